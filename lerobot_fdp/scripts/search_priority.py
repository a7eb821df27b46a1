"""``lerobot-fdp-search``: choose FDP's modality order by training the candidates and ranking them.

The paper calls the order (``prop>vision``, ``env-state>prop``, ...) a hyperparameter and picks it by
intuition. This command trains every candidate on one dataset under one budget through the real
``lerobot-train`` (candidates and their shared bases: ``search.candidates``), ranks them by the
held-out denoising loss of each composed model (every run holds out the same episodes and scores
each of their frames on the same draw: ``search.dataset``), and, given ``--env.type``, also by the
success of a short ``lerobot-eval`` of each one, saying whether the two rankings agree
(``search.ranking``). It writes ``search.json`` (everything), ``search.md`` (the table) and
``search.png`` (the curves and bars: ``search.report``) into ``--output_dir``, with the runs under
``runs/`` and the evaluations under ``evals/``.

Example::

    lerobot-fdp-search --dataset.repo_id=local/door --dataset.root=data/door --output_dir=outputs/search-door \\
        --orders "env-state>prop" "prop>env-state" dp-dit --steps 3000 --batch_size 64 \\
        --policy.dim_model=128 --policy.n_layers=4 --policy.n_heads=4 \\
        --policy.optimizer_lr=5e-4 --policy.scheduler_warmup_steps=100 \\
        --env.type=adroit --env.task=door --eval.n_episodes=10

Every ``--policy.<field>=<value>`` goes to every ``lerobot-train`` (model size, learning rate, ...);
every other ``--env.<field>=<value>`` to every ``lerobot-eval``. Bad input fails before anything is
trained or written. Re-running the same command resumes: finished runs and evaluations are skipped,
a killed run continues from its last checkpoint; another budget in the same ``--output_dir`` fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import sys
from pathlib import Path

import draccus
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.utils import init_logging

from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.search import report as search_report
from lerobot_fdp.search import runs as search_runs
from lerobot_fdp.search.candidates import (
    COMPOSITIONS,
    DP_DIT,
    Candidate,
    Run,
    dataset_modalities,
    default_orders,
    plan,
)
from lerobot_fdp.search.dataset import held_out_episodes, input_keys
from lerobot_fdp.search.ranking import (
    Scored,
    agreement_line,
    evaluation_ranking,
    pairwise_agreement,
    validation_ranking,
)
from lerobot_fdp.search.success import check_reports_success

logger = logging.getLogger(__name__)

PROG = "lerobot-fdp-search"
STATE = "search.json"
# Policy fields the search sets itself, per run: a --policy.* flag may not name them.
RESERVED_POLICY_FIELDS = ("type", "phase", "priority", "composition", "base_path", "base_source", "base_selection",
                          "device", "push_to_hub", "repo_id", "pretrained_path")


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, list[str], list[str]]:
    """(arguments, ``--policy.*`` flags for lerobot-train, other ``--env.*`` flags for lerobot-eval)."""
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0], allow_abbrev=False,
                                epilog="Also: --policy.<field>=<value> (every lerobot-train) and "
                                "--env.<field>=<value> (every lerobot-eval).")
    p.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    p.add_argument("--dataset.root", dest="root", default=None, help="local dataset folder (default: LeRobot's cache)")
    p.add_argument("--dataset.eval_split", dest="eval_split", type=float, default=0.1,
                   help="fraction of each task's episodes held out (its last ones), the same for every run")
    p.add_argument("--output_dir", type=Path, required=True)
    p.add_argument("--orders", nargs="+", default=None,
                   help=f"priority orders such as 'prop>env-state', or '{DP_DIT}' (default: every split of the "
                   f"dataset's modalities into two groups, plus {DP_DIT})")
    p.add_argument("--compositions", nargs="+", default=["blockwise"],
                   help=f"FDP compositions: {' '.join(COMPOSITIONS)}")
    p.add_argument("--steps", type=int, default=3000, help="training steps of every network (base, residual, DP-DiT)")
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--validations", type=int, default=4,
                   help="held-out evaluations (and checkpoints) per run, evenly spaced; must divide --steps")
    p.add_argument("--seed", type=int, default=1000, help="lerobot-train's --seed, the same for every run")
    p.add_argument("--num_workers", type=int, default=2, help="lerobot-train's data-loading workers")
    p.add_argument("--device", default=None, help="--policy.device of every run (default: LeRobot's choice)")
    p.add_argument("--env.type", dest="env_type", default=None, help="evaluate every candidate in this env")
    p.add_argument("--env.task", dest="env_task", default=None)
    p.add_argument("--eval.n_episodes", dest="n_episodes", type=int, default=10)
    p.add_argument("--eval.batch_size", dest="eval_batch_size", type=int, default=10,
                   help="parallel envs (at most n_episodes)")
    p.add_argument("--eval.seed", dest="eval_seed", type=int, default=1000,
                   help="first env seed (lerobot-eval's --seed)")
    args, extra = p.parse_known_args(argv)
    policy_flags, env_flags = [], []
    for flag in extra:
        if flag.startswith("--policy.") and "=" in flag:
            policy_flags.append(flag)
        elif flag.startswith("--env.") and "=" in flag:
            env_flags.append(flag)
        else:
            p.error(f"unrecognized argument {flag!r} (pass-through flags are --policy.<field>=<value> and "
                    "--env.<field>=<value>)")
    return args, policy_flags, env_flags


@dataclasses.dataclass
class Search:
    """A checked search: what to train and evaluate, and the budget that ``search.json`` pins."""

    output_dir: Path
    candidates: list[Candidate]
    runs: dict[str, Run]  # by folder name, bases first
    train_flags: list[str]  # common to every lerobot-train
    eval_flags: list[str] | None  # common to every lerobot-eval; None: no evaluation
    budget: dict
    dataset: dict

    @property
    def runs_dir(self) -> Path:
        return self.output_dir / "runs"


def prepare(args: argparse.Namespace, policy_flags: list[str], env_flags: list[str]) -> Search:
    """Check everything and plan the search; raises ``ValueError`` naming the flag; writes nothing."""
    _check_budget(args)
    meta = _dataset(args)
    keys = input_keys(meta)
    orders = args.orders or default_orders(dataset_modalities(keys))
    candidates, runs = plan(orders, args.compositions, keys)
    train_episodes, held_out = held_out_episodes(meta, args.eval_split)
    if not train_episodes:
        raise ValueError(f"--dataset.eval_split={args.eval_split} holds out all {meta.total_episodes} episodes.")
    _check_policy_flags(policy_flags, candidates[0].order)
    every = args.steps // args.validations
    budget = {
        "steps": args.steps, "batch_size": args.batch_size, "validate_every": every, "eval_split": args.eval_split,
        "seed": args.seed, "policy_flags": policy_flags,
    }
    root = str(Path(args.root).resolve()) if args.root else None
    dataset = {"repo_id": args.repo_id, "root": root, "episodes": meta.total_episodes, "held_out_episodes": held_out}
    _check_same_budget(args.output_dir / STATE, budget, dataset)
    device = [f"--policy.device={args.device}"] if args.device else []
    train_flags = [
        f"--dataset.repo_id={args.repo_id}", *([f"--dataset.root={root}"] if root else []),
        f"--dataset.eval_split={args.eval_split}", f"--steps={args.steps}", f"--batch_size={args.batch_size}",
        f"--save_freq={every}", f"--eval_steps={every}", f"--log_freq={min(100, every)}",
        f"--num_workers={args.num_workers}", f"--seed={args.seed}", "--wandb.enable=false",
        "--policy.push_to_hub=false", *device, *policy_flags,
    ]
    eval_flags = _eval_flags(args, env_flags, device)
    return Search(args.output_dir, candidates, runs, train_flags, eval_flags, budget, dataset)


def _check_budget(args: argparse.Namespace) -> None:
    for flag, value, least in (("--steps", args.steps, 1), ("--batch_size", args.batch_size, 1),
                               ("--validations", args.validations, 1), ("--num_workers", args.num_workers, 0),
                               ("--eval.n_episodes", args.n_episodes, 1),
                               ("--eval.batch_size", args.eval_batch_size, 1)):
        if value < least:
            raise ValueError(f"{flag}={value} must be >= {least}.")
    if args.steps % args.validations:
        raise ValueError(f"--validations={args.validations} must divide --steps={args.steps}, so that the last "
                         "checkpoint is validated too.")
    if not 0.0 < args.eval_split < 1.0:
        raise ValueError(f"--dataset.eval_split={args.eval_split} must be in (0, 1): the ranking needs held-out "
                         "episodes.")
    if (args.env_type is None) != (args.env_task is None):
        raise ValueError("--env.type and --env.task go together (give both to evaluate, neither to rank by loss "
                         "alone).")


def _dataset(args: argparse.Namespace) -> LeRobotDatasetMetadata:
    if args.root and not (Path(args.root) / "meta" / "info.json").is_file():
        raise ValueError(f"--dataset.root={args.root} holds no LeRobot dataset (no meta/info.json).")
    return LeRobotDatasetMetadata(args.repo_id, root=args.root)


def _check_policy_flags(policy_flags: list[str], order: str) -> None:
    """Every ``--policy.*`` flag names a field of FDP's config that the search leaves to the user,
    with a value FDP accepts."""
    fields = {field.name for field in dataclasses.fields(FDPConfig)}
    config_args = [f"--priority={order}"]
    for flag in policy_flags:
        name = flag.removeprefix("--policy.").split("=", 1)[0]
        if name.split(".")[0] not in fields:
            raise ValueError(f"{flag}: '{name}' is not a field of the fdp policy's config.")
        if name in RESERVED_POLICY_FIELDS:
            raise ValueError(f"{flag}: the search sets --policy.{name} itself"
                             + (" (use --device)." if name == "device" else "."))
        config_args.append("--" + flag.removeprefix("--policy."))
    try:
        draccus.parse(FDPConfig, args=config_args)
    except draccus.utils.ParsingError as error:
        raise ValueError(f"{' '.join(policy_flags)}: {error.__cause__ or error}") from None


def _eval_flags(args: argparse.Namespace, env_flags: list[str], device: list[str]) -> list[str] | None:
    """The flags of every lerobot-eval, after checking the env config they make; None without an env."""
    if args.env_type is None:
        if env_flags:
            raise ValueError(f"{env_flags[0]} needs --env.type and --env.task.")
        return None
    register_third_party_plugins()
    known = EnvConfig.get_known_choices()
    if args.env_type not in known:
        raise ValueError(f"--env.type={args.env_type} is not one of {', '.join(sorted(known))}.")
    config_class = EnvConfig.get_choice_class(args.env_type)
    fields = {field.name for field in dataclasses.fields(config_class)}
    for flag in env_flags:
        name = flag.removeprefix("--env.").split("=", 1)[0]
        if name.split(".")[0] not in fields:
            raise ValueError(f"{flag}: '{name}' is not a field of the {args.env_type} env config.")
    try:
        env_config = draccus.parse(
            config_class, args=[f"--task={args.env_task}", *("--" + flag.removeprefix("--env.") for flag in env_flags)]
        )
    except (draccus.utils.ParsingError, ValueError) as error:
        raise ValueError(f"--env.type={args.env_type} --env.task={args.env_task} {' '.join(env_flags)}: "
                         f"{getattr(error, '__cause__', None) or error}") from None
    check_reports_success(env_config, "lerobot-fdp-search")  # else lerobot-eval's pc_success reads 100 for all
    return [
        f"--env.type={args.env_type}", f"--env.task={args.env_task}", *env_flags,
        f"--eval.n_episodes={args.n_episodes}", f"--eval.batch_size={min(args.eval_batch_size, args.n_episodes)}",
        "--eval.use_async_envs=false", f"--seed={args.eval_seed}", *device,
    ]


def _check_same_budget(path: Path, budget: dict, dataset: dict) -> None:
    if not path.exists():
        return
    saved = json.loads(path.read_text())
    ours = {"budget": budget, "dataset": {k: dataset[k] for k in ("repo_id", "root")}}
    theirs = {"budget": saved["budget"], "dataset": {k: saved["dataset"][k] for k in ("repo_id", "root")}}
    changed = [f"{part}.{key}: {theirs[part].get(key)!r} there, {ours[part][key]!r} now"
               for part in ours for key in ours[part] if theirs[part].get(key) != ours[part][key]]
    if changed:
        raise ValueError(f"--output_dir={path.parent} holds a search with another budget ({'; '.join(changed)}); "
                         "use a new --output_dir, or the same budget to resume it.")


def train_all(search: Search) -> dict[str, str]:
    """Train every run (bases before the residuals on them); returns what each one took."""
    done = {}
    for name, run in search.runs.items():
        flags = [*search.train_flags, *run.flags]
        if run.base:
            flags.append(f"--policy.base_path={(search.runs_dir / run.base).resolve()}")
        done[name] = search_runs.train(search.runs_dir / name, flags)
    return done


def candidate_result(search: Search, candidate: Candidate) -> dict:
    """The composed model's checkpoint of lowest held-out loss, its curve and its updates."""
    composed = search.runs_dir / candidate.composed_run
    curve = search_runs.validation_curve(composed)
    if not curve:
        raise RuntimeError(f"{composed} has no validated checkpoint ({search_runs.VALIDATION_FILE}).")
    step, loss = min(curve, key=lambda point: point[1])
    checkpoint = search_runs.checkpoint_dir(composed, step)
    result = {
        "name": candidate.name, "order": candidate.order, "composition": candidate.composition,
        "runs": list(candidate.runs), "updates": {"joint": step},
        "checkpoint": str(checkpoint.relative_to(search.output_dir)), "validation_loss": loss,
        "validation_curve": curve, "base_curve": [], "evaluation": None,
    }
    if candidate.is_fdp:  # the residual's base: the base run's checkpoint of lowest held-out loss
        base_step = int(Path(json.loads((checkpoint / "config.json").read_text())["base_source"]).parent.name)
        base = search_runs.checkpoint_dir(search.runs_dir / candidate.base_run, base_step)
        result["updates"] = {"base": base_step, "residual": step}
        result["base_checkpoint"] = str(base.relative_to(search.output_dir))
        result["base_curve"] = search_runs.validation_curve(search.runs_dir / candidate.base_run)
    return result


def evaluate_all(search: Search, results: list[dict]) -> None:
    """A short lerobot-eval of each candidate's chosen checkpoint, once per evaluation setting."""
    setting = hashlib.sha1(json.dumps(search.eval_flags).encode()).hexdigest()[:8]
    for result in results:
        flags = list(search.eval_flags)
        if result["composition"]:
            flags.append("--policy.on_deprioritized_failure=ignore")  # the paper's FDP, as benchmarks/ evaluate it
        out = search.output_dir / "evals" / f"{result['runs'][-1]}-{setting}"
        overall = search_runs.evaluate((search.output_dir / result["checkpoint"]).resolve(), out, flags)
        result["evaluation"] = {"pc_success": overall["pc_success"], "avg_sum_reward": overall["avg_sum_reward"],
                                "n_episodes": overall["n_episodes"], "dir": str(out.relative_to(search.output_dir))}


def rank(results: list[dict]) -> tuple[list[dict], dict | None]:
    """Results best held-out loss first, each with its ranks; and the agreement, if evaluated."""
    scores = [Scored(r["name"], r["validation_loss"], *(
        (r["evaluation"]["pc_success"], r["evaluation"]["avg_sum_reward"]) if r["evaluation"] else ()))
        for r in results]
    by_validation = validation_ranking(scores)
    by_evaluation = evaluation_ranking(scores)
    for result in results:
        result["rank"] = {"validation": by_validation.index(result["name"]) + 1,
                          "evaluation": by_evaluation.index(result["name"]) + 1 if result["evaluation"] else None}
    results = sorted(results, key=lambda r: r["rank"]["validation"])
    if not by_evaluation:
        return results, None
    agreement = pairwise_agreement(scores)
    return results, {"agrees": agreement.agrees, "pairs": agreement.pairs, "agreeing": agreement.agreeing,
                     "tied": agreement.tied, "disagreements": [dataclasses.asdict(d) for d in agreement.disagreements],
                     "line": agreement_line(scores, agreement)}


def write_state(search: Search, candidates: list[dict], agreement: dict | None, runs: dict) -> dict:
    """``search.json``, replaced whole (a killed write leaves the previous one)."""
    state = {"dataset": search.dataset, "budget": search.budget,
             "evaluation": {"flags": search.eval_flags} if search.eval_flags else None,
             "candidates": candidates, "agreement": agreement, "runs": runs}
    search.output_dir.mkdir(parents=True, exist_ok=True)
    partial = search.output_dir / f"{STATE}.partial"
    partial.write_text(json.dumps(state, indent=1) + "\n")
    os.replace(partial, search.output_dir / STATE)
    return state


def run(search: Search) -> dict:
    planned = [{"name": c.name, "order": c.order, "composition": c.composition, "runs": list(c.runs)}
               for c in search.candidates]
    write_state(search, planned, None, {})  # pins the budget before the first run starts
    done = train_all(search)
    logger.info("runs: %s", ", ".join(f"{name} {how}" for name, how in done.items()))
    results = [candidate_result(search, candidate) for candidate in search.candidates]
    if search.eval_flags:
        evaluate_all(search, results)
    results, agreement = rank(results)
    runs = {name: json.loads((search.runs_dir / name / search_runs.TRAINED).read_text()) for name in search.runs}
    state = write_state(search, results, agreement, runs)
    (search.output_dir / "search.md").write_text(search_report.markdown(state))
    search_report.plot(state, search.output_dir / "search.png")
    print(search_report.markdown(state), flush=True)
    return state


def main(argv: list[str] | None = None) -> int:
    init_logging()
    args, policy_flags, env_flags = parse_args(argv)
    try:
        search = prepare(args, policy_flags, env_flags)
    except ValueError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    search_runs.exit_on_sigterm()
    run(search)
    return 0


if __name__ == "__main__":
    sys.exit(main())
