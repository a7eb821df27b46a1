"""Whether an env reports ``is_success``, which ``lerobot-eval``'s ``pc_success`` silently depends on.

LeRobot 0.6.1's ``lerobot-eval`` (``scripts/lerobot_eval.py``, ``rollout``) reads success from
``info["final_info"]["is_success"]``; when an env's ``final_info`` lacks that key it falls back to a
Python list of ``False`` and takes ``bool()`` of it, which is ``True``: every episode counts as a
success and ``pc_success`` reads 100 whatever the policy did (seen with a published SO-101 env plugin
that reports ``info["succeed"]``). Whatever ranks policies by ``pc_success`` must check first.
"""

from __future__ import annotations

from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env

from lerobot_fdp.datasets.from_env import require_env_package

SUCCESS_KEY = "is_success"


def reports_success(env_cfg: EnvConfig, seed: int = 0) -> bool:
    """Build one env of ``env_cfg`` as ``lerobot-eval`` does, take one step of a sampled action and say
    whether its ``info`` holds ``is_success`` (LeRobot's own env types and the project's report it at
    every step)."""
    require_env_package(env_cfg)
    vec = make_env(env_cfg, n_envs=1)[env_cfg.type][0]
    try:
        env = vec.envs[0]
        env.reset(seed=seed)
        env.action_space.seed(seed)
        _, _, _, _, info = env.step(env.action_space.sample())
        return SUCCESS_KEY in info
    finally:
        vec.close()


def check_reports_success(env_cfg: EnvConfig, reader: str) -> None:
    """Raise ``ValueError`` when ``env_cfg``'s env does not report ``is_success``: ``reader`` (e.g.
    ``lerobot-fdp-search``) would otherwise read LeRobot's ``pc_success`` of 100 for every policy."""
    if not reports_success(env_cfg):
        raise ValueError(
            f"--env.type={env_cfg.type}: the env's step info has no '{SUCCESS_KEY}', so LeRobot 0.6.1's lerobot-eval "
            f"counts every episode a success (pc_success 100 whatever the policy does) and {reader} cannot rank by "
            f"it. Make the env report info['{SUCCESS_KEY}'] (a gymnasium wrapper over the plugin's env), or rank "
            "without --env.type (by validation loss) and read avg_max_reward of lerobot-eval's eval_info.json "
            "for a sparse 0/1 reward (docs/datasets-and-envs.md)."
        )
