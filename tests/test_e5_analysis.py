"""E5's registered statistics (``benchmarks.experiments.e5``) on rows whose answer is known."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.experiments import e5

REPOSITORY = Path(__file__).resolve().parents[1]


def rows() -> list[dict]:
    """Two seeds, 10 episodes each: DP-DiT wins every episode as trained and half of them flipped; FDP wins
    8 of 10 under every condition; the control (random-cue demos) 6 of 10 under both."""
    outcomes = {
        ("as_trained", "dp_dit", "as_trained"): [1] * 10,
        ("as_trained", "dp_dit", "flipped"): [1, 0] * 5,
        ("as_trained", "fdp_blockwise", "as_trained"): [1] * 8 + [0] * 2,
        ("as_trained", "fdp_blockwise", "flipped"): [1] * 8 + [0] * 2,
        ("random", "dp_dit", "as_trained"): [1] * 6 + [0] * 4,
        ("random", "dp_dit", "flipped"): [1] * 6 + [0] * 4,
    }
    return [{"task": "push-v3", "placement": "narrow", "cue": cue, "demos": 25, "seed": seed, "method": method,
             "priority": "", "shift": "none", "cue_condition": condition, "successes": values}
            for (cue, method, condition), values in outcomes.items() for seed in (0, 1)]


def test_the_registered_statistics_pair_each_seed_and_episode():
    result = e5.analyse(rows())
    primary = result["primary"]["fdp_blockwise - dp_dit, flipped"]
    assert primary["mean"] == 30.0 and primary["per_seed"] == [30.0, 30.0] and primary["ci"][0] > 0
    assert primary["verdict"] == "holds"
    assert result["drops"]["as_trained/dp_dit: flipped - as_trained"]["mean"] == -50.0
    assert result["drops"]["as_trained/fdp_blockwise: flipped - as_trained"]["mean"] == 0.0
    assert result["drops"]["random/dp_dit: flipped - as_trained"]["ci"] == (0.0, 0.0)
    assert result["drop_differences"]["fdp_blockwise's drop - dp_dit's"]["mean"] == 50.0
    assert result["success"]["as_trained/dp_dit/flipped"] == {"per_seed": {0: 50.0, 1: 50.0}, "mean": 50.0, "episodes": 20}
    assert "dp_dit_equal" not in json.dumps(result["primary"])  # not run: not reported


def test_two_rows_of_one_cell_and_a_missing_root_are_refused(tmp_path):
    with pytest.raises(ValueError, match="two rows for"):
        e5.analyse(rows() + rows()[:1])
    result = subprocess.run([sys.executable, "-m", "benchmarks.experiments.e5", str(tmp_path)], cwd=REPOSITORY,
                            capture_output=True, text=True)
    assert result.returncode == 2 and "results.json does not exist" in result.stderr
    (tmp_path / "results.json").write_text(json.dumps(rows()))
    shown = subprocess.run([sys.executable, "-m", "benchmarks.experiments.e5", str(tmp_path), "--json",
                            str(tmp_path / "e5.json")], cwd=REPOSITORY, capture_output=True, text=True, check=True)
    assert "| fdp_blockwise - dp_dit, flipped | +30.0 |" in shown.stdout
    assert json.loads((tmp_path / "e5.json").read_text())["primary"]
