"""Does a bfloat16 training run track float32's? The same ``lerobot-train`` run twice, once with
``--policy.dtype=bfloat16``: the base phase, then the block-wise residual over each run's own base,
on Adroit Door demonstrations recorded by the project's expert. Prints both loss curves' last
points and their ratio, and plots them.

    .venv/bin/python -m benchmarks.performance.precision --root runs/precision          # ~10 min on 2 CPU cores
    .venv/bin/python -m benchmarks.performance.precision --root runs/precision --device cuda --steps 5000

On CPUs without AMX or AVX-512-BF16 bfloat16 is emulated, so the bf16 run is slower there; the
question here is only whether its loss tracks float32's.
"""

from __future__ import annotations

import argparse
import re
import subprocess
from pathlib import Path

from benchmarks.harness.runner import BIN, ENV

LOSS = re.compile(r"step:(\d+)\S* .*?loss:([0-9.]+)")


def train(root: Path, data: Path, name: str, args, *flags: str) -> list[tuple[int, float]]:
    """One ``lerobot-train`` run (skipped if its log is complete); its (step, loss) log lines."""
    out, log = root / name, root / f"{name}.log"
    if not (out / "checkpoints" / "last").exists():
        command = [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/door",
            f"--dataset.root={data}",
            "--policy.type=fdp",
            "--policy.push_to_hub=false",
            f"--policy.device={args.device}",
            "--policy.dim_model=128",
            "--policy.n_layers=4",
            "--policy.n_heads=4",
            "--policy.scheduler_warmup_steps=50",
            "--policy.optimizer_lr=5e-4",
            f"--steps={args.steps}",
            f"--batch_size={args.batch_size}",
            f"--log_freq={args.log_freq}",
            f"--save_freq={args.steps}",
            "--num_workers=0",
            "--seed=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
            *flags,
        ]
        with log.open("w") as stream:
            subprocess.run(command, env=ENV, stdout=stream, stderr=subprocess.STDOUT, check=True)
    return [(int(step), float(loss)) for step, loss in LOSS.findall(log.read_text())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("runs/precision"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--log-freq", type=int, default=20)
    args = parser.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)

    data = args.root / "door"
    if not (data / "meta" / "info.json").exists():
        record = [str(BIN / "lerobot-fdp-record"), "--env", "adroit", "--task", "door", "--episodes", str(args.demos)]
        subprocess.run([*record, "--output", str(data)], env=ENV, check=True, stdout=subprocess.DEVNULL)

    curves = {}
    for dtype in ("float32", "bfloat16"):
        priority = "--policy.priority=prop>env-state"
        base = train(args.root, data, f"base-{dtype}", args, priority, f"--policy.dtype={dtype}")
        base_dir = args.root / f"base-{dtype}" / "checkpoints" / "last"
        residual = train(
            args.root, data, f"residual-{dtype}", args, priority, f"--policy.dtype={dtype}",
            "--policy.phase=residual", f"--policy.base_path={base_dir}",
        )
        curves[dtype] = {"base": base, "residual": residual}

    print("| phase | last loss float32 | last loss bfloat16 | bf16 / fp32 | mean absolute gap over the curve |")
    print("|---|---:|---:|---:|---:|")
    for phase in ("base", "residual"):
        fp32, bf16 = curves["float32"][phase], curves["bfloat16"][phase]
        gap = sum(abs(a[1] - b[1]) for a, b in zip(fp32, bf16, strict=True)) / len(fp32)
        print(f"| {phase} | {fp32[-1][1]:.4f} | {bf16[-1][1]:.4f} | {bf16[-1][1] / fp32[-1][1]:.3f} | {gap:.4f} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for axis, phase in zip(axes, ("base", "residual"), strict=True):
        for dtype, style in (("float32", "-"), ("bfloat16", "--")):
            steps, losses = zip(*curves[dtype][phase], strict=True)
            axis.plot(steps, losses, style, label=dtype)
        axis.set(title=f"FDP {phase} (Door, prop>env-state)", xlabel="step", ylabel="training loss", yscale="log")
        axis.legend()
    figure.tight_layout()
    figure.savefig(args.root / "precision.png", dpi=110)
    print(f"\nplot: {args.root / 'precision.png'}")


if __name__ == "__main__":
    main()
