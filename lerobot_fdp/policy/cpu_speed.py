"""Whether a reduced-precision setting is fast on this CPU, measured when the policy is loaded.

``--policy.dtype=bfloat16`` runs on native units only on CPUs that have them (AVX-512-BF16, AMX);
elsewhere torch emulates it, several times slower than float32 (5x on a 2-core AVX2 AMD EPYC,
``docs/inference.md``). ``--policy.inference_quantization=int8`` pays off where torch's quantized engine
has fast int8 kernels (VNNI); a torch without the kernels is refused by ``quantization.check_int8_kernels``.

:func:`warn_of_slow_settings` times a DiT-S-sized MLP (256 -> 1024 -> 256 on 64 rows; best of 9, interleaved,
a few milliseconds) in float32 and in the setting, as the policy runs it (bf16 weights under autocast,
``inference_weights``; the int8 Linear of ``quantization``): a setting measured slower than float32 by more than :data:`SLOWER` is logged as a
warning naming the flag, the measured ratio and the alternative. Nothing is measured for float32 or off
the CPU; the result is kept per setting for the process.
"""

from __future__ import annotations

import copy
import functools
import logging
import time
from collections.abc import Callable

import torch
from torch import nn

from lerobot_fdp.policy.quantization import int8_linear

logger = logging.getLogger(__name__)

SLOWER = 1.2  # a setting this much slower than float32 (or more) is warned of


def _probe() -> nn.Module:
    generator = torch.Generator().manual_seed(0)
    probe = nn.Sequential(nn.Linear(256, 1024), nn.GELU(), nn.Linear(1024, 256)).eval()
    with torch.no_grad():
        for parameter in probe.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.05)
    return probe


def _best_ratio(run: Callable[[], object], reference: Callable[[], object], repeats: int = 9) -> float:
    """The best time of ``run`` over the best of ``reference``, the two interleaved (a busy machine
    slows both alike)."""
    run(), reference()  # warm-up (kernel selection, first-call allocations)
    best = [float("inf"), float("inf")]
    for _ in range(repeats):
        for index, function in enumerate((run, reference)):
            start = time.perf_counter()
            function()
            best[index] = min(best[index], time.perf_counter() - start)
    return best[0] / best[1]


@functools.cache
def measured_slowdown(setting: str) -> float:
    """The setting's time over float32's on the probe MLP (> 1: slower), on this CPU, once per process.
    ``setting``: ``bfloat16`` (autocast, as the policy runs) or ``int8`` (torch.ao dynamic quantisation)."""
    probe, x = _probe(), torch.randn(64, 256, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        if setting == "bfloat16":  # the weights stored in bf16 (inference_weights), autocast
            bf16 = copy.deepcopy(probe).to(torch.bfloat16)

            def run():
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return bf16(x)

        elif setting == "int8":
            quantized = nn.Sequential(int8_linear(probe[0]), probe[1], int8_linear(probe[2]))

            def run():
                return quantized(x)

        else:
            raise ValueError(f"no probe for {setting!r}: bfloat16 | int8")
        return _best_ratio(run, lambda: probe(x))


def warn_of_slow_settings(device: str | None, dtype: str, quantization: str) -> None:
    """Warn of each setting measured slower than float32 on this CPU (nothing off the CPU)."""
    if (torch.device(device).type if device else "cpu") != "cpu":
        return
    if quantization == "int8":
        _warn_if_slow("--policy.inference_quantization=int8", "int8", "--policy.inference_quantization=none")
    if dtype == "bfloat16":
        _warn_if_slow("--policy.dtype=bfloat16", "bfloat16", "--policy.dtype=float32 (or int8 inference)")


def _warn_if_slow(flag: str, setting: str, alternative: str) -> None:
    ratio = measured_slowdown(setting)
    if ratio > SLOWER:
        logger.warning(
            "%s measured %.1fx slower than float32 on this CPU (%s; a 256x1024 MLP timed at policy load): "
            "this CPU has no fast %s kernels, so torch emulates them. Use %s.",
            flag, ratio, torch.backends.cpu.get_cpu_capability(), setting, alternative,
        )
