"""The experiment runner's bookkeeping: per-setting aggregation over seeds and the published table."""

import pytest

from lerobot_fdp.experiments import markdown_table, plot, summarise


def row(seed, success, method="fdp_blockwise", shift="none"):
    return dict(task="door", demos=10, seed=seed, method=method, priority="prop>vision", shift=shift,
                success=success, episodes=50, train_s=120.0, eval_s=60.0)


def test_summary_is_mean_and_std_over_seeds(tmp_path):
    results = [row(0, 40.0), row(1, 60.0), row(2, 50.0), row(0, 10.0, method="dp_dit")]
    summary = summarise(results)
    fdp = summary[("door", 10, "fdp_blockwise", "prop>vision", "none")]
    assert fdp["mean"] == pytest.approx(50.0) and fdp["std"] == pytest.approx(8.1650, abs=1e-3)
    assert fdp["seeds"] == 3 and fdp["train_min"] == pytest.approx(2.0)
    table = markdown_table(summary)
    assert "| door | 10 | FDP blockwise | prop>vision | none | 50.0 ± 8.2 | 3 | 2.0 | 1.0 |" in table
    assert "| door | 10 | DP-DiT | prop>vision | none | 10.0 ± 0.0 | 1 |" in table
    plot(summary, tmp_path / "results.png")
    assert (tmp_path / "results.png").stat().st_size > 10_000
