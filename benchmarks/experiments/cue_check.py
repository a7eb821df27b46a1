"""E5's manipulation check without rollouts: how far a trained policy's chunk moves when only its
camera image is edited, the observation otherwise and the initial noise the same.

Takes ``--frames`` frames of a recorded dataset (evenly spaced over it; each with the policy's
observation window, as ``lerobot-train`` batches it), runs them through the checkpoint's own
preprocessor, and samples the chunk (``policy.model.sample``, one fixed noise per frame) once as
recorded and once per edit of every camera frame in the window:

- ``cue_neutral``: only the cue's pixels (the top-left ``round(cue_size * min(H, W))`` square) set to
  the neutral mid-grey (128/255, ``lerobot_fdp.envs.cues``' ``neutral``);
- ``cue_flipped``: only the cue's pixels inverted (1 - value: the colour of the negated action,
  ``flipped``, to within 1/255);
- ``mirror``: the whole image mirrored left-right;
- ``rb_swap``: the red and blue channels swapped;
- ``other_noise`` (a scale, no edit): the recorded frames with another initial noise.

The edits are made on the dataset's images in [0, 1], before the preprocessor (resizing,
normalisation), as an env frame would reach it. The change is measured on the executed slice of the
chunk (``n_obs_steps - 1`` to ``n_obs_steps - 1 + n_action_steps``, what ``select_action`` acts on), in
normalised action units (before the postprocessor unnormalises): ``max_abs`` the largest |change| of
any action dimension at any step of any frame; ``mean_abs`` the mean |change| over frames, steps and
dimensions; ``mean_l2`` the mean over frames and steps of the change's L2 norm over dimensions (the
measure of ``lerobot-fdp-inspect``'s camera ablation, ``lerobot_fdp.policy.influence``).

    .venv/bin/python -m benchmarks.experiments.cue_check --policy-path <run>/checkpoints/last/pretrained_model \\
        [--dataset-root <demos>] [--frames 32] [--json out.json]

``--dataset-root`` defaults to the checkpoint's training data (its ``train_config.json``), and
``--cue-size`` to the dataset's ``meta/recording.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors

from lerobot_fdp.policy.modeling_fdp import FDPPolicy

NEUTRAL = 128 / 255  # lerobot_fdp.envs.cues: round((0 + 1) * 127.5) = 128


def cue_side(cue_size: float, height: int, width: int) -> int:
    """The cue square's side in pixels, as ``ActionCue.draw`` draws it."""
    return max(1, round(cue_size * min(height, width)))


def edits(side: int) -> dict:
    """{name: edit of images (..., C, H, W) in [0, 1] returning a new tensor}."""

    def cue_neutral(x):
        x = x.clone()
        x[..., :side, :side] = NEUTRAL
        return x

    def cue_flipped(x):
        x = x.clone()
        x[..., :side, :side] = 1.0 - x[..., :side, :side]
        return x

    return {
        "cue_neutral": cue_neutral,
        "cue_flipped": cue_flipped,
        "mirror": lambda x: x.flip(-1),
        "rb_swap": lambda x: x[..., [2, 1, 0], :, :],
    }


def change(edited: torch.Tensor, original: torch.Tensor) -> dict:
    delta = (edited - original).float()
    return {"max_abs": float(delta.abs().max()), "mean_abs": float(delta.abs().mean()),
            "mean_l2": float(delta.norm(dim=-1).mean())}


def load(policy_path: Path, dataset_root: Path | None, device: str):
    policy = FDPPolicy.from_pretrained(policy_path).to(device).eval()
    preprocessor, _ = make_pre_post_processors(
        policy_cfg=policy.config, pretrained_path=str(policy_path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    train_config = json.loads((policy_path / "train_config.json").read_text())
    repo_id = train_config["dataset"]["repo_id"]
    root = dataset_root or Path(train_config["dataset"]["root"])
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    return policy, preprocessor, dataset, root


@torch.no_grad()
def check(policy_path: Path, dataset_root: Path | None = None, frames: int = 32, cue_size: float | None = None,
          seed: int = 0, device: str = "cpu") -> dict:
    policy, preprocessor, dataset, root = load(policy_path, dataset_root, device)
    recording = root / "meta" / "recording.json"
    recorded = json.loads(recording.read_text()) if recording.exists() else {}
    if cue_size is None:
        cue_size = float(recorded.get("cue_size", 0.25))
    cameras = list(policy.config.image_features)
    if not cameras:
        raise ValueError(f"{policy_path} reads no camera: nothing to edit.")
    indices = np.linspace(0, len(dataset) - 1, frames).round().astype(int).tolist()
    items = [dataset[i] for i in indices]
    batch = torch.utils.data.default_collate(items)
    height, width = batch[cameras[0]].shape[-2:]
    side = cue_side(cue_size, height, width)
    config = policy.config
    start, stop = config.n_obs_steps - 1, config.n_obs_steps - 1 + config.n_action_steps
    shape = (len(indices), config.horizon, config.action_feature.shape[0])
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(seed)).to(device)
    other = torch.randn(shape, generator=torch.Generator().manual_seed(seed + 1)).to(device)

    def chunk(images: dict, initial: torch.Tensor) -> torch.Tensor:
        processed = preprocessor({**batch, **images})
        observations = policy.prepare_observations(processed, inference=True)
        weight, observations = policy.residual_weight(observations)
        return policy.model.sample(observations, initial.clone(), residual_weight=weight)[:, start:stop]

    original = chunk({}, noise)
    rows = {"other_noise": change(chunk({}, other), original)}
    for name, edit in edits(side).items():
        rows[name] = change(chunk({key: edit(batch[key]) for key in cameras}, noise), original)
    return {
        "policy": str(policy_path), "dataset": str(root), "frames": indices, "cameras": cameras,
        "priority": config.priority, "phase": config.phase, "composition": config.composition,
        "recorded_cue": recorded.get("cue", "none"), "cue_size": cue_size, "cue_pixels": side,
        "image_hw": [int(height), int(width)], "seed": seed, "units": "normalised actions, executed slice",
        "slice": [start, stop], "changes": rows,
    }


def table(result: dict) -> str:
    lines = [f"{result['policy']} ({result['phase']}, {result['priority']}), {len(result['frames'])} frames of "
             f"{result['dataset']} (cue {result['recorded_cue']}, {result['cue_pixels']} px of "
             f"{result['image_hw'][0]}x{result['image_hw'][1]}); normalised action units, executed slice",
             "| edit | max abs | mean abs | mean L2 |", "|---|---:|---:|---:|"]
    for name, value in result["changes"].items():
        lines.append(f"| {name} | {value['max_abs']:.4f} | {value['mean_abs']:.4f} | {value['mean_l2']:.4f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy-path", type=Path, required=True, help="an FDP/DP-DiT pretrained_model folder")
    parser.add_argument("--dataset-root", type=Path, default=None, help="default: the checkpoint's training data")
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--cue-size", type=float, default=None, help="default: the dataset's recorded cue_size")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial noise")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames={args.frames} must be >= 1")
    if args.cue_size is not None and not 0 < args.cue_size <= 1:
        parser.error(f"--cue-size={args.cue_size} must be in (0, 1]")
    torch.set_num_threads(1)
    result = check(args.policy_path, args.dataset_root, args.frames, args.cue_size, args.seed, args.device)
    print(table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
