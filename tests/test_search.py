"""lerobot-fdp-search: candidates and their shared bases, flag checks before any training, the held-out
episodes every run shares (against LeRobot's own split), ranking and agreement, resumable bookkeeping;
and, slow, a whole search through the real lerobot-train and lerobot-eval on recorded reach-v3 demos."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY_FLAGS

from lerobot_fdp.search import runs as search_runs
from lerobot_fdp.search.candidates import dataset_modalities, default_orders, plan
from lerobot_fdp.scripts.search_priority import main, parse_args, prepare, write_state
from lerobot_fdp.search.ranking import Scored, agreement_line, evaluation_ranking, pairwise_agreement

STATE, ENV_STATE = "observation.state", "observation.environment_state"
KEYS = [STATE, ENV_STATE, "observation.images.top", "observation.images.wrist"]


# --- candidates --------------------------------------------------------------------------------


def test_the_default_orders_are_every_split_into_two_groups_plus_dp_dit():
    modalities = dataset_modalities([*KEYS, "observation.force"])
    assert modalities == ["prop", "env-state", "vision", "observation.force"]  # two cameras: one modality
    orders = default_orders(modalities[:3])
    assert orders[-1] == "dp-dit" and len(orders) == 2**3 - 2 + 1
    for order in orders[:-1]:
        first, rest = (set(group.split(",")) for group in order.split(">"))
        assert first and rest and not first & rest and first | rest == {"prop", "env-state", "vision"}
    assert len(set(orders)) == len(orders)


def test_candidates_with_the_same_prioritised_keys_share_one_base():
    candidates, runs = plan(["prop>env-state,vision", "prop>vision", "observation.state>vision"],
                            ["blockwise", "output"], KEYS)
    # The third order is the second written with a key instead of an alias: the same candidates.
    assert [c.name for c in candidates] == [
        "FDP blockwise prop>env-state,vision", "FDP output prop>env-state,vision",
        "FDP blockwise prop>vision", "FDP output prop>vision",
    ]
    bases = [name for name, run in runs.items() if run.base is None]
    assert bases == ["base-prop"] and {c.base_run for c in candidates} == {"base-prop"}
    assert next(iter(runs)) == "base-prop"  # bases are trained before the residuals on them
    residual = runs["residual-output-prop_gt_vision"]
    assert residual.base == "base-prop"
    assert {"--policy.phase=residual", "--policy.composition=output", "--policy.priority=prop>vision",
            "--policy.base_selection=validation"} <= set(residual.flags)


def test_the_order_inside_the_prioritised_group_makes_another_base():
    _, runs = plan(["prop,env-state>vision", "env-state,prop>vision"], ["blockwise"], KEYS)
    assert sorted(name for name in runs if name.startswith("base-")) == ["base-env-state+prop", "base-prop+env-state"]


def test_dp_dit_is_one_model_on_every_modality_whatever_the_compositions():
    candidates, runs = plan(["dp-dit", "prop,env-state,vision"], ["blockwise", "output"], KEYS)
    assert [c.name for c in candidates] == ["DP-DiT prop,env-state,vision"] and not candidates[0].is_fdp
    assert runs["joint-prop+env-state+vision"].flags == (
        "--policy.type=fdp", "--policy.phase=base", "--policy.priority=prop,env-state,vision")
    joint, _ = plan(["prop,vision"], ["blockwise"], KEYS)
    assert joint[0].name == "joint prop,vision"  # not every modality: not DP-DiT


@pytest.mark.parametrize(("orders", "compositions", "fragment"), [
    (["prop>sound"], ["blockwise"], "--orders 'prop>sound': unknown modality 'sound'"),
    (["prop>tactile"], ["blockwise"], "--orders 'prop>tactile': 'tactile' matches no input feature"),
    (["prop>vision>env-state"], ["blockwise"], "--orders 'prop>vision>env-state' has 3 groups"),
    (["prop>observation.images.side"], ["blockwise"], "feature key 'observation.images.side' is not an input"),
    (["prop>vision"], ["poco"], "--compositions: 'poco' is not one of blockwise, output"),
    ([], ["blockwise"], "--orders is empty"),
])
def test_bad_orders_and_compositions_name_the_flag(orders, compositions, fragment):
    with pytest.raises(ValueError) as error:
        plan(orders, compositions, KEYS)
    assert fragment in str(error.value)


# --- the dataset and the flags -----------------------------------------------------------------


def write_lowdim_dataset(root: Path, tasks: list[str]) -> Path:
    """A low-dimensional LeRobotDataset with one episode per entry of ``tasks`` (that episode's task)."""
    import numpy as np
    from lerobot.datasets import LeRobotDataset

    features = {key: {"dtype": "float32", "shape": (3,), "names": None} for key in (STATE, ENV_STATE, "action")}
    dataset = LeRobotDataset.create("local/lowdim", fps=10, features=features, root=root, use_videos=False)
    for episode, task in enumerate(tasks):
        for frame in range(20):
            value = np.full(3, episode + frame / 20, dtype=np.float32)
            dataset.add_frame({STATE: value, ENV_STATE: -value, "action": value / 2, "task": task})
        dataset.save_episode()
    dataset.finalize()
    return root


@pytest.fixture(scope="module")
def lowdim(tmp_path_factory):
    return write_lowdim_dataset(tmp_path_factory.mktemp("search") / "lowdim", ["a", "b", "a", "b", "a", "b", "a"])


def search_args(dataset: Path, output_dir: Path, *flags: str) -> list[str]:
    return ["--dataset.repo_id=local/lowdim", f"--dataset.root={dataset}", f"--output_dir={output_dir}", *flags]


def test_every_run_holds_out_the_episodes_lerobot_train_holds_out(lowdim):
    """LeRobot 0.6.1 holds out the last ceil(n * eval_split) episodes of each task, whatever the policy:
    the split the search records is the one every one of its lerobot-train runs makes."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_train_eval_datasets

    from lerobot_fdp.policy.configuration_fdp import FDPConfig

    search = prepare(*parse_args(search_args(lowdim, lowdim.parent / "unused", "--dataset.eval_split=0.4")))
    # Per task, not over the dataset (its last ceil(7 * 0.4) = 3 would be 4 5 6): a: 0 2 4 6 -> 4 6; b: 1 3 5 -> 3 5.
    assert search.dataset["held_out_episodes"] == [3, 4, 5, 6]
    for priority in ("prop>env-state", "env-state>prop", "prop,env-state"):
        cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/lowdim", root=str(lowdim), eval_split=0.4),
                                  policy=FDPConfig(priority=priority, device="cpu"))
        train, held_out = make_train_eval_datasets(cfg)
        assert sorted(held_out.episodes) == search.dataset["held_out_episodes"]
        assert sorted(train.episodes) == [0, 1, 2]


BAD_FLAGS = [
    (["--orders", "prop>sound"], "--orders 'prop>sound': unknown modality 'sound'"),
    (["--orders", "prop>vision"], "--orders 'prop>vision': 'vision' matches no input feature"),
    (["--steps", "0"], "--steps=0 must be >= 1"),
    (["--steps", "10", "--validations", "3"], "--validations=3 must divide --steps=10"),
    (["--dataset.eval_split", "0"], "--dataset.eval_split=0.0 must be in (0, 1)"),
    (["--batch_size", "-1"], "--batch_size=-1 must be >= 1"),
    (["--policy.dim_modle=64"], "--policy.dim_modle=64: 'dim_modle' is not a field"),
    (["--policy.phase=residual"], "the search sets --policy.phase itself"),
    (["--policy.device=cuda"], "the search sets --policy.device itself (use --device)"),
    (["--policy.dim_model=30", "--policy.n_heads=4"], "--policy.dim_model=30 must be divisible by n_heads=4"),
    (["--policy.n_obs_steps=0"], "--policy.n_obs_steps=0 must be >= 1"),
    (["--policy.n_layers=two"], "Couldn't parse 'two' into an int"),
    (["--env.type=nowhere", "--env.task=door"], "--env.type=nowhere is not one of"),
    (["--env.type=adroit"], "--env.type and --env.task go together"),
    (["--env.cameras=top"], "--env.cameras=top needs --env.type and --env.task"),
    (["--env.type=adroit", "--env.task=door", "--env.cameras=nope"], "Unknown camera 'nope'"),
    (["--env.type=adroit", "--env.task=door", "--env.camera=top"], "--env.camera=top: 'camera' is not a field"),
    (["--eval.n_episodes", "0", "--env.type=adroit", "--env.task=door"], "--eval.n_episodes=0 must be >= 1"),
]


@pytest.mark.parametrize(("flags", "fragment"), BAD_FLAGS)
def test_bad_input_fails_before_training_naming_the_flag_and_writes_nothing(lowdim, tmp_path, capsys, flags, fragment):
    out = tmp_path / "search"
    assert main(search_args(lowdim, out, *flags)) == 2
    assert fragment in capsys.readouterr().err
    assert not out.exists()


def test_a_dataset_folder_without_a_dataset_is_refused(tmp_path, capsys):
    assert main(search_args(tmp_path / "nothing", tmp_path / "search")) == 2
    assert "--dataset.root=" in capsys.readouterr().err and not (tmp_path / "search").exists()


def test_another_budget_in_the_same_output_dir_fails_and_the_same_one_resumes(lowdim, tmp_path, capsys):
    out = tmp_path / "search"
    flags = ["--steps", "20", "--validations", "2", "--policy.dim_model=32", "--policy.n_heads=2"]
    search = prepare(*parse_args(search_args(lowdim, out, *flags)))
    write_state(search, [], None, {})  # what a search killed during its first run leaves
    assert json.loads((out / "search.json").read_text())["budget"]["steps"] == 20
    before = (out / "search.json").read_text()
    for changed, fragment in ((["--steps", "40"], "budget.steps: 20 there, 40 now"),
                              (["--policy.dim_model=64"], "budget.policy_flags"),
                              (["--seed", "7"], "budget.seed: 1000 there, 7 now")):
        assert main(search_args(lowdim, out, *flags, *changed)) == 2
        assert fragment in capsys.readouterr().err
    assert (out / "search.json").read_text() == before
    assert prepare(*parse_args(search_args(lowdim, out, *flags))).budget == search.budget  # the same: resumes


def test_the_default_candidates_of_a_lowdim_dataset(lowdim, tmp_path):
    search = prepare(*parse_args(search_args(lowdim, tmp_path / "search")))
    assert [c.name for c in search.candidates] == [
        "FDP blockwise prop>env-state", "FDP blockwise env-state>prop", "DP-DiT prop,env-state"]
    assert list(search.runs) == ["base-prop", "base-env-state", "joint-prop+env-state",
                                 "residual-blockwise-prop_gt_env-state", "residual-blockwise-env-state_gt_prop"]
    flags = search.train_flags
    assert {"--dataset.eval_split=0.1", "--save_freq=750", "--eval_steps=750", "--steps=3000"} <= set(flags)


# --- ranking and agreement ---------------------------------------------------------------------


def test_rankings_that_agree_and_ties():
    scores = [Scored("a", 0.10, 20.0, 5.0), Scored("b", 0.20, 10.0, 9.0), Scored("c", 0.30, 10.0, 1.0),
              Scored("d", 0.40, 10.0, 1.0), Scored("unevaluated", 0.05)]
    agreement = pairwise_agreement(scores)
    assert agreement.agrees and (agreement.pairs, agreement.agreeing, agreement.tied) == (6, 5, 1)  # c, d tie
    assert evaluation_ranking(scores) == ["a", "b", "c", "d"]  # success, then mean return
    assert agreement_line(scores, agreement) == (
        "The validation-loss and success rankings agree (5 of 6 pairs agree, 1 tied).")


def test_rankings_that_disagree_say_on_which_pairs_and_by_what():
    scores = [Scored("low loss", 0.10, 0.0, -100.0), Scored("high loss", 0.30, 10.0, 300.0),
              Scored("mid loss", 0.20, 0.0, 50.0)]
    agreement = pairwise_agreement(scores)
    assert not agreement.agrees and agreement.agreeing == 0
    assert {(d.by_validation, d.by_evaluation, d.decided_by) for d in agreement.disagreements} == {
        ("low loss", "high loss", "success"), ("low loss", "mid loss", "mean return"),
        ("mid loss", "high loss", "success")}
    line = agreement_line(scores, agreement)
    assert line.startswith("The validation-loss and success rankings disagree (0 of 3 pairs agree)")
    assert ("low loss vs high loss (held-out loss prefers low loss, 0.1000 < 0.3000; "
            "success prefers high loss, 10% > 0%)") in line
    assert "success ties at 0%, mean return prefers mid loss, 50.0 > -100.0" in line


# --- resumable bookkeeping ---------------------------------------------------------------------


def fake_checkpoint(run: Path, step: int, loss: float) -> Path:
    folder = search_runs.checkpoint_dir(run, step)
    folder.mkdir(parents=True)
    (folder / "validation.json").write_text(json.dumps({"validation_loss": loss}))
    return folder


def test_a_finished_run_is_not_trained_again_and_its_curve_skips_last(tmp_path):
    run = tmp_path / "runs" / "base-prop"
    for step, loss in ((4, 0.5), (8, 0.3), (12, 0.4)):
        fake_checkpoint(run, step, loss)
    (run / "checkpoints" / "last").symlink_to("000012")
    (run / search_runs.TRAINED).write_text("{}")
    stamp = (run / search_runs.TRAINED).stat().st_mtime_ns
    # lerobot-train on these flags would fail at once (no dataset): the run is finished, so nothing runs.
    assert search_runs.train(run, ["--dataset.repo_id=none/none"]) == "finished before"
    assert (run / search_runs.TRAINED).stat().st_mtime_ns == stamp
    assert not run.with_name("base-prop.train.log").exists()
    assert search_runs.validation_curve(run) == [(4, 0.5), (8, 0.3), (12, 0.4)]


def test_an_evaluation_is_reused_for_its_checkpoint_only(tmp_path, monkeypatch):
    # lerobot-eval stands in as a script that logs its arguments and fails (the real one: the end-to-end tests)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "lerobot-eval").write_text('#!/bin/sh\necho "ran $*"\nexit 1\n')
    (tmp_path / "bin" / "lerobot-eval").chmod(0o755)
    monkeypatch.setattr(search_runs, "BIN", tmp_path / "bin")
    out, checkpoint = tmp_path / "evals" / "joint", tmp_path / "ckpt"
    out.mkdir(parents=True)
    (out / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 30.0, "avg_sum_reward": 1.0}}))
    (out / search_runs.EVALUATED).write_text(json.dumps({"checkpoint": str(checkpoint)}))
    assert search_runs.evaluate(checkpoint, out, ["--env.type=none"])["pc_success"] == 30.0
    assert not out.with_name("joint.eval.log").exists()  # reused: nothing ran
    with pytest.raises(RuntimeError, match="lerobot-eval failed"):  # another checkpoint: evaluated anew
        search_runs.evaluate(tmp_path / "other", out, ["--env.type=none"])
    assert f"ran --policy.path={tmp_path / 'other'} --env.type=none" in out.with_name("joint.eval.log").read_text()
    assert not (out / "eval_info.json").exists()  # the stale result is gone


# --- end to end --------------------------------------------------------------------------------

ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
STEPS = 12


def search(data: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [
        sys.executable, "-m", "lerobot_fdp.scripts.search_priority", "--dataset.repo_id=local/reach",
        f"--dataset.root={data}", f"--output_dir={out}", "--orders", "prop>env-state", "dp-dit",
        "--compositions", "blockwise", "output", "--steps", str(STEPS), "--validations", "2", "--batch_size", "8",
        "--num_workers", "0", "--device", "cpu", *(f for f in TINY_FLAGS if "device" not in f),
        "--env.type=fdp_metaworld", "--env.task=reach-v3", "--env.episode_length=24", "--env.render_size=32",
        "--eval.n_episodes=2", *extra,
    ]
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=1200)


def mtimes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    root = tmp_path_factory.mktemp("search_e2e")
    data = root / "reach"
    record = subprocess.run(
        [sys.executable, "-m", "lerobot_fdp.scripts.record", "--env", "metaworld", "--task", "reach-v3",
         "--episodes", "3", "--output", str(data)], capture_output=True, text=True, env=ENV, timeout=300)
    assert record.returncode == 0, record.stderr[-3000:]
    result = search(data, root / "search")
    assert result.returncode == 0, result.stderr[-4000:]
    return data, root / "search"


@pytest.mark.slow
def test_a_search_ranks_every_candidate_on_real_validation_losses_and_evaluations(searched):
    _, out = searched
    state = json.loads((out / "search.json").read_text())
    names = [c["name"] for c in state["candidates"]]
    assert sorted(names) == ["DP-DiT prop,env-state", "FDP blockwise prop>env-state", "FDP output prop>env-state"]
    losses = [c["validation_loss"] for c in state["candidates"]]
    assert all(math.isfinite(loss) and loss > 0 for loss in losses) and losses == sorted(losses)
    assert [c["rank"]["validation"] for c in state["candidates"]] == [1, 2, 3]
    for candidate in state["candidates"]:
        assert [step for step, _ in candidate["validation_curve"]] == [STEPS // 2, STEPS]
        assert candidate["evaluation"]["n_episodes"] == 2 and 0 <= candidate["evaluation"]["pc_success"] <= 100
        if candidate["composition"]:
            assert candidate["base_checkpoint"].startswith("runs/base-prop/checkpoints/")
            assert set(candidate["updates"]) == {"base", "residual"}
    # The two FDP candidates share one base, trained once.
    assert sorted(p.name for p in (out / "runs").iterdir() if p.is_dir()) == [
        "base-prop", "joint-prop+env-state", "residual-blockwise-prop_gt_env-state",
        "residual-output-prop_gt_env-state"]
    assert (out / "runs" / "base-prop.train.log").read_text().count("$ ") == 1
    # Every run held out the same episode (the last of the three).
    assert state["dataset"]["held_out_episodes"] == [2]
    for train_log in (out / "runs").glob("*.train.log"):
        assert "Train/eval split: 2 train, 1 eval" in train_log.read_text()
    markdown = (out / "search.md").read_text()
    assert state["agreement"]["line"] in markdown and "base + residual updates" in markdown
    assert "| 1 | " + state["candidates"][0]["name"] in markdown
    assert (out / "search.png").stat().st_size > 20_000


@pytest.mark.slow
def test_a_rerun_trains_and_evaluates_nothing_and_a_killed_run_resumes(searched):
    data, out = searched
    before = mtimes(out / "runs") | {f"evals/{k}": v for k, v in mtimes(out / "evals").items()}
    rerun = search(data, out)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    after = mtimes(out / "runs") | {f"evals/{k}": v for k, v in mtimes(out / "evals").items()}
    assert after == before
    assert "residual-output-prop_gt_env-state finished before" in rerun.stderr

    # A residual killed after its first checkpoint: its later checkpoint and the marker gone.
    run = out / "runs" / "residual-output-prop_gt_env-state"
    assert (search_runs.checkpoint_dir(run, STEPS) / "model.safetensors").is_file()
    shutil.rmtree(run / "checkpoints" / f"{STEPS:06d}")
    (run / "checkpoints" / "last").unlink()
    (run / "checkpoints" / "last").symlink_to(f"{STEPS // 2:06d}")
    (run / search_runs.TRAINED).unlink()
    resumed = search(data, out)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "residual-output-prop_gt_env-state resumed" in resumed.stderr
    assert json.loads((run / search_runs.TRAINED).read_text())["how"] == "resumed"
    log = run.with_name(f"{run.name}.train.log").read_text()
    assert "--resume=true" in log and "Resuming data order at epoch" in log
    assert search_runs.validation_curve(run)[-1][0] == STEPS
    others = {k: v for k, v in mtimes(out / "runs").items() if not k.startswith(run.name)}
    assert others == {k: v for k, v in before.items() if k in others}

    # Another budget in the same folder fails before anything runs.
    changed = search(data, out, "--batch_size", "4")
    assert changed.returncode == 2 and "budget.batch_size: 8 there, 4 now" in changed.stderr
