"""The claims table (E1, E2): every shift of every comparison, the pre-registered words, the CLI's checks."""

import json
import subprocess
import sys

import pytest

from benchmarks.harness.claims import DP_DIT, E1_CLAIMS, E2_CLAIMS, PROP_FIRST, VISION_FIRST, Claim, evaluate, markdown


def row(placement, seed, method, priority, shift, success, episodes=50):
    return {"task": "push-v3", "placement": placement, "demos": 25, "seed": seed, "method": method,
            "priority": priority, "shift": shift, "success": success, "episodes": episodes}


def test_a_consistent_gap_holds_its_reverse_fails_and_a_draw_cannot_be_told_apart():
    results = {"narrow": [
        *(row("narrow", s, "fdp_blockwise", "prop>vision", "occlusion", 70.0) for s in range(5)),
        *(row("narrow", s, "dp_dit", "", "occlusion", 20.0) for s in range(5)),
        *(row("narrow", s, "fdp_blockwise", "vision>prop", "occlusion", 70.0) for s in range(5)),
    ]}
    claims = (
        Claim("prop>vision beats DP-DiT", "narrow", PROP_FIRST, DP_DIT, ("occlusion",), paper=40),
        Claim("DP-DiT beats prop>vision", "narrow", DP_DIT, PROP_FIRST, ("occlusion",)),
        Claim("the orders differ", "narrow", PROP_FIRST, VISION_FIRST, ("occlusion",)),
    )
    gap, reverse, draw = evaluate(claims, results)
    assert gap["per_seed"] == [50.0] * 5 and gap["verdict"] == "holds; the paper's +40 is below the interval"
    assert reverse["mean"] == pytest.approx(-50.0) and reverse["verdict"] == "fails"
    assert draw["per_seed"] == [0.0] * 5 and draw["ci"][0] < 0 < draw["ci"][1]
    assert draw["verdict"] == "cannot be told apart at this scale"


def test_only_shared_seeds_count_and_a_comparison_without_one_is_left_out():
    results = {"wide": [row("wide", 0, "fdp_blockwise", "vision>prop", "none", 12.0),
                        row("wide", 1, "fdp_blockwise", "vision>prop", "none", 30.0),
                        row("wide", 0, "fdp_blockwise", "prop>vision", "none", 2.0),
                        row("wide", 2, "dp_dit", "", "none", 4.0)]}
    rows = evaluate(E1_CLAIMS, results)
    assert [(r["claim"].text, r["shift"], r["seeds"], r["per_seed"]) for r in rows] == [
        ("a wide range favours vision>prop", "none", [0], [10.0])]
    table = markdown(rows)
    assert "| wide | none (pre-registered) | FDP `vision>prop` − FDP `prop>vision` | 1 | +10 | +10.0 |" in table


def test_every_shift_of_every_registered_comparison_is_printed():
    results = {p: [row(p, 0, m, pr, shift, 40.0)
                   for m, pr in (("dp_dit", ""), ("dp_dit_adapted", ""), ("fdp_blockwise", "prop>vision"),
                                 ("fdp_blockwise", "vision>prop"), ("fdp_blockwise_adapted", "prop>vision"),
                                 ("fdp_blockwise_adapted", "vision>prop"))
                   for shift in ("none", "color", "distractor", "occlusion")] for p in ("narrow", "wide")}
    rows = evaluate(E1_CLAIMS, results)
    assert len(rows) == sum(len(claim.shifts) for claim in E1_CLAIMS) == 32
    registered = [(r["claim"].placement, r["shift"]) for r in rows if r["shift"] in r["claim"].registered]
    assert ("narrow", "occlusion") in registered and registered.count(("wide", "none")) == 1
    assert markdown(rows).count("(pre-registered)") == len(registered) == 1 + 12 + 4


def test_the_cli_names_the_flag_of_a_missing_root_and_writes_the_table(tmp_path):
    narrow, wide = tmp_path / "narrow", tmp_path / "wide"
    narrow.mkdir()
    (narrow / "results.json").write_text(json.dumps([row("narrow", 0, "dp_dit", "", "occlusion", 60.0),
                                                     row("narrow", 0, "fdp_blockwise", "prop>vision", "occlusion", 64.0)]))
    command = [sys.executable, "-m", "benchmarks.harness.claims", "--narrow", str(narrow), "--wide", str(wide)]
    missing = subprocess.run(command, capture_output=True, text=True)
    assert missing.returncode == 2 and f"--wide: {wide / 'results.json'} does not exist" in missing.stderr
    wide.mkdir()
    (wide / "results.json").write_text(json.dumps([row("narrow", 0, "dp_dit", "", "none", 1.0)]))
    wrong = subprocess.run(command, capture_output=True, text=True)
    assert wrong.returncode == 2 and "has no row with placement='wide'" in wrong.stderr
    (wide / "results.json").write_text(json.dumps([row("wide", 0, "dp_dit", "", "none", 1.0)]))
    out = tmp_path / "claims.md"
    done = subprocess.run([*command, "--output", str(out)], capture_output=True, text=True, check=True)
    assert out.read_text() == done.stdout
    assert "| narrow | occlusion (pre-registered) | FDP `prop>vision` − DP-DiT | 1 | +4 | +4.0 |" in done.stdout


def test_a_root_with_two_rows_for_one_seed_is_an_error_not_a_silent_choice():
    ten_demos = {**row("narrow", 0, "dp_dit", "", "occlusion", 60.0), "demos": 10}
    twice = [row("narrow", 0, "dp_dit", "", "occlusion", 40.0), ten_demos]
    results = {"narrow": [*twice, row("narrow", 0, "fdp_blockwise", "prop>vision", "occlusion", 50.0)]}
    with pytest.raises(ValueError, match="DP-DiT on 'occlusion' has two rows for seed 0"):
        evaluate(E1_CLAIMS, results)


def test_e2_judges_both_orders_against_dp_dit_on_the_lowdim_root_alone(tmp_path):
    lowdim = tmp_path / "lowdim"
    lowdim.mkdir()
    rows = [{**row("default", s, m, pr, "none", success), "demos": 10}
            for s in range(3) for m, pr, success in (("dp_dit", "", 60.0 + 2 * s),
                                                     ("fdp_blockwise", "env-state>prop", 80.0 + 2 * s),
                                                     ("fdp_blockwise", "prop>env-state", 60.0 + 2 * s))]
    (lowdim / "results.json").write_text(json.dumps(rows))
    done = subprocess.run([sys.executable, "-m", "benchmarks.harness.claims", "--lowdim", str(lowdim)],
                          capture_output=True, text=True, check=True)
    lines = [line for line in done.stdout.splitlines() if "15 points" in line]
    assert len(lines) == len(E2_CLAIMS) == 2 and all("| default | none (pre-registered) |" in line for line in lines)
    first, second = lines
    assert "FDP `env-state>prop` − DP-DiT | 3 | +20 / +20 / +20 | +20.0 |" in first
    assert first.endswith("| +10.0 to +30.0 | holds; the paper's +15 is inside the interval |")
    assert "FDP `prop>env-state` − DP-DiT | 3 | +0 / +0 / +0 | 0.0 | -10.7 to +10.7 |" in second
    assert second.endswith("| cannot be told apart at this scale; the paper's +15 is above the interval |")
    assert "vision" not in done.stdout.split("\n", 2)[2]  # no E1 claim without E1's roots
    nothing = subprocess.run([sys.executable, "-m", "benchmarks.harness.claims"], capture_output=True, text=True)
    assert nothing.returncode == 2 and "give at least one root: --narrow and --wide (E1), --lowdim (E2)" in nothing.stderr
