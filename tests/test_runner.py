"""The benchmark runner's bookkeeping (resuming, shared base runs, stopping), aggregation over seeds, the
published table, and the evidence and episode-statistics scripts' helpers."""

import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from conftest import TINY_FLAGS, write_dataset
from safetensors.torch import load_file

from benchmarks.experiments import episode_stats, evidence
from benchmarks.harness.report import markdown_table, panels, plot, summarise
from benchmarks.harness.locks import root_lock
from benchmarks.harness.runner import Budget, Runner, Task

# The working folder of the runner processes a test starts: where ``benchmarks`` imports from.
REPOSITORY = Path(__file__).parents[1]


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
    assert "| door | 10 | FDP blockwise | prop>vision | none | 50.0 ± 8.2 | 40 / 60 / 50 | 3 | 2.0 | 1.0 |" in table
    assert "| door | 10 | DP-DiT | prop>vision | none | 10.0 ± 0.0 | 10 | 1 |" in table
    plot(summary, tmp_path / "results.png")
    assert (tmp_path / "results.png").stat().st_size > 10_000


def test_the_plot_has_a_scene_panel_per_setting_and_a_demos_panel_only_where_demos_vary():
    one_count = summarise([row(0, 40.0), row(0, 30.0, shift="occlusion"), row(0, 10.0, method="dp_dit")])
    assert panels(one_count) == ["door, 10 demos"]
    two_counts = summarise([row(0, 40.0), {**row(0, 50.0), "demos": 25}])
    assert panels(two_counts, curves={"door 10d FDP": [(250, 40.0)]}) == [
        "Success vs demonstrations", "door, 10 demos", "door, 25 demos", "Validation learning curves"]



@pytest.mark.slow  # a subprocess
def test_the_report_command_rewrites_tables_and_plot_from_the_rows_and_names_a_missing_root(tmp_path):
    rows = [row(0, 40.0), row(1, 60.0), row(0, 10.0, method="dp_dit"), row(1, 30.0, method="dp_dit")]
    for row_ in rows:
        row_["priority"] = "" if row_["method"] == "dp_dit" else row_["priority"]
    (tmp_path / "results.json").write_text(json.dumps(rows))
    command = [sys.executable, "-m", "benchmarks.harness.report"]
    subprocess.run([*command, str(tmp_path)], cwd=REPOSITORY, check=True, capture_output=True)
    table = (tmp_path / "results.md").read_text()
    assert "| door | 10 | FDP blockwise | prop>vision | none | 50.0 ± 10.0 | 40 / 60 | 2 |" in table
    assert "| +30 / +30 | +30.0 |" in table  # the paired differences against DP-DiT
    assert (tmp_path / "results.png").stat().st_size > 10_000
    missing = subprocess.run([*command, str(tmp_path / "elsewhere")], cwd=REPOSITORY, capture_output=True, text=True)
    assert missing.returncode == 2 and "elsewhere/results.json does not exist" in missing.stderr
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "results.json").write_text(json.dumps({"chunks": 3}))
    before = (tmp_path / "results.md").stat().st_mtime_ns
    both = [*command, str(tmp_path), str(tmp_path / "other")]
    other = subprocess.run(both, cwd=REPOSITORY, capture_output=True, text=True)
    assert other.returncode == 2 and "other/results.json is not a list of evidence rows" in other.stderr
    assert (tmp_path / "results.md").stat().st_mtime_ns == before  # nothing written


def test_the_report_imports_nothing_of_lerobot():
    """Tables and plots are rewritten from the rows alone: the report starts in a fraction of a second."""
    script = "import sys, benchmarks.harness.report; print(sorted({m.split('.')[0] for m in sys.modules} & {'lerobot', 'lerobot_fdp', 'torch'}))"
    result = subprocess.run([sys.executable, "-c", script], cwd=REPOSITORY, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


@pytest.mark.slow  # records, trains and evaluates through LeRobot's CLIs
def test_the_evidence_command_records_trains_evaluates_and_prints_the_published_table(tmp_path):
    root = tmp_path / "evidence"
    command = [sys.executable, "-m", "benchmarks.experiments.evidence", "--root", str(root), "--env", "metaworld",
               "--task", "reach-v3", "--demos", "2", "--seeds", "0", "--methods", "dp_dit", "--steps", "2",
               "--dim", "32", "--layers", "1", "--heads", "2", "--batch-size", "4", "--episodes", "1",
               "--episode-length", "100"]
    result = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    [row_] = json.loads((root / "results.json").read_text())
    assert (row_["task"], row_["demos"], row_["seed"], row_["method"], row_["episodes"]) == ("reach-v3", 2, 0, "dp_dit", 1)
    table_row = "| reach-v3 | 2 | DP-DiT | - | none |"
    assert table_row in (root / "results.md").read_text()
    assert table_row in result.stdout  # the table it ends with
    assert (root / "results.png").stat().st_size > 10_000


@pytest.mark.slow
def test_a_step_reruns_from_scratch_over_what_an_interrupted_attempt_left(tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "half-written").write_text("stale")
    runner = Runner(tmp_path, verbose=False)
    script = f"import pathlib; p = pathlib.Path({str(out)!r}); p.mkdir(); (p / 'fresh').write_text('ok')"
    runner._run([sys.executable, "-c", script], tmp_path / "run.log", out)
    assert sorted(p.name for p in out.iterdir()) == ["fresh"]


def test_a_base_run_with_intermediate_checkpoints_but_no_finish_is_trained_again(tmp_path, monkeypatch):
    run = tmp_path / "base"
    (run / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
    (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").write_bytes(b"step 250 of 1000")
    calls = []
    monkeypatch.setattr(Runner, "_run", lambda self, command, log, output: calls.append(output))
    runner = Runner(tmp_path, verbose=False)
    runner.train(Task("metaworld", "push-v3"), tmp_path / "data", run, [])
    assert calls == [run]  # not taken as finished
    runner.train(Task("metaworld", "push-v3"), tmp_path / "data", run, [])
    assert calls == [run]  # finished now (wall_time.json written): not run again


@pytest.mark.slow
def test_an_interrupted_training_continues_from_its_last_checkpoint_and_ends_as_an_uninterrupted_one(tmp_path):
    """A kill after step 4 of 8 (the later checkpoint gone, no finish marker): the runner resumes it
    with lerobot-train --resume=true instead of training it again, and it ends bit for bit where the
    uninterrupted run ends; its time counts the attempt before the kill."""
    data = write_dataset(tmp_path / "data")
    runner = Runner(tmp_path, Budget(steps=8, batch_size=16, checkpoints=2, num_workers=0, warmup_steps=1),
                    verbose=False)
    task, flags = Task("metaworld", "tiny"), ["--policy.type=fdp", "--policy.priority=prop>vision,env-state",
                                               *TINY_FLAGS]
    whole = tmp_path / "whole"
    runner.train(task, data, whole, flags, selected=True)
    assert not (tmp_path / "whole.attempts.json").exists()  # a finished run keeps no attempt ledger
    cut = tmp_path / "cut"
    shutil.copytree(whole, cut, symlinks=True)
    (cut / "wall_time.json").unlink()
    shutil.rmtree(cut / "checkpoints" / "000008")
    (cut / "checkpoints" / "last").unlink()
    (cut / "checkpoints" / "last").symlink_to("000004")
    kept = cut / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors"
    (tmp_path / "cut.attempts.json").write_text(json.dumps([kept.stat().st_mtime - 30.0]))  # killed 30 s in
    kept_mtime = kept.stat().st_mtime_ns
    checkpoint = runner.train(task, data, cut, flags, selected=True)
    assert checkpoint.resolve() == (cut / "checkpoints" / "000008" / "pretrained_model").resolve()
    assert "Resuming data order at epoch 0, sample 64" in (tmp_path / "cut.train.log").read_text()
    record = json.loads((cut / "wall_time.json").read_text())
    assert record["resumed_from_step"] == 4 and record["train_s"] >= 30.0
    assert kept.stat().st_mtime_ns == kept_mtime  # the kept checkpoint was continued, not rewritten
    ours, theirs = (load_file(run / "checkpoints" / "000008" / "pretrained_model" / "model.safetensors")
                    for run in (cut, whole))
    assert set(ours) == set(theirs) and all(torch.equal(ours[key], theirs[key]) for key in ours)


def test_demos_whose_folder_was_deleted_are_recorded_again_despite_their_done_marker(tmp_path, monkeypatch):
    task = Task("adroit", "door")
    calls = []

    def record(self, command, log, output):
        calls.append(output)
        (output / "meta").mkdir(parents=True)
        (output / "meta" / "info.json").write_text(json.dumps({"total_episodes": 10}))

    monkeypatch.setattr(Runner, "_run", record)
    runner = Runner(tmp_path, verbose=False)
    data = runner.record(task, 10, seed=2)
    assert calls == [data] and runner.record(task, 10, seed=2) == data and calls == [data]  # reused
    shutil.rmtree(data)  # the .done marker stays behind
    assert runner.record(task, 10, seed=2) == data and calls == [data, data]  # recorded again


def recording_run(commands: list):
    """A ``Runner._run`` stand-in that records each command and writes an empty ``eval_info.json``."""

    def record(self, command, log, output):
        commands.append(command)
        output.mkdir(parents=True, exist_ok=True)
        (output / "eval_info.json").write_text('{"overall": {"pc_success": 0.0}}')

    return record


def test_every_training_and_evaluation_runs_on_the_budget_device(tmp_path, monkeypatch):
    commands = []
    monkeypatch.setattr(Runner, "_run", recording_run(commands))
    runner = Runner(tmp_path, Budget(device="cuda"), verbose=False)
    task = Task("metaworld", "push-v3")
    checkpoint = runner.train_method(task, tmp_path / "data", tmp_path / "seed0", "fdp_blockwise", "prop>env-state")
    runner.evaluate(task, checkpoint, tmp_path / "eval")
    assert [Path(c[0]).name for c in commands] == ["lerobot-train", "lerobot-train", "lerobot-eval"]
    assert all("--policy.device=cuda" in c and "--policy.device=cpu" not in c for c in commands)


def test_the_budget_window_reaches_every_trained_network_and_the_residual_takes_its_bases(tmp_path, monkeypatch):
    commands = []
    monkeypatch.setattr(Runner, "_run", recording_run(commands))
    task = Task("metaworld", "push-v3", cameras="corner2")
    for n_obs_steps, flags in ((None, set()), (1, {"--policy.n_obs_steps=1"})):
        runner = Runner(tmp_path / str(n_obs_steps), Budget(n_obs_steps=n_obs_steps), verbose=False)
        for method in ("dp_dit", "diffusion", "fdp_blockwise"):
            runner.train_method(task, tmp_path / "data", tmp_path / str(n_obs_steps) / "seed0", method, "prop>vision")
        windows = [{flag for flag in c if flag.startswith("--policy.n_obs_steps")} for c in commands]
        assert windows == [flags, flags, flags, set()]  # dp_dit, diffusion, the base; the residual adopts the base's
        commands.clear()


def test_e5s_methods_the_base_alone_dp_dit_at_fdps_total_updates_and_actions_per_chunk_at_evaluation(tmp_path, monkeypatch):
    """``fdp_base`` tests the base checkpoint FDP's residual is trained over (the lowest validation loss) and
    trains nothing more; ``dp_dit_equal`` trains DP-DiT for twice the steps; ``eval_n_action_steps`` reaches
    every lerobot-eval, validation included, and no lerobot-train."""
    commands = []

    def run(self, command, log, output):
        commands.append(command)
        output.mkdir(parents=True, exist_ok=True)
        if Path(command[0]).name == "lerobot-train":
            for step, loss in (("000002", 0.5), ("000004", 0.3), ("000006", 0.4), ("000008", 0.6)):
                (output / "checkpoints" / step / "pretrained_model").mkdir(parents=True, exist_ok=True)
                (output / "checkpoints" / step / "pretrained_model" / "validation.json").write_text(
                    json.dumps({"validation_loss": loss}))
            return
        (output / "eval_info.json").write_text(json.dumps({"overall": {"pc_success": 50.0}, "per_task": [
            {"metrics": {"successes": [1, 0]}}]}))

    monkeypatch.setattr(Runner, "_run", run)
    runner = Runner(tmp_path, Budget(steps=8, checkpoints=2, eval_n_action_steps=2), verbose=False)
    task = Task("metaworld", "push-v3", cameras="corner2")
    seed_dir = tmp_path / "seed0"
    base = runner.train_method(task, tmp_path / "data", seed_dir, "fdp_base", "prop>vision")
    assert base == seed_dir / "base-prop_gt_vision" / "checkpoints" / "000004" / "pretrained_model"
    runner.train_method(task, tmp_path / "data", seed_dir, "fdp_blockwise", "prop>vision")
    equal = runner.train_method(task, tmp_path / "data", seed_dir, "dp_dit_equal", "prop>vision")
    runner.evaluate(task, base, tmp_path / "eval")
    trains = [c for c in commands if Path(c[0]).name == "lerobot-train"]
    assert [Path(next(f for f in c if f.startswith("--output_dir=")).split("=", 1)[1]).name for c in trains] == [
        "base-prop_gt_vision", "fdp_blockwise-prop_gt_vision", "dp_dit_equal"]  # the base once
    assert {"--steps=16", "--save_freq=8", "--policy.priority=prop,vision"} <= set(trains[2])  # selected as DP-DiT is
    assert equal.parts[-4] == "dp_dit_equal"
    evals = [c for c in commands if Path(c[0]).name == "lerobot-eval"]
    assert {"--seed=5000", "--seed=1000"} <= {flag for c in evals for flag in c}  # validation and test evaluations
    assert all("--policy.n_action_steps=2" in c for c in evals)
    assert not any(flag.startswith("--policy.n_action_steps") for c in trains for flag in c)


def test_parallel_methods_sharing_a_base_train_it_once(tmp_path, monkeypatch):
    calls = []

    def slow_run(self, command, log, output):
        calls.append(output)
        time.sleep(0.2)
        output.mkdir(parents=True, exist_ok=True)

    monkeypatch.setattr(Runner, "_run", slow_run)
    runner = Runner(tmp_path, verbose=False)
    task = Task("metaworld", "push-v3")
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = [
            pool.submit(runner.train_method, task, tmp_path / "data", tmp_path / "seed0", method, "prop>env-state")
            for method in ("poco", "fdp_output", "fdp_blockwise")
        ]
        checkpoints = [future.result() for future in futures]
    runs = sorted(path.name for path in calls)
    assert runs == ["base-prop_gt_env-state", "fdp_blockwise-prop_gt_env-state", "fdp_output-prop_gt_env-state",
                    "poco-prop_gt_env-state"]
    assert [c.parts[-4] for c in checkpoints] == ["poco-prop_gt_env-state", "fdp_output-prop_gt_env-state",
                                                  "fdp_blockwise-prop_gt_env-state"]


@pytest.mark.slow
def test_a_runner_waits_for_a_run_another_runner_process_is_training_and_reuses_it(tmp_path, monkeypatch):

    run, held = tmp_path / "seed0" / "base-prop_gt_env-state", tmp_path / "held"
    other_runner = f"""
import pathlib, time
from benchmarks.harness.runner import Runner
run = pathlib.Path({str(run)!r})
with Runner(pathlib.Path({str(tmp_path)!r}), verbose=False)._hold(run):
    pathlib.Path({str(held)!r}).touch()
    time.sleep(2.0)  # training
    run.mkdir(parents=True)
    (run / "wall_time.json").write_text("{{}}")
"""
    other = subprocess.Popen([sys.executable, "-c", other_runner], cwd=REPOSITORY)
    deadline = time.time() + 120
    while not held.exists() and other.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert held.exists(), "the other runner never took the run"
    calls = []
    monkeypatch.setattr(Runner, "_run", lambda self, command, log, output: calls.append(output))
    checkpoint = Runner(tmp_path, verbose=False).train(Task("adroit", "door"), tmp_path / "data", run, [])
    assert calls == []  # it waited for the other process to let go, then found the run finished
    assert checkpoint == run / "checkpoints" / "last" / "pretrained_model" and other.wait(timeout=60) == 0


def test_dp_dit_conditions_in_one_order_whichever_priority_the_runner_is_given(tmp_path, monkeypatch):
    commands = []

    def record(self, command, log, output):
        commands.append(command)
        output.mkdir(parents=True)

    monkeypatch.setattr(Runner, "_run", record)
    runner = Runner(tmp_path, verbose=False)
    for seed, priority in enumerate(("env-state>prop", "prop>env-state", "vision>prop")):
        runner.train_method(Task("adroit", "door"), tmp_path / "data", tmp_path / f"seed{seed}", "dp_dit", priority)
    orders = [flag for command in commands for flag in command if flag.startswith("--policy.priority=")]
    assert orders == ["--policy.priority=prop,env-state"] * 2 + ["--policy.priority=prop,vision"]


def test_a_failing_unit_does_not_stop_the_others_and_is_raised_once_they_finish(tmp_path):
    finished = []

    def unit(name: str, fails: bool) -> None:
        if fails:
            raise RuntimeError(f"unit {name} failed")
        time.sleep(0.2)
        finished.append(name)

    units = [("first", True), ("second", False), ("third", False), ("fourth", False)]
    with pytest.raises(RuntimeError, match="unit first failed"):
        Runner(tmp_path, verbose=False).run_parallel(unit, units, jobs=2)
    assert sorted(finished) == ["fourth", "second", "third"]


# A step that starts a worker of its own, as lerobot-train starts data-loading workers.
STEP_WITH_A_WORKER = """
import os, pathlib, subprocess, sys, time
worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
pathlib.Path(sys.argv[1]).write_text(f"{os.getpid()} {worker.pid}")
time.sleep(120)
"""

RUNNER_OF_THREE_STEPS = """
import pathlib, sys
from benchmarks.harness.runner import Runner

root = pathlib.Path(sys.argv[1])
runner = Runner(root, verbose=False)

def unit(name):
    runner._run([sys.executable, "-c", sys.argv[2], str(root / f"{name}.pids")], root / f"{name}.log", root / name)

runner.run_parallel(unit, [("a",), ("b",), ("c",)], jobs=2)
"""


def is_running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has exited; only its parent has not reaped it


@pytest.mark.slow
def test_sigterm_to_a_runner_stops_its_steps_with_their_workers_and_starts_no_more(tmp_path):
    import signal

    runner = subprocess.Popen(
        [sys.executable, "-c", RUNNER_OF_THREE_STEPS, str(tmp_path), STEP_WITH_A_WORKER], cwd=REPOSITORY
    )
    pid_files = [tmp_path / "a.pids", tmp_path / "b.pids"]
    deadline = time.monotonic() + 180  # a loaded machine imports lerobot slowly
    while not all(f.exists() and f.read_text() for f in pid_files):
        assert runner.poll() is None and time.monotonic() < deadline, "the two steps did not start"
        time.sleep(0.1)
    pids = [int(pid) for f in pid_files for pid in f.read_text().split()]
    assert all(map(is_running, pids))

    runner.send_signal(signal.SIGTERM)
    assert runner.wait(timeout=30) == 128 + signal.SIGTERM
    deadline = time.monotonic() + 10
    while any(map(is_running, pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert [pid for pid in pids if is_running(pid)] == []  # steps and their workers: none orphaned
    assert not (tmp_path / "c.log").exists()  # the queued third step never started


def result_row(seed: int, method: str, success: float) -> dict:
    return {"task": "door", "demos": 10, "seed": seed, "method": method, "priority": "", "shift": "none",
            "success": success}


def test_evidence_merge_row_keeps_rows_another_runner_wrote_to_the_same_root(tmp_path):
    results_file = tmp_path / "results.json"
    evidence.merge_row(results_file, result_row(0, "dp_dit", 10.0))  # runner A
    rows = evidence.merge_row(results_file, result_row(1, "dp_dit", 30.0))  # runner B, started before A wrote
    assert [(r["seed"], r["success"]) for r in rows] == [(0, 10.0), (1, 30.0)]
    rows = evidence.merge_row(results_file, result_row(0, "dp_dit", 12.0))  # the same unit again replaces its row
    assert [(r["seed"], r["success"]) for r in rows] == [(1, 30.0), (0, 12.0)]
    assert json.loads(results_file.read_text()) == rows
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_evidence_root_lock_excludes_every_other_holder_until_released(tmp_path):
    import fcntl

    def try_lock() -> bool:  # what another runner's process would get: its own open file, its own flock
        with open(tmp_path / ".results.lock", "a") as other:
            try:
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            return True

    with root_lock(tmp_path):  # the lock evidence takes (benchmarks.harness.runner)
        assert not try_lock()
    assert try_lock()


def test_episode_stats_count_episodes_that_reached_each_reward_level():
    eval_info = {"per_task": [
        {"metrics": {"max_rewards": [-0.2, 1.9, 10.0], "sum_rewards": [-100.0, 50.0, 2000.0], "successes": [False] * 3}},
        {"metrics": {"max_rewards": [20.0], "sum_rewards": [150.0], "successes": [True]}},
    ]}
    stats = episode_stats.episode_stats(eval_info, above=[1.5, 9.5])
    assert stats == {"episodes": 4, "success %": 25.0, "mean return": 525.0,
                     "max reward >= 1.5 (%)": 75.0, "max reward >= 9.5 (%)": 50.0}


def test_episode_stats_over_seeds_merge_only_runs_that_differ_in_their_seed():
    def stats(success):
        return {"episodes": 50, "success %": success, "mean return": 2 * success}
    rows = [(Path("r/10demos/seed0/eval/dp_dit-joint-none/eval_info.json"), stats(10.0)),
            (Path("r/10demos/seed1/eval/dp_dit-joint-none/eval_info.json"), stats(30.0)),
            (Path("r/25demos/seed0/eval/dp_dit-joint-none/eval_info.json"), stats(40.0))]
    assert episode_stats.over_seeds(rows) == [
        ("r/10demos/seed*/eval/dp_dit-joint-none",
         {"seeds": "2", "episodes": "50/50", "success %": "20.0 ± 10.0", "mean return": "40.0 ± 20.0"}),
        ("r/25demos/seed*/eval/dp_dit-joint-none",
         {"seeds": "1", "episodes": "50", "success %": "40.0 ± 0.0", "mean return": "80.0 ± 0.0"}),
    ]


def _fake_steps(successes_by_checkpoint: dict[str, list[int]], commands: list):
    """A ``Runner._run`` stand-in: lerobot-train writes numbered checkpoints, lerobot-eval writes an
    ``eval_info.json`` whose per-episode successes depend on the checkpoint evaluated."""

    def run(self, command, log, output):
        commands.append(command)
        output.mkdir(parents=True, exist_ok=True)
        if Path(command[0]).name == "lerobot-train":
            for name in (*successes_by_checkpoint, "last"):
                (output / "checkpoints" / name / "pretrained_model").mkdir(parents=True)
            return
        path = next(flag for flag in command if flag.startswith("--policy.path=")).split("=", 1)[1]
        outcomes = successes_by_checkpoint.get(Path(path).parent.name, [1, 1, 1, 1])
        (output / "eval_info.json").write_text(json.dumps({
            "overall": {"pc_success": 100 * sum(outcomes) / len(outcomes), "n_episodes": len(outcomes)},
            "per_task": [{"metrics": {"successes": outcomes}}],
        }))

    return run


def test_the_tested_checkpoint_is_the_best_on_validation_seeds_and_ties_go_to_the_later_step(tmp_path, monkeypatch):
    commands = []
    curve = {"000250": [0, 0, 0, 1], "000500": [1, 1, 0, 0], "000750": [0, 1, 1, 0], "001000": [0, 0, 0, 0]}
    monkeypatch.setattr(Runner, "_run", _fake_steps(curve, commands))
    budget = Budget(steps=1000, checkpoints=4, validation_episodes=4, validation_seed=5000)
    runner = Runner(tmp_path, budget, verbose=False)
    task = Task("metaworld", "push-v3", placement="narrow")
    checkpoint = runner.train_method(task, tmp_path / "data", tmp_path / "seed0", "dp_dit", "prop>env-state")
    assert checkpoint == tmp_path / "seed0" / "dp_dit" / "checkpoints" / "000750" / "pretrained_model"
    selection = json.loads((tmp_path / "seed0" / "dp_dit" / "selection.json").read_text())
    assert [(p["step"], p["success"]) for p in selection["curve"]] == [(250, 25.0), (500, 50.0), (750, 50.0), (1000, 0.0)]
    train, *validations = commands
    assert "--save_freq=250" in train and len(validations) == 4
    assert all("--seed=5000" in c and "--eval.n_episodes=4" in c and "--env.shift=none" in c for c in validations)
    assert all("--env.placement=narrow" in c for c in validations)
    # the test episodes come from the test seeds, never the validation ones; nothing is evaluated twice
    result = runner.evaluate(task, checkpoint, tmp_path / "test")
    assert "--seed=1000" in commands[-1] and result["successes"] == [False, True, True, False]
    assert runner.train_method(task, tmp_path / "data", tmp_path / "seed0", "dp_dit", "prop>env-state") == checkpoint
    assert len(commands) == 6


def test_without_checkpoint_selection_the_last_checkpoint_is_tested_and_saved_once(tmp_path, monkeypatch):
    commands = []
    monkeypatch.setattr(Runner, "_run", _fake_steps({}, commands))
    runner = Runner(tmp_path, Budget(steps=1000), verbose=False)
    checkpoint = runner.train_method(Task("adroit", "door"), tmp_path / "data", tmp_path / "s", "dp_dit", "prop>env-state")
    assert checkpoint.parent.name == "last" and "--save_freq=1000" in commands[0] and len(commands) == 1


def record_commands(monkeypatch) -> list[list[str]]:
    """Replace the runner's subprocesses by a recorder of their commands that writes what each leaves (3
    demos; an evaluation at 0%); returns the list the commands go to."""
    commands = []

    def run(self, command, log, output):
        commands.append(command)
        (output / "meta").mkdir(parents=True, exist_ok=True)
        (output / "meta" / "info.json").write_text(json.dumps({"total_episodes": 3}))
        (output / "eval_info.json").write_text('{"overall": {"pc_success": 0.0}}')

    monkeypatch.setattr(Runner, "_run", run)
    return commands


def test_the_recorder_and_the_evaluation_get_the_same_placement(tmp_path, monkeypatch):
    commands = record_commands(monkeypatch)
    runner = Runner(tmp_path, verbose=False)
    task = Task("metaworld", "push-v3", cameras="corner2", placement="wide")
    data = runner.record(task, 3, seed=0)
    runner.evaluate(task, tmp_path / "ckpt", tmp_path / "eval", "occlusion")
    assert "push-v3-corner264-wide" in str(data)
    record_cmd, eval_cmd = commands
    assert record_cmd[record_cmd.index("--placement") + 1] == "wide" and "--env.placement=wide" in eval_cmd


@pytest.mark.slow  # a subprocess
def test_progress_gets_every_line_and_the_log_every_byte(tmp_path):
    lines = []
    runner = Runner(tmp_path, verbose=False, progress=lambda label, line: lines.append((label, line)))
    script = "import sys; sys.stdout.write('Training: 1/4 [00:01<00:03]\\rTraining: 2/4 [00:02<00:02]\\nstep:2 loss:0.5\\n')"
    runner._run([sys.executable, "-c", script], tmp_path / "step.log", tmp_path / "step")
    assert lines == [("step", "Training: 1/4 [00:01<00:03]"), ("step", "Training: 2/4 [00:02<00:02]"),
                     ("step", "step:2 loss:0.5")]
    assert (tmp_path / "step.log").read_bytes() == b"Training: 1/4 [00:01<00:03]\rTraining: 2/4 [00:02<00:02]\nstep:2 loss:0.5\n"


def test_demo_progress_prints_a_line_per_fifth_of_a_bar_with_the_latest_loss(capsys):
    from examples.demo import ProgressPrinter

    printer = ProgressPrinter()
    printer("dp_dit", "INFO step:100 smpl:3K ep:54 epch:2.17 loss:0.251 grdn:2.7")
    for done in range(0, 501, 25):
        printer("dp_dit", f"Training:  {done // 5}%|##| {done}/500 [01:{done % 60:02d}<02:00,  1.2s/step]")
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 6 and out[0].strip().startswith("dp_dit: 0/500 steps, loss 0.251")
    assert out[-1].strip().startswith("dp_dit: 500/500 steps")


def test_rows_published_before_placement_existed_count_as_the_default_placement():
    old = dict(task="push-v3", demos=10, seed=0, method="dp_dit", priority="", shift="none")
    assert evidence.row_key(old) == evidence.row_key({**old, "placement": "default"})
    assert evidence.row_key(old) != evidence.row_key({**old, "placement": "narrow"})


def test_fdp_evaluations_pin_the_failure_mode_and_other_policies_get_no_fdp_flag(tmp_path, monkeypatch):
    """Benchmarks evaluate the paper's FDP (``ignore``) unless the budget says otherwise; LeRobot's
    diffusion would reject an FDP flag; ``policy_flags`` reach lerobot-eval."""
    commands = []
    monkeypatch.setattr(Runner, "_run", recording_run(commands))
    task = Task("metaworld", "push-v3")
    for policy_type in ("fdp", "diffusion"):
        (tmp_path / policy_type).mkdir()
        (tmp_path / policy_type / "config.json").write_text(json.dumps({"type": policy_type}))
    Runner(tmp_path, Budget(), verbose=False).evaluate(task, tmp_path / "fdp", tmp_path / "e1")
    Runner(tmp_path, Budget(on_deprioritized_failure="base"), verbose=False).evaluate(
        task, tmp_path / "fdp", tmp_path / "e2", "blackout", policy_flags=("--policy.residual_scale=0",))
    Runner(tmp_path, Budget(), verbose=False).evaluate(task, tmp_path / "diffusion", tmp_path / "e3")
    assert "--policy.on_deprioritized_failure=ignore" in commands[0]
    assert commands[1][-2:] == ["--policy.on_deprioritized_failure=base", "--policy.residual_scale=0"]
    assert not any("on_deprioritized_failure" in flag for flag in commands[2])


def test_lerobots_pusht_is_evaluated_at_its_defaults_and_the_project_envs_keep_their_flags():
    pusht = Task("pusht", "PushT-v0", priorities=("prop>vision",))
    assert pusht.env_flags("none") == ["--env.type=pusht", "--env.task=PushT-v0"]
    assert pusht.folder == "PushT-v0"
    with pytest.raises(ValueError, match="pusht has no scene shifts"):
        pusht.env_flags("occlusion")
    push = Task("metaworld", "push-v3", cameras="corner2", image_size=64, placement="narrow", episode_length=200)
    assert push.env_flags("color") == [
        "--env.type=fdp_metaworld", "--env.task=push-v3", "--env.image_size=64", "--env.shift=color",
        "--env.placement=narrow", "--env.cameras=corner2", "--env.episode_length=200"]


def test_a_cue_is_recorded_into_its_own_data_folder_and_each_condition_reaches_lerobot_eval(tmp_path, monkeypatch):
    """E5: ``--cue`` goes to the recorder and names the data folder (cue and no-cue demos never mix);
    an evaluation shows the training cue unless it asks for another condition."""
    commands = record_commands(monkeypatch)
    runner = Runner(tmp_path, verbose=False)
    task = Task("metaworld", "push-v3", cameras="corner2", placement="narrow", cue="as_trained", cue_size=0.4)
    data = runner.record(task, 3, seed=0)
    assert task.folder == "push-v3-corner264-narrow-cue_as_trained0.4" and task.folder in str(data)
    assert Task("metaworld", "push-v3", cameras="corner2", placement="narrow").folder == "push-v3-corner264-narrow"
    runner.evaluate(task, tmp_path / "ckpt", tmp_path / "e1")
    runner.evaluate(task, tmp_path / "ckpt", tmp_path / "e2", cue="flipped")
    runner.evaluate(task, tmp_path / "ckpt", tmp_path / "e3", cue="none")
    record_cmd, trained, flipped, without = commands
    assert record_cmd[record_cmd.index("--cue") + 1] == "as_trained" and "--cue-size" in record_cmd
    assert {"--env.cue=as_trained", "--env.cue_size=0.4"} <= set(trained)
    assert {"--env.cue=flipped", "--env.cue_size=0.4"} <= set(flipped)
    assert not any(flag.startswith("--env.cue") for flag in without)
    with pytest.raises(ValueError, match="as_trained"):
        task.env_flags("none", cue="inverted")
    with pytest.raises(ValueError, match="needs one of the project's env types with a camera"):
        Task("metaworld", "push-v3", cue="as_trained")


def test_evidence_rows_are_keyed_by_training_cue_and_cue_condition_and_unknown_cues_fail_at_parse(monkeypatch, capsys):
    old = dict(task="push-v3", demos=25, seed=0, method="dp_dit", priority="", shift="none")
    assert evidence.row_key(old) == evidence.row_key({**old, "cue": "none", "cue_condition": "none"})
    trained = {**old, "cue": "as_trained", "cue_condition": "as_trained"}
    assert evidence.row_key(trained) != evidence.row_key({**trained, "cue_condition": "flipped"})
    for flags in (["--cue", "inverted"], ["--cue", "as_trained", "--cue-conditions", "as_trained", "upside"]):
        argv = ["evidence", "--env", "metaworld", "--task", "push-v3", "--cameras", "corner2", *flags]
        monkeypatch.setattr(sys, "argv", argv)
        with pytest.raises(SystemExit) as exit_:
            evidence.main()
        assert exit_.value.code == 2 and "'none', 'as_trained', 'neutral', 'flipped', 'random'" in capsys.readouterr().err
