"""The evidence benchmark: record demos, train every method with one budget, evaluate with lerobot-eval.

Low-dimensional comparison (all methods, both priority orders), e.g. Adroit Door:

    .venv/bin/python -m benchmarks.experiments.evidence --root runs/evidence --env adroit --task door \\
        --demos 10 25 --seeds 0 1 2 --priorities "prop>env-state" "env-state>prop"

Vision task (state + camera only), robustness to shifts and few-shot adaptation on 5 shifted demos:

    .venv/bin/python -m benchmarks.experiments.evidence --root runs/evidence --env adroit --task door \\
        --cameras top --demos 25 --seeds 0 1 2 --methods dp_dit fdp_blockwise \\
        --priorities "prop>vision" "vision>prop" --shifts none color distractor occlusion --adapt 5

Finished steps are skipped, so rerunning the same command resumes. Results accumulate in
``<root>/results.json``; ``results.md`` and ``results.png`` are rewritten after every evaluation.
Several runners may share a root (another seed in another shell): each row is merged into
``results.json`` under a file lock, so none overwrites another's rows, and each run folder is
locked across processes, so two runners never train or evaluate the same unit at once: the
second waits and reuses what the first wrote.
Stopping a runner (Ctrl-C, or SIGTERM) stops its running trainings and evaluations with their data
workers, so none keeps a core busy unrecorded; rerunning resumes after the last finished step.
``--jobs 2`` runs two trainings or evaluations at once, each process on one core with in-process data
loading: on 2 cores that trains ~1.5x faster than one run with two loader workers.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
from pathlib import Path

from benchmarks.harness.report import markdown_table, summarise, write_report
from benchmarks.harness.locks import root_lock
from benchmarks.harness.methods import DEFAULT_METHODS, METHODS, PRIORITY_FREE
from benchmarks.harness.runner import Budget, Runner, Task
from lerobot_fdp.envs.cues import CUES

# What one results root is trained with: rows of another budget may not be mixed into it.
BUDGET_FIELDS = ("steps", "batch_size", "dim_model", "n_layers", "n_heads", "lr", "warmup_steps", "checkpoints",
                 "validation_episodes", "n_obs_steps", "eval_n_action_steps")
# Rows published before a field existed hold its default:
BUDGET_DEFAULTS = {"checkpoints": 0, "validation_episodes": None, "n_obs_steps": None, "eval_n_action_steps": None}
# ``cue``: the cue recorded into the training demos; ``cue_condition``: the cue lerobot-eval showed (E5).
KEY_FIELDS = ("task", "placement", "cue", "demos", "seed", "method", "priority", "shift", "cue_condition")
KEY_DEFAULTS = {"placement": "default", "cue": "none", "cue_condition": "none"}  # rows published before the fields existed


def row_key(row: dict) -> tuple:
    """What identifies a result: one evaluation of one trained unit."""
    return tuple(row.get(name, KEY_DEFAULTS.get(name)) for name in KEY_FIELDS)


def merge_row(results_file: Path, row: dict) -> list[dict]:
    """Add ``row`` to the rows on disk (replacing one with its key), write them back, return them all.

    Call it under ``root_lock``: re-reading the file is what keeps the rows other runners wrote.
    """
    rows = json.loads(results_file.read_text()) if results_file.exists() else []
    rows = [r for r in rows if row_key(r) != row_key(row)] + [row]
    partial = results_file.with_suffix(".json.partial")
    partial.write_text(json.dumps(rows, indent=1))
    os.replace(partial, results_file)  # a reader never sees half a file
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("runs/evidence"))
    parser.add_argument("--env", default="adroit", choices=("adroit", "metaworld"))
    parser.add_argument("--task", default="door")
    parser.add_argument("--cameras", default="", help="comma-separated cameras; empty: low-dimensional")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--placement", default="default", help="object/goal range: narrow | default | wide | a factor")
    parser.add_argument("--demos", type=int, nargs="+", default=[10, 25])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=METHODS)
    parser.add_argument("--priorities", nargs="+", default=["prop>env-state", "env-state>prop"])
    parser.add_argument("--shifts", nargs="+", default=["none"])
    parser.add_argument("--cue", default="none", choices=CUES,
                        help="cue recorded into the demos (E5; lerobot_fdp.envs.cues); its own data folder")
    parser.add_argument("--cue-size", type=float, default=0.25, help="the cue's side, a fraction of the frame's")
    parser.add_argument("--cue-conditions", nargs="+", default=None, choices=CUES,
                        help="cue conditions each trained policy is evaluated under (--env.cue), one row each "
                             "(default: the training --cue)")
    parser.add_argument("--test-seed", type=int, default=Budget.test_seed,
                        help="first env seed of the test episodes (lerobot-eval --seed)")
    parser.add_argument("--adapt", type=int, default=0, help="shifted demos for few-shot adaptation (0: none)")
    parser.add_argument("--steps", type=int, default=Budget.steps)
    parser.add_argument("--batch-size", type=int, default=Budget.batch_size)
    parser.add_argument("--dim", type=int, default=Budget.dim_model)
    parser.add_argument("--layers", type=int, default=Budget.n_layers)
    parser.add_argument("--heads", type=int, default=Budget.n_heads)
    parser.add_argument("--episodes", type=int, default=Budget.eval_episodes)
    parser.add_argument("--episode-length", type=int, default=0)
    parser.add_argument("--n-obs-steps", type=int, default=None,
                        help="observation steps of every trained policy (default: each policy's own, 2)")
    parser.add_argument("--eval-n-action-steps", type=int, default=None,
                        help="actions executed per chunk in every evaluation (default: each checkpoint's own, 8)")
    parser.add_argument("--lr", type=float, default=Budget.lr)
    parser.add_argument("--warmup", type=int, default=Budget.warmup_steps)
    parser.add_argument("--device", default=Budget.device, help="torch device of every run: cpu, cuda, ...")
    parser.add_argument(
        "--num-workers", type=int, default=None,
        help=f"data loader workers per run (default: {Budget.num_workers} with --jobs 1, else 0: one core per run)",
    )
    parser.add_argument(
        "--checkpoints", type=int, default=0,
        help="checkpoints per trained policy evaluated on validation seeds to choose the one tested (0: the last)",
    )
    parser.add_argument("--validation-episodes", type=int, default=Budget.validation_episodes,
                        help="episodes per checkpoint on the validation seeds (from env seed 5000)")
    parser.add_argument("--jobs", type=int, default=1, help="trainings/evaluations run at once (one core each)")
    args = parser.parse_args()
    cue_conditions = args.cue_conditions or [args.cue]

    num_workers = args.num_workers
    if num_workers is None:  # two-core default: loader workers for one run, in-process loading for several
        num_workers = Budget.num_workers if args.jobs == 1 else 0
    budget = Budget(
        steps=args.steps,
        batch_size=args.batch_size,
        dim_model=args.dim,
        n_layers=args.layers,
        n_heads=args.heads,
        eval_episodes=args.episodes,
        lr=args.lr,
        warmup_steps=args.warmup,
        n_obs_steps=args.n_obs_steps,
        eval_n_action_steps=args.eval_n_action_steps,
        num_workers=num_workers,
        device=args.device,
        checkpoints=args.checkpoints,
        validation_episodes=args.validation_episodes,
        test_seed=args.test_seed,
    )
    runner = Runner(args.root, budget)
    try:
        task = Task(args.env, args.task, args.cameras, args.image_size, tuple(args.priorities), args.episode_length,
                    args.placement, args.cue, args.cue_size)
    except ValueError as error:
        parser.error(str(error))
    results_file = args.root / "results.json"
    results = json.loads(results_file.read_text()) if results_file.exists() else []
    done = {row_key(r) for r in results}
    setting = {name: getattr(budget, name) for name in BUDGET_FIELDS}
    if not budget.checkpoints:
        setting["validation_episodes"] = None  # no checkpoint selection: no validation episodes
    for row in results:
        held = {name: row.get(name, BUDGET_DEFAULTS.get(name)) for name in BUDGET_FIELDS}
        if held != setting:
            parser.error(f"{results_file} holds results trained with {held}; this run asks for {setting}. "
                         "One root holds one budget: pass another --root.")

    lock = threading.Lock()

    def record_result(demos, seed, method, priority, shift, checkpoint, run_dir, cue="none"):
        key = (task.name, task.placement, task.cue, demos, seed, method, priority, shift, cue)
        if key in done:
            return
        out = run_dir / "eval" / f"{method}-{priority.replace('>', '_gt_') or 'joint'}-{shift}"
        if cue != "none":
            out = out.with_name(f"{out.name}-cue_{cue}")
        overall = runner.evaluate(task, checkpoint, out, shift, cue=cue)
        train_s = json.loads((checkpoint.parent.parent.parent / "wall_time.json").read_text())["train_s"]
        eval_s = json.loads((out / "wall_time.json").read_text())["eval_s"]
        row = dict(zip(KEY_FIELDS, key, strict=True))
        row |= {"success": overall["pc_success"], "episodes": overall["n_episodes"], "train_s": train_s, "eval_s": eval_s}
        row["successes"] = [int(s) for s in overall["successes"]]  # per episode, env seeds from --test seed
        row |= {"test_seed": budget.test_seed, "cue_size": task.cue_size}
        selection = checkpoint.parent.parent.parent / "selection.json"
        if selection.exists():
            chosen = json.loads(selection.read_text())
            row |= {"chosen_step": int(chosen["chosen"]), "curve": chosen["curve"]}
        row |= setting
        with lock, root_lock(args.root):
            results[:] = merge_row(results_file, row)
            done.update(map(row_key, results))  # other runners' rows count as done too
            write_report(args.root, results)
        print(f"{key}: {overall['pc_success']:.1f}% success", flush=True)

    def run_unit(demos: int, seed: int, method: str, priority: str) -> None:
        """Train one method (and its adaptations), evaluate it on every shift."""
        adapted = args.adapt and method in ("dp_dit", "fdp_blockwise")
        wanted = [(method, shift, cue) for shift in args.shifts for cue in cue_conditions]
        wanted += [(f"{method}_adapted", shift, task.cue) for shift in args.shifts if adapted and shift != "none"]
        if all((task.name, task.placement, task.cue, demos, seed, name, priority, shift, cue) in done
               for name, shift, cue in wanted):
            return  # published already (results.json is kept in git; runs/ need not be)
        data = runner.record(task, demos, seed)
        run_dir = args.root / task.folder / f"{demos}demos" / f"seed{seed}"
        checkpoint = runner.train_method(task, data, run_dir, method, priority or args.priorities[0])
        for shift in args.shifts:
            for cue in cue_conditions:
                record_result(demos, seed, method, priority, shift, checkpoint, run_dir, cue)
        if adapted:
            for shift in (s for s in args.shifts if s != "none"):
                shifted = runner.record(task, args.adapt, seed, shift=shift)
                tag = f"{method}-{(priority or 'joint').replace('>', '_gt_')}-adapt-{shift}"
                checkpoint_adapted = runner.adapt(task, checkpoint, shifted, run_dir / tag, method)
                record_result(demos, seed, f"{method}_adapted", priority, shift, checkpoint_adapted, run_dir, task.cue)

    units = [
        (demos, seed, method, priority)
        for demos in args.demos
        for seed in args.seeds
        for method in args.methods
        for priority in ([""] if method in PRIORITY_FREE else args.priorities)
    ]
    # Units that share an FDP base wait for it (Runner holds a lock per run folder, across processes).
    runner.run_parallel(run_unit, units, jobs=args.jobs)
    print(markdown_table(summarise(results)))


if __name__ == "__main__":
    main()
