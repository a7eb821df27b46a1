"""What an inference setting changes in a trained policy's chunk, against what FDP's residual adds.

For each checkpoint, on ``--frames`` frames spread evenly over its training dataset, each chunk from the
same observation and the same initial noise (a generator keyed by the frame), in the normalised action
space, over the ``n_action_steps`` actions a chunk executes:

- ``residual``: |chunk - chunk with --policy.residual_scale=0| (FDP only: what the residual adds to the
  base), and the residual's share of the noise prediction, ``||eps_phi|| / ||eps_theta||`` averaged over
  the steps (``policy.influence.chunk_influence``, the diagnostic of ``lerobot-fdp-inspect``);
- ``int8``: |chunk under --policy.inference_quantization=int8 - chunk in float32|, with its default
  ``--policy.int8_scope=base`` (the residual float32) and, for FDP, ``int8_all`` with
  ``--policy.int8_scope=all`` (the residual in int8 too);
- ``clip rule``: |DPM-Solver++ 4 chunk - the one of its clipping rule before 2026-12-25| (the noise
  re-derived from the clipped ``x0``, where DDIM keeps the raw noise; ``samplers.py``), with the share of
  DDIM 8's clean-chunk estimates ``x0`` that leave [-1, 1] on its path.

Prints a markdown table: per frame the largest |difference| over the chunk, then its median and max over
the frames. ``--residual-parts``: also, for FDP, int8 with the residual in int8 but for one part of it
kept float32 (its action embedding, attention, MLPs, AdaLN modulations, first or last block), to see
whether a part alone keeps int8's change small.

    .venv/bin/python -m benchmarks.performance.inference_fidelity --checkpoint <fdp .../pretrained_model> \\
        --checkpoint <dp-dit .../pretrained_model> --dataset <its dataset root> --frames 21
"""

from __future__ import annotations

import argparse
import json
from contextlib import contextmanager
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_fdp.policy.influence import chunk_influence
from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.quantization import Int8Inference
from lerobot_fdp.policy.samplers import implied_eps, predicted_x0

# --residual-parts: {part: prefixes of the residual's Linear names kept float32}, given its layer count
RESIDUAL_PARTS = {
    "action embedding": lambda layers: ("residual.action_embed",),
    "attention": lambda layers: tuple(f"residual.blocks.{i}.attn." for i in range(layers)),
    "MLPs": lambda layers: tuple(f"residual.blocks.{i}.mlp." for i in range(layers)),
    "AdaLN modulations": lambda layers: tuple(f"residual.blocks.{i}.modulation." for i in range(layers)),
    "first block": lambda layers: ("residual.blocks.0.",),
    "last block": lambda layers: (f"residual.blocks.{layers - 1}.",),
}


def load(checkpoint: Path, **overrides) -> FDPPolicy:
    config = PreTrainedConfig.from_pretrained(checkpoint)
    for name, value in overrides.items():
        setattr(config, name, value)
    return FDPPolicy.from_pretrained(checkpoint, config=config).eval()


@contextmanager
def residual_scale(policy: FDPPolicy, scale: float):
    kept, policy.config.residual_scale = policy.config.residual_scale, scale
    try:
        yield
    finally:
        policy.config.residual_scale = kept


@contextmanager
def multistep_clipping_before(policy: FDPPolicy):
    """The multistep samplers' clipping rule before 2026-12-25: the noise re-derived from the clipped x0."""
    sampler, step = policy.model.sampler, policy.model.sampler.step
    clip_range, sampler.clip_range = sampler.clip_range, None

    def rederived(model_output, timestep, sample, *args, **kwargs):
        a = sampler.alphas_cumprod[int(timestep)]
        x0 = predicted_x0(model_output, sample, a).clamp(-clip_range, clip_range)
        return step(implied_eps(x0, sample, a), timestep, sample, *args, **kwargs)

    sampler.step = rederived
    try:
        yield
    finally:
        sampler.step, sampler.clip_range = step, clip_range


def x0_outside(policy: FDPPolicy, observation: dict, noise: torch.Tensor) -> float:
    """The share of clean-chunk estimates outside the clip range on DDIM's path for this chunk."""
    outside, step = [], policy.model.sampler.step

    def recording(model_output, timestep, sample, *args, **kwargs):
        a = policy.model.sampler.alphas_cumprod[int(timestep)]
        x0 = predicted_x0(model_output, sample, a)
        outside.append(float((x0.abs() > policy.config.clip_sample_range).float().mean()))
        return step(model_output, timestep, sample, *args, **kwargs)

    policy.model.sampler.step = recording
    try:
        policy.predict_action_chunk(observation, noise=noise.clone())
    finally:
        policy.model.sampler.step = step
    return sum(outside) / len(outside)


def frames(dataset_root: Path, count: int, preprocessor, keys) -> list[dict[str, torch.Tensor]]:
    dataset = LeRobotDataset("local/fidelity", root=dataset_root)
    indices = torch.linspace(0, len(dataset) - 1, count).round().long().tolist()
    out = []
    for index in indices:
        item = dataset[index]
        observation = {key: item[key] for key in keys}
        out.append({key: value for key, value in preprocessor(observation).items() if key in keys})
    return out


def summary(differences: list[torch.Tensor]) -> dict[str, float]:
    """Per frame the largest |difference|; their median and max over the frames."""
    values = torch.stack([d.abs().max() for d in differences])
    return {"median": float(values.median()), "max": float(values.max())}


@torch.no_grad()
def measure(checkpoint: Path, dataset_root: Path, count: int, residual_parts: bool = False) -> dict:
    policy = load(checkpoint)
    int8 = load(checkpoint, inference_quantization="int8", int8_scope="base")
    int8_all = load(checkpoint, inference_quantization="int8", int8_scope="all")
    dpm_solver = load(checkpoint, sampler="dpm_solver", num_inference_steps=4)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    observations = frames(dataset_root, count, preprocessor, policy.input_keys)
    horizon, action_dim = policy.config.horizon, policy.config.action_feature.shape[0]
    results = {name: [] for name in ("residual", "int8", "int8_all", "clip_rule")}
    parts = {}
    if residual_parts and policy.config.phase == "residual" and policy.config.composition == "blockwise":
        for part, prefixes in RESIDUAL_PARTS.items():
            parts[part] = load(checkpoint)
            parts[part].model.inference_weights = Int8Inference(parts[part].model, scope="all", keep_float=prefixes(policy.config.n_layers))
            results[f"int8_all, {part} float32"] = []
    shares, outside = [], []
    for i, observation in enumerate(observations):
        noise = torch.randn(1, horizon, action_dim, generator=torch.Generator().manual_seed(i))
        for p in (policy, int8, int8_all, dpm_solver):
            p.reset()
        chunk = policy.predict_action_chunk(observation, noise=noise.clone())
        results["int8"].append(int8.predict_action_chunk(observation, noise=noise.clone()) - chunk)
        if policy.config.phase != "base":
            results["int8_all"].append(int8_all.predict_action_chunk(observation, noise=noise.clone()) - chunk)
        for part, partial in parts.items():
            partial.reset()
            results[f"int8_all, {part} float32"].append(partial.predict_action_chunk(observation, noise=noise.clone()) - chunk)
        multistep = dpm_solver.predict_action_chunk(observation, noise=noise.clone())
        with multistep_clipping_before(dpm_solver):
            results["clip_rule"].append(dpm_solver.predict_action_chunk(observation, noise=noise.clone()) - multistep)
        outside.append(x0_outside(policy, observation, noise))
        if policy.config.phase != "base":
            with residual_scale(policy, 0.0):
                results["residual"].append(policy.predict_action_chunk(observation, noise=noise.clone()) - chunk)
            influence = chunk_influence(policy, policy.prepare_observations(observation, inference=True), noise, {})
            shares.append(influence["eps_residual"] / influence["eps_base"])
    row = {name: summary(values) for name, values in results.items() if values}
    row["x0_outside"] = sum(outside) / len(outside)
    if shares:
        row["residual_share"] = sum(shares) / len(shares)
    return {"checkpoint": str(checkpoint), "phase": policy.config.phase, "frames": count, **row}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, action="append", required=True)
    parser.add_argument("--dataset", type=Path, required=True, help="the checkpoints' training dataset root")
    parser.add_argument("--frames", type=int, default=21)
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    parser.add_argument("--residual-parts", action="store_true", help="int8 with one part of the residual float32")
    args = parser.parse_args()
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    rows = [measure(checkpoint, args.dataset, args.frames, args.residual_parts) for checkpoint in args.checkpoint]

    def cell(row, name):
        return f"{row[name]['median']:.4f} / {row[name]['max']:.4f}" if name in row else "-"

    print("| checkpoint | residual adds (median / max) | residual share of eps | int8 changes (residual float32) "
          "| int8 changes (int8_scope=all) | DPM-Solver++ 4: clipping rule changes | DDIM 8's x0 outside [-1, 1] |\n"
          "|---|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        share = f"{row['residual_share']:.3f}" if "residual_share" in row else "-"
        print(f"| {row['checkpoint']} | {cell(row, 'residual')} | {share} | {cell(row, 'int8')} | "
              f"{cell(row, 'int8_all')} | {cell(row, 'clip_rule')} | {100 * row['x0_outside']:.2f}% |")
    for row in rows:
        for name in (n for n in row if n.startswith("int8_all, ")):
            print(f"| {row['checkpoint']} | {name.removeprefix('int8_all, ')}: int8 changes | {cell(row, name)} |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
