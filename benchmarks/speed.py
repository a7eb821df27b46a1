"""Per-chunk inference latency and training throughput on this machine, as ratios to DP-DiT.

Measures, in one run and at the same number of DDIM steps: DP-DiT (one DiT on every modality),
FDP output composition, FDP block-wise composition (conv and linear zero layers) and LeRobot's
own ``diffusion`` policy (UNet). Run:

    .venv/bin/python -m benchmarks.speed                 # paper-sized DiT-S, low-dim Adroit Door shapes
    .venv/bin/python -m benchmarks.speed --camera 96     # plus one 96x96 camera
    .venv/bin/python -m benchmarks.speed --device cuda   # on a GPU

Numbers are medians over repeats; models are measured interleaved so that machine noise hits all.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

STATE, ENV, ACTION = 27, 12, 28  # Adroit Door split (paper Table: robot 27, env 12, action 28)


def features(camera: int | None) -> dict[str, PolicyFeature]:
    found = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV,)),
    }
    if camera:
        found["observation.images.top"] = PolicyFeature(FeatureType.VISUAL, (3, camera, camera))
    return found


def fdp(args, base_dir: Path, **overrides) -> FDPPolicy:
    size = dict(dim_model=args.dim, n_layers=args.layers, n_heads=args.heads)
    config = FDPConfig(
        input_features=features(args.camera),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        num_inference_steps=args.ddim_steps,
        device=args.device,
        **size,
        **overrides,
    )
    return FDPPolicy(config)


def build_models(args, workdir: Path) -> dict[str, torch.nn.Module]:
    rest = "env-state,vision" if args.camera else "env-state"
    models = {"DP-DiT": fdp(args, workdir, priority=f"prop,{rest}")}
    fdp(args, workdir, priority=f"prop>{rest}").save_pretrained(workdir / "base")
    for name, composition, zero in (
        ("FDP output", "output", "conv"),
        ("FDP blockwise (conv)", "blockwise", "conv"),
        ("FDP blockwise (linear)", "blockwise", "linear"),
    ):
        models[name] = fdp(
            args,
            workdir,
            priority=f"prop>{rest}",
            phase="residual",
            composition=composition,
            zero_layer=zero,
            base_path=str(workdir / "base"),
        )
    diffusion = DiffusionConfig(
        input_features=features(args.camera),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION,))},
        horizon=16,  # FDP's defaults, so that both predict the same chunk
        n_action_steps=8,
        noise_scheduler_type="DDIM",
        num_inference_steps=args.ddim_steps,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        crop_shape=None,
        device=args.device,
    )
    models["LeRobot diffusion (UNet)"] = DiffusionPolicy(diffusion)
    return {name: model.to(args.device) for name, model in models.items()}


def make_batch(args, batch_size: int, with_action: bool) -> dict[str, torch.Tensor]:
    batch = {
        "observation.state": torch.randn(batch_size, 2, STATE),
        "observation.environment_state": torch.randn(batch_size, 2, ENV),
    }
    if args.camera:
        batch["observation.images.top"] = torch.rand(batch_size, 2, 3, args.camera, args.camera)
    if with_action:
        batch["action"] = torch.randn(batch_size, 16, ACTION).clamp(-1, 1)
        batch["action_is_pad"] = torch.zeros(batch_size, 16, dtype=torch.bool)
    return {k: v.to(args.device) for k, v in batch.items()}


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def chunk_latency(model, batch, device) -> float:
    model.eval()
    sync(device)
    start = time.perf_counter()
    model.predict_action_chunk(batch)
    sync(device)
    return time.perf_counter() - start


def train_throughput(model, batch, optimizer, device) -> float:
    model.train()
    sync(device)
    start = time.perf_counter()
    loss, _ = model.forward(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    sync(device)
    return batch["action"].shape[0] / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--camera", type=int, default=0, help="add one camera of this size (0: low-dim only)")
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--ddim-steps", type=int, default=8)
    parser.add_argument("--train-batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.manual_seed(0)

    with tempfile.TemporaryDirectory() as tmp:
        models = build_models(args, Path(tmp))
    observation = make_batch(args, 1, with_action=False)
    training = make_batch(args, args.train_batch, with_action=True)
    optimizers = {
        name: torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-4)
        for name, m in models.items()
    }
    latencies = {name: [] for name in models}
    throughputs = {name: [] for name in models}
    for name, model in models.items():  # warm-up
        chunk_latency(model, observation, args.device)
        train_throughput(model, training, optimizers[name], args.device)
    for _ in range(args.repeats):  # interleaved so drift in machine load hits every model
        for name, model in models.items():
            latencies[name].append(chunk_latency(model, observation, args.device))
            throughputs[name].append(train_throughput(model, training, optimizers[name], args.device))

    latency = {name: statistics.median(values) * 1000 for name, values in latencies.items()}
    throughput = {name: statistics.median(values) for name, values in throughputs.items()}
    params = {name: sum(p.numel() for p in m.parameters()) / 1e6 for name, m in models.items()}
    reference = "DP-DiT"
    device = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU, {torch.get_num_threads()} threads"
    print(
        f"# {device}; DiT {args.layers}x{args.dim} ({args.heads} heads); {args.ddim_steps} DDIM steps; "
        f"camera: {args.camera or 'none'}; chunk latency at batch 1, training at batch {args.train_batch}"
    )
    print("| model | params (M) | chunk latency (ms) | latency / DP-DiT | train samples/s | throughput / DP-DiT |")
    print("|---|---:|---:|---:|---:|---:|")
    for name in models:
        print(
            f"| {name} | {params[name]:.1f} | {latency[name]:.1f} | {latency[name] / latency[reference]:.2f}x "
            f"| {throughput[name]:.0f} | {throughput[name] / throughput[reference]:.2f}x |"
        )


if __name__ == "__main__":
    main()
