"""FDP on a third-party LeRobot env plugin (issue 53, item 3): a ``lerobot_env_tinyreach`` package written
here (a tiny gymnasium env and an ``EnvConfig`` registered as ``--env.type=tinyreach``), found by LeRobot's
own plugin discovery (a ``.dist-info`` on ``PYTHONPATH``), recorded with the project's recorder, trained
with ``lerobot-train`` and evaluated with ``lerobot-eval --env.type=tinyreach``; and the ``is_success``
check that keeps ``lerobot-fdp-search`` from ranking by LeRobot's ``pc_success`` of an env without it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_FLAGS

BIN = Path(sys.executable).parent
PLUGIN = "lerobot_env_tinyreach"

ENV_MODULE = '''
"""A point reaching a goal in the unit square; a 16x16 camera shows both, the state is the point. The
reward is minus the distance to the goal (dense: any change of action changes an episode's sum)."""
import gymnasium as gym
import numpy as np


class ReachEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, report_success=True):
        self.report_success = report_success
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),
            "agent_pos": gym.spaces.Box(0, 1, (2,), np.float32),
        })
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        image = np.zeros((16, 16, 3), np.uint8)
        gx, gy = (self.goal * 15).astype(int)
        ax, ay = (self.agent * 15).astype(int)
        image[gy, gx, 1] = 255
        image[ay, ax, 0] = 255
        return {"pixels": image, "agent_pos": self.agent.astype(np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.agent, self.goal = self.np_random.uniform(0, 1, (2, 2))
        return self._obs(), {}

    def step(self, action):
        self.agent = np.clip(self.agent + 0.1 * np.clip(action, -1, 1), 0, 1)
        reached = bool(np.linalg.norm(self.agent - self.goal) < 0.1)
        info = {"is_success": reached} if self.report_success else {"succeed": reached}
        return self._obs(), -float(np.linalg.norm(self.agent - self.goal)), reached, False, info

    def render(self):
        return self._obs()["pixels"]
'''

INIT_MODULE = '''
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

gym.register("lerobot_env_tinyreach/Reach-v0", entry_point="lerobot_env_tinyreach.env:ReachEnv")
# The same env reporting info["succeed"] instead, as a published SO-101 plugin does.
gym.register("lerobot_env_tinyreach/ReachNoSuccess-v0", entry_point="lerobot_env_tinyreach.env:ReachEnv",
             kwargs={"report_success": False})


@EnvConfig.register_subclass("tinyreach")
@dataclass
class TinyReachEnv(EnvConfig):
    task: str | None = "Reach-v0"
    fps: int = 10
    episode_length: int = 30
    report_success: bool | None = None  # None: the registered task's own
    features: dict[str, PolicyFeature] = field(default_factory=lambda: {
        "action": PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
        "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(16, 16, 3)),
    })
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action", "agent_pos": "observation.state", "pixels": "observation.image",
    })

    @property
    def package_name(self) -> str:
        return "lerobot_env_tinyreach"

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {"max_episode_steps": self.episode_length}
        return kwargs if self.report_success is None else {**kwargs, "report_success": self.report_success}
'''


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """The plugin package and its ``.dist-info`` (what ``pip install`` would leave) in a folder, put on
    this process's ``sys.path`` and on the subprocesses' ``PYTHONPATH``; LeRobot's
    ``register_third_party_plugins`` finds it by its distribution name."""
    root = tmp_path_factory.mktemp("site")
    (root / PLUGIN).mkdir()
    (root / PLUGIN / "__init__.py").write_text(textwrap.dedent(INIT_MODULE))
    (root / PLUGIN / "env.py").write_text(textwrap.dedent(ENV_MODULE))
    info = root / f"{PLUGIN}-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {PLUGIN}\nVersion: 0.1.0\n")
    sys.path.insert(0, str(root))
    __import__(PLUGIN)
    yield root
    sys.path.remove(str(root))


def env_config(**overrides):
    from lerobot.envs.configs import EnvConfig

    return EnvConfig.get_choice_class("tinyreach")(**overrides)


def reach(raw: dict, env) -> np.ndarray:
    """A scripted expert: straight at the goal."""
    return np.clip((env.goal - env.agent) / 0.1, -1, 1).astype(np.float32)


def subprocess_env(plugin: Path) -> dict:
    path = os.pathsep.join(p for p in (str(plugin), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONPATH": path}


def test_the_success_check_tells_an_env_without_is_success(plugin):
    from lerobot_fdp.search.success import check_reports_success, reports_success

    assert reports_success(env_config())
    assert not reports_success(env_config(report_success=False))
    check_reports_success(env_config(), "lerobot-fdp-search")
    with pytest.raises(ValueError) as error:
        check_reports_success(env_config(report_success=False), "lerobot-fdp-search")
    message = str(error.value)
    assert message.startswith("--env.type=tinyreach: the env's step info has no 'is_success'")
    assert "pc_success 100" in message and "avg_max_reward" in message


def test_search_refuses_an_env_without_is_success(plugin, tmp_path, capsys):
    """lerobot-fdp-search checks the env before training anything."""
    from conftest import write_dataset

    from lerobot_fdp.scripts.search_priority import main

    data = write_dataset(tmp_path / "data", episodes=2, frames=12)
    flags = ["--dataset.repo_id=local/tiny", f"--dataset.root={data}", f"--output_dir={tmp_path / 'search'}",
             "--env.type=tinyreach", "--env.task=Reach-v0"]
    assert main([*flags, "--env.report_success=false"]) != 0
    assert "--env.type=tinyreach: the env's step info has no 'is_success'" in capsys.readouterr().err
    assert not (tmp_path / "search" / "search.json").exists()


def test_the_benchmark_runner_refuses_an_env_without_is_success(plugin, tmp_path, monkeypatch):
    """The runner reads pc_success too: it checks each env type and task once, before any lerobot-eval."""
    from benchmarks.harness.runner import Runner, Task

    calls = []
    monkeypatch.setattr(Runner, "_run", lambda self, command, log, output: calls.append(command))
    monkeypatch.setattr(Task, "env_type", property(lambda self: "tinyreach"))
    runner = Runner(tmp_path, verbose=False)
    with pytest.raises(ValueError, match="--env.type=tinyreach: the env's step info has no 'is_success'"):
        runner.evaluate(Task("metaworld", "ReachNoSuccess-v0"), tmp_path / "checkpoint", tmp_path / "eval")
    assert calls == []
    with pytest.raises(FileNotFoundError):  # checked, then lerobot-eval (faked here) runs
        runner.evaluate(Task("metaworld", "Reach-v0"), tmp_path / "checkpoint", tmp_path / "eval")
    assert len(calls) == 1 and runner._reports_success == {("tinyreach", "Reach-v0")}


class ReachEveryOtherEpisode:
    """A scripted expert (``reset``/``act``) that reaches the goal in every other episode and stands still in
    the others, so half of its rollouts fail."""

    def reset(self, env, rng):
        self.episodes = getattr(self, "episodes", 0) + 1

    def act(self, env):
        return reach({}, env) if self.episodes % 2 else np.zeros(2, np.float32)


def test_recording_only_successes_discards_the_failed_rollouts(plugin, tmp_path):
    from lerobot.datasets import LeRobotDataset

    from lerobot_fdp.datasets.from_env import record_from_env

    recorded = record_from_env(env_config(episode_length=20), tmp_path / "data", episodes=3, repo_id="local/reach",
                               expert=ReachEveryOtherEpisode(), successes_only=True)
    assert recorded["episodes"] == 3 and recorded["rollouts"] == 5 and recorded["successes"] == 3
    dataset = LeRobotDataset("local/reach", root=tmp_path / "data")
    assert dataset.meta.total_episodes == 3 and dataset.num_frames == recorded["frames"]
    lengths = [int(e["length"]) for e in dataset.meta.episodes]
    assert max(lengths) < 20  # every episode written ended on its success, none ran to the time limit
    with pytest.raises(FileExistsError):  # and an existing folder is never written into
        record_from_env(env_config(), tmp_path / "data", episodes=1, expert=ReachEveryOtherEpisode())


def test_recording_only_successes_of_an_expert_that_never_succeeds_leaves_nothing(plugin, tmp_path):
    from lerobot_fdp.datasets.from_env import record_from_env

    class StandStill:
        def reset(self, env, rng):
            pass

        def act(self, env):
            return np.zeros(2, np.float32)

    with pytest.raises(ValueError, match="none of 6 rollouts of --env.type=tinyreach succeeded; wrote nothing"):
        record_from_env(env_config(episode_length=5), tmp_path / "data", episodes=2, repo_id="local/reach",
                        expert=StandStill(), successes_only=True, seed=100)
    assert not (tmp_path / "data").exists()


@pytest.fixture(scope="module")
def reach_checkpoint(plugin, tmp_path_factory):
    """FDP trained by lerobot-train on demos recorded on the plugin env: its checkpoint folder."""
    from lerobot_fdp.datasets.from_env import record_from_env

    tmp_path = tmp_path_factory.mktemp("reach")
    data = tmp_path / "data"
    recorded = record_from_env(env_config(episode_length=20), data, episodes=4, repo_id="local/reach", act=reach)
    assert recorded["successes"] >= 3  # the scripted expert reaches the goal
    env = subprocess_env(plugin)
    out = tmp_path / "train"
    train = subprocess.run(
        [str(BIN / "lerobot-train"), "--dataset.repo_id=local/reach", f"--dataset.root={data}", "--policy.type=fdp",
         "--policy.push_to_hub=false", *TINY_FLAGS, "--policy.priority=prop>vision", "--policy.n_obs_steps=1",
         "--policy.horizon=8", "--policy.n_action_steps=4", "--policy.num_inference_steps=2", "--steps=6",
         "--batch_size=4", "--save_freq=6", "--num_workers=0", "--wandb.enable=false", f"--output_dir={out}"],
        check=False, capture_output=True, text=True, env=env, timeout=300,
    )
    assert train.returncode == 0, train.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def evaluate_reach(plugin, checkpoint, out: Path, episodes: int, batch_size: int) -> dict:
    """``lerobot-eval`` of ``checkpoint`` on the plugin env: its eval_info.json."""
    evaluation = subprocess.run(
        [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=tinyreach",
         "--env.episode_length=10", f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch_size}",
         "--eval.use_async_envs=false", f"--output_dir={out}"],
        check=False, capture_output=True, text=True, env=subprocess_env(plugin), timeout=300,
    )
    assert evaluation.returncode == 0, evaluation.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow  # lerobot-train and lerobot-eval as subprocesses
def test_an_episode_acts_the_same_at_any_eval_batch_size(plugin, reach_checkpoint, tmp_path):
    """FDP trained by lerobot-train on a plugin env's demos, evaluated by lerobot-eval on it. Each chunk's
    noise is keyed by the episode's env seed, which lerobot-eval hands to an FDP policy (issue 62, item 1):
    25 episodes at ``--eval.batch_size`` 1, 5 and 25 are the same episodes, seed for seed, with the same
    dense rewards (to the float32 rounding of batched matmuls) and outcomes."""
    infos = {size: evaluate_reach(plugin, reach_checkpoint, tmp_path / f"batch{size}", 25, size) for size in (1, 5, 25)}
    assert all(info["overall"]["n_episodes"] == 25 for info in infos.values())
    runs = {size: info["per_task"][0]["metrics"] for size, info in infos.items()}  # per episode, in seed order
    rewards = {size: np.array(run["sum_rewards"]) for size, run in runs.items()}
    assert rewards[25].shape == (25,) and np.ptp(rewards[25]) > 0.5  # the episodes differ: a real comparison
    # LeRobot sums an episode's rewards up to the step after its end where the batch runs on, so only
    # the episodes that ran their full length (the failures) are summed alike at every batch size.
    full_length = ~np.array(runs[25]["successes"])
    assert full_length.sum() >= 10
    for size in (1, 5):
        assert runs[size]["successes"] == runs[25]["successes"]
        np.testing.assert_allclose(rewards[size][full_length], rewards[25][full_length], rtol=0, atol=1e-3)
