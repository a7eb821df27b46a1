"""Chunk latency, training throughput and training memory on this machine, as ratios to DP-DiT.

Measures, in one run and at the same number of DDIM steps, DP-DiT (one DiT on every modality), FDP
output, FDP block-wise (conv and linear zero layers) and LeRobot's own ``diffusion`` policy (UNet),
in float32 and bfloat16 (``--policy.dtype``: autocast, float32 weights), in two settings:

- ``lowdim``: Adroit Door's shapes (state 27, environment state 12, action 28), ``prop>env-state``;
- ``cameras``: the paper's visual setting, state and two 96x96 cameras, ``prop>vision``;
- ``door-cameras`` (not run by default): Adroit Door's shapes and the two cameras, ``prop>env-state,vision``.

Columns: chunk latency at batch 1 (``predict_action_chunk``, encodings and all), training samples/s
at batch 64 with the batch ready in memory (compute only) and drawn from a ``LeRobotDataset`` through
the ``DataLoader`` and preprocessor ``lerobot-train`` builds (data loading included), and the
training step's memory (CUDA: peak allocated; CPU: weights, gradients, AdamW state and the tensors
autograd saves, counted once per storage). ``--compile`` adds DP-DiT and FDP block-wise with
``--policy.compile_model=true`` rows and prints their compile time. Run from the repository root:

    .venv/bin/python -m benchmarks.performance.speed                       # both settings, paper-sized DiT-S
    .venv/bin/python -m benchmarks.performance.speed --settings lowdim --compile
    .venv/bin/python -m benchmarks.performance.speed --device cuda         # on a GPU

Latencies are medians over ``--repeats`` (batch 1) and throughputs over ``--train-repeats``; models
are measured interleaved so that machine noise hits all of them alike.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

STATE, ENV, ACTION = 27, 12, 28  # Adroit Door split (paper Table: robot 27, env 12, action 28)
CAMERAS, IMAGE = ("left", "right"), 96
SETTINGS = {  # name -> (observation keys, DP-DiT's priority, FDP's priority)
    "lowdim": (("observation.state", "observation.environment_state"), "prop,env-state", "prop>env-state"),
    "cameras": (("observation.state", *(f"observation.images.{c}" for c in CAMERAS)), "prop,vision", "prop>vision"),
    # issue 62's table: Adroit Door's shapes and the two cameras, FDP's base on the state alone
    "door-cameras": (("observation.state", "observation.environment_state", *(f"observation.images.{c}" for c in CAMERAS)),
                     "prop,env-state,vision", "prop>env-state,vision"),
}
DEFAULT_SETTINGS = ("lowdim", "cameras")
PRECISIONS = ("float32", "bfloat16")
REFERENCE = "DP-DiT"


def feature(key: str) -> PolicyFeature:
    if key.startswith("observation.images."):
        return PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE))
    if key == "observation.environment_state":
        return PolicyFeature(FeatureType.ENV, (ENV,))
    return PolicyFeature(FeatureType.STATE, (STATE,))


def policy_features(setting: str) -> tuple[dict, dict]:
    return {key: feature(key) for key in SETTINGS[setting][0]}, {"action": PolicyFeature(FeatureType.ACTION, (ACTION,))}


def build_models(setting: str, args, workdir: Path, stats: dict) -> dict[str, torch.nn.Module]:
    """Every model of the table, float32 weights, on ``args.device``; the residuals' base is saved
    with its processors, as ``lerobot-train`` saves one."""
    inputs, outputs = policy_features(setting)
    _, joint, prioritised = SETTINGS[setting]
    common = dict(
        input_features=inputs,
        output_features=outputs,
        num_inference_steps=args.ddim_steps,
        device=args.device,
        dim_model=args.dim,
        n_layers=args.layers,
        n_heads=args.heads,
    )
    models = {REFERENCE: FDPPolicy(FDPConfig(priority=joint, **common))}
    base = FDPPolicy(FDPConfig(priority=prioritised, **common))
    base.save_pretrained(workdir / "base")
    for processor in make_pre_post_processors(base.config, dataset_stats=stats):
        processor.save_pretrained(workdir / "base")
    residual = {k: v for k, v in common.items() if k not in ("dim_model", "n_layers", "n_heads")}
    for name, composition, zero_layer in (
        ("FDP output", "output", "conv"),
        ("FDP blockwise (conv)", "blockwise", "conv"),
        ("FDP blockwise (linear)", "blockwise", "linear"),
    ):
        config = FDPConfig(
            priority=prioritised,
            phase="residual",
            composition=composition,
            zero_layer=zero_layer,
            base_path=str(workdir / "base"),
            **residual,
        )
        models[name] = FDPPolicy(config)
    if args.compile:
        models[f"{REFERENCE}, compiled"] = FDPPolicy(FDPConfig(priority=joint, compile_model=True, **common))
        config = FDPConfig(priority=prioritised, phase="residual", base_path=str(workdir / "base"), compile_model=True, **residual)
        models["FDP blockwise (conv), compiled"] = FDPPolicy(config)
    diffusion = DiffusionConfig(
        input_features=inputs,
        output_features=outputs,
        horizon=16,  # FDP's horizons, so that both predict the same chunk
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


def precision(model: torch.nn.Module, dtype: str, device: str):
    """Run ``model`` in ``dtype``: FDP through ``config.dtype``, LeRobot's policy under autocast
    (as ``lerobot-train``/``lerobot-eval`` do for ``use_amp``)."""
    if isinstance(model, FDPPolicy):
        model.config.dtype = dtype
        return contextlib.nullcontext()
    if dtype == "float32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=getattr(torch, dtype))


def random_batch(setting: str, batch_size: int, device: str, with_action: bool) -> dict[str, torch.Tensor]:
    batch = {}
    for key in SETTINGS[setting][0]:
        shape = feature(key).shape
        batch[key] = torch.rand(batch_size, 2, *shape) if len(shape) == 3 else torch.randn(batch_size, 2, *shape)
    if with_action:
        batch["action"] = torch.rand(batch_size, 16, ACTION) * 2 - 1
        batch["action_is_pad"] = torch.zeros(batch_size, 16, dtype=torch.bool)
    return {k: v.to(device) for k, v in batch.items()}


def write_dataset(setting: str, root: Path, episodes: int = 16, frames: int = 120) -> Path:
    """A LeRobotDataset of the setting's shapes (images stored in parquet, as the recorder writes),
    large enough (~30 batches of 64) that no epoch ends, and no loader restarts, while measuring."""
    keys = SETTINGS[setting][0]
    features = {"action": {"dtype": "float32", "shape": (ACTION,), "names": None}}
    for key in keys:
        if key.startswith("observation.images."):
            features[key] = {"dtype": "image", "shape": (IMAGE, IMAGE, 3), "names": ["height", "width", "channels"]}
        else:
            features[key] = {"dtype": "float32", "shape": feature(key).shape, "names": None}
    dataset = LeRobotDataset.create("local/speed", fps=100, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for _ in range(frames):
            frame = {"task": "benchmark"}
            for key, spec in features.items():
                if spec["dtype"] == "image":
                    frame[key] = rng.integers(0, 256, spec["shape"], dtype=np.uint8)
                else:
                    frame[key] = rng.standard_normal(spec["shape"]).astype(np.float32)
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return root


class DataPath:
    """What ``lerobot-train`` feeds a policy: the dataset with the policies' frame window (2
    observation steps, 16 actions: the same for every model here), LeRobot's ``DataLoader`` settings
    (``spawn``ed persistent workers) and each policy's preprocessor; endless batches."""

    def __init__(self, root: Path, window_config, args):
        meta = LeRobotDataset("local/speed", root=root).meta
        delta = resolve_delta_timestamps(window_config, meta)
        workers = args.num_workers
        self.stats = meta.stats
        self.loader = torch.utils.data.DataLoader(
            LeRobotDataset("local/speed", root=root, delta_timestamps=delta),
            batch_size=args.train_batch,
            shuffle=True,
            num_workers=workers,
            pin_memory=args.device.startswith("cuda"),
            drop_last=True,
            prefetch_factor=args.prefetch_factor if workers else None,
            persistent_workers=workers > 0,
            multiprocessing_context="spawn" if workers else None,
        )
        self._batches = iter(self.loader)  # starts the workers now, before the models exist

    def batches_for(self, model):
        preprocessor, _ = make_pre_post_processors(model.config, dataset_stats=self.stats)

        def next_batch() -> dict[str, torch.Tensor]:
            batch = next(self._batches, None)
            if batch is None:
                self._batches = iter(self.loader)
                batch = next(self._batches)
            return preprocessor(batch)

        return next_batch


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def chunk_latency(model, observation, device) -> float:
    model.eval()
    model.reset()
    sync(device)
    start = time.perf_counter()
    model.predict_action_chunk(observation)
    sync(device)
    return time.perf_counter() - start


def train_step(model, batch, optimizer) -> None:
    loss, _ = model.forward(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def train_throughput(model, next_batch, optimizer, steps: int, device: str) -> float:
    """Samples/s over ``steps`` training steps whose batches come from ``next_batch()``."""
    model.train()
    sync(device)
    start = time.perf_counter()
    samples = 0
    for _ in range(steps):
        batch = next_batch()
        train_step(model, batch, optimizer)
        samples += batch["action"].shape[0]
    sync(device)
    return samples / (time.perf_counter() - start)


def training_memory_mib(model, batch, optimizer, device: str) -> float:
    """Memory of one training step (see the module docstring), MiB."""
    model.train()
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        train_step(model, batch, optimizer)
        return torch.cuda.max_memory_allocated() / 2**20
    saved: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        saved[storage.data_ptr()] = storage.nbytes()
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        train_step(model, batch, optimizer)
    trainable = sum(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() * p.element_size() for p in model.parameters() if not p.requires_grad)
    return (frozen + 4 * trainable + sum(saved.values())) / 2**20  # weights, grads, Adam m and v


def median_ms(values: list[float]) -> float:
    return statistics.median(values) * 1000


def measure(setting: str, args, workdir: Path) -> str:
    torch.manual_seed(0)
    root = write_dataset(setting, workdir / f"data-{setting}")
    inputs, outputs = policy_features(setting)
    path = DataPath(root, FDPConfig(input_features=inputs, output_features=outputs, device=args.device), args)
    models = build_models(setting, args, workdir / setting, path.stats)
    observation = random_batch(setting, 1, args.device, with_action=False)
    ready = random_batch(setting, args.train_batch, args.device, with_action=True)
    optimizers = {
        name: torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4) for name, model in models.items()
    }
    data = {name: path.batches_for(model) for name, model in models.items()}
    trained = args.train_precisions or args.precisions
    latency = {(name, dtype): [] for name in models for dtype in args.precisions}
    compute = {(name, dtype): [] for name in models for dtype in trained}
    loaded = {(name, dtype): [] for name in models for dtype in trained}
    compile_s = {}
    for name, model in models.items():  # warm-up: first calls, compilation, data workers
        for dtype in args.precisions:
            with precision(model, dtype, args.device):
                start = time.perf_counter()
                chunk_latency(model, observation, args.device)
                if "compiled" in name:
                    compile_s[name, dtype] = time.perf_counter() - start
                if dtype in trained:
                    train_throughput(model, lambda: ready, optimizers[name], 1, args.device)
                    train_throughput(model, data[name], optimizers[name], 1, args.device)
    for _ in range(args.repeats):  # interleaved so drift in machine load hits every model alike
        for (name, dtype), values in latency.items():
            with precision(models[name], dtype, args.device):
                values.append(chunk_latency(models[name], observation, args.device))
    for _ in range(args.train_repeats):
        for (name, dtype), values in compute.items():
            model = models[name]
            with precision(model, dtype, args.device):
                values.append(train_throughput(model, lambda: ready, optimizers[name], args.train_steps, args.device))
                loaded[name, dtype].append(train_throughput(model, data[name], optimizers[name], args.train_steps, args.device))
    memory = {}
    for name, model in models.items():
        with precision(model, "float32", args.device):
            memory[name] = training_memory_mib(model, ready, optimizers[name], args.device)

    ms = {key: median_ms(values) for key, values in latency.items()}
    fast = {key: statistics.median(values) for key, values in compute.items()}
    real = {key: statistics.median(values) for key, values in loaded.items()}
    for key in latency.keys() - fast.keys():  # precisions whose training was not measured
        fast[key] = real[key] = float("nan")
    params = {name: sum(p.numel() for p in m.parameters()) / 1e6 for name, m in models.items()}
    first = args.precisions[0]
    head = " | ".join(
        [*(f"chunk ms {d}" for d in args.precisions), f"chunk / {REFERENCE} ({first})"]
        + [*(f"train/s {d}" for d in args.precisions), *(f"train/s with data {d}" for d in args.precisions)]
        + [f"train / {REFERENCE} with data ({first})", "train step MiB"]
    )
    lines = [
        f"### {setting}: {', '.join(SETTINGS[setting][0])}",
        "",
        f"| model | params (M) | {head} |",
        "|---|" + "---:|" * (head.count("|") + 2),
    ]
    def number(value: float) -> str:
        return "not run" if value != value else f"{value:.0f}"  # NaN: not measured (--train-precisions)

    for name in models:
        cells = [f"{params[name]:.1f}"]
        cells += [f"{ms[name, d]:.0f}" for d in args.precisions]
        cells += [f"{ms[name, first] / ms[REFERENCE, first]:.2f}x"]
        cells += [number(fast[name, d]) for d in args.precisions]
        cells += [number(real[name, d]) for d in args.precisions]
        cells += [f"{real[name, first] / real[REFERENCE, first]:.2f}x", f"{memory[name]:.0f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for (name, dtype), seconds in compile_s.items():
        lines.append(f"\nFirst call of `{name}` ({dtype}, compile included): {seconds:.1f} s.")
    return "\n".join(lines)


def machine(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name()
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    bf16 = [flag for flag in ("amx_bf16", "avx512_bf16") if f" {flag}" in flags]
    return (
        f"CPU {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
        f"kernels {torch.backends.cpu.get_cpu_capability()}, bf16 hardware: {', '.join(bf16) or 'none (emulated)'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=list(PRECISIONS) + ["float16"])
    parser.add_argument("--dim", type=int, default=384)
    parser.add_argument("--layers", type=int, default=12)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--ddim-steps", type=int, default=8)
    parser.add_argument("--train-batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=7, help="chunk latencies per model and precision")
    parser.add_argument("--train-repeats", type=int, default=3, help="throughput measurements per model and precision")
    parser.add_argument("--train-steps", type=int, default=2, help="training steps per throughput measurement")
    parser.add_argument("--num-workers", type=int, default=2, help="DataLoader workers (lerobot-train's --num_workers)")
    parser.add_argument("--prefetch-factor", type=int, default=4, help="lerobot-train's --prefetch_factor")
    parser.add_argument("--compile", action="store_true", help="add rows with --policy.compile_model=true")
    parser.add_argument(
        "--train-precisions", nargs="+", choices=list(PRECISIONS) + ["float16"],
        help="precisions whose training throughput is measured (default: --precisions; emulated bf16 is slow)",
    )
    args = parser.parse_args()

    print(
        f"# {machine(args.device)}; DiT {args.layers}x{args.dim} ({args.heads} heads); {args.ddim_steps} DDIM "
        f"steps; chunk latency at batch 1, training at batch {args.train_batch}; data: {args.num_workers} workers\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for setting in args.settings:
            print(measure(setting, args, Path(tmp)), "\n", flush=True)


if __name__ == "__main__":
    main()
