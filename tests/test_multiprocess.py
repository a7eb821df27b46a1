"""Several processes: ``torchrun --standalone --nproc_per_node 2 lerobot-train`` (gloo on a CPU) trains
the base and the residual; the held-out loss that picks the base is the one a single process computes,
and the EMA weights match a single-process run with the same global batch and seed."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
import torch
from conftest import TINY_FLAGS, random_batch, run_process_tree, tiny_config
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.factory import make_train_eval_datasets
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import load_file

from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.validation import VALIDATION_FILE, ValidationLoss


BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
PRIORITY = "--policy.priority=prop>vision,env-state"
GLOBAL_BATCH, STEPS, EVERY = 8, 6, 3  # 72 training frames: 9 steps an epoch
HELD_OUT = 20  # frames of the held-out episode scored: 5 batches of 4 over 2 processes, so one is padded
# float32 in two layouts (batches of 4 on two processes, gradients all-reduced, against batches of 8 on
# one): after 6 AdamW steps at lr 1e-3 (one step moves a weight by up to ~1e-3; steps 4-6 moved them
# by up to 8e-4) the largest difference seen was 4e-7 (base) and 4e-8 (residual).
WEIGHT_ATOL = 1e-5
# Parameters the output is invariant to: the conv zero layer's bias adds one constant to every channel
# of an action token, and the base reads its residual stream only through LayerNorms, which remove it.
# Their gradient is rounding noise that AdamW's normalisation turns into steps of up to ~lr, so they
# differ between any two layouts of the same computation (by 2.7e-4 here) without changing a prediction.
OUTPUT_INVARIANT = re.compile(r"residual\.zero_layers\.\d+\.conv\.bias")


def lerobot_batch(size: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch as lerobot-train hands it over: with the frames' dataset ``index``."""
    batch = random_batch(batch_size=size, seed=seed)
    batch["index"] = torch.arange(100, 100 + size)
    return batch


def split(batch: dict, parts: int) -> list[dict]:
    return [{key: value.chunk(parts)[i] for key, value in batch.items()} for i in range(parts)]


@pytest.mark.parametrize("phase", ["base", "cfg"])
def test_a_training_step_draws_the_same_for_a_frame_whichever_process_gets_it(phase):
    """One policy on a batch of 8 against two copies (two processes) on 4 each, at the same step: the
    same per-sample losses, so DDP's averaged gradient is the single-process one. Noise, timestep,
    CFG drop and crop are keyed by (seed, step, frame), not drawn from the global RNG."""
    torch.manual_seed(0)
    one = FDPPolicy(tiny_config(priority="prop>vision,env-state", phase=phase, crop_shape=(28, 28)))
    ranks = [FDPPolicy(one.config) for _ in range(2)]
    for rank in ranks:
        rank.load_state_dict(one.state_dict())
    for step in range(2):
        batch = lerobot_batch(seed=step)
        torch.manual_seed(100 + step)  # the global RNG differs between processes: it must not matter
        alone, _ = one.forward(batch, reduction="none")
        shards = []
        for rank, shard in zip(ranks, split(batch, 2), strict=True):
            torch.manual_seed(1000 + len(shards))  # each process's global RNG in another state
            shards.append(rank.forward(shard, reduction="none")[0])
        torch.testing.assert_close(torch.cat(shards), alone, rtol=1e-6, atol=1e-7)
    # The step keys the draws: the same batch at the next step is scored on new draws.
    assert not torch.allclose(one.forward(batch, reduction="none")[0], alone)


def test_the_validation_loss_does_not_depend_on_batching_padding_or_rounds():
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state"))
    held_out = lerobot_batch(size=12, seed=3)
    whole = policy.validation_loss([held_out])
    in_threes = policy.validation_loss(split(held_out, 4))
    padded = policy.validation_loss([*split(held_out, 2), split(held_out, 4)[0]])  # a frame scored twice
    assert whole == pytest.approx(in_threes, rel=1e-6) and whole == pytest.approx(padded, rel=1e-6)
    losses = ValidationLoss()
    losses.add(torch.tensor([1.0, 2.0]), [(0, 5), (0, 6)])
    losses.add(torch.tensor([1.0, 4.0]), [(0, 5), (0, 7)])  # frame 5 again (padding): counted once
    losses.close_round()
    assert losses.last == pytest.approx(7.0 / 3)


HOLD_SCRIPT = """
import sys
import torch
import torch.distributed as dist
from conftest import random_batch, tiny_config
from lerobot_fdp.policy import process_group
from lerobot_fdp.policy.modeling_fdp import FDPPolicy

policy = FDPPolicy(tiny_config(priority="prop>vision,env-state")).train()
policy.forward(random_batch())
policy.update()
assert process_group._HELD == [], "held a process group that does not exist"
dist.init_process_group("gloo", init_method="file://" + sys.argv[1], rank=0, world_size=1)
world = dist.group.WORLD
model = torch.nn.parallel.DistributedDataParallel(policy)
model(random_batch())[0].backward()
policy.update()  # lerobot-train's after the optimizer step
dist.destroy_process_group()  # as accelerate's end_training does, then train() returns:
del model  # the Reducer's reference goes; the group must not be destroyed with it
assert len(process_group._HELD) == 1 and process_group._HELD[0] is world, process_group._HELD
print("held until exit", flush=True)
"""


def test_a_training_step_holds_the_process_group_so_that_the_reducer_does_not_destroy_it(tmp_path):
    """The workaround for the gloo deadlock at the end of a multi-process run (``process_group.py``):
    the first training step (its ``update()``) holds the default group, so the DDP Reducer freed when ``train()``
    returns does not destroy it; the exit handler releases it and the process ends."""
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-c", HOLD_SCRIPT, str(tmp_path / "store")], capture_output=True,
                            text=True, env=env, timeout=120)
    assert result.returncode == 0 and "held until exit" in result.stdout, result.stderr[-3000:]


HUNG_LAUNCHER = """
import subprocess, sys, time
# As torchrun does: a worker in a session of its own; then both hang.
worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
open(sys.argv[1], "w").write(str(worker.pid))
time.sleep(600)
"""


def test_a_timed_out_launcher_leaves_no_worker_running(tmp_path):
    """The runner of the torchrun tests below: on a timeout it kills the launcher's workers too (killing
    only the launcher, as ``subprocess.run`` does, left a hung rank running after CI)."""
    pid_file = tmp_path / "worker.pid"
    with pytest.raises(subprocess.TimeoutExpired):
        run_process_tree([sys.executable, "-c", HUNG_LAUNCHER, str(pid_file)], timeout=5)
    worker = int(pid_file.read_text())
    try:
        status = psutil.Process(worker).status()
    except psutil.NoSuchProcess:
        status = psutil.STATUS_DEAD
    if status not in (psutil.STATUS_ZOMBIE, psutil.STATUS_DEAD):
        psutil.Process(worker).kill()  # nor does this test leave it behind when it fails
    assert status in (psutil.STATUS_ZOMBIE, psutil.STATUS_DEAD), f"worker {worker} is {status} after the timeout"


def train(dataset, output_dir, processes: int, *flags):
    runner = [str(BIN / "lerobot-train")]
    if processes > 1:
        runner = [str(BIN / "torchrun"), "--standalone", f"--nproc_per_node={processes}", *runner]
    command = [
        *runner,
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        "--policy.type=fdp",
        "--policy.push_to_hub=false",
        *TINY_FLAGS,
        PRIORITY,
        # No warm-up and a larger rate, so that 6 steps move the weights well beyond the tolerance.
        "--policy.scheduler_warmup_steps=0",
        "--policy.optimizer_lr=1e-3",
        f"--steps={STEPS}",
        f"--batch_size={GLOBAL_BATCH // processes}",
        f"--save_freq={EVERY}",
        "--log_freq=3",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *flags,
    ]
    result = run_process_tree(command, timeout=400, env=ENV)
    assert result.returncode == 0, result.stderr[-4000:]
    log = result.stdout + result.stderr
    # LeRobot 0.6.1's "4 x 2 = 8"; its main branch's "4 x 2 dp workers x 1 grad accum = 8 (topology: ...)"
    effective = rf"Effective batch size: {GLOBAL_BATCH // processes} x {processes}( dp workers x 1 grad accum)? = "
    assert re.search(effective + rf"{GLOBAL_BATCH}\b", log), log[-4000:]
    return log


BASE_FLAGS = ("--policy.phase=base", "--dataset.eval_split=0.25", f"--eval_steps={EVERY}",
              f"--max_eval_samples={HELD_OUT}")


@pytest.fixture(scope="module")
def base_runs(tiny_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("multiprocess")
    train(tiny_dataset, root / "two", 2, *BASE_FLAGS)
    train(tiny_dataset, root / "one", 1, *BASE_FLAGS)
    return root / "two", root / "one"


def checkpoint(run: Path, step: int) -> Path:
    return run / "checkpoints" / f"{step:06d}" / "pretrained_model"


def single_process_validation_loss(pretrained: Path) -> float:
    """The checkpoint scored in this process on the held-out frames lerobot-train used (the same
    split and ``--max_eval_samples`` subset), in batches of 7, neither run's batch size."""
    cfg = TrainPipelineConfig.from_pretrained(pretrained)
    _, held_out = make_train_eval_datasets(cfg)
    policy = FDPPolicy.from_pretrained(pretrained)
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(pretrained))
    frames = torch.utils.data.Subset(held_out, range(HELD_OUT))
    batches = []
    for batch in torch.utils.data.DataLoader(frames, batch_size=7, shuffle=False):
        for key in held_out.meta.camera_keys:
            batch[key] = batch[key].to(torch.float32) / 255.0
        batches.append(preprocessor(batch))
    return policy.validation_loss(batches)


@pytest.mark.slow  # LeRobot's CLI as subprocesses, two of them at once
def test_the_validation_loss_is_the_one_a_single_process_computes(base_runs):
    two, one = base_runs
    for step in (EVERY, STEPS):
        recorded = json.loads((checkpoint(two, step) / VALIDATION_FILE).read_text())["validation_loss"]
        assert recorded == pytest.approx(single_process_validation_loss(checkpoint(two, step)), rel=1e-6)
        alone = json.loads((checkpoint(one, step) / VALIDATION_FILE).read_text())["validation_loss"]
        assert recorded == pytest.approx(alone, rel=1e-5)  # the one-process run's, on its (equal) weights


def frame_batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.randn(4, 2, 5, generator=g),
        "observation.environment_state": torch.randn(4, 2, 4, generator=g),
        "observation.images.top": torch.rand(4, 2, 3, 32, 32, generator=g),
    }


def predictions(policy: FDPPolicy) -> torch.Tensor:
    noise = torch.randn(4, policy.config.horizon, 3, generator=torch.Generator().manual_seed(1))
    return policy.predict_action_chunk(frame_batch(), noise=noise)


def assert_same_weights(run: Path, other: Path) -> None:
    """The EMA weights of the two runs agree within ``WEIGHT_ATOL`` (output-invariant ones aside), well
    below what the last 3 steps moved them, and the two policies predict the same actions."""
    ours, theirs = (load_file(checkpoint(r, STEPS) / "model.safetensors") for r in (run, other))
    assert set(ours) == set(theirs)
    compared = [key for key in ours if not OUTPUT_INVARIANT.fullmatch(key)]
    worst = max((ours[key] - theirs[key]).abs().max().item() for key in compared)
    assert worst <= WEIGHT_ATOL, worst
    start = load_file(checkpoint(run, EVERY) / "model.safetensors")
    moved = max((start[key] - ours[key]).abs().max().item() for key in compared)
    assert moved > 30 * WEIGHT_ATOL, moved
    policies = [FDPPolicy.from_pretrained(checkpoint(r, STEPS)) for r in (run, other)]
    torch.testing.assert_close(predictions(policies[0]), predictions(policies[1]), rtol=0, atol=1e-5)
    invariant = [p for name, p in policies[0].model.named_parameters() if OUTPUT_INVARIANT.fullmatch(name)]
    if invariant:  # they really do not matter: shift them by a lot
        before = predictions(policies[0])
        with torch.no_grad():
            for p in invariant:
                p.add_(1.0)
        torch.testing.assert_close(predictions(policies[0]), before, rtol=0, atol=1e-5)


@pytest.mark.slow  # LeRobot's CLI as subprocesses, two of them at once
def test_two_processes_train_the_single_process_ema_weights(base_runs):
    assert_same_weights(*base_runs)


@pytest.mark.slow  # LeRobot's CLI as subprocesses, two of them at once
def test_the_residual_phase_with_two_processes(base_runs, tiny_dataset, tmp_path):
    base = checkpoint(base_runs[0], STEPS).parent
    residual = ("--policy.phase=residual", f"--policy.base_path={base}")
    train(tiny_dataset, tmp_path / "two", 2, *residual)
    train(tiny_dataset, tmp_path / "one", 1, *residual)
    assert_same_weights(tmp_path / "two", tmp_path / "one")
    policy = FDPPolicy.from_pretrained(checkpoint(tmp_path / "two", STEPS))
    frame = {key: value[:1, -1] for key, value in frame_batch().items()}  # one frame (1, ...)
    assert policy.select_action(frame).shape == (1, 3)
