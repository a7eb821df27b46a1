"""Paired differences against a baseline with a hierarchical bootstrap 95% interval.

A cell of the evidence tables is one method on one setting over several training seeds, each seed
evaluated on the same episodes (env seeds) as the baseline's run of that seed. The difference of a
method against the baseline is taken per seed (success points), and its uncertainty has two sources:
which training seeds were drawn, and which episodes each seed was evaluated on. The bootstrap
resamples both: seeds with replacement, then, for every drawn seed, each policy's episodes with
replacement (a binomial draw at that seed's success rate, which is what resampling its Bernoulli
episode outcomes gives). The interval is the 2.5 and 97.5 percentiles of the resampled mean
difference. A cell at 0% (or 100%) on every seed has no resampled spread: the interval of two such
cells collapses to a point, the plug-in bootstrap's known limit at the floor.

    >>> result = paired_difference({0: (30, 50), 1: (40, 50)}, {0: (20, 50), 1: (10, 50)})
    >>> result["per_seed"], result["mean"]
    ([10.0, 30.0], 20.0)
"""

from __future__ import annotations

import numpy as np

RESAMPLES = 10_000


def paired_difference(
    method: dict[int, tuple[float, int]],
    baseline: dict[int, tuple[float, int]],
    resamples: int = RESAMPLES,
    rng_seed: int = 0,
) -> dict:
    """``method`` and ``baseline`` map a training seed to (success %, episodes). Seeds that only one of
    them has are left out. Returns the seeds used, the per-seed differences (points), their mean and
    the bootstrap 95% interval ``ci`` (points)."""
    seeds = sorted(set(method) & set(baseline))
    if not seeds:
        raise ValueError("no training seed is shared by the method and the baseline")
    rates_m = np.array([method[s][0] / 100 for s in seeds])
    rates_b = np.array([baseline[s][0] / 100 for s in seeds])
    n_m = np.array([method[s][1] for s in seeds])
    n_b = np.array([baseline[s][1] for s in seeds])
    # Differences and resampled means lie on a lattice (success counts over episodes, over seeds) that holds
    # 0; float arithmetic misses a lattice point by ~1e-15, which would put a mean or an interval end "at" 0
    # on one side of it. Rounding to 1e-9 points puts it back (an interval ending at 0 includes 0: ``verdict``).
    per_seed = np.round(100 * (rates_m - rates_b), 9)

    rng = np.random.default_rng(rng_seed)
    drawn = rng.integers(len(seeds), size=(resamples, len(seeds)))  # seeds with replacement
    episodes_m = rng.binomial(n_m[drawn], rates_m[drawn]) / n_m[drawn]  # each drawn seed's episodes again
    episodes_b = rng.binomial(n_b[drawn], rates_b[drawn]) / n_b[drawn]
    boot = 100 * (episodes_m - episodes_b).mean(axis=1)
    low, high = np.round(np.percentile(boot, [2.5, 97.5]), 9)
    return {
        "seeds": seeds,
        "per_seed": [float(d) for d in per_seed],
        "mean": float(np.round(per_seed.mean(), 9)),
        "ci": (float(low), float(high)),
    }


def paired_episodes(
    method: list[float], baseline: list[float], resamples: int = RESAMPLES, rng_seed: int = 0
) -> dict:
    """The per-episode paired bootstrap: ``method`` and ``baseline`` are one value per test episode (1.0 or 0.0
    for success, or a reward), in the same episode (env seed) order. The episodes are resampled *jointly*, so
    an episode both policies solve (or both fail) adds no spread; the interval is the 2.5 and 97.5 percentiles
    of the resampled mean difference, x 100 (points). Returns ``mean``, ``ci`` and ``discordant`` (the
    episodes whose values differ).

    >>> result = paired_episodes([1, 1, 0, 1], [1, 0, 0, 1])
    >>> result["mean"], result["discordant"]
    (25.0, 1)
    """
    a, b = np.asarray(method, dtype=float), np.asarray(baseline, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"expected one value per episode for both, in the same order; got {a.shape} and {b.shape}")
    difference = a - b
    drawn = np.random.default_rng(rng_seed).integers(a.size, size=(resamples, a.size))
    boot = 100 * difference[drawn].mean(axis=1)
    low, high = np.round(np.percentile(boot, [2.5, 97.5]), 9)  # back onto the lattice, as paired_difference does
    return {"mean": float(np.round(100 * difference.mean(), 9)), "ci": (float(low), float(high)),
            "discordant": int(np.count_nonzero(difference))}


def paired_seeds_and_episodes(
    method: dict[int, list[float]], baseline: dict[int, list[float]], resamples: int = RESAMPLES, rng_seed: int = 0
) -> dict:
    """The paired bootstrap over training seeds and episodes: ``method`` and ``baseline`` map a training seed
    to one value per test episode (1.0 or 0.0 for success), the same episodes (env seeds) in the same order
    for both. Resamples the shared seeds with replacement, then each drawn seed's episodes *jointly* (an
    episode both solve or both fail adds no spread), and averages the per-seed mean differences. Returns
    ``seeds``, ``per_seed`` (points), ``mean``, ``ci`` (the 2.5 and 97.5 percentiles, points) and
    ``discordant`` (per seed, the episodes whose values differ). Episodes resampled within a seed, not the
    seed's rate: the pairing on the same noise is what the episodes share (``episode_noise``).

    >>> result = paired_seeds_and_episodes({0: [1, 1, 0, 1], 1: [0, 0]}, {0: [1, 0, 0, 1], 1: [0, 1]})
    >>> result["per_seed"], result["mean"], result["discordant"]
    ([25.0, -50.0], -12.5, [1, 1])
    """
    seeds = sorted(set(method) & set(baseline))
    if not seeds:
        raise ValueError("no training seed is shared by the method and the baseline")
    differences = []
    for seed in seeds:
        a, b = np.asarray(method[seed], dtype=float), np.asarray(baseline[seed], dtype=float)
        if a.shape != b.shape or a.ndim != 1 or a.size == 0:
            raise ValueError(f"seed {seed}: expected one value per episode for both, in the same order; "
                             f"got {a.shape} and {b.shape}")
        differences.append(a - b)
    rng = np.random.default_rng(rng_seed)
    drawn = rng.integers(len(seeds), size=(resamples, len(seeds)))  # seeds with replacement
    boot = np.zeros(resamples)
    for index, difference in enumerate(differences):  # every draw of seed ``index``: its episodes again
        hits = drawn == index  # (resamples, draws)
        count = int(hits.sum())
        if count:
            means = difference[rng.integers(difference.size, size=(count, difference.size))].mean(axis=1)
            boot += np.bincount(np.nonzero(hits)[0], weights=means, minlength=resamples)
    boot = 100 * boot / len(seeds)
    per_seed = np.round([100 * d.mean() for d in differences], 9)
    low, high = np.round(np.percentile(boot, [2.5, 97.5]), 9)  # back onto the lattice, as paired_difference does
    return {
        "seeds": seeds,
        "per_seed": [float(d) for d in per_seed],
        "mean": float(np.round(per_seed.mean(), 9)),
        "ci": (float(low), float(high)),
        "discordant": [int(np.count_nonzero(d)) for d in differences],
    }


def format_points(value: float) -> str:
    """Success points as the tables print them: signed, one decimal. A value that one decimal would
    round to 0 keeps its side of 0 (two significant digits), so an interval end reads as its verdict
    does: ``+0.013`` excludes 0, ``0.0`` does not.

    >>> format_points(4.44), format_points(0.0125), format_points(-0.004), format_points(-0.0)
    ('+4.4', '+0.013', '-0.004', '0.0')
    """
    if value == 0:
        return "0.0"
    text = f"{value:+.1f}"
    return text if float(text) != 0 else f"{value:+.2g}"


def format_per_seed(differences: list[float]) -> str:
    """Per-seed differences as the tables print them: signed whole points (over 50 episodes a seed's
    difference is a multiple of 2), in seed order.

    >>> format_per_seed([10.0, 0.0, -2.0])
    '+10 / +0 / -2'
    """
    return " / ".join(f"{d:+.0f}" for d in differences)


def format_interval(ci: tuple[float, float]) -> str:
    """A 95% interval as the tables print it (each end by ``format_points``).

    >>> format_interval((-6.4, 0.0))
    '-6.4 to 0.0'
    """
    low, high = ci
    return f"{format_points(low)} to {format_points(high)}"


def verdict(result: dict, claimed: float | None = None) -> str:
    """The pre-registered words for a difference the paper expects positive: it **holds** when the
    interval excludes 0 above, **fails** when it excludes 0 below, and **cannot be told apart at this
    scale** otherwise; a claimed gain (points) is then placed inside, above or below the interval."""
    low, high = result["ci"]
    words = "holds" if low > 0 else "fails" if high < 0 else "cannot be told apart at this scale"
    if claimed is not None:
        where = "inside" if low <= claimed <= high else ("above" if claimed > high else "below")
        words += f"; the paper's {claimed:+.0f} is {where} the interval"
    return words
