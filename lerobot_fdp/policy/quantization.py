"""Int8 inference on a CPU (``--policy.inference_quantization=int8``).

At batch 1, sampling a chunk is bound by reading the denoising networks' weights from memory once
per denoising step. ``Int8Inference`` holds int8 copies of those networks' ``nn.Linear`` layers
(torch.ao dynamic quantisation: int8 weights with one scale per output channel, activations
quantised per call, fbgemm/onednn kernels) and swaps them in for the duration of one chunk's
sampling (``swapped``). Dynamic quantisation is the one used, not weight-only int8
(``torch._weight_int8pack_mm``); the measurements that chose it, and int8's latency and accuracy,
are in docs/inference.md.

The float32 weights stay the policy's parameters: ``state_dict``, ``save_pretrained``, training and
the EMA never see int8, and nothing is quantised outside sampling. The int8 copies are rebuilt when
the float32 weights change (an optimizer step, ``load_state_dict``, ``.to()``, the EMA swap), so they
never go stale; a policy moved off the CPU (LeRobot's policy server moves it to ``--policy_device``)
raises at its next chunk instead of quantising weights that int8 does not run on. Quantised: every
Linear the denoising loop runs (the DiTs' blocks, final layers, action embeddings and AdaLN
modulations; the block-wise residual's blocks, action embedding and zero layers); not the
observation encoders, the block-wise tokenizer or the conditioning embedding, which run once per
chunk and gain nothing from it, nor the small timestep MLPs (``FLOAT32_MODULES``). By default
(``--policy.int8_scope=base``) the residual levels' Linears stay float32 too, so that int8 cannot round
away what the residual adds; ``all`` quantises them (``docs/inference.md``).
"""

from __future__ import annotations

import copy
import logging
import warnings

import torch
from torch import nn

from lerobot_fdp.policy.inference_weights import InferenceWeights

logger = logging.getLogger(__name__)

QUANTIZATIONS = ("none", "int8")
# Which denoising networks int8 rounds (``--policy.int8_scope``): the base alone, the residuals kept
# float32 [default], or every network the denoising loop runs.
INT8_SCOPES = ("base", "all")
# Submodules whose Linears stay float32: those run once per chunk, not once per denoising step (the
# observation encoders, the block-wise tokenizer, the conditioning embedding), and the timestep MLPs
# (two D x D layers, which read their weight's dtype; the base's run once per chunk too).
FLOAT32_MODULES = ("encoder", "tokenizer", "cond_embed", "time_embed")


def check_int8_settings(device: str | None, dtype: str, compile_model: bool) -> None:
    """What the config alone can tell: int8 runs on a CPU, in float32, eagerly."""
    device_type = torch.device(device).type if device else "cpu"
    if device_type != "cpu":
        raise ValueError(
            f"--policy.inference_quantization=int8 runs on a CPU only (--policy.device={device}); "
            "use --policy.inference_quantization=none on a GPU."
        )
    if dtype != "float32":
        raise ValueError(
            f"--policy.inference_quantization=int8 runs with --policy.dtype=float32 (got {dtype}); "
            "int8 takes the place of reduced precision."
        )
    if compile_model:
        raise ValueError(
            "--policy.inference_quantization=int8 runs eagerly; set --policy.compile_model=false "
            "(or --policy.inference_quantization=none)."
        )


def check_int8_kernels() -> None:
    """Raise naming the flag where this PyTorch build has no int8 CPU kernels."""
    engine = torch.backends.quantized.engine
    if engine == "none" or engine not in torch.backends.quantized.supported_engines:
        raise ValueError(
            f"--policy.inference_quantization=int8 needs PyTorch's quantized CPU kernels, but its engine is "
            f"'{engine}' (supported here: {torch.backends.quantized.supported_engines}); "
            "use --policy.inference_quantization=none."
        )
    try:
        int8_linear(nn.Linear(8, 8))(torch.zeros(1, 8))
    except (RuntimeError, NotImplementedError) as error:
        raise ValueError(
            f"--policy.inference_quantization=int8: PyTorch's int8 Linear kernel does not run here ({error}); "
            "use --policy.inference_quantization=none."
        ) from error


def int8_linear(linear: nn.Linear) -> nn.Module:
    """A dynamically quantised copy of ``linear`` (int8 weights, per-output-channel scales)."""
    from torch.ao.nn.quantized.dynamic import Linear as DynamicInt8Linear
    from torch.ao.quantization import per_channel_dynamic_qconfig

    float_linear = copy.copy(linear)  # shares the weights; the qconfig goes on the copy only
    float_linear.qconfig = per_channel_dynamic_qconfig
    with warnings.catch_warnings():  # torch.ao's eager quantisation announces its move to torchao
        warnings.simplefilter("ignore", DeprecationWarning)
        return DynamicInt8Linear.from_float(float_linear)


def denoising_linears(model: nn.Module, scope: str = "all") -> dict[str, nn.Linear]:
    """{qualified name: Linear} of every Linear the denoising loop runs (see the module docstring);
    with ``scope="base"`` not those inside ``model.residual_levels`` (``FDPModel``'s residual networks)."""
    if scope not in INT8_SCOPES:
        raise ValueError(f"--policy.int8_scope={scope!r} must be one of {', '.join(INT8_SCOPES)}.")
    levels = getattr(model, "residual_levels", []) if scope == "base" else []
    residual = {id(module) for level in levels for module in level.modules()}
    return {
        name: module
        for name, module in model.named_modules()
        if type(module) is nn.Linear and not set(name.split(".")) & set(FLOAT32_MODULES) and id(module) not in residual
    }


class Int8Inference(InferenceWeights):
    """Int8 copies of a policy's denoising Linears, swapped in while it samples
    (``inference_weights.InferenceWeights``). Built for a policy loaded for inference
    (``FDPPolicy.from_pretrained``); raises before any episode where this CPU cannot run int8."""

    def __init__(self, policy: nn.Module, scope: str | None = None, keep_float: tuple[str, ...] = (),
                 swaps=None):
        """``policy``: the module holding the denoising networks (``FDPModel``: ``base``, ``residual``,
        ...), with its ``config``. ``scope``: ``--policy.int8_scope`` (None: the config's).
        ``keep_float``: prefixes of qualified Linear names also kept float32 (a measurement's knob:
        ``benchmarks.performance.inference_fidelity``). ``swaps``: the policy's ``TrainingLifecycle``
        (``InferenceWeights``)."""
        super().__init__(swaps)
        device = next(policy.parameters()).device
        check_int8_settings(str(device), policy.config.dtype, policy.config.compile_model)
        check_int8_kernels()
        self.scope = policy.config.int8_scope if scope is None else scope
        self.keep_float = tuple(keep_float)
        self.refresh(policy)
        logger.info(
            "FDP: int8 inference (--policy.inference_quantization=int8, --policy.int8_scope=%s): %d Linear "
            "layers of the denoising networks run with int8 weights (torch.ao dynamic quantisation, per "
            "output channel).",
            self.scope,
            len(self._copies),
        )

    def layers(self, model: nn.Module) -> dict[str, nn.Module]:
        return {name: linear for name, linear in denoising_linears(model, self.scope).items()
                if not name.startswith(self.keep_float)}

    def copy(self, layer: nn.Module) -> nn.Module:
        return int8_linear(layer)

    def check(self, layers: dict[str, nn.Module]) -> None:
        """int8 copies are built from CPU weights only: a policy moved elsewhere after loading (LeRobot's
        policy server moves it to the client's --policy_device) raises, naming both."""
        for name, linear in layers.items():
            device = linear.weight.device
            if device.type != "cpu":
                raise RuntimeError(
                    f"--policy.inference_quantization=int8 runs on a CPU only, but the policy's weights are on "
                    f"{device} ({name}.weight), moved there after loading (e.g. by LeRobot's policy server, "
                    f"--policy_device={device.type}): keep the policy on the CPU (--policy_device=cpu), or load "
                    "it with --policy.inference_quantization=none."
                )
