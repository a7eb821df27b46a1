"""A resumable experiment runner over LeRobot's real CLIs: record demos with the project's experts,
train every method with ``lerobot-train`` under one budget, evaluate with ``lerobot-eval``.

Used by ``examples/demo.py`` (small, end to end) and ``benchmarks/experiments/evidence.py`` (the published
benchmark; its tables and plots are ``benchmarks/harness/report.py``). Every step is a subprocess of the
real command; a step whose output already exists is not run again, so an interrupted benchmark
resumes where it stopped, and an interrupted training continues from its last checkpoint
(``lerobot-train --resume=true``, which ends bit for bit where an uninterrupted run does:
``tests/test_resume.py``; after the first epoch only since ``lerobot_fdp.datasets.resume_epoch``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.envs.factory import make_env_config

from benchmarks.harness.locks import file_lock

from lerobot_fdp.envs.cues import check_cue
from lerobot_fdp.policy.priority import ALIASES
from lerobot_fdp.policy.validation import best_checkpoint
from lerobot_fdp.search.runs import resume_command, stop_group
from lerobot_fdp.search.success import check_reports_success

BIN = Path(sys.executable).parent
ENV = {
    **os.environ,
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
    "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    # One intra-op thread: the data-loading workers take the other cores, and spinning OpenMP
    # threads competing with them slow small models several-fold.
    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
}



def joint_order(priority: str) -> str:
    """The one-group priority DP-DiT is trained with: the modalities of ``priority`` in the alias
    order (``prop`` first), whichever order ``priority`` gives them, so every seed conditions alike.

    >>> joint_order("env-state>prop")
    'prop,env-state'
    """
    entries = priority.replace(">", ",").split(",")
    rank = {alias: index for index, alias in enumerate(ALIASES)}
    return ",".join(sorted(entries, key=lambda entry: rank.get(entry, len(rank))))


def priority_tag(priority: str) -> str:
    """``priority`` as run folders name it.

    >>> priority_tag("prop>vision,env-state")
    'prop_gt_vision+env-state'
    """
    return priority.replace(">", "_gt_").replace(",", "+")


@dataclass
class Budget:
    """The same for every trained network: steps, batch and model size."""

    steps: int = 2000
    batch_size: int = 64
    dim_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    unet_down_dims: tuple[int, ...] = (64, 128, 256)  # LeRobot's UNet at a comparable size
    # Observation steps every trained policy sees (None: each policy's default, 2 for FDP, DP-DiT and
    # LeRobot's diffusion). FDP's residual takes its base's (``n_obs_steps`` is base-defined).
    n_obs_steps: int | None = None
    # Actions executed per chunk in every evaluation, validation included (None: the checkpoint's own, 8).
    # Inference only: the trainings keep their own, which also sets the frames a training samples.
    eval_n_action_steps: int | None = None
    eval_episodes: int = 50
    eval_batch: int = 25
    lr: float = 1e-4  # the paper's AdamW learning rate; the same for every method
    warmup_steps: int = 500
    validation_every: int = 0  # base runs: validate and checkpoint every N steps (0: steps // 4)
    # Checkpoint selection of the trained policies (FDP bases are chosen by validation loss instead):
    # ``checkpoints`` evenly spaced checkpoints, each evaluated on ``validation_episodes`` episodes of
    # the default scene from env seed ``validation_seed`` (disjoint from the test seeds, which start at
    # ``test_seed``); the one with the highest success is tested (ties: the later step). 0: the last one.
    checkpoints: int = 0
    validation_episodes: int = 20
    validation_seed: int = 5000
    test_seed: int = 1000  # lerobot-eval's default
    num_workers: int = 2  # data loading dominates small models' steps on CPU
    device: str = "cpu"  # --policy.device of every training and evaluation (e.g. "cuda")
    # --policy.on_deprioritized_failure of every FDP evaluation: "ignore" measures FDP as the paper
    # defines it (blank or occluded frames reach the residual); "base" measures the fallback to the base.
    on_deprioritized_failure: str = "ignore"

    def fdp_flags(self) -> list[str]:
        return [
            f"--policy.dim_model={self.dim_model}",
            f"--policy.n_layers={self.n_layers}",
            f"--policy.n_heads={self.n_heads}",
            *self.window_flags(),
            *self.optimizer_flags(),
        ]

    def window_flags(self) -> list[str]:
        return [] if self.n_obs_steps is None else [f"--policy.n_obs_steps={self.n_obs_steps}"]

    def optimizer_flags(self) -> list[str]:
        return [f"--policy.optimizer_lr={self.lr}", f"--policy.scheduler_warmup_steps={self.warmup_steps}"]


@dataclass
class Task:
    env: str  # "adroit" | "metaworld" (the project's env types) | "pusht" (LeRobot's own, at its defaults)
    name: str  # "door", "push-v3", "PushT-v0", ...
    cameras: str = ""
    image_size: int = 64
    priorities: tuple[str, ...] = ("prop>env-state", "env-state>prop")
    episode_length: int = 0  # 0: the suite's default
    placement: str = "default"  # --env.placement of the recorder and of lerobot-eval alike
    # The cue recorded into the demos (E5; lerobot_fdp.envs.cues): the training condition; lerobot-eval
    # gets it as well unless an evaluation asks for another condition.
    cue: str = "none"
    cue_size: float = 0.25

    def __post_init__(self) -> None:
        check_cue(self.cue, self.cue_size)
        if self.cue != "none" and (self.env == "pusht" or not self.cameras):
            raise ValueError(f"--cue {self.cue} needs one of the project's env types with a camera "
                             f"(adroit, metaworld with --cameras); got env={self.env!r}, cameras={self.cameras!r}")

    @property
    def folder(self) -> str:
        """Run folder name: what the recorded data depends on (task, cameras, image size, length, placement,
        cue), so data recorded with and without a cue never share a folder."""
        length = f"-len{self.episode_length}" if self.episode_length else ""
        if self.env == "pusht":  # LeRobot's env: its own camera and resolution
            return f"{self.name}{length}"
        cameras = f"-{self.cameras.replace(',', '+')}{self.image_size}" if self.cameras else "-lowdim"
        placement = f"-{self.placement}" if self.placement != "default" else ""
        cue = f"-cue_{self.cue}{self.cue_size:g}" if self.cue != "none" else ""
        return f"{self.name}{cameras}{length}{placement}{cue}"

    @property
    def env_type(self) -> str:
        return {"adroit": "adroit", "pusht": "pusht"}.get(self.env, "fdp_metaworld")

    def env_flags(self, shift: str, cue: str | None = None) -> list[str]:
        """``lerobot-eval``'s ``--env.*`` flags for this task under ``shift`` and cue condition ``cue``
        (None: the training cue)."""
        cue = self.cue if cue is None else cue
        check_cue(cue, self.cue_size)
        flags = [f"--env.type={self.env_type}", f"--env.task={self.name}"]
        if self.env != "pusht":  # the project's env types: cameras, resolution, scene shift, placement
            flags += [f"--env.image_size={self.image_size}", f"--env.shift={shift}", f"--env.placement={self.placement}"]
            if self.cameras:
                flags.append(f"--env.cameras={self.cameras}")
            if cue != "none":
                flags += [f"--env.cue={cue}", f"--env.cue_size={self.cue_size}"]
        elif shift != "none":
            raise ValueError(f"--env.type=pusht has no scene shifts; got shift={shift!r}")
        elif cue != "none":
            raise ValueError(f"--env.type=pusht has no cue; got cue={cue!r}")
        if self.episode_length:
            flags.append(f"--env.episode_length={self.episode_length}")
        return flags


@dataclass
class Runner:
    root: Path
    budget: Budget = field(default_factory=Budget)
    verbose: bool = True
    # Called with (step label, line) for every line a step prints (lerobot-train's and lerobot-eval's
    # progress bars included); None: the output only goes to the step's log.
    progress: Callable[[str, str], None] | None = None
    _locks: dict[Path, threading.Lock] = field(default_factory=dict, repr=False)
    _locks_guard: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _steps: set[subprocess.Popen] = field(default_factory=set, repr=False)  # the commands running now
    _stopped: threading.Event = field(default_factory=threading.Event, repr=False)
    _reports_success: set[tuple[str, str]] = field(default_factory=set, repr=False)  # (env type, task) checked

    # --- steps ------------------------------------------------------------------------------

    def record(self, task: Task, episodes: int, seed: int, shift: str = "none") -> Path:
        """Record ``episodes`` successful demos once; a unit asking for data another unit (or
        another runner on this root) is recording waits for it and reuses it."""
        out = self.root / task.folder / "data" / f"{episodes}demos-seed{seed}-{shift}"
        with self._hold(out):
            return self._record(task, episodes, seed, shift, out)

    def _record(self, task: Task, episodes: int, seed: int, shift: str, out: Path) -> Path:
        finished = out.parent / f"{out.name}.done"
        if finished.exists() and (out / "meta" / "info.json").exists():
            return out
        finished.unlink(missing_ok=True)  # a marker whose dataset was deleted vouches for nothing
        command = [
            str(BIN / "lerobot-fdp-record"),
            *("--env", task.env, "--task", task.name, "--successes", str(episodes)),
            *("--image-size", str(task.image_size), "--seed", str(100_000 * (seed + 1))),
            *("--shift", shift, "--output", str(out), "--repo-id", f"local/{task.name}"),
            *("--placement", task.placement),
        ]
        if task.cameras:
            command += ["--cameras", task.cameras]
        if task.episode_length:
            command += ["--max-steps", str(task.episode_length)]
        if task.cue != "none":
            command += ["--cue", task.cue, "--cue-size", str(task.cue_size)]
        self._run(command, out.parent / f"{out.name}.record.log", out)
        written = json.loads((out / "meta" / "info.json").read_text())["total_episodes"]
        if written < episodes:
            raise RuntimeError(
                f"The {task.name} expert produced {written} of the {episodes} demonstrations asked for "
                f"in {3 * episodes} rollouts (see {out.parent / f'{out.name}.record.log'}); delete {out} and "
                "use a longer episode length or another seed."
            )
        finished.touch()
        return out

    def train(
        self, task: Task, data: Path, run: Path, flags: list[str], validated: bool = False, steps: int | None = None,
        selected: bool = False,
    ) -> Path:
        """Train into ``run`` once; a unit asking for a run another unit (or another runner on this
        root) is training waits for it and reuses it. ``validated``: an FDP base, its checkpoints scored by
        held-out loss; ``selected``: a tested policy, saving the budget's ``checkpoints`` for selection."""
        with self._hold(run):
            return self._train(task, data, run, flags, validated, steps, selected)

    def _train(self, task: Task, data: Path, run: Path, flags: list[str], validated: bool, steps: int | None,
               selected: bool = False) -> Path:
        checkpoint = run / "checkpoints" / "last" / "pretrained_model"
        if (run / "wall_time.json").exists():  # written once lerobot-train has finished
            return checkpoint
        attempts = run.parent / f"{run.name}.attempts.json"  # start times, to count an interrupted run's time
        if (checkpoint / "train_config.json").is_file() and attempts.is_file():
            return self._resume_training(run, attempts)
        steps = steps or self.budget.steps
        every = self.budget.validation_every or max(steps // 4, 1)
        if validated:
            save_every = every
        elif self.budget.checkpoints and selected:
            save_every = max(steps // self.budget.checkpoints, 1)
        else:
            save_every = steps
        command = [
            str(BIN / "lerobot-train"),
            f"--dataset.repo_id=local/{task.name}",
            f"--dataset.root={data}",
            f"--steps={steps}",
            f"--batch_size={self.budget.batch_size}",
            f"--save_freq={save_every}",
            "--log_freq=100",
            f"--num_workers={self.budget.num_workers}",
            "--wandb.enable=false",
            "--policy.push_to_hub=false",
            f"--policy.device={self.budget.device}",
            f"--output_dir={run}",
            *flags,
        ]
        if validated:
            command += ["--dataset.eval_split=0.1", f"--eval_steps={every}"]
        started = time.time()
        attempts.parent.mkdir(parents=True, exist_ok=True)
        attempts.write_text(json.dumps([started]))
        self._run(command, run.parent / f"{run.name}.train.log", run)
        (run / "wall_time.json").write_text(json.dumps({"train_s": time.time() - started}))
        attempts.unlink()
        return checkpoint

    def _resume_training(self, run: Path, attempts: Path) -> Path:
        """Continue an interrupted ``lerobot-train`` run from its last checkpoint with the train config
        saved there. ``train_s`` counts each earlier attempt up to that checkpoint (the steps after it
        are redone) plus this attempt; ``resumed_from_step`` says where it continued."""
        checkpoint = run / "checkpoints" / "last" / "pretrained_model"
        kept_until = (checkpoint / "model.safetensors").stat().st_mtime
        starts = json.loads(attempts.read_text())
        before = sum(max(0.0, min(kept_until, end) - start) for start, end in zip(starts, [*starts[1:], kept_until]))
        step = int(checkpoint.parent.resolve().name)
        started = time.time()
        attempts.write_text(json.dumps([*starts, started]))
        self._run(resume_command(run), run.parent / f"{run.name}.train.log", run, resume=True)
        record = {"train_s": before + time.time() - started, "resumed_from_step": step}
        (run / "wall_time.json").write_text(json.dumps(record))
        attempts.unlink()
        return checkpoint

    def evaluate(
        self, task: Task, checkpoint: Path, out: Path, shift: str = "none", episodes: int | None = None,
        seed: int | None = None, policy_flags: tuple[str, ...] = (), cue: str | None = None,
    ) -> dict:
        """Evaluate ``checkpoint`` into ``out`` once (``episodes`` from env seed ``seed``; default: the
        budget's test episodes and seeds; ``policy_flags`` added to lerobot-eval's; ``cue``: the cue
        condition, None for the task's training cue) and return LeRobot's overall metrics plus
        ``successes`` and ``max_rewards``, the per-episode outcomes in seed order."""
        with self._hold(out):
            return self._evaluate(task, checkpoint, out, shift, episodes or self.budget.eval_episodes,
                                  self.budget.test_seed if seed is None else seed, policy_flags, cue)

    def _evaluate(self, task: Task, checkpoint: Path, out: Path, shift: str, episodes: int, seed: int,
                  policy_flags: tuple[str, ...] = (), cue: str | None = None) -> dict:
        info = out / "eval_info.json"
        if not info.exists():
            self._check_reports_success(task)
            self._run_eval(task, checkpoint, out, shift, episodes, seed, policy_flags, cue)
        eval_info = json.loads(info.read_text())
        per_task = [t["metrics"] for t in eval_info.get("per_task", [])]
        return {**eval_info["overall"], "successes": [bool(s) for m in per_task for s in m["successes"]],
                "max_rewards": [float(r) for m in per_task for r in m.get("max_rewards", [])]}

    def _check_reports_success(self, task: Task) -> None:
        """Refuse an env whose step info lacks ``is_success``: LeRobot 0.6.1's lerobot-eval would count
        every episode a success (``lerobot_fdp.search.success``). Checked once per env type and task."""
        key = (task.env_type, task.name)
        with self._locks_guard:
            if key in self._reports_success:
                return
        check_reports_success(make_env_config(task.env_type, task=task.name), "the benchmark runner")
        with self._locks_guard:
            self._reports_success.add(key)

    def _run_eval(self, task: Task, checkpoint: Path, out: Path, shift: str, episodes: int, seed: int,
                  policy_flags: tuple[str, ...] = (), cue: str | None = None) -> None:
        command = [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            f"--policy.device={self.budget.device}",
            *task.env_flags(shift, cue),
            *self._video_flags(task),
            f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={min(self.budget.eval_batch, episodes)}",
            "--eval.use_async_envs=false",
            f"--seed={seed}",
            f"--output_dir={out}",
        ]
        config = checkpoint / "config.json"
        if config.exists() and json.loads(config.read_text()).get("type") == "fdp":
            command.append(f"--policy.on_deprioritized_failure={self.budget.on_deprioritized_failure}")
        if self.budget.eval_n_action_steps is not None:
            command.append(f"--policy.n_action_steps={self.budget.eval_n_action_steps}")
        command.extend(policy_flags)
        started = time.time()
        self._run(command, out.parent / f"{out.name}.eval.log", out)
        (out / "wall_time.json").write_text(json.dumps({"eval_s": time.time() - started}))

    @staticmethod
    def _video_flags(task: Task) -> list[str]:
        """lerobot-eval renders videos of 10 episodes every step: with cameras they show the first
        policy camera's own frames (no second render); state-only tasks get small ones; LeRobot's env types
        keep its defaults."""
        if task.env == "pusht":
            return []
        if not task.cameras:
            return ["--env.render_size=48"]
        return [f"--env.render_camera={task.cameras.split(',')[0]}", f"--env.render_size={task.image_size}"]

    def select_checkpoint(self, task: Task, run: Path) -> Path:
        """The checkpoint of ``run`` to test, by the rule fixed in ``Budget`` (``checkpoints``): every
        saved checkpoint is evaluated on the validation seeds of the default scene and the one with the
        highest success wins, ties going to the later step. Writes ``<run>/selection.json`` (the rule,
        the learning curve, the chosen step) and returns the chosen ``pretrained_model`` folder."""
        last = run / "checkpoints" / "last" / "pretrained_model"
        if not self.budget.checkpoints:
            return last
        selection = run / "selection.json"
        if selection.exists():
            return run / "checkpoints" / json.loads(selection.read_text())["chosen"] / "pretrained_model"
        curve = []
        for folder in sorted(p for p in (run / "checkpoints").iterdir() if p.name.isdigit()):
            overall = self.evaluate(
                task, folder / "pretrained_model", run / "validation" / folder.name, "none",
                self.budget.validation_episodes, self.budget.validation_seed,
            )
            curve.append({"step": int(folder.name), "checkpoint": folder.name, "success": overall["pc_success"]})
        best = max(curve, key=lambda point: (point["success"], point["step"]))
        rule = (f"highest success over {self.budget.validation_episodes} default-scene episodes from env seed "
                f"{self.budget.validation_seed}; ties: the later step")
        partial = selection.with_suffix(".json.partial")
        partial.write_text(json.dumps({"rule": rule, "curve": curve, "chosen": best["checkpoint"]}, indent=1))
        os.replace(partial, selection)
        return run / "checkpoints" / best["checkpoint"] / "pretrained_model"

    # --- methods ----------------------------------------------------------------------------

    def train_method(self, task: Task, data: Path, run_dir: Path, method: str, priority: str) -> Path:
        """Train ``method`` (FDP and PoCo reuse the base run of their priority) and return its checkpoint;
        ``fdp_base``'s is the base checkpoint FDP's residual is trained over (the lowest validation loss)."""
        if method == "fdp_base":
            return best_checkpoint(self._base_run(task, data, run_dir, priority))
        run, flags = self._method_run(task, data, run_dir, method, priority)
        steps = 2 * self.budget.steps if method == "dp_dit_equal" else None
        self.train(task, data, run, flags, steps=steps, selected=True)
        with self._hold(run / "validation"):
            return self.select_checkpoint(task, run)

    def _method_run(self, task: Task, data: Path, run_dir: Path, method: str, priority: str) -> tuple[Path, list[str]]:
        """The run folder and ``lerobot-train`` flags of ``method`` (training the FDP/PoCo base first)."""
        budget = self.budget.fdp_flags()
        if method in ("dp_dit", "dp_dit_equal"):  # dp_dit_equal: trained for 2 x the steps (train_method)
            return run_dir / method, ["--policy.type=fdp", f"--policy.priority={joint_order(priority)}", *budget]
        if method == "diffusion":
            return run_dir / "diffusion", self.diffusion_flags()
        tag = priority_tag(priority)
        if method == "cfg":
            return run_dir / f"cfg-{tag}", ["--policy.type=fdp", f"--policy.priority={priority}", "--policy.phase=cfg", *budget]
        base_run = self._base_run(task, data, run_dir, priority)
        composition = {"poco": "poco", "fdp_output": "output", "fdp_blockwise": "blockwise"}[method]
        flags = [
            "--policy.type=fdp",
            f"--policy.priority={priority}",
            "--policy.phase=residual",
            f"--policy.composition={composition}",
            f"--policy.base_path={base_run}",
            "--policy.base_selection=validation",
            *self.budget.optimizer_flags(),
        ]
        return run_dir / f"{method}-{tag}", flags

    def _base_run(self, task: Task, data: Path, run_dir: Path, priority: str) -> Path:
        """The FDP/PoCo base of ``priority`` (its first group), trained once with validated checkpoints."""
        base_run = run_dir / f"base-{priority_tag(priority)}"
        flags = ["--policy.type=fdp", f"--policy.priority={priority}", *self.budget.fdp_flags()]
        self.train(task, data, base_run, flags, validated=True)
        return base_run

    def adapt(self, task: Task, checkpoint: Path, data: Path, run: Path, method: str) -> Path:
        """Few-shot adaptation on shifted demos: FDP fine-tunes only its residual (the base stays
        frozen and keeps its normalisation); DP-DiT fine-tunes the whole network."""
        steps = max(self.budget.steps // 4, 1)
        if method.startswith("fdp"):
            trained = json.loads((checkpoint / "config.json").read_text())
            flags = [
                "--policy.type=fdp",
                f"--policy.priority={trained['priority']}",
                "--policy.phase=residual",
                f"--policy.composition={trained['composition']}",
                f"--policy.zero_layer={trained['zero_layer']}",
                f"--policy.base_path={checkpoint}",  # a residual checkpoint: its residual is fine-tuned
                *self.budget.optimizer_flags(),
            ]
        else:
            flags = [f"--policy.path={checkpoint}"]
        return self.train(task, data, run, flags, steps=steps)

    def diffusion_flags(self) -> list[str]:
        """LeRobot's UNet diffusion policy at FDP's horizons and sampler, with untrained encoders."""
        return [
            "--policy.type=diffusion",
            "--policy.pretrained_backbone_weights=null",
            "--policy.use_group_norm=true",
            "--policy.crop_shape=null",
            "--policy.horizon=16",
            "--policy.n_action_steps=8",
            "--policy.noise_scheduler_type=DDIM",
            "--policy.num_inference_steps=8",
            f"--policy.down_dims=[{','.join(map(str, self.budget.unet_down_dims))}]",
            *self.budget.window_flags(),
            *self.budget.optimizer_flags(),
        ]

    # --- plumbing ---------------------------------------------------------------------------

    @contextmanager
    def _hold(self, output: Path) -> Iterator[None]:
        """Hold ``output`` while its step runs, against this runner's other threads and against
        other runners' processes on the same root (``flock`` on a file beside it); steps writing
        different folders run in parallel."""
        with self._lock_for(output):
            output.parent.mkdir(parents=True, exist_ok=True)
            with file_lock(output.parent / f".{output.name}.lock"):
                yield

    def _lock_for(self, output: Path) -> threading.Lock:
        """One thread lock per output folder: this runner's threads queue here, not on the file."""
        with self._locks_guard:
            return self._locks.setdefault(output, threading.Lock())

    def _run(self, command: list[str], log: Path, output: Path, resume: bool = False) -> None:
        """Run one step into ``output``; what an interrupted earlier attempt left there is removed,
        unless the step ``resume``s it (its log is then appended to).

        The command runs in its own process group, so stopping it also stops what it started
        (``lerobot-train``'s data-loading workers); it stays in the runner's session, so ``nice``
        on the runner still ranks its steps against other work."""
        if output.exists() and not resume:
            shutil.rmtree(output)
        log.parent.mkdir(parents=True, exist_ok=True)
        if self.verbose:
            print(f"$ {' '.join(command)}", flush=True)
        with open(log, "ab" if resume else "wb") as handle:
            with self._locks_guard:  # stop() either sees this step or it never starts
                if self._stopped.is_set():
                    raise RuntimeError(f"The runner was stopped: {output} is not started.")
                step = subprocess.Popen(
                    command, stdout=subprocess.PIPE if self.progress else handle, stderr=subprocess.STDOUT,
                    env=ENV, process_group=0,
                )
                self._steps.add(step)
            relay = None
            if self.progress:
                relay = threading.Thread(target=self._relay, args=(step.stdout, handle, output.name), daemon=True)
                relay.start()
            try:
                returncode = step.wait()
                if relay:
                    relay.join()
            except BaseException:  # Ctrl-C while this thread waits: the step must not outlive the runner
                stop_group(step)
                raise
            finally:
                with self._locks_guard:
                    self._steps.discard(step)
        if returncode != 0:
            tail = log.read_text()[-2500:]
            raise RuntimeError(f"Command failed ({returncode}), log {log}:\n{tail}")

    def _relay(self, stream, log, label: str) -> None:
        """Copy a step's output into its log and hand each line (``\\r``-ended progress-bar updates
        included) to ``progress``."""
        pending = b""
        while chunk := stream.read1(65536):
            log.write(chunk)
            log.flush()
            *lines, pending = (pending + chunk).replace(b"\r", b"\n").split(b"\n")
            for line in lines:
                if line.strip():
                    self.progress(label, line.decode(errors="replace"))

    def stop(self) -> None:
        """Stop every running step with its process group and start no more."""
        self._stopped.set()
        with self._locks_guard:
            running = list(self._steps)
        for step in running:
            stop_group(step)

    def run_parallel(self, unit: Callable[..., None], units: Iterable[tuple], jobs: int) -> None:
        """Run ``unit(*args)`` for every ``args`` in ``units``, ``jobs`` at a time.

        A unit that fails does not stop the others; the first failure is raised once every unit has
        finished. SIGTERM or Ctrl-C stops the running steps (no orphaned ``lerobot-train`` keeps a
        core busy) and cancels the units not started yet."""
        pool = ThreadPoolExecutor(max_workers=jobs)
        handles_sigterm = threading.current_thread() is threading.main_thread()  # only it may set handlers
        if handles_sigterm:
            previous = signal.signal(signal.SIGTERM, _exit_on_signal)
        try:
            futures = [pool.submit(unit, *args) for args in units]
            for future in futures:
                future.exception()  # wait for every unit
            for future in futures:
                future.result()  # re-raise the first failure
        except (KeyboardInterrupt, SystemExit):
            pool.shutdown(wait=False, cancel_futures=True)
            self.stop()
            raise
        finally:
            pool.shutdown(wait=True)
            if handles_sigterm:
                signal.signal(signal.SIGTERM, previous)


def _exit_on_signal(signum: int, frame) -> None:
    raise SystemExit(128 + signum)
