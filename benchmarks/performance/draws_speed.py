"""What the vectorised keyed draws cost a training step, against one seeded generator per sample.

Every FDP training step draws, per sample, the diffusion noise (H x A), the timestep and CFG's drop
uniform, keyed by ``(seed, step, frame)`` so that a frame gets the same draws in any process and batch
position (``lerobot_fdp/policy/draws.py``). The baseline is the per-sample loop those draws were before
(a ``torch.Generator`` seeded through numpy's SeedSequence for each sample). In one run, alternating the
two, median of ``--repeats`` calls, at each ``--batch-sizes``; horizon 16, 8-dimensional actions.

    .venv/bin/python -m benchmarks.performance.draws_speed
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lerobot_fdp.policy import draws


def per_sample_loop(actions: torch.Tensor, num_train_timesteps: int, seed: int, step: int, keys):
    """The baseline: one keyed generator per sample (the draws before vectorisation)."""
    noise, timesteps, uniforms = [], [], []
    for dataset_index, frame in keys:
        generator = draws.keyed_generator(seed, step, 1, dataset_index, frame)
        noise.append(torch.randn(actions.shape[1:], generator=generator))
        timesteps.append(torch.randint(0, num_train_timesteps, (1,), generator=generator))
        uniforms.append(torch.rand((1,), generator=generator))
    return torch.stack(noise), torch.cat(timesteps), torch.cat(uniforms)


def median_ms(function, *args, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function(*args)
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256, 1024])
    parser.add_argument("--repeats", type=int, default=21)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| batch | per-sample generators (ms) | vectorised (ms) | speed-up |")
    print("|---:|---:|---:|---:|")
    for batch in args.batch_sizes:
        actions = torch.zeros(batch, 16, 8)
        keys = [(0, 1000 + i) for i in range(batch)]
        loop, vectorised = [], []
        for round_ in range(3):  # interleaved rounds
            loop.append(median_ms(per_sample_loop, actions, 100, 0, round_, keys, repeats=args.repeats))
            vectorised.append(median_ms(draws.training_draws, actions, 100, 0, round_, keys, repeats=args.repeats))
        slow, fast = statistics.median(loop), statistics.median(vectorised)
        print(f"| {batch} | {slow:.2f} | {fast:.3f} | {slow / fast:.0f}x |", flush=True)


if __name__ == "__main__":
    main()
