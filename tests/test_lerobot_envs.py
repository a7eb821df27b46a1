"""FDP on LeRobot's own env types (issue 53): a dataset recorded from ``--env.type=pusht`` / ``aloha`` with
LeRobot's feature names, ``lerobot-train`` of FDP ``prop>vision`` (base, residual) and DP-DiT, and
``lerobot-eval --env.type=<type>`` of each checkpoint with LeRobot's own env processors.

The budgets are interface-sized (random actions, ~10 training steps, one short episode): the test checks
that everything connects, not that the policies succeed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY_FLAGS

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}

# env type: (gym package, extra flags of its EnvConfig, recorded episodes x frames, image bound)
ENVS = {
    "pusht": ("gym_pusht", [], (3, 30), "[32,32]"),
    "aloha": ("gym_aloha", ["--env.task=AlohaTransferCube-v0"], (2, 16), "[24,32]"),
}


# Several LeRobot CLIs, one after the other, in one Python process (one start-up instead of seven): each
# ``[module:function, *argv]`` runs the console script's own function with its own sys.argv.
CLIS_IN_ONE_PROCESS = """
import importlib, json, sys
for entry, *argv in json.loads(sys.argv[1]):
    module, function = entry.split(":")
    sys.argv = [entry, *argv]
    getattr(importlib.import_module(module), function)()
"""
TRAIN = "lerobot.scripts.lerobot_train:main"  # lerobot-train's console script
EVAL = "lerobot.scripts.lerobot_eval:main"  # lerobot-eval's
INSPECT = "lerobot_fdp.scripts.inspect_policy:main"  # lerobot-fdp-inspect's


def run(*command, timeout=300):
    result = subprocess.run([str(c) for c in command], check=False, capture_output=True, text=True, env=ENV,
                            timeout=timeout)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    return result


def record(env_type: str, output: Path) -> dict:
    """The recorder in-process, from the same EnvConfig that lerobot-eval builds for these flags."""
    import draccus
    from lerobot.envs.configs import EnvConfig

    from lerobot_fdp.datasets.from_env import record_from_env

    _, flags, (episodes, frames), _ = ENVS[env_type]
    config = draccus.parse(EnvConfig.get_choice_class(env_type),
                           args=[flag.replace("--env.", "--") for flag in flags] + [f"--episode_length={frames}"])
    return record_from_env(config, output, episodes=episodes, repo_id=f"local/{env_type}")


def train_args(data: Path, env_type: str, out: Path, *flags: str) -> list[str]:
    """``lerobot-train`` of a tiny FDP on the recorded data (6 steps, cameras resized small)."""
    return [TRAIN, f"--dataset.repo_id=local/{env_type}", f"--dataset.root={data}", "--policy.type=fdp",
            "--policy.push_to_hub=false", *TINY_FLAGS, "--policy.n_obs_steps=1", "--policy.horizon=8",
            "--policy.n_action_steps=4", "--policy.num_inference_steps=2", f"--policy.resize_shape={ENVS[env_type][3]}",
            "--steps=6", "--batch_size=4", "--save_freq=6", "--log_freq=3", "--num_workers=0", "--wandb.enable=false",
            f"--output_dir={out}", *flags]


def eval_args(checkpoint: Path, env_type: str, out: Path) -> list[str]:
    """``lerobot-eval`` of one checkpoint on one short episode."""
    return [EVAL, f"--policy.path={checkpoint}", "--policy.device=cpu", f"--env.type={env_type}", *ENVS[env_type][1],
            "--env.episode_length=8", "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false",
            f"--output_dir={out}"]


@pytest.mark.slow  # LeRobot's CLIs as subprocesses
@pytest.mark.parametrize("env_type", list(ENVS))
def test_fdp_trains_and_evaluates_on_lerobot_env_type(env_type, tmp_path):
    pytest.importorskip(ENVS[env_type][0], reason=f"pip install 'lerobot_policy_fdp[{env_type}]'")
    data = tmp_path / "data"
    recorded = record(env_type, data)
    assert recorded["frames"] == ENVS[env_type][2][0] * ENVS[env_type][2][1]
    from lerobot.datasets import LeRobotDatasetMetadata

    camera = "observation.image" if env_type == "pusht" else "observation.images.top"
    meta = LeRobotDatasetMetadata(f"local/{env_type}", root=data)
    assert {camera, "observation.state", "action"} <= set(meta.features) and meta.features[camera]["dtype"] == "image"

    checkpoints = {name: tmp_path / name / "checkpoints" / "last" / "pretrained_model"
                   for name in ("base", "residual", "dp_dit")}
    trains = [
        train_args(data, env_type, tmp_path / "base", "--policy.priority=prop>vision"),
        train_args(data, env_type, tmp_path / "residual", "--policy.priority=prop>vision", "--policy.phase=residual",
                   f"--policy.base_path={checkpoints['base']}"),
        train_args(data, env_type, tmp_path / "dp_dit", "--policy.priority=prop,vision"),
    ]
    evals = [eval_args(checkpoint, env_type, tmp_path / f"eval_{name}") for name, checkpoint in checkpoints.items()]
    inspect = [INSPECT, f"--policy.path={checkpoints['residual']}", "--policy.device=cpu", f"--env.type={env_type}",
               *ENVS[env_type][1], "--episodes=1", "--max_steps=4", f"--output_dir={tmp_path / 'inspect'}"]
    run(sys.executable, "-c", CLIS_IN_ONE_PROCESS, json.dumps([*trains, *evals, inspect]))

    config = json.loads((checkpoints["residual"] / "config.json").read_text())
    assert config["phase"] == "residual" and config["input_features"][camera]["type"] == "VISUAL"
    for name in checkpoints:
        overall = json.loads((tmp_path / f"eval_{name}" / "eval_info.json").read_text())["overall"]
        assert overall["n_episodes"] == 1, name
        assert 0.0 <= overall["pc_success"] <= 100.0 and overall["avg_max_reward"] == overall["avg_max_reward"]

    # The camera reaches the residual: its share of the noise prediction and the ablation of the camera.
    steps = json.loads((tmp_path / "inspect" / "trace.json").read_text())
    steps = steps["episodes"][0] if isinstance(steps, dict) else steps[0]
    assert steps and all(step["eps_residual"] > 0 for step in steps)
    assert any(step["ablation"][camera] > 0 for step in steps)


def test_missing_env_package_names_the_extra(monkeypatch):
    """An env type whose gym package is absent fails naming the project's extra."""
    import gymnasium as gym
    from lerobot.envs.configs import PushtEnv

    from lerobot_fdp.datasets.from_env import require_env_package

    monkeypatch.setitem(sys.modules, "gym_pusht", None)  # importing it raises ModuleNotFoundError

    monkeypatch.setattr(gym, "registry", {k: v for k, v in gym.registry.items() if not k.startswith("gym_pusht/")})
    with pytest.raises(ModuleNotFoundError) as error:
        require_env_package(PushtEnv())
    assert "--env.type=pusht needs the Python package 'gym_pusht'" in str(error.value)
    assert "pip install 'lerobot_policy_fdp[pusht]'" in str(error.value)
