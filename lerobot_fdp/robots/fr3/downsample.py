"""Downsample a recorded LeRobot dataset in time (30 Hz recording -> 10 Hz training, as in the paper).

    python -m lerobot_fdp.robots.fr3.downsample --src DIR30 --dst DIR10 --factor 3 [--repo-id local/x_10hz]

Keeps every ``factor``-th frame of each episode (frame_index % factor == 0), so the action of a kept frame
(the joint target recorded at 30 Hz) stays paired with its observation, and writes a new dataset at
``fps / factor``. Images are written back as (H, W, C) uint8.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

AUTO_KEYS = {"index", "timestamp", "frame_index", "episode_index", "task_index"}


def to_frame_value(value, feature: dict):
    array = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
    if feature["dtype"] in ("image", "video"):
        array = np.moveaxis(array, 0, -1) if array.shape[0] in (1, 3) else array  # CHW -> HWC
        array = (np.clip(array, 0.0, 1.0) * 255).round().astype(np.uint8) if array.dtype != np.uint8 else array
    return array.astype(feature["dtype"]) if feature["dtype"] not in ("image", "video", "string") else array


def downsample(src: Path, dst: Path, factor: int, repo_id: str = "local/downsampled") -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    source = LeRobotDataset(repo_id, root=src)
    features = {k: v for k, v in source.meta.features.items() if k not in AUTO_KEYS}
    use_videos = any(f["dtype"] == "video" for f in features.values())
    out = LeRobotDataset.create(repo_id, fps=round(source.meta.fps / factor), features=features, root=dst,
                                robot_type=source.meta.robot_type, use_videos=use_videos)
    for ep in range(source.meta.total_episodes):
        start = int(source.meta.episodes["dataset_from_index"][ep])
        stop = int(source.meta.episodes["dataset_to_index"][ep])
        for idx in range(start, stop, factor):
            item = source[idx]
            frame = {k: to_frame_value(item[k], f) for k, f in features.items()}
            out.add_frame({**frame, "task": item["task"]})
        out.save_episode()
    out.finalize()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, required=True)
    parser.add_argument("--dst", type=Path, required=True)
    parser.add_argument("--factor", type=int, default=3)
    parser.add_argument("--repo-id", default="local/downsampled")
    args = parser.parse_args()
    downsample(args.src, args.dst, args.factor, args.repo_id)


if __name__ == "__main__":
    main()
