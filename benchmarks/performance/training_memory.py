"""What one training step of the paper-sized models costs: memory, FLOPs, parameters and time.

For DP-DiT (``prop,vision``: one DiT on every input), FDP's base (``prop>vision`` phase 1: a DiT on
the proprioception alone) and FDP's block-wise residual (phase 2: the ViT residual with conv zero
layers over the frozen base), with the paper's DiT-S (12 layers x 384, 6 heads) and
``benchmarks/performance/speed.py``'s ``cameras`` setting (state 27, two 96x96 cameras, 2 observation steps, a
16 x 28 action chunk), batch 64 (the paper's). A step is what ``lerobot-train`` runs: forward,
backward, gradient clipping, AdamW (the policy's preset), and the EMA update.

Each model is measured in a fresh subprocess, so that no other model's memory is counted:

- ``CPU step peak RSS``: the process's peak resident memory over ``--steps`` steps (``VmHWM`` of
  ``/proc/self/status``, reset through ``/proc/self/clear_refs`` just before the first step) minus
  its resident memory before that step, when the model, its weights and the batch already exist:
  the gradients, AdamW's and the EMA's state, and the activations autograd keeps;
- ``process peak RSS``: the same process's peak, everything included (Python, torch, LeRobot, the
  weights): what the training process needs on this machine;
- ``weights + grads + AdamW + EMA``: computed, float32: every weight, then per trainable weight its
  gradient, AdamW's two moments and the EMA shadow (a frozen base's weights count once);
- ``GFLOP / step``: ``torch.utils.flop_counter.FlopCounterMode`` over one forward and backward
  (matrix products, convolutions, attention; element-wise work is not counted), counted at batch
  ``--flop-batch`` and scaled to the batch (each counted operation is per sample: the count is
  linear in the batch);
- ``CPU s / step``: the mean over the steps after the first (which allocates the optimiser state);
- on a GPU, when ``torch.cuda.is_available()``: ``torch.cuda.max_memory_allocated`` over the steps
  (weights included) and the time per step; else those columns say it was not measured.

Run from the repository root (on two shared CPU cores: about 5 minutes for DP-DiT, 2 for each FDP phase):

    .venv/bin/python -m benchmarks.performance.training_memory
    .venv/bin/python -m benchmarks.performance.training_memory --steps 3 --batch 64
"""

from __future__ import annotations

import argparse
import gc
import json
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from lerobot.policies.factory import make_pre_post_processors
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.performance.latency import placeholder_stats
from benchmarks.performance.speed import SETTINGS, machine, policy_features, random_batch
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

SETTING = "cameras"
MODELS = ("DP-DiT", "FDP base", "FDP blockwise residual")  # in this order: the base child saves the residual's base
LABELS = {
    "DP-DiT": "DP-DiT (prop,vision)",
    "FDP base": "FDP base (prop)",
    "FDP blockwise residual": "FDP block-wise residual (prop>vision, base frozen)",
}
RESULT = "RESULT "  # the prefix of a child's result line


def build(name: str, args, workdir: Path) -> FDPPolicy:
    """The model ``name`` on ``args.device``, float32, configured as ``benchmarks/performance/speed.py`` and
    ``benchmarks/performance/latency.py`` configure it (paper-sized unless ``--dim``/``--layers``/``--heads``)."""
    inputs, outputs = policy_features(SETTING)
    _, joint, prioritised = SETTINGS[SETTING]
    common = {"input_features": inputs, "output_features": outputs, "device": args.device}
    size = {"dim_model": args.dim, "n_layers": args.layers, "n_heads": args.heads}
    torch.manual_seed(0)
    if name == "DP-DiT":
        policy = FDPPolicy(FDPConfig(priority=joint, **common, **size))
    elif name == "FDP base":
        policy = FDPPolicy(FDPConfig(priority=prioritised, **common, **size))
    else:  # the residual adopts its base's architecture
        config = FDPConfig(priority=prioritised, phase="residual", composition="blockwise", zero_layer="conv",
                           base_path=str(workdir / "base"), **common)
        policy = FDPPolicy(config)
    return policy.to(args.device)


def save_base(policy: FDPPolicy, workdir: Path) -> None:
    """The base checkpoint the residual trains over, saved as ``lerobot-train`` saves one."""
    policy.save_pretrained(workdir / "base")
    for processor in make_pre_post_processors(policy.config, dataset_stats=placeholder_stats(SETTING)):
        processor.save_pretrained(workdir / "base")


def train_step(policy: FDPPolicy, batch: dict[str, torch.Tensor], optimizer: torch.optim.Optimizer) -> None:
    """One step as ``lerobot-train``'s ``update_policy`` runs it (float32, no sample weights)."""
    loss, _ = policy.forward(batch)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
    optimizer.step()
    optimizer.zero_grad()
    policy.update()


def status_kib(field: str) -> int:
    return int(re.search(rf"^{field}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.MULTILINE).group(1))


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure(name: str, args, workdir: Path) -> dict:
    """In a fresh process: build the model and a batch, run ``args.steps`` steps, count FLOPs."""
    device = args.device
    policy = build(name, args, workdir)
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    batch = random_batch(SETTING, args.batch, device, with_action=True)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    result = {
        "params_m": (trainable + frozen) / 1e6,
        "trainable_m": trainable / 1e6,
        "state_mib": 4 * (frozen + 5 * trainable) / 2**20,  # weights; per trainable: grad, m, v, EMA shadow
    }
    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    else:
        rss_before = status_kib("VmRSS")
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
    seconds = []
    for _ in range(args.steps):
        sync(device)
        start = time.perf_counter()
        train_step(policy, batch, optimizer)
        sync(device)
        seconds.append(time.perf_counter() - start)
    result["s_per_step"] = statistics.mean(seconds[1:] or seconds)
    result["first_step_s"] = seconds[0]
    if device.startswith("cuda"):
        result["gpu_peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
        return result
    result["step_rss_mib"] = (status_kib("VmHWM") - rss_before) / 2**10
    result["process_peak_mib"] = max(status_kib("VmHWM"), _rusage_peak_kib()) / 2**10
    result["gflop"] = step_flops(policy, args.flop_batch) * args.batch / args.flop_batch / 1e9
    optimizer.zero_grad()
    if name == "FDP base":
        save_base(policy, workdir)
    return result


def step_flops(policy: FDPPolicy, batch_size: int) -> int:
    """FLOPs of one forward and backward at ``batch_size`` (every counted operation is per sample, so
    the count is linear in the batch: a small batch gives the count at any batch, at a fraction of
    the time). Run after the memory measurement: its bookkeeping is not counted there."""
    batch = random_batch(SETTING, batch_size, next(policy.parameters()).device.type, with_action=True)
    with FlopCounterMode(display=False) as counter:
        loss, _ = policy.forward(batch)
        loss.backward()
    return counter.get_total_flops()


def _rusage_peak_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


def run_child(name: str, device: str, args, workdir: Path) -> dict:
    command = [sys.executable, "-m", "benchmarks.performance.training_memory", "--child", name, "--device", device,
               "--workdir", str(workdir), "--steps", str(args.steps), "--batch", str(args.batch),
               "--flop-batch", str(args.flop_batch),
               "--dim", str(args.dim), "--layers", str(args.layers), "--heads", str(args.heads)]
    done = subprocess.run(command, check=False, capture_output=True, text=True, cwd=Path(__file__).parents[2])
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT)]
    if done.returncode or not lines:
        raise RuntimeError(f"{name} on {device} failed:\n{done.stderr[-3000:]}")
    return json.loads(lines[-1][len(RESULT):])


def table(cpu: dict[str, dict], gpu: dict[str, dict] | None) -> str:
    lines = [
        (
            "| model | params (M) | trainable (M) | GFLOP / step (fwd+bwd) | weights + grads + AdamW + EMA (MiB) "
            "| CPU step peak RSS (MiB) | process peak RSS (MiB) | CPU s / step | GPU peak allocated (MiB) | GPU ms / step |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, row in cpu.items():
        if gpu is None:
            gpu_cells = ["not measured: no GPU"] * 2
        else:
            gpu_cells = [f"{gpu[name]['gpu_peak_mib']:.0f}", f"{gpu[name]['s_per_step'] * 1000:.0f}"]
        cells = [f"{row['params_m']:.1f}", f"{row['trainable_m']:.1f}", f"{row['gflop']:.0f}",
                 f"{row['state_mib']:.0f}", f"{row['step_rss_mib']:.0f}", f"{row['process_peak_mib']:.0f}",
                 f"{row['s_per_step']:.1f}", *gpu_cells]
        lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3, help="training steps per model (time: all but the first)")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--flop-batch", type=int, default=4, help="batch the FLOPs are counted at, then scaled")
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--device", default="cpu", help=argparse.SUPPRESS)  # a child's device
    parser.add_argument("--child", choices=MODELS, help=argparse.SUPPRESS)  # measure one model, print its result
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(RESULT + json.dumps(measure(args.child, args, args.workdir)), flush=True)
        return

    gpu_name = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    print(f"# {machine('cpu')}; GPU: {gpu_name or 'none'}; DiT {args.layers}x{args.dim} ({args.heads} heads); "
          f"state + two 96x96 cameras, 2 observation steps; batch {args.batch}; {args.steps} steps per model\n")
    with tempfile.TemporaryDirectory() as tmp:
        cpu = {name: run_child(name, "cpu", args, Path(tmp)) for name in MODELS}
        gpu = {name: run_child(name, "cuda", args, Path(tmp)) for name in MODELS} if gpu_name else None
    print(table(cpu, gpu))
    if gpu is None:
        print("\nGPU: not measured: no GPU (torch.cuda.is_available() is False).")
    first = ", ".join(f"{name} {row['first_step_s']:.1f} s" for name, row in cpu.items())
    print(f"\nFirst CPU step (allocates AdamW's and the EMA's state): {first}.")


if __name__ == "__main__":
    main()
