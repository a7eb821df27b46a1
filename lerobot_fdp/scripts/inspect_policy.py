"""``lerobot-fdp-inspect``: run an FDP checkpoint in an env and record, per chunk, how much it leans on
each input (``lerobot_fdp.policy.influence``): ``||eps_theta||``, ``||eps_phi||`` and the action
change when each de-prioritised input is replaced by its dataset mean.

Example (the flags of ``lerobot-eval``)::

    lerobot-fdp-inspect --policy.path=<checkpoint> --env.type=fdp_metaworld --env.task=push-v3 \\
        --env.cameras=corner2 --env.image_size=64 --episodes=1 --output_dir=outputs/inspect

The policy acts exactly as under ``lerobot-eval`` (``select_action``, the same pre/post-processors);
each chunk's diagnostics reuse its initial noise. (No ``from __future__ import annotations`` here:
LeRobot's ``parser.wrap`` reads the config class from the annotation of ``inspect``.) Writes ``<output_dir>/trace.json`` (per control
step: the chunk it came from, the diagnostics, success) and ``<output_dir>/influence.png`` (the
diagnostics over each episode under camera frames at chunk starts).
"""

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from lerobot import envs
from lerobot.configs import PreTrainedConfig, parser
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep
from lerobot.utils.constants import ACTION
from lerobot.utils.utils import init_logging

from lerobot_fdp.policy.influence import chunk_influence, normalised_mean

logger = logging.getLogger(__name__)


@dataclass
class InspectConfig:
    env: envs.EnvConfig
    policy: PreTrainedConfig | None = None
    episodes: int = 1
    seed: int = 1000  # the first episode's env seed (lerobot-eval's default)
    max_steps: int | None = None  # per episode; None: the env's own limit
    frames: int = 6  # camera frames shown above the plot, per episode
    output_dir: Path = Path("outputs/inspect")

    def __post_init__(self) -> None:
        path = parser.get_path_arg("policy")
        if not path:
            raise ValueError("lerobot-fdp-inspect needs --policy.path=<an FDP checkpoint folder or hub id>.")
        overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
        self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        self.policy.pretrained_path = Path(path)
        if self.policy.type != "fdp":
            raise ValueError(f"--policy.path={path} is a '{self.policy.type}' policy; lerobot-fdp-inspect reads FDP.")
        if self.episodes < 1 or self.frames < 1:
            raise ValueError(f"--episodes={self.episodes} and --frames={self.frames} must be >= 1.")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def dataset_means(policy, preprocessor) -> dict:
    """{de-prioritised key: its normalised dataset mean}, from the checkpoint's normaliser statistics."""
    normalizer = next(step for step in preprocessor.steps if isinstance(step, NormalizerProcessorStep))
    mapping = policy.config.normalization_mapping
    means = {}
    for key in policy.deprioritized_keys:
        mode = mapping.get(policy.config.input_features[key].type.value)
        means[key] = normalised_mean(normalizer.stats[key], mode)
    return means


def run_episode(cfg, env, policy, preprocessor, postprocessor, env_pre, env_post, means, seed) -> list[dict]:
    observation, _ = env.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})  # as lerobot-eval starts one
    policy.reset()
    steps, chunk, frames = [], -1, []
    limit = cfg.max_steps or env.call("_max_episode_steps")[0]
    camera = next(iter(policy.config.image_features), None)
    for step in range(limit):
        batch = preprocess_observation(observation)
        batch["task"] = [""]
        batch = preprocessor(env_pre(batch))
        new_chunk = policy.chunk_due
        noise = torch.randn(1, policy.config.horizon, policy.config.action_feature.shape[0])
        with torch.inference_mode():
            action = policy.select_action(batch, noise=noise)
        if new_chunk:
            chunk += 1
            window = policy.observation_window()
            with torch.inference_mode():
                diagnostics = chunk_influence(policy, policy.prepare_observations(window, inference=True), noise, means)
            if camera is not None:
                frames.append((step, (batch[camera][0].clamp(-3, 3).cpu().numpy())))
        action = env_post({ACTION: postprocessor(action)})[ACTION]
        observation, _, terminated, truncated, info = env.step(action.cpu().numpy())
        success = bool(np.asarray(info.get("is_success", [False])).any()) if isinstance(info, dict) else False
        steps.append({"step": step, "chunk": chunk, "eps_base": diagnostics["eps_base"],
                      "eps_residual": diagnostics["eps_residual"], "ablation": diagnostics["ablation"],
                      "success": success})
        if bool(np.asarray(terminated).any() or np.asarray(truncated).any()) or success:
            break
    return steps, frames


def plot(path: Path, episodes: list[tuple[list[dict], list]], frames: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(2 * frames, 4.5 * len(episodes)), constrained_layout=True)
    grid = fig.add_gridspec(2 * len(episodes), frames, height_ratios=[1, 1.6] * len(episodes))
    for e, (steps, shots) in enumerate(episodes):
        chosen = [shots[int(i)] for i in np.linspace(0, len(shots) - 1, min(frames, len(shots)))] if shots else []
        for i, (step, image) in enumerate(chosen):
            ax = fig.add_subplot(grid[2 * e, i])
            image = np.transpose(image, (1, 2, 0))
            ax.imshow((image - image.min()) / (np.ptp(image) + 1e-8))
            ax.set_title(f"step {step}", fontsize=8)
            ax.axis("off")
        ax = fig.add_subplot(grid[2 * e + 1, :])
        x = [s["step"] for s in steps]
        ax.plot(x, [s["eps_base"] for s in steps], color="tab:blue", label="||eps_theta|| (base)")
        ax.plot(x, [s["eps_residual"] for s in steps], color="tab:orange", label="||eps_phi|| (residual)")
        ax2 = ax.twinx()
        colours = iter(["tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"])
        for key in steps[0]["ablation"] if steps else []:
            ax2.plot(x, [s["ablation"][key] for s in steps], "--", color=next(colours, "tab:gray"),
                     label=f"action change, {key} -> mean")
        for step, _ in chosen:
            ax.axvline(step, color="0.85", lw=0.8, zorder=0)
        ax.set_xlabel("control step")
        ax.set_ylabel("noise norm, mean over DDIM steps")
        ax2.set_ylabel("action change (normalised)")
        success = any(s["success"] for s in steps)
        ax.set_title(f"episode {e}: {'success' if success else 'no success'} in {len(steps)} steps", fontsize=9)
        lines = ax.get_legend_handles_labels()
        extra = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + extra[0], lines[1] + extra[1], fontsize=7, loc="upper right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


@parser.wrap()
def inspect(cfg: InspectConfig) -> dict:
    torch.manual_seed(cfg.seed)
    suites = make_env(cfg.env, n_envs=1)
    env = next(iter(next(iter(suites.values())).values()))
    policy = make_policy(cfg=cfg.policy, env_cfg=cfg.env).eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    means = dataset_means(policy, preprocessor)
    episodes = [run_episode(cfg, env, policy, preprocessor, postprocessor, env_pre, env_post, means, cfg.seed + e)
                for e in range(cfg.episodes)]
    env.close()
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    trace = {"policy": str(cfg.policy.pretrained_path), "priority": cfg.policy.priority,
             "composition": cfg.policy.composition, "phase": cfg.policy.phase, "seed": cfg.seed,
             "episodes": [steps for steps, _ in episodes]}
    (cfg.output_dir / "trace.json").write_text(json.dumps(trace, indent=1) + "\n")
    plot(cfg.output_dir / "influence.png", episodes, cfg.frames)
    for e, (steps, _) in enumerate(episodes):
        mean = {name: float(np.mean([s[name] for s in steps])) for name in ("eps_base", "eps_residual")}
        ablation = {k: float(np.mean([s["ablation"][k] for s in steps])) for k in steps[0]["ablation"]}
        logger.info("episode %d: %d steps, success=%s, mean ||eps_theta||=%.3f, ||eps_phi||=%.3f, ablation %s", e,
                    len(steps), any(s["success"] for s in steps), mean["eps_base"], mean["eps_residual"], ablation)
    logger.info("wrote %s and %s", cfg.output_dir / "trace.json", cfg.output_dir / "influence.png")
    return trace


def main() -> None:
    init_logging()
    inspect()


if __name__ == "__main__":
    main()
