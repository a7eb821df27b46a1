"""``lerobot-fdp-record``: roll out a scripted expert and write a local LeRobotDataset v3.

Example::

    lerobot-fdp-record --env metaworld --task push-v3 --episodes 50 --cameras corner2 \\
        --image-size 96 --output data/push [--repo-id local/push] [--seed 0] \\
        [--shift none --shift-severity 1.0] [--placement default] [--cue none --cue-size 0.25]

Episodes use seeds ``seed, seed+1, ...`` (default 0; ``lerobot-eval`` starts at 1000, so the default
demos never share an initial state with evaluation). Only successful episodes are written; the
expert's success rate is printed. Features: ``observation.state``, ``observation.environment_state``,
``observation.images.<cam>`` (dtype ``image``, stored in parquet), ``action``; plus the task string.
How it was recorded (env, task, seeds, placement, shift, cue, cameras, expert noise) is written to
``meta/recording.json`` beside LeRobot's own metadata; ``lerobot-eval --env.placement=...`` applies the
same placement range.
Bad input (unknown env/task/camera/shift, an existing output folder) fails before anything is written.

``--env pusht`` records LeRobot's own ``--env.type=pusht`` (the project's ``pusht`` extra) with the scripted
PushT expert, through LeRobot's env processors (``lerobot_fdp.datasets.from_env``), so the dataset has the
keys ``lerobot-eval --env.type=pusht`` feeds a policy (``observation.image`` 96x96, ``observation.state``)::

    lerobot-fdp-record --env pusht --successes 100 --seed 100000 --output data/pusht
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from lerobot_fdp.envs.cues import CUES, check_cue
from lerobot_fdp.envs.mujoco_gl import choose_mujoco_gl
from lerobot_fdp.envs.specs import (
    ADROIT_CAMERA_NAMES,
    ADROIT_DIMS,
    ADROIT_FPS,
    ADROIT_MAX_EPISODE_STEPS,
    ADROIT_PLACEMENT_TASKS,
    METAWORLD_CAMERA_NAMES,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    METAWORLD_TASKS,
    PLACEMENTS,
    SHIFTS,
    check_choice,
    placement_scale,
)

SUITES = {
    # env: (tasks, cameras, fps, max steps, robot_type)
    "adroit": (tuple(ADROIT_DIMS), ADROIT_CAMERA_NAMES, ADROIT_FPS, ADROIT_MAX_EPISODE_STEPS, "adroit_hand"),
    "metaworld": (METAWORLD_TASKS, METAWORLD_CAMERA_NAMES, METAWORLD_FPS, METAWORLD_MAX_EPISODE_STEPS, "sawyer"),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="lerobot-fdp-record", description=__doc__.split("\n")[0])
    p.add_argument("--env", default="adroit", help="adroit | metaworld | pusht (LeRobot's --env.type=pusht)")
    p.add_argument("--task", default="door", help="adroit: door|hammer|pen|relocate; metaworld: e.g. push-v3")
    p.add_argument("--episodes", type=int, default=50, help="episodes to roll out (successful ones are kept)")
    p.add_argument(
        "--successes", type=int, default=0,
        help="instead: roll out until this many successful episodes are kept (at most 3x as many rollouts)",
    )
    p.add_argument("--cameras", default="", help="comma-separated camera names (default: none)")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--output", required=True, help="dataset folder to create (must not exist)")
    p.add_argument("--repo-id", default=None, help="default: local/<task>")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--shift", default="none", help="none|color|distractor|occlusion|blackout")
    p.add_argument("--shift-severity", type=float, default=1.0)
    p.add_argument(
        "--placement", default="default",
        help=f"object/goal placement range: {'|'.join(PLACEMENTS)} or a factor of the suite's range",
    )
    p.add_argument("--cue", default="none", help=f"a cue in the cameras (E5; lerobot_fdp.envs.cues): {'|'.join(CUES)}")
    p.add_argument("--cue-size", type=float, default=0.25, help="the cue's side, a fraction of the frame's")
    p.add_argument("--noise", type=float, default=None, help="expert action-noise std (default: the expert's)")
    p.add_argument("--max-steps", type=int, default=0, help="episode length (0: the suite's default)")
    return p.parse_args(argv)


def validate(args: argparse.Namespace) -> list[str]:
    """Check every input before anything is written; returns the camera list."""
    check_choice("env", args.env, SUITES)
    tasks, cameras, *_ = SUITES[args.env]
    check_choice(f"{args.env} task", args.task, tasks)
    cams = [c.strip() for c in args.cameras.split(",") if c.strip()]
    for cam in cams:
        check_choice(f"{args.env} camera", cam, cameras)
    check_choice("shift", args.shift, SHIFTS)
    if args.shift_severity < 0:
        raise ValueError(f"--shift-severity must be >= 0, got {args.shift_severity}")
    check_cue(args.cue, args.cue_size)
    if args.cue != "none" and not cams:
        raise ValueError(f"--cue={args.cue} draws in the cameras; give --cameras")
    try:
        scale = placement_scale(args.placement)
    except ValueError as err:
        raise ValueError(f"--placement: {err}") from None
    if scale != 1.0 and args.env == "adroit" and args.task not in ADROIT_PLACEMENT_TASKS:
        raise ValueError(
            f"--placement={args.placement} is not available for adroit task {args.task!r}; "
            f"tasks with a placement range: {', '.join(ADROIT_PLACEMENT_TASKS)}"
        )
    if args.successes < 0:
        raise ValueError(f"--successes must be >= 0, got {args.successes}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.image_size < 1:
        raise ValueError(f"--image-size must be >= 1, got {args.image_size}")
    if Path(args.output).exists():
        raise FileExistsError(f"Output folder {args.output!r} already exists; choose a new --output")
    return cams


def build_env(args: argparse.Namespace, cams: list[str]):
    kwargs = dict(
        task=args.task, cameras=tuple(cams), image_height=args.image_size, image_width=args.image_size,
        terminate_on_success=True, shift=args.shift, shift_severity=args.shift_severity,
        placement=args.placement, cue=args.cue, cue_size=args.cue_size,
    )
    max_steps = args.max_steps or SUITES[args.env][3]
    if args.env == "adroit":
        from lerobot_fdp.envs.adroit import AdroitFDPEnv

        return AdroitFDPEnv(max_episode_steps=max_steps, **kwargs)
    from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv

    return MetaworldFDPEnv(max_episode_steps=max_steps, **kwargs)


def dataset_features(env, cams: list[str], image_size: int) -> dict:
    n_robot = env.observation_space["agent_pos"].shape[0]
    n_env = env.observation_space["environment_state"].shape[0]
    n_act = env.action_space.shape[0]
    features = {
        "observation.state": {"dtype": "float32", "shape": (n_robot,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (n_env,), "names": None},
        "action": {"dtype": "float32", "shape": (n_act,), "names": None},
    }
    for cam in cams:
        features[f"observation.images.{cam}"] = {
            "dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"],
        }
    return features


def rollout(env, expert, seed: int, cams: list[str]) -> tuple[list[dict], bool]:
    """One episode -> (frames, success). A frame is the observation and the action taken from it."""
    obs, _ = env.reset(seed=seed)
    expert.reset(env, np.random.default_rng([seed, 12345]))
    frames, success = [], False
    while True:
        action = expert.act(env)
        frame = {
            "observation.state": obs["agent_pos"].astype(np.float32),
            "observation.environment_state": obs["environment_state"].astype(np.float32),
            "action": np.asarray(action, dtype=np.float32),
        }
        for cam in cams:
            frame[f"observation.images.{cam}"] = obs["pixels"][cam]
        frames.append(frame)
        obs, _, terminated, truncated, info = env.step(action)
        success = success or bool(info["is_success"])
        if terminated or truncated:
            return frames, success


def record(args: argparse.Namespace) -> dict:
    cams = validate(args)
    from tqdm import tqdm

    choose_mujoco_gl()  # before the experts and envs import MuJoCo
    from lerobot_fdp.experts import make_expert

    expert = make_expert(args.env, args.task, args.noise)  # fails before writing if no expert
    env = build_env(args, cams)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = SUITES[args.env][2]
    dataset = LeRobotDataset.create(
        args.repo_id or f"local/{args.task}", fps, dataset_features(env, cams, args.image_size),
        root=args.output, robot_type=SUITES[args.env][4], use_videos=False,
    )
    n_success = n_rollouts = 0
    attempts = 3 * args.successes if args.successes else args.episodes
    bar = tqdm(range(args.seed, args.seed + attempts), desc=f"{args.env}/{args.task}", unit="ep")
    try:
        for seed in bar:
            frames, success = rollout(env, expert, seed, cams)
            n_rollouts += 1
            if success:
                n_success += 1
                for frame in frames:
                    dataset.add_frame({**frame, "task": env.task_description})
                dataset.save_episode()
            bar.set_postfix(success=f"{n_success}/{n_rollouts}")
            if args.successes and n_success == args.successes:
                break
    finally:
        dataset.finalize()
        env.close()
    if n_success == 0:
        shutil.rmtree(args.output, ignore_errors=True)
        raise ValueError(f"the {args.env}/{args.task} expert succeeded in none of {n_rollouts} episodes; wrote nothing")
    write_recording_info(args, cams, n_success, n_rollouts)
    rate = n_success / n_rollouts
    print(f"Expert success rate: {rate:.1%} ({n_success}/{n_rollouts}); "
          f"wrote {n_success} episodes to {args.output}")
    return {"success_rate": rate, "episodes_written": n_success, "output": args.output}


def write_recording_info(args: argparse.Namespace, cams: list[str], n_success: int, n_rollouts: int) -> None:
    """``meta/recording.json``: what the demonstrations were recorded under, so that evaluation can
    match it (``--env.placement``, ``--env.image_size``, ``--env.cameras``, ``--env.cue``)."""
    info = {
        "env": args.env,
        "task": args.task,
        "first_seed": args.seed,
        "rollouts": n_rollouts,
        "episodes_written": n_success,
        "placement": args.placement,
        "placement_scale": placement_scale(args.placement),
        "shift": args.shift,
        "shift_severity": args.shift_severity,
        "cue": args.cue,
        "cue_size": args.cue_size,
        "cameras": cams,
        "image_size": args.image_size,
        "expert_noise": args.noise,
        "max_steps": args.max_steps or SUITES[args.env][3],
    }
    (Path(args.output) / "meta" / "recording.json").write_text(json.dumps(info, indent=2) + "\n")


def record_pusht(args: argparse.Namespace) -> dict:
    """``--env pusht``: LeRobot's env type at its defaults (``--max-steps`` its episode length), the PushT
    expert's successful episodes only when ``--successes`` is given."""
    from lerobot.envs.configs import PushtEnv

    from lerobot_fdp.datasets.from_env import record_from_env
    from lerobot_fdp.experts import make_expert

    defaults = parse_args(["--output", args.output])
    for name in ("cameras", "shift", "placement", "image_size", "cue"):
        if getattr(args, name) != getattr(defaults, name):
            raise ValueError(f"--{name.replace('_', '-')} is not available with --env pusht (LeRobot's env has one "
                             f"96x96 camera); got {getattr(args, name)!r}")
    config = PushtEnv(episode_length=args.max_steps) if args.max_steps else PushtEnv()
    wanted = args.successes or args.episodes
    recorded = record_from_env(config, Path(args.output), wanted, repo_id=args.repo_id or "local/pusht",
                               expert=make_expert("pusht", config.task), seed=args.seed,
                               successes_only=bool(args.successes))
    print(f"Expert success rate: {recorded['successes'] / recorded['rollouts']:.1%} "
          f"({recorded['successes']}/{recorded['rollouts']}); wrote {recorded['episodes']} episodes to {args.output}")
    return recorded


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        record_pusht(args) if args.env == "pusht" else record(args)
    except (ValueError, FileExistsError) as err:
        print(f"lerobot-fdp-record: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
