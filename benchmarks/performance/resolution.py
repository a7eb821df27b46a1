"""Camera resolution: what two 480x640 cameras cost FDP, against the same data at 96x96.

1. Parameter counts of the base (``prop>vision``), DP-DiT (``prop,vision``) and FDP's block-wise
   residual (``prop>vision``, conv zero layers, over that base) for two 96x96 and two 480x640
   cameras with the default ``--policy.resize_shape`` (a 96x96 bound), and what the residual would
   have without the bound (its patch is the whole camera image).
2. A training step, data loading included, through ``lerobot-train`` itself: two datasets written
   with ``LeRobotDataset.create(use_videos=True)`` as ``lerobot-record`` writes them (two mp4 cameras,
   a 6-DoF arm), the same frames at 480x640 and resized to 96x96. Each model trains ``--warmup +
   --steps`` steps on each (``--log_freq=1``); a step is the logged ``data_s + updt_s`` (the wait for
   the batch, lerobot-train's uint8-to-float conversion and the preprocessor, with the resize, then
   forward, backward, optimizer and EMA), median over the measured steps. Prints the 480x640 / 96x96
   ratio per model (target: at most 1.5x). LeRobot decodes every video key of a dataset, also those a
   policy never reads, so the prop-only base is also timed on the 480x640 data's camera-free view
   (``lerobot-edit-dataset --operation.type=remove_feature``, the README's recipe for a base that reads
   no camera), against the base on the 96x96 video data.

Run from the repository root (``OMP_NUM_THREADS=1`` unless set: the loader workers take the other
cores):

    .venv/bin/python -m benchmarks.performance.resolution                                  # paper-sized DiT-S, batch 64
    .venv/bin/python -m benchmarks.performance.resolution --tiny --steps 2 --warmup 1 --batch-size 4 --episodes 2 --frames 24
    .venv/bin/python -m benchmarks.performance.resolution --device cuda --num-workers 8
"""

from __future__ import annotations

import argparse
import platform
import re
import statistics
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from benchmarks.harness.runner import BIN, ENV
from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.processor_fdp import resize_images

CAMERAS = ("front", "wrist")
DOF = 6
SIZES = {"480x640": (480, 640), "96x96": (96, 96)}
# name -> (priority, phase): what each timed lerobot-train run trains
MODELS = {
    "FDP base (prop>vision)": ("prop>vision", "base"),
    "DP-DiT (prop,vision)": ("prop,vision", "base"),
    "FDP blockwise residual (prop>vision)": ("prop>vision", "residual"),
}
STEP = re.compile(r"step:(\d+)\S* .*?updt_s:([0-9.]+) data_s:([0-9.]+)")


def model_flags(args) -> list[str]:
    if args.tiny:
        return ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2",
                "--policy.lowdim_hidden_dim=32", "--policy.lowdim_embed_dim=16"]
    return [f"--policy.dim_model={args.dim}", f"--policy.n_layers={args.layers}", f"--policy.n_heads={args.heads}"]


def model_kwargs(args) -> dict:
    flags = (flag.removeprefix("--policy.").split("=") for flag in model_flags(args))
    return {key: int(value) for key, value in flags}


# --- parameter counts ----------------------------------------------------------------------


def features(height: int, width: int) -> dict[str, PolicyFeature]:
    return {
        "observation.state": PolicyFeature(FeatureType.STATE, (DOF,)),
        **{f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, height, width)) for c in CAMERAS},
    }


def millions(module: torch.nn.Module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


def parameter_counts(args, workdir: Path) -> str:
    """Base, DP-DiT and block-wise residual parameters (M) for each camera size, default bound."""
    kwargs = {**model_kwargs(args), "device": "cpu"}
    action = {"action": PolicyFeature(FeatureType.ACTION, (DOF,))}
    rows = {name: {} for name in ("FDP base (prop>vision)", "DP-DiT (prop,vision)", "FDP blockwise residual (conv)")}
    unbounded = {}
    for size, (height, width) in SIZES.items():
        base = FDPConfig(input_features=features(height, width), output_features=dict(action),
                         priority="prop>vision", **kwargs)
        base_policy = FDPPolicy(base)
        base_policy.save_pretrained(workdir / f"count-base-{size}")
        rows["FDP base (prop>vision)"][size] = millions(base_policy)
        dp_dit = FDPConfig(input_features=features(height, width), output_features=dict(action),
                           priority="prop,vision", **kwargs)
        rows["DP-DiT (prop,vision)"][size] = millions(FDPPolicy(dp_dit))
        residual = FDPConfig(input_features=features(height, width), output_features=dict(action),
                             priority="prop>vision", phase="residual",
                             base_path=str(workdir / f"count-base-{size}"))
        residual_policy = FDPPolicy(residual)
        rows["FDP blockwise residual (conv)"][size] = millions(residual_policy.model.residual)
        # Without the bound each camera's patch would be its whole native image (3 x H x W x width).
        patch = residual_policy.model.residual.tokenizer.embed["observation_images_front"].weight.shape
        unbounded[size] = rows["FDP blockwise residual (conv)"][size] + len(CAMERAS) * patch[0] * 3 * (
            height * width - patch[2] * patch[3]
        ) / 1e6
    lines = [
        "| model | two 96x96 cameras (M) | two 480x640 cameras (M) |",
        "|---|---:|---:|",
        *(f"| {name} | {row['96x96']:.1f} | {row['480x640']:.1f} |" for name, row in rows.items()),
        f"| FDP blockwise residual without the bound (`--policy.resize_shape=[480,640]`) | "
        f"{unbounded['96x96']:.1f} | {unbounded['480x640']:.1f} |",
    ]
    return "\n".join(lines)


# --- datasets --------------------------------------------------------------------------------


def scene(episode: int, step: int, camera: int) -> np.ndarray:
    """A 480x640 RGB frame: a fixed textured background per episode and camera, two moving squares."""
    rng = np.random.default_rng(1000 * episode + camera)
    height, width = SIZES["480x640"]
    rows, cols = np.mgrid[0:height, 0:width]
    image = np.stack([cols * 255 // width, rows * 255 // height, np.full_like(rows, 90 + 60 * camera)], axis=-1)
    image = (image + rng.integers(-20, 21, (height, width, 1))).clip(0, 255).astype(np.uint8)
    for phase, colour in ((0.0, (255, 255, 255)), (2.0, (255, 40, 40))):
        t = 0.12 * step + phase + episode
        row = int((0.5 + 0.4 * np.sin(t)) * (height - 90))
        col = int((0.5 + 0.4 * np.cos(1.3 * t)) * (width - 90))
        image[row : row + 90, col : col + 90] = colour
    return image


def write_datasets(root: Path, episodes: int, frames: int) -> dict[str, Path]:
    """The same episodes twice, as lerobot-record writes them: cameras as mp4 at 480x640, and the
    same frames resized to 96x96 (antialiased) stored the same way."""
    from lerobot.datasets import LeRobotDataset

    roots = {size: root / f"arm-{size}" for size in SIZES}
    if all((path / "meta" / "info.json").exists() for path in roots.values()):
        return roots
    names = [f"joint{i}.pos" for i in range(DOF)]
    datasets = {}
    for size, (height, width) in SIZES.items():
        features = {
            "observation.state": {"dtype": "float32", "shape": (DOF,), "names": names},
            "action": {"dtype": "float32", "shape": (DOF,), "names": names},
            **{
                f"observation.images.{c}": {
                    "dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]
                }
                for c in CAMERAS
            },
        }
        datasets[size] = LeRobotDataset.create(
            "local/arm", fps=10, features=features, root=roots[size], robot_type="arm", use_videos=True
        )
    for episode in range(episodes):
        for step in range(frames):
            state = np.sin(0.12 * step + episode + np.arange(DOF)).astype(np.float32)
            large = {f"observation.images.{c}": scene(episode, step, i) for i, c in enumerate(CAMERAS)}
            small = {
                key: resize_images(torch.from_numpy(image).permute(2, 0, 1), SIZES["96x96"]).permute(1, 2, 0).numpy()
                for key, image in large.items()
            }
            for size, images in (("480x640", large), ("96x96", small)):
                datasets[size].add_frame({"observation.state": state, "action": 0.5 * state, **images, "task": "reach"})
        for dataset in datasets.values():
            dataset.save_episode()
    for dataset in datasets.values():
        dataset.finalize()
    return roots


# --- training steps --------------------------------------------------------------------------


def lerobot_train(data: Path, out: Path, args, steps: int, *flags: str) -> str:
    command = [
        str(BIN / "lerobot-train"), "--dataset.repo_id=local/arm", f"--dataset.root={data}",
        "--dataset.video_backend=pyav", "--policy.type=fdp", "--policy.push_to_hub=false",
        f"--policy.device={args.device}", *model_flags(args), f"--steps={steps}",
        f"--batch_size={args.batch_size}", f"--num_workers={args.num_workers}", "--log_freq=1",
        f"--save_freq={max(steps, 1)}", "--wandb.enable=false", f"--output_dir={out}", *flags,
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV)
    if result.returncode:
        raise RuntimeError(f"lerobot-train failed ({' '.join(command)}):\n{result.stderr[-3000:]}")
    return result.stdout + result.stderr


def step_seconds(log: str, warmup: int) -> tuple[float, float]:
    """Median over the measured steps of (data_s + updt_s, data_s), seconds."""
    logged = [(int(step), float(update), float(data)) for step, update, data in STEP.findall(log)]
    measured = [(update + data, data) for step, update, data in logged if step > warmup]
    if not measured:
        raise RuntimeError(f"no step after the warm-up in the log:\n{log[-2000:]}")
    return statistics.median(m[0] for m in measured), statistics.median(m[1] for m in measured)


def camera_free_view(root: Path, out: Path) -> Path:
    """``root`` without its cameras, written by LeRobot's own ``lerobot-edit-dataset remove_feature``:
    what a prop-only base trains on, since LeRobot decodes every video key of a dataset it reads."""
    if not (out / "meta" / "info.json").exists():
        cameras = ",".join(f"observation.images.{c}" for c in CAMERAS)
        command = [str(BIN / "lerobot-edit-dataset"), "--repo_id=local/arm", f"--root={root}",
                   "--new_repo_id=local/arm-state", f"--new_root={out}", "--operation.type=remove_feature",
                   f"--operation.feature_names=[{cameras}]"]
        result = subprocess.run(command, capture_output=True, text=True, env=ENV)
        if result.returncode:
            raise RuntimeError(f"lerobot-edit-dataset failed ({' '.join(command)}):\n{result.stderr[-3000:]}")
    return out


def measure(args, workdir: Path, roots: dict[str, Path]) -> str:
    total = args.warmup + args.steps
    results = {name: {} for name in args.models}
    for size in ("96x96", "480x640"):
        base = None  # a prop>vision base run on this data, for the residual
        for name in args.models:
            priority, phase = MODELS[name]
            flags = [f"--policy.priority={priority}"]
            if phase == "residual":
                if base is None:
                    base = workdir / f"base-{size}"
                    lerobot_train(roots[size], base, args, 1, "--policy.priority=prop>vision")
                flags += ["--policy.phase=residual", f"--policy.base_path={base / 'checkpoints' / 'last'}"]
            out = workdir / f"{name.split()[0].lower()}-{phase}-{priority.replace('>', '_gt_')}-{size}"
            log = lerobot_train(roots[size], out, args, total, *flags)
            if (priority, phase) == ("prop>vision", "base"):
                base = out
            results[name][size] = step_seconds(log, args.warmup)
            print(f"  {name}, {size}: step {results[name][size][0]:.3f} s (data {results[name][size][1]:.3f} s)",
                  flush=True)
    base_name = "FDP base (prop>vision)"
    if base_name in results:  # the same base on the 480x640 data's camera-free view (the README's recipe)
        view = camera_free_view(roots["480x640"], workdir / "arm-480x640-state")
        log = lerobot_train(view, workdir / "base-view-480x640", args, total, "--policy.priority=prop")  # no camera
        results[f"{base_name}, on the camera-free view of the 480x640 data"] = {
            "96x96": results[base_name]["96x96"], "480x640": step_seconds(log, args.warmup)}
    lines = [
        "| model | step s, 96x96 video | step s, 480x640 video | 480x640 / 96x96 | data s, 96x96 | data s, 480x640 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, row in results.items():
        (small, small_data), (large, large_data) = row["96x96"], row["480x640"]
        lines.append(
            f"| {name} | {small:.3f} | {large:.3f} | {large / small:.2f}x | {small_data:.3f} | {large_data:.3f} |"
        )
    return "\n".join(lines)


def machine(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name()
    return f"CPU {platform.processor() or platform.machine()}, OMP_NUM_THREADS={ENV['OMP_NUM_THREADS']}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--tiny", action="store_true", help="DiT 32 x 2 (a smoke run)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="measured steps per run")
    parser.add_argument("--warmup", type=int, default=2, help="steps per run before measuring")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--frames", type=int, default=80, help="frames per episode (10 fps)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--workdir", type=Path, help="keep the datasets and runs here (default: a temporary folder)")
    parser.add_argument("--skip-timing", action="store_true", help="parameter counts only")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        size = "tiny DiT 32 x 2" if args.tiny else f"DiT {args.dim} x {args.layers} ({args.heads} heads)"
        print(f"*{machine(args.device)}; {size}; two cameras, {DOF}-DoF state and action; default resize_shape*\n")
        print("Parameters:\n")
        print(parameter_counts(args, workdir), flush=True)
        if args.skip_timing:
            return
        print(f"\nWriting the datasets ({args.episodes} episodes x {args.frames} frames, mp4)...", flush=True)
        roots = write_datasets(workdir / "data", args.episodes, args.frames)
        print(f"Training steps (batch {args.batch_size}, {args.num_workers} workers, PyAV decoding; median of "
              f"{args.steps} after {args.warmup} warm-up):", flush=True)
        table = measure(args, workdir, roots)
        print("\n" + table)


if __name__ == "__main__":
    main()
