"""Paired differences against DP-DiT with the hierarchical bootstrap interval, and the report's table of them."""

import doctest

import numpy as np
import pytest

import benchmarks.harness.bootstrap
from benchmarks.harness.bootstrap import format_points, paired_difference, verdict
from benchmarks.harness.report import paired, paired_table


def test_per_seed_differences_and_their_mean():
    result = paired_difference({0: (40.0, 50), 1: (48.0, 50), 2: (26.0, 50)}, {0: (38.0, 50), 1: (38.0, 50), 2: (40.0, 50)})
    assert result["seeds"] == [0, 1, 2] and result["per_seed"] == [2.0, 10.0, -14.0]
    assert result["mean"] == pytest.approx(-2 / 3)
    low, high = result["ci"]
    assert low < result["mean"] < high and low < 0 < high


def test_a_consistent_large_gap_excludes_zero_and_equal_policies_do_not():
    gap = paired_difference({s: (70.0, 50) for s in range(5)}, {s: (20.0, 50) for s in range(5)})
    assert gap["ci"][0] > 35 and gap["ci"][1] < 65
    same = paired_difference({s: (30.0, 50) for s in range(5)}, {s: (30.0, 50) for s in range(5)})
    assert same["ci"][0] < 0 < same["ci"][1]
    assert verdict(gap) == "holds" and verdict(same) == "cannot be told apart at this scale"
    assert verdict(gap, 50) == "holds; the paper's +50 is inside the interval"
    assert verdict(gap, 70).endswith("above the interval") and verdict(gap, 30).endswith("below the interval")
    behind = paired_difference({s: (20.0, 50) for s in range(5)}, {s: (70.0, 50) for s in range(5)})
    assert verdict(behind, 40) == "fails; the paper's +40 is above the interval"


def test_an_interval_end_near_zero_prints_on_the_side_of_zero_its_verdict_reads():
    assert [format_points(v) for v in (4.44, -12.36, 0.0125, -0.004, 0.0, -0.0)] == [
        "+4.4", "-12.4", "+0.013", "-0.004", "0.0", "0.0"]
    # the claims table and the roots' paired table print ends this way: "+0.0 to ... holds" cannot appear,
    # the printed lower end is above 0 exactly when the verdict says the interval excludes 0
    for low, words in ((0.0125, "holds"), (0.0, "cannot be told apart at this scale"),
                       (-0.01, "cannot be told apart at this scale")):
        assert verdict({"ci": (low, 9.0)}) == words
        assert (float(format_points(low)) > 0) == (words == "holds")


def test_an_interval_that_ends_at_zero_includes_it():
    # E1 `wide`, default scene, seeds 0-3: `vision>prop` against `prop>vision`. The 2.5 percentile is the
    # lattice point 0, which float sums put at +8.7e-17 before rounding, and the verdict then read "holds".
    ours = {0: (12.0, 50), 1: (4.0, 50), 2: (10.0, 50), 3: (2.0, 50)}
    theirs = {0: (2.0, 50), 1: (0.0, 50), 2: (4.0, 50), 3: (2.0, 50)}
    result = paired_difference(ours, theirs)
    assert result["ci"][0] == 0.0 and verdict(result) == "cannot be told apart at this scale"
    assert format_points(result["ci"][0]) == "0.0"
    # per-seed differences that cancel have a mean of exactly 0 (float arithmetic alone gives 5.6e-15)
    cancelling = paired_difference({0: (80.0, 50), 1: (68.0, 50)}, {0: (78.0, 50), 1: (70.0, 50)})
    assert cancelling["per_seed"] == [2.0, -2.0] and cancelling["mean"] == 0.0
    assert format_points(cancelling["mean"]) == "0.0"


def test_more_episodes_and_more_seeds_narrow_the_interval():
    width = lambda r: r["ci"][1] - r["ci"][0]  # noqa: E731
    few = paired_difference({0: (40.0, 20)}, {0: (30.0, 20)})
    many = paired_difference({0: (40.0, 200)}, {0: (30.0, 200)})
    assert width(many) < width(few) / 2
    spread = {0: (10.0, 50), 1: (50.0, 50), 2: (30.0, 50)}
    assert width(paired_difference(spread, {s: (20.0, 50) for s in range(3)})) > width(
        paired_difference({s: (30.0, 50) for s in range(3)}, {s: (20.0, 50) for s in range(3)}))


def test_the_interval_is_reproducible_and_unshared_seeds_are_refused():
    a, b = {0: (40.0, 50), 1: (20.0, 50)}, {0: (30.0, 50), 1: (30.0, 50)}
    assert paired_difference(a, b) == paired_difference(a, b)
    assert paired_difference({**a, 7: (100.0, 50)}, b)["seeds"] == [0, 1]  # only seeds both have
    with pytest.raises(ValueError, match="no training seed"):
        paired_difference({3: (10.0, 50)}, b)


def test_report_pairs_each_method_with_dp_dit_and_adapted_ones_with_adapted_dp_dit():
    def row(method, priority, seed, success, shift="none"):
        return dict(task="push-v3", placement="narrow", demos=25, seed=seed, method=method, priority=priority,
                    shift=shift, success=success, episodes=50)

    results = [row("dp_dit", "", 0, 20.0), row("dp_dit", "", 1, 30.0), row("fdp_blockwise", "prop>vision", 0, 50.0),
               row("fdp_blockwise", "prop>vision", 1, 40.0), row("dp_dit_adapted", "", 0, 10.0, "color"),
               row("fdp_blockwise_adapted", "prop>vision", 0, 30.0, "color")]
    comparisons = paired(results)
    assert set(comparisons) == {("push-v3 (narrow)", 25, "fdp_blockwise", "prop>vision", "none"),
                                ("push-v3 (narrow)", 25, "fdp_blockwise_adapted", "prop>vision", "color")}
    assert comparisons[("push-v3 (narrow)", 25, "fdp_blockwise", "prop>vision", "none")]["per_seed"] == [30.0, 10.0]
    table = paired_table(comparisons)
    assert "| push-v3 (narrow) | 25 | FDP blockwise | prop>vision | none | DP-DiT | +30 / +10 | +20.0 |" in table
    assert "DP-DiT, fine-tuned to the shift | +20 | +20.0 |" in table


def test_the_module_examples_print_what_they_say():
    failed, attempted = doctest.testmod(benchmarks.harness.bootstrap)
    assert attempted >= 5 and failed == 0


def test_the_per_episode_bootstrap_pairs_the_episodes():
    """Identical outcomes give a point interval at 0 (pairing removes the shared episodes' spread), which the
    per-cell bootstrap does not; one discordant episode in 50 moves the mean by 2 points."""
    from benchmarks.harness.bootstrap import paired_episodes

    outcomes = [1.0] * 20 + [0.0] * 30
    same = paired_episodes(outcomes, outcomes)
    assert same["mean"] == 0.0 and same["ci"] == (0.0, 0.0) and same["discordant"] == 0
    unpaired = paired_difference({0: (40.0, 50)}, {0: (40.0, 50)})
    assert unpaired["ci"][0] < -10 and unpaired["ci"][1] > 10
    one_more = paired_episodes([*outcomes[:49], 1.0], outcomes)
    assert one_more["mean"] == 2.0 and one_more["discordant"] == 1 and one_more["ci"][0] == 0.0
    with pytest.raises(ValueError, match="one value per episode"):
        paired_episodes([1.0, 0.0], [1.0])


def test_the_seed_and_episode_bootstrap_pairs_episodes_within_seeds():
    """Identical outcomes on every seed give a zero-width interval at 0; one discordant episode in 100 per
    seed gives a narrow one; an extra seed that moves the other way widens it; seeds are resampled."""
    from benchmarks.harness.bootstrap import paired_seeds_and_episodes

    rng = np.random.default_rng(0)
    reference = {seed: list(rng.integers(0, 2, 100).astype(float)) for seed in range(3)}
    same = paired_seeds_and_episodes(reference, reference)
    assert same["mean"] == 0.0 and same["ci"] == (0.0, 0.0) and same["discordant"] == [0, 0, 0]
    shifted = {seed: list(outcomes) for seed, outcomes in reference.items()}
    for seed in shifted:  # one more success per seed: +1 point each
        shifted[seed][shifted[seed].index(0.0)] = 1.0
    one = paired_seeds_and_episodes(shifted, reference)
    assert one["per_seed"] == [1.0, 1.0, 1.0] and one["mean"] == 1.0 and one["discordant"] == [1, 1, 1]
    assert 0.0 <= one["ci"][0] < 1.0 < one["ci"][1] <= 3.0
    shifted[3], reference[3] = [0.0] * 100, [1.0] * 30 + [0.0] * 70  # a seed 30 points worse
    mixed = paired_seeds_and_episodes(shifted, reference)
    assert mixed["mean"] == -6.75 and mixed["ci"][0] < -20 and mixed["ci"][1] > 0
    with pytest.raises(ValueError, match="seed 0: expected one value per episode"):
        paired_seeds_and_episodes({0: [1.0, 0.0]}, {0: [1.0]})


def test_the_report_keeps_each_cue_condition_its_own_cell():
    """E5's rows of one seed under several cue conditions are cells of their own, not seeds of one."""
    from benchmarks.harness.report import summarise

    row = dict(task="push-v3", placement="narrow", cue="as_trained", demos=25, seed=90, method="dp_dit", priority="",
               shift="none", episodes=50, train_s=60.0, eval_s=60.0)
    rows = [{**row, "cue_condition": cue, "success": success} for cue, success in (("as_trained", 66.0), ("flipped", 54.0))]
    rows.append({**row, "cue": "none", "seed": 0, "success": 70.0})  # a row from before the cue fields
    summary = summarise(rows)
    assert sorted(summary) == [
        ("push-v3 (narrow)", 25, "dp_dit", "", "none"),
        ("push-v3 (narrow, cue as_trained)", 25, "dp_dit", "", "none, cue as_trained"),
        ("push-v3 (narrow, cue as_trained)", 25, "dp_dit", "", "none, cue flipped"),
    ]
    assert [cell["seeds"] for cell in summary.values()] == [1, 1, 1]
