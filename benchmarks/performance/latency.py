"""Chunk latency at batch 1 for few-step samplers and int8 CPU inference, in one interleaved run.

For DP-DiT (FDP's base on every modality), FDP block-wise (conv zero layers) and LeRobot's own
``diffusion`` policy (UNet), at each sampler setting (``--samplers``, default DDIM 8, DPM-Solver++ 4,
DPM-Solver++ 2, UniPC 4; ``dpm3``: DPM-Solver++ 3) and precision (float32; ``bf16``: bfloat16 autocast; int8: ``--policy.inference_quantization=int8``'s
``Int8Inference`` for FDP, its default ``--policy.int8_scope=base`` keeping the residual float32, and
``int8-all`` with the residual in int8 too (FDP only); torch.ao's dynamic int8 of the UNet's Linear
layers for LeRobot's policy; ``bf16`` for FDP as ``--policy.dtype=bfloat16`` loads it, the Linear and
convolution weights stored in bf16 once, and ``bf16-cast``, FDP only, autocast over the float32 weights,
cast at every call: the difference is ``inference_weights.ReducedPrecisionWeights``'s gain; ``fp32+compile``
and ``bf16+compile``, FDP only: the same with ``--policy.compile_model=true``, ``torch.compile`` of the
denoising step, its compile time paid in the warm-up),
in the settings of ``benchmarks/performance/speed.py`` (``lowdim``: Adroit Door's shapes; ``cameras``: state
and two 96x96 cameras; ``door-cameras``, not run by default: Adroit Door's shapes and the two cameras,
issue 62's table). Every (model, sampler, precision) cell is timed once per round, rounds
interleaved, so machine noise hits all cells alike; p50 and p90 over ``--repeats`` rounds.

``CPU ms``: this process's CPU time per chunk (all its threads), which a machine shared with other
jobs inflates less than the wall time. ``max abs d``: the largest difference of the cell's chunk
from the same model's float32 DDIM 8 chunk, and of an int8 chunk from the float32 one of the same
sampler, for the same observation and initial noise (normalised action units). The weights are
untrained, as in ``speed.py``: an untrained noise prediction defines no consistent denoising path,
so the first column says little about samplers (``tests/test_samplers.py`` measures them on an exact
Gaussian noise prediction); the second is int8's numerical effect on these networks. LeRobot's policy takes DPM-Solver++ / UniPC through the same schedulers
(``lerobot_fdp.policy.samplers``) swapped into its ``noise_scheduler``. Run from the repository root:

    .venv/bin/python -m benchmarks.performance.latency                        # both settings, DiT-S, 7 rounds
    .venv/bin/python -m benchmarks.performance.latency --settings cameras --models "DP-DiT" "FDP blockwise (conv)"
    .venv/bin/python -m benchmarks.performance.latency --settings door-cameras --samplers ddim8 dpm4 dpm3 \
        --precisions fp32 bf16 bf16-cast int8 --repeats 5          # issue 62 item 3's table
"""

from __future__ import annotations

import argparse
import copy
from contextlib import nullcontext
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from torch import nn

from benchmarks.performance.speed import ACTION, DEFAULT_SETTINGS, SETTINGS, machine, policy_features, random_batch
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.inference_weights import ReducedPrecisionWeights
from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.quantization import Int8Inference
from lerobot_fdp.policy.samplers import make_sampler

MODELS = ("DP-DiT", "FDP blockwise (conv)", "LeRobot diffusion (UNet)")
REFERENCE = "DP-DiT"
SAMPLER_SETTINGS = {"ddim8": ("ddim", 8), "dpm4": ("dpm_solver", 4), "dpm3": ("dpm_solver", 3), "dpm2": ("dpm_solver", 2),
                    "unipc4": ("unipc", 4)}
LABELS = {"ddim8": "DDIM 8", "dpm4": "DPM-Solver++ 4", "dpm3": "DPM-Solver++ 3", "dpm2": "DPM-Solver++ 2",
          "unipc4": "UniPC 4"}
# int8: --policy.inference_quantization=int8 as loaded (its default --policy.int8_scope=base: the residual
# float32); int8-all: every denoising network in int8 (FDP only; for the others it is int8); bf16: the
# networks under bfloat16 autocast (--policy.dtype=bfloat16; native only on AVX-512-BF16 or AMX CPUs), for FDP
# with the weights stored in bf16 as an inference load does; bf16-cast: autocast over the float32 weights (FDP only).
PRECISIONS = ("fp32", "int8", "int8-all", "bf16", "bf16-cast", "fp32+compile", "bf16+compile")
DEFAULT_SAMPLERS = ("ddim8", "dpm4", "dpm2", "unipc4")
DEFAULT_PRECISIONS = ("fp32", "int8", "int8-all")


def placeholder_stats(setting: str) -> dict[str, dict[str, torch.Tensor]]:
    """Identity-like normalisation statistics of the setting's features (the base checkpoint needs some)."""
    inputs, outputs = policy_features(setting)
    stats = {}
    for key, feature in {**inputs, **outputs}.items():
        shape = (feature.shape[0], 1, 1) if len(feature.shape) == 3 else feature.shape
        stats[key] = {"mean": torch.zeros(shape), "std": torch.ones(shape), "min": -torch.ones(shape),
                      "max": torch.ones(shape)}
    return stats


class Cell:
    """One model with a switch for each sampler setting and precision."""

    def __init__(self, name: str, model: nn.Module):
        self.name, self.model = name, model
        self.is_fdp = isinstance(model, FDPPolicy)
        if self.is_fdp:
            scheduler = model.model.noise_scheduler
            # as from_pretrained builds it for --policy.inference_quantization=int8
            self.copies = {scope: Int8Inference(model.model, scope=name, swaps=model.lifecycle)
                           for scope, name in (("int8", "base"), ("int8-all", "all"))}
            self.copies["bf16"] = ReducedPrecisionWeights(model.model, torch.bfloat16, swaps=model.lifecycle)
        else:
            scheduler = model.diffusion.noise_scheduler
            self.float_unet = model.diffusion.unet
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                self.int8_unet = torch.ao.quantization.quantize_dynamic(
                    copy.deepcopy(self.float_unet), {nn.Linear: torch.ao.quantization.per_channel_dynamic_qconfig}
                )
        self.samplers = {key: make_sampler(name, scheduler, steps) for key, (name, steps) in SAMPLER_SETTINGS.items()}

    def select(self, sampler: str, precision: str) -> None:
        steps = SAMPLER_SETTINGS[sampler][1]
        self.bf16 = precision.startswith("bf16")
        if self.is_fdp:
            self.model.model.sampler = self.samplers[sampler]
            self.model.config.num_inference_steps = steps
            self.model.model.inference_weights = self.copies.get(precision.removesuffix("+compile"))
            self.model.config.compile_model = precision.endswith("+compile")  # FDPModel._denoiser reads it
            self.model.config.dtype = "bfloat16" if self.bf16 else "float32"  # FDPModel.autocast reads it
        else:
            self.model.diffusion.noise_scheduler = self.samplers[sampler]
            self.model.diffusion.num_inference_steps = steps
            self.model.diffusion.unet = self.int8_unet if precision.startswith("int8") else self.float_unet

    def runs(self, precision: str) -> bool:
        """int8-all differs from int8 only where there is a residual (FDP's composition); bf16-cast
        from bf16 only where bf16 stores the weights (FDP); compiled cells are FDP's."""
        if precision == "bf16-cast" or precision.endswith("+compile"):
            return self.is_fdp
        return precision != "int8-all" or (self.is_fdp and self.model.config.phase == "residual")

    @torch.no_grad()
    def chunk(self, observation: dict[str, torch.Tensor], noise: torch.Tensor | None) -> tuple[float, float, torch.Tensor]:
        """(wall seconds, this process's CPU seconds, the chunk)."""
        self.model.eval()
        self.model.reset()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if self.bf16 and not self.is_fdp else nullcontext()
        start, start_cpu = time.perf_counter(), time.process_time()
        with autocast:
            actions = self.model.predict_action_chunk(observation, noise=noise)
        return time.perf_counter() - start, time.process_time() - start_cpu, actions


def build(setting: str, args, workdir: Path) -> list[Cell]:
    inputs, outputs = policy_features(setting)
    _, joint, prioritised = SETTINGS[setting]
    common = dict(input_features=inputs, output_features=outputs, device="cpu", dim_model=args.dim,
                  n_layers=args.layers, n_heads=args.heads)
    torch.manual_seed(0)
    models = {}
    if "DP-DiT" in args.models:
        models["DP-DiT"] = FDPPolicy(FDPConfig(priority=joint, **common))
    if "FDP blockwise (conv)" in args.models:
        base = FDPPolicy(FDPConfig(priority=prioritised, **common))
        base.save_pretrained(workdir / "base")
        for processor in make_pre_post_processors(base.config, dataset_stats=placeholder_stats(setting)):
            processor.save_pretrained(workdir / "base")
        residual = {k: v for k, v in common.items() if k not in ("dim_model", "n_layers", "n_heads")}
        config = FDPConfig(priority=prioritised, phase="residual", composition="blockwise", zero_layer="conv",
                           base_path=str(workdir / "base"), **residual)
        models["FDP blockwise (conv)"] = FDPPolicy(config)
    if "LeRobot diffusion (UNet)" in args.models:
        diffusion = DiffusionConfig(input_features=inputs, output_features=outputs, horizon=16, n_action_steps=8,
                                    noise_scheduler_type="DDIM", num_inference_steps=8, pretrained_backbone_weights=None,
                                    use_group_norm=True, crop_shape=None, device="cpu")
        models["LeRobot diffusion (UNet)"] = DiffusionPolicy(diffusion)
    return [Cell(name, model.eval()) for name, model in models.items()]


def percentile(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1] if len(values) > 1 else values[0]


def measure(setting: str, args, workdir: Path) -> str:
    cells = build(setting, args, workdir)
    observation = random_batch(setting, 1, "cpu", with_action=False)
    noise = torch.randn(1, 16, ACTION, generator=torch.Generator().manual_seed(0))
    keys = [(cell, sampler, precision) for cell in cells for sampler in args.samplers for precision in args.precisions
            if cell.runs(precision)]
    deviation, int8_deviation = {}, {}
    for cell in cells:  # warm-up, and each cell's chunk from the same noise against float32 DDIM 8
        cell.select("ddim8", "fp32")
        *_, reference = cell.chunk(observation, noise.clone())
        for sampler in args.samplers:
            chunks = {}
            for precision in filter(cell.runs, args.precisions):
                cell.select(sampler, precision)
                *_, chunks[precision] = cell.chunk(observation, noise.clone())
                deviation[cell.name, sampler, precision] = float((chunks[precision] - reference).abs().max())
            for precision in chunks.keys() - {"fp32"}:  # int8's or bf16's numerical effect
                if "fp32" in chunks:
                    int8_deviation[cell.name, sampler, precision] = float((chunks[precision] - chunks["fp32"]).abs().max())
    times = {(cell.name, sampler, precision): [] for cell, sampler, precision in keys}
    cpu_times = {key: [] for key in times}
    for _ in range(args.repeats):
        for cell, sampler, precision in keys:
            cell.select(sampler, precision)
            seconds, cpu_seconds, _ = cell.chunk(observation, None)
            times[cell.name, sampler, precision].append(seconds)
            cpu_times[cell.name, sampler, precision].append(cpu_seconds)
    p50 = {key: statistics.median(values) * 1000 for key, values in times.items()}
    p90 = {key: percentile(values, 90) * 1000 for key, values in times.items()}
    cpu = {key: statistics.median(values) * 1000 for key, values in cpu_times.items()}
    lines = [
        f"### {setting}: {', '.join(SETTINGS[setting][0])}",
        "",
        "| model | sampler | precision | p50 ms | p90 ms | CPU ms (p50) | p50 / DP-DiT (same setting) "
        "| p50 / own fp32 DDIM 8 | max abs d to fp32 DDIM 8 | max abs d int8 or bf16 to fp32 (same sampler) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for cell in cells:
        name = cell.name
        for sampler in args.samplers:
            for precision in filter(cell.runs, args.precisions):
                key = (name, sampler, precision)
                reference = p50.get((REFERENCE, sampler, "int8" if precision == "int8-all" else precision))
                ratio = f"{p50[key] / reference:.2f}x" if reference else "-"
                own = p50.get((name, "ddim8", "fp32"))
                speedup = f"{p50[key] / own:.2f}x" if own else "-"
                quantised = int8_deviation.get(key)
                lines.append(f"| {name} | {LABELS[sampler]} | {precision} | {p50[key]:.0f} | {p90[key]:.0f} | {cpu[key]:.0f} | {ratio} | "
                             f"{speedup} | {deviation[key]:.3f} | {'-' if quantised is None else f'{quantised:.3f}'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--samplers", nargs="+", default=list(DEFAULT_SAMPLERS), choices=list(SAMPLER_SETTINGS))
    parser.add_argument("--precisions", nargs="+", default=list(DEFAULT_PRECISIONS), choices=list(PRECISIONS))
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=7, help="interleaved rounds (p50 and p90 over them)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"# {machine('cpu')}; DiT {args.layers}x{args.dim} ({args.heads} heads); chunk latency at batch 1; "
          f"{args.repeats} interleaved rounds\n")
    with tempfile.TemporaryDirectory() as tmp:
        for setting in args.settings:
            print(measure(setting, args, Path(tmp) / setting), "\n", flush=True)


if __name__ == "__main__":
    main()
