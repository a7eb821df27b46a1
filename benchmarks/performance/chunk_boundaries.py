"""Joint-space jumps at chunk boundaries on the simulated FR3: plain chunking against real-time
chunking (RTC, ``chunk_inpainting``).

1. Demonstrations: the MuJoCo FR3 (``--robot.type=fr3 --robot.backend=sim``) driven at 10 Hz by a
   scripted expert that reaches one of two joint-space goals (chosen per episode, invisible to the
   policy: the chunk distribution is bimodal until the arm has committed), written as a LeRobotDataset
   with the robot's own features (``observation.state``: 7 joints + gripper; ``action``: the same 8);
   ``benchmarks.harness.fr3_reach``.
2. ``lerobot-train`` an FDP policy on ``prop`` (one observation step: RTC passes a single frame).
3. Closed loop on the simulated FR3, the checkpoint's own pre/post-processors, LeRobot's RTC
   ``ActionQueue`` (as ``lerobot-rollout --inference.type=rtc`` uses it), and an inference delay
   simulated in control steps, so every run is deterministic:
   - ``sync``: plain chunking as ``lerobot-rollout --inference.type=sync`` executes it (a chunk of
     ``n_action_steps``, the next one sampled when it is used up, no delay);
   - ``async``: a new chunk of ``--chunk`` actions every ``--interval`` steps from the observation of
     that step, the robot executing ``--delay`` more actions of the old chunk meanwhile, then
     switching (no guidance);
   - ``rtc``: the same schedule, the new chunk inpainting the old one's left-over.
   A boundary jump is ``||q_target(t) - q_target(t-1)||_2`` over the 7 joints [rad] at a step whose
   target comes from a different chunk than the previous one; the within-chunk step is the same norm
   elsewhere. Every command passes the robot's joint-delta guard, at ``SAFETY_THRESHOLD`` (a trip
   ends that rollout and is counted).

Run from the repository root:

    .venv/bin/python -m benchmarks.performance.chunk_boundaries                       # the README figure
    .venv/bin/python -m benchmarks.performance.chunk_boundaries --episodes 6 --steps 60 --rollouts 2   # quick

Writes ``results.json`` and ``results.md`` under ``--root``; the demonstrations and the checkpoint stay
in ``data/`` and ``train/`` there and are reused (``--retrain`` records and trains again).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
from pathlib import Path

import numpy as np
import torch

from benchmarks.harness.fr3_reach import make_robot, record
from benchmarks.harness.runner import BIN, ENV

# The rollouts' guard threshold [rad]: above the default so that a jump is measured, not only stopped
# (a trip still ends the rollout and is counted).
SAFETY_THRESHOLD = 0.3


def train(dataset: Path, output: Path, steps: int) -> Path:
    command = [
        str(BIN / "lerobot-train"), "--dataset.repo_id=local/fr3_two_goal_reach", f"--dataset.root={dataset}",
        "--policy.type=fdp", "--policy.priority=prop", "--policy.n_obs_steps=1", "--policy.horizon=16",
        "--policy.n_action_steps=8", "--policy.dim_model=64", "--policy.n_layers=3", "--policy.n_heads=4",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.optimizer_lr=1e-3",
        "--policy.scheduler_warmup_steps=50", f"--steps={steps}", "--batch_size=64", f"--save_freq={steps}",
        "--log_freq=200", "--num_workers=0", "--wandb.enable=false", "--seed=0", f"--output_dir={output}",
    ]
    subprocess.run(command, check=True, env=ENV)
    return output / "checkpoints/last/pretrained_model"


def rollout(checkpoint: Path, mode: str, steps: int, interval: int, delay: int, seed: int,
            execution_horizon: int, chunk: int) -> dict:
    """One closed-loop episode; returns its boundary jumps and within-chunk steps [rad]. ``chunk``:
    the actions each inference returns in the async modes (``--policy.n_action_steps`` at rollout)."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.rtc.action_queue import ActionQueue
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.rollout.inference.rtc import _normalize_prev_actions_length

    from lerobot_fdp.policy.modeling_fdp import FDPPolicy
    from lerobot_fdp.robots.safety import SafetyStopError

    policy = FDPPolicy.from_pretrained(checkpoint).eval()
    policy.config.rtc_config = RTCConfig(execution_horizon=execution_horizon)
    if mode != "sync":  # the rest of the chunk is what the next one continues (RTC predicts ahead)
        policy.config.n_action_steps = chunk
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    robot = make_robot(safety_threshold=SAFETY_THRESHOLD)
    rng = np.random.default_rng(seed)
    robot.reset_episode(np.asarray(robot.config.home_joints) + rng.uniform(-0.05, 0.05, 7))
    torch.manual_seed(seed)
    queue = ActionQueue(RTCConfig(enabled=mode != "sync", execution_horizon=execution_horizon))
    chunk_of_step, targets, pending = [], [], None  # pending: (chunk id, steps until it lands, chunk)
    chunk_id = 0

    def infer(observation: dict, guided: bool):
        state = torch.tensor([[observation[f"joint_{i}.pos"] for i in range(1, 8)] + [observation["gripper.pos"]]],
                             dtype=torch.float32)
        batch = preprocessor({"observation.state": state})
        left_over = queue.get_left_over() if guided else None
        if left_over is not None:  # padded or cut to the execution horizon, as LeRobot's RTC engine does
            left_over = _normalize_prev_actions_length(left_over, target_steps=execution_horizon)
        actions = policy.predict_action_chunk(batch, inference_delay=delay, prev_chunk_left_over=left_over)
        return actions.squeeze(0), postprocessor(actions).squeeze(0)

    sources = []  # the chunk each queued action comes from
    for step in range(steps):
        observation = robot.get_observation()
        if mode == "sync":
            if queue.empty():
                original, processed = infer(observation, guided=False)
                queue.merge(original, processed, 0)
                chunk_id += 1
                sources = [chunk_id] * len(processed)
        else:
            if step % interval == 0:
                pending = (chunk_id + 1, delay, *infer(observation, guided=mode == "rtc"))
            if pending is not None and pending[1] == 0:  # the chunk lands: LeRobot's merge drops `delay` actions
                chunk_id, _, original, processed = pending
                queue.merge(original, processed, delay)
                sources = [chunk_id] * (len(processed) - delay)
                pending = None
            elif pending is not None:
                pending = (pending[0], pending[1] - 1, pending[2], pending[3])
        index = queue.get_action_index()
        action = queue.get()
        if action is None:  # the first chunk is still on its way: hold the arm
            continue
        names = [*(f"joint_{i}.pos" for i in range(1, 8)), "gripper.pos"]
        try:
            sent = robot.send_action(dict(zip(names, action.tolist(), strict=True)))
        except SafetyStopError:  # nothing was sent; the episode ends here, failed
            break
        targets.append([sent[f"joint_{i}.pos"] for i in range(1, 8)])
        chunk_of_step.append(sources[index])
    trips = int(robot.episode_failed)
    robot.disconnect()
    targets = np.asarray(targets).reshape(-1, 7)
    steps_norm = np.linalg.norm(np.diff(targets, axis=0), axis=1)
    switch = np.diff(np.asarray(chunk_of_step)) != 0
    return {"boundary": steps_norm[switch].tolist(), "within": steps_norm[~switch].tolist(), "guard_trips": trips}


def summarise(runs: list[dict]) -> dict:
    boundary = [x for run in runs for x in run["boundary"]]
    within = [x for run in runs for x in run["within"]]
    return {
        "boundaries": len(boundary),
        "boundary_mean": statistics.fmean(boundary),
        "boundary_p95": float(np.percentile(boundary, 95)),
        "boundary_max": max(boundary),
        "within_mean": statistics.fmean(within),
        "guard_trips": sum(run["guard_trips"] for run in runs),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("benchmarks/results/chunk-boundaries"))
    parser.add_argument("--episodes", type=int, default=40, help="demonstrations")
    parser.add_argument("--demo-steps", type=int, default=40, help="control steps per demonstration")
    parser.add_argument("--train-steps", type=int, default=1500)
    parser.add_argument("--rollouts", type=int, default=10, help="closed-loop episodes per mode")
    parser.add_argument("--steps", type=int, default=60, help="control steps per rollout")
    parser.add_argument("--interval", type=int, default=4, help="async/rtc: steps between inferences")
    parser.add_argument("--delay", type=int, default=2, help="async/rtc: inference delay in control steps")
    parser.add_argument("--execution-horizon", type=int, default=10, help="--inference.rtc.execution_horizon")
    parser.add_argument("--chunk", type=int, default=16,
                        help="async/rtc: actions per inference (--policy.n_action_steps at rollout; sync keeps 8)")
    parser.add_argument("--retrain", action="store_true", help="record and train again although a checkpoint exists")
    args = parser.parse_args()

    data, training = args.root / "data", args.root / "train"
    checkpoint = training / "checkpoints/last/pretrained_model"
    if args.retrain or not checkpoint.exists():
        for path in (data, training):
            if path.exists():
                shutil.rmtree(path)
        record(data, args.episodes, args.demo_steps, seed=0)
        checkpoint = train(data, training, args.train_steps)
    results = {"config": {k: v for k, v in vars(args).items() if k != "root"}, "modes": {}}
    for mode in ("sync", "async", "rtc"):
        runs = [rollout(checkpoint, mode, args.steps, args.interval, args.delay, 100 + i, args.execution_horizon,
                        args.chunk) for i in range(args.rollouts)]
        results["modes"][mode] = summarise(runs)
        print(mode, json.dumps(results["modes"][mode]), flush=True)
    modes = results["modes"]
    results["rtc_over_async_boundary_mean"] = modes["rtc"]["boundary_mean"] / modes["async"]["boundary_mean"]
    results["rtc_over_sync_boundary_mean"] = modes["rtc"]["boundary_mean"] / modes["sync"]["boundary_mean"]
    (args.root / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "| execution | boundaries | mean jump [rad] | 95th pct | max | within-chunk step [rad] | guard trips |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, row in modes.items():
        lines.append(f"| {mode} | {row['boundaries']} | {row['boundary_mean']:.4f} | {row['boundary_p95']:.4f} | "
                     f"{row['boundary_max']:.4f} | {row['within_mean']:.4f} | {row['guard_trips']} |")
    lines.append("")
    lines.append(f"RTC / async mean boundary jump: {results['rtc_over_async_boundary_mean']:.2f}x; "
                 f"RTC / sync: {results['rtc_over_sync_boundary_mean']:.2f}x.")
    (args.root / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
