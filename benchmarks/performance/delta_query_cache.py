"""What a delta-query column cache costs on a large state-only dataset, and what reading without one costs.

``lerobot_fdp.datasets.delta_query`` reads each delta key (observation history, action chunk) of a sample
from a one-column view of LeRobot's ``hf_dataset``. It used to format each numeric column whole, once per
reader, and index the stacked tensor: that start-up cost and memory are paid again in every process and
DataLoader worker. This writes a state-only dataset of ``--frames`` rows with LeRobot 0.6.1's own parquet
features (``observation.state`` 8, ``observation.environment_state`` 8, ``action`` 4, float32, plus
LeRobot's index columns), loads it as LeRobot does (``load_nested_dataset``, memory-mapped Arrow, the
``hf_transform_to_torch`` transform) and, each in a fresh process, times the first sample (start-up), the
mean of ``--samples`` random samples after it (FDP's deltas: 2 state and 2 env-state steps, 16 actions),
and the resident memory the reads added:

- ``lerobot``: LeRobot's own query, ``torch.stack(hf_dataset[key][indices])`` (formats whole rows);
- ``cache``: the former column cache, ``torch.stack(view[:][key])`` once per key, then indexed;
- ``view``: what the module does now, ``torch.stack(view[indices][key])`` per query.

    .venv/bin/python -m benchmarks.performance.delta_query_cache --root runs/delta-query-cache --frames 1000000
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
    "observation.environment_state": {"dtype": "float32", "shape": (8,), "names": None},
    "action": {"dtype": "float32", "shape": (4,), "names": None},
}
DELTAS = {"observation.state": range(-1, 1), "observation.environment_state": range(-1, 1), "action": range(-1, 15)}
EPISODE_FRAMES = 500
VARIANTS = ("lerobot", "cache", "view")


def write(root: Path, frames: int) -> Path:
    """``root/data/chunk-000/file-000.parquet`` with LeRobot's features for ``FEATURES`` (once)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.utils.constants import DEFAULT_FEATURES

    path = root / "data" / "chunk-000" / "file-000.parquet"
    if path.exists() and pq.read_metadata(path).num_rows == frames:
        return root
    path.parent.mkdir(parents=True, exist_ok=True)
    features = get_hf_features_from_features({**FEATURES, **DEFAULT_FEATURES})
    rng = np.random.default_rng(0)
    index = np.arange(frames, dtype=np.int64)
    columns = {
        key: pa.FixedSizeListArray.from_arrays(rng.standard_normal(frames * spec["shape"][0], dtype=np.float32),
                                               spec["shape"][0])
        for key, spec in FEATURES.items()
    }
    columns |= {"timestamp": pa.array((index % EPISODE_FRAMES) / 10, pa.float32()),
                "frame_index": pa.array(index % EPISODE_FRAMES), "episode_index": pa.array(index // EPISODE_FRAMES),
                "index": pa.array(index), "task_index": pa.array(np.zeros(frames, dtype=np.int64))}
    table = pa.table(columns).cast(features.arrow_schema)
    pq.write_table(table, path, row_group_size=EPISODE_FRAMES * 100)
    return root


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def measure(root: Path, variant: str, samples: int) -> dict:
    """One variant in this process: start-up seconds, ms per sample, MB of resident memory the reads added."""
    import torch
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import hf_transform_to_torch, load_nested_dataset
    from lerobot.utils.constants import DEFAULT_FEATURES

    hf_dataset = load_nested_dataset(root / "data", features=get_hf_features_from_features({**FEATURES, **DEFAULT_FEATURES}))
    hf_dataset.set_transform(hf_transform_to_torch)
    n = len(hf_dataset)
    views, cached = {}, {}

    def query(frame: int) -> dict:
        out = {}
        for key, deltas in DELTAS.items():
            start = frame - frame % EPISODE_FRAMES
            indices = [min(max(frame + d, start), start + EPISODE_FRAMES - 1) for d in deltas]  # LeRobot clamps
            if variant == "lerobot":
                out[key] = torch.stack(hf_dataset[key][indices])
                continue
            view = views.get(key)
            if view is None:
                view = views[key] = hf_dataset.select_columns([key])
                if variant == "cache":
                    cached[key] = torch.stack(view[:][key])
            out[key] = cached[key][indices] if variant == "cache" else torch.stack(view[indices][key])
        return out

    frames = random.Random(0).sample(range(n), samples + 1)
    before = rss_mb()
    started = time.perf_counter()
    first = query(frames[0])
    startup = time.perf_counter() - started
    started = time.perf_counter()
    for frame in frames[1:]:
        query(frame)
    per_sample_ms = 1e3 * (time.perf_counter() - started) / samples
    digest = [float(first[key].double().sum()) for key in DELTAS]
    return {"variant": variant, "frames": n, "startup_s": round(startup, 3), "ms_per_sample": round(per_sample_ms, 3),
            "rss_added_mb": round(rss_mb() - before, 1), "first_sample_sums": digest}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("runs/delta-query-cache"))
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--samples", type=int, default=300, help="random samples timed after the first")
    parser.add_argument("--variant", choices=VARIANTS, help="measure one variant in this process (internal)")
    args = parser.parse_args()
    if args.variant:
        print(json.dumps(measure(args.root, args.variant, args.samples)))
        return
    started = time.perf_counter()
    write(args.root, args.frames)
    print(f"dataset: {args.frames} frames at {args.root} ({time.perf_counter() - started:.1f} s to write or check)")
    results = []
    for variant in VARIANTS:
        command = [sys.executable, "-m", "benchmarks.performance.delta_query_cache", "--root", str(args.root),
                   "--samples", str(args.samples), "--variant", variant]
        done = subprocess.run(command, capture_output=True, text=True, timeout=1800, check=True)
        results.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(results[-1]))
    assert len({tuple(r["first_sample_sums"]) for r in results}) == 1, "the variants read different values"
    print(f"\n| query ({args.frames} frames, 3 delta keys) | start-up s | ms / sample | RSS added MB |")
    print("|---|---|---|---|")
    for r in results:
        print(f"| {r['variant']} | {r['startup_s']} | {r['ms_per_sample']} | {r['rss_added_mb']} |")


if __name__ == "__main__":
    main()
