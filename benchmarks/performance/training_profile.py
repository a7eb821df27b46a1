"""Where a visual training step's time goes: LeRobot's data path, the preprocessor, the observation
encoders, the denoiser, backward, AdamW and the EMA, for DP-DiT and FDP's block-wise residual.

The demo's setting: Adroit Door demonstrations with one 64x64 camera (recorded here by the
project's expert if ``--data`` does not exist), batch 32, DiT 128 x 4, ``prop,vision`` for DP-DiT
and ``prop>vision`` for FDP. Each stage is timed on its own (median over ``--repeats`` steps):

    .venv/bin/python -m benchmarks.performance.training_profile --data runs/profile/door64
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features

from benchmarks.harness.runner import BIN, ENV
from lerobot_fdp.policy import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

SIZE = dict(dim_model=128, n_layers=4, n_heads=4, device="cpu")


def timed(function) -> tuple[float, object]:
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def profile(policy: FDPPolicy, loader, preprocessor, repeats: int) -> dict[str, float]:
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    encoders = [policy.model.base] + ([policy.model.residual] if policy.model.residual is not None else [])
    stages: dict[str, list[float]] = {}
    batches = iter(loader)
    policy.train()
    for step in range(repeats + 1):  # the first step warms up
        seconds = {}
        seconds["data (LeRobotDataset + collate)"], batch = timed(lambda: next(batches))
        seconds["preprocessor"], batch = timed(lambda: preprocessor(batch))
        observations = policy.prepare_observations(batch)
        seconds["encoders, forward"], _ = timed(lambda: [e.encode(observations) for e in encoders])
        forward, (loss, _) = timed(lambda: policy.forward(batch))
        seconds["denoiser, forward"] = max(forward - seconds["encoders, forward"], 0.0)
        optimizer.zero_grad(set_to_none=True)
        seconds["backward"], _ = timed(loss.backward)
        seconds["AdamW step"], _ = timed(optimizer.step)
        seconds["EMA update"], _ = timed(policy.update)
        if step:
            for name, value in seconds.items():
                stages.setdefault(name, []).append(value)
    return {name: statistics.median(values) for name, values in stages.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("runs/profile/door64"))
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if not (args.data / "meta" / "info.json").exists():
        record = [str(BIN / "lerobot-fdp-record"), "--env", "adroit", "--task", "door", "--episodes", str(args.demos)]
        record += ["--cameras", "top", "--image-size", "64", "--output", str(args.data)]
        subprocess.run(record, env=ENV, check=True, stdout=subprocess.DEVNULL)

    meta = LeRobotDataset("local/door", root=args.data).meta
    features = dataset_to_policy_features(meta.features)
    inputs = {k: v for k, v in features.items() if k != "action"}
    outputs = {"action": features["action"]}
    columns = {}
    with tempfile.TemporaryDirectory() as tmp:
        base_config = FDPConfig(input_features=inputs, output_features=outputs, priority="prop>vision", **SIZE)
        base = FDPPolicy(base_config)
        base.save_pretrained(Path(tmp) / "base")
        for processor in make_pre_post_processors(base_config, dataset_stats=meta.stats):
            processor.save_pretrained(Path(tmp) / "base")
        policies = {
            "DP-DiT": FDPPolicy(FDPConfig(input_features=inputs, output_features=outputs, priority="prop,vision", **SIZE)),
            "FDP blockwise residual": FDPPolicy(
                FDPConfig(
                    input_features=inputs, output_features=outputs, priority="prop>vision", phase="residual",
                    base_path=str(Path(tmp) / "base"), device="cpu",
                )
            ),
        }
        for name, policy in policies.items():
            delta = resolve_delta_timestamps(policy.config, meta)
            dataset = LeRobotDataset("local/door", root=args.data, delta_timestamps=delta)
            loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, num_workers=0)
            preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
            columns[name] = profile(policy, loader, preprocessor, args.repeats)

    names = list(columns)
    print(f"# {torch.get_num_threads()} compute threads, batch {args.batch_size}, one 64x64 camera, DiT 128 x 4\n")
    print("| stage | " + " | ".join(f"{n} (ms)" for n in names) + " | " + " | ".join(f"{n} (%)" for n in names) + " |")
    print("|---|" + "---:|" * (2 * len(names)))
    totals = {n: sum(columns[n].values()) for n in names}
    for stage in columns[names[0]]:
        ms = " | ".join(f"{columns[n][stage] * 1000:.0f}" for n in names)
        share = " | ".join(f"{100 * columns[n][stage] / totals[n]:.0f}" for n in names)
        print(f"| {stage} | {ms} | {share} |")
    print("| total | " + " | ".join(f"{totals[n] * 1000:.0f}" for n in names) + " | " + " | ".join("100" for _ in names) + " |")


if __name__ == "__main__":
    main()
