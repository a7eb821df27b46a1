"""The priority search's runs through LeRobot's own CLIs, each done once across re-runs.

- ``train``: a run folder holding ``TRAINED`` (written once ``lerobot-train`` has exited cleanly) is
  finished and left alone; one holding a checkpoint continues from it with LeRobot's resume
  convention, ``lerobot-train --resume=true --config_path=<run>/checkpoints/last/pretrained_model/
  train_config.json --output_dir=<run>``; anything else (killed before its first checkpoint) is
  removed and trained afresh.
- ``evaluate``: an evaluation folder whose ``EVALUATED`` names the checkpoint asked for is reused;
  otherwise ``lerobot-eval`` runs into it anew (it has no resume).
- ``validation_curve``: a run's held-out loss at each validated checkpoint (``validation.json``,
  ``lerobot_fdp.policy.validation``).

Each command runs in its own process group with its output appended to a log beside its folder; if
the search is stopped (Ctrl-C, SIGTERM) the group is stopped with it, data-loading workers included.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from lerobot_fdp.policy.validation import VALIDATION_FILE, own_step_loss

logger = logging.getLogger(__name__)

BIN = Path(sys.executable).parent  # lerobot-train and lerobot-eval of this environment
TRAINED = "search_trained.json"
EVALUATED = "search_evaluated.json"
LAST_CONFIG = Path("checkpoints") / "last" / "pretrained_model" / "train_config.json"


def train(run_dir: Path, flags: list[str]) -> str:
    """Train ``run_dir`` with ``lerobot-train <flags>`` unless it is finished; returns what happened:
    ``"finished before"``, ``"resumed"`` or ``"trained"``."""
    if (run_dir / TRAINED).exists():
        return "finished before"
    log = run_dir.with_name(f"{run_dir.name}.train.log")
    if (run_dir / LAST_CONFIG).exists():
        how = "resumed"
        command = resume_command(run_dir)
    else:
        how = "trained"
        shutil.rmtree(run_dir, ignore_errors=True)  # killed before its first checkpoint: nothing to keep
        command = [str(BIN / "lerobot-train"), *flags, f"--output_dir={run_dir}"]
    logger.info("%s %s (log %s)", "resuming" if how == "resumed" else "training", run_dir.name, log)
    started = time.time()
    run_logged(command, log)
    (run_dir / TRAINED).write_text(json.dumps({"how": how, "wall_s": round(time.time() - started, 1)}) + "\n")
    return how


def resume_command(run_dir: Path) -> list[str]:
    """LeRobot's resume of an interrupted run from its last checkpoint: ``lerobot-train --resume=true``
    with the train config saved there (and the folder named again: a copied run resumes in place)."""
    return [str(BIN / "lerobot-train"), f"--config_path={run_dir / LAST_CONFIG}", "--resume=true",
            f"--output_dir={run_dir}"]


def validation_curve(run_dir: Path) -> list[tuple[int, float]]:
    """(step, held-out loss) of every validated checkpoint of a run, by step."""
    curve = []
    for path in (run_dir / "checkpoints").glob(f"*/pretrained_model/{VALIDATION_FILE}"):
        step = path.parent.parent.name
        loss = own_step_loss(path)
        if step.isdigit() and loss is not None:  # "last" is a link to one of them
            curve.append((int(step), loss))
    return sorted(curve)


def checkpoint_dir(run_dir: Path, step: int) -> Path:
    return run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"


def evaluate(checkpoint: Path, out_dir: Path, flags: list[str]) -> dict:
    """``lerobot-eval --policy.path=<checkpoint> <flags>`` into ``out_dir`` unless done for this
    checkpoint; returns LeRobot's overall metrics (``pc_success``, ``avg_sum_reward``, ...)."""
    record = out_dir / EVALUATED
    if not (record.exists() and json.loads(record.read_text())["checkpoint"] == str(checkpoint)):
        shutil.rmtree(out_dir, ignore_errors=True)
        log = out_dir.with_name(f"{out_dir.name}.eval.log")
        logger.info("evaluating %s (log %s)", checkpoint, log)
        started = time.time()
        run_logged([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", *flags, f"--output_dir={out_dir}"], log)
        record.write_text(json.dumps({"checkpoint": str(checkpoint), "wall_s": round(time.time() - started, 1)}) + "\n")
    return json.loads((out_dir / "eval_info.json").read_text())["overall"]


def run_logged(command: list[str], log: Path) -> None:
    """Run ``command`` with its output appended to ``log``; raise with the log's tail if it fails.
    Stopping the search (any exception while waiting, SIGTERM included) stops its process group."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as handle:
        handle.write(f"$ {shlex.join(command)}\n".encode())
        handle.flush()
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, process_group=0)
        try:
            returncode = process.wait()
        except BaseException:
            stop_group(process)
            raise
    if returncode != 0:
        tail = log.read_text(errors="replace")[-2500:]
        raise RuntimeError(f"{Path(command[0]).name} failed ({returncode}); log {log}:\n{tail}")


def stop_group(process: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM ``process``'s group, wait ``grace_s`` for it, then SIGKILL what is left."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=grace_s)
    except ProcessLookupError:
        return
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def exit_on_sigterm() -> None:
    """Turn SIGTERM into ``SystemExit`` so that a running step's group is stopped on the way out."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
