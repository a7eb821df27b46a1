"""Model card for an FDP checkpoint pushed to a model hub."""

from __future__ import annotations

from huggingface_hub import ModelCard, ModelCardData

_METHOD = {
    "base": "diffusion policy (DiT) on the prioritised modalities; with one priority group this is DP-DiT",
    "cfg": "classifier-free guidance baseline over the de-prioritised modalities",
}
_COMPOSITION = {
    "blockwise": "block-wise: ViT residual added to the frozen base DiT's blocks through zero layers (paper Fig. c)",
    "output": "output-level: a second DiT whose noise prediction is added to the frozen base's (paper Fig. b)",
    "poco": "PoCo-style: independently trained full-conditional DiT added with weight poco_weight",
}

SAMPLER_NAMES = {"ddim": "DDIM", "dpm_solver": "DPM-Solver++", "unipc": "UniPC"}  # --policy.sampler


def _levels(config) -> list[str]:
    """One line per level of a residual-phase checkpoint: the base, the frozen residual levels, the top."""
    priority, top = config.resolved_priority, config.n_residual_levels
    lines = []
    for index, keys in enumerate(priority.levels[: top + 1]):
        role = "base" if index == 0 else "residual"
        state = "trained last, the level this checkpoint adds" if index == top else "frozen"
        inputs = ", ".join(f"`{key}`" for key in keys)
        lines.append(f"  {index}. level {index}, {role} ({state}): {inputs}")
    return lines


def build_model_card(config, dataset_repo_id: str | None, license: str | None = None, tags=None) -> ModelCard:
    """A card that states the priority order, the composition and how to evaluate the policy."""
    priority = config.resolved_priority
    method = (
        f"FDP residual, {_COMPOSITION[config.composition]}"
        if config.phase == "residual"
        else _METHOD[config.phase]
    )
    data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "fdp", "diffusion-policy"}),
        datasets=dataset_repo_id,
    )
    repo = config.repo_id or "<repo_id>"
    groups = " > ".join("{" + ", ".join(f"`{k}`" for k in group) + "}" for group in priority.groups)
    lines = [
        "---",
        data.to_yaml(),
        "---",
        "",
        f"# FDP policy `{repo}`",
        "",
        "A Factorized Diffusion Policy (*Factorizing Diffusion Policies for Observation Modality "
        "Prioritization*) trained with "
        "[lerobot-fdp](https://pypi.org/project/lerobot_policy_fdp/).",
        "",
        f"- **Priority order:** `{config.priority}` = {groups}",
        f"- **Prioritised (base) modalities:** {', '.join(f'`{k}`' for k in priority.prioritized)}",
        f"- **Phase / method:** `{config.phase}`: {method}",
    ]
    if config.phase == "residual":
        below = "the base" if config.n_residual_levels == 1 else "the levels below the top one"
        lines += [
            f"- **Composition:** `{config.composition}`"
            + (f", zero layer `{config.zero_layer}`" if config.composition == "blockwise" else ""),
            f"- **Trained over:** `{config.base_source or config.base_path}` ({below}; its weights are included here)",
            "- **Levels** (each predicts noise on the inputs listed; sampling adds them up):",
            *_levels(config),
        ]
    lines += [
        f"- **Backbone:** DiT, {config.n_layers} layers, {config.n_heads} heads, width {config.dim_model}; "
        f"DDPM {config.num_train_timesteps} train steps, {SAMPLER_NAMES[config.sampler]} {config.num_inference_steps} "
        f"sampling steps" + (", int8 inference" if config.inference_quantization == "int8" else ""),
        f"- **Horizons:** {config.n_obs_steps} observation steps, {config.horizon}-step chunks, "
        f"{config.n_action_steps} executed",
        f"- **Dataset:** `{dataset_repo_id}`",
        "",
        "## Evaluate",
        "",
        "```bash",
        "pip install lerobot_policy_fdp",
        f"lerobot-eval --policy.path={repo} --env.type=<env> --env.task=<task> --eval.n_episodes=50",
        "```",
        "",
    ]
    return ModelCard("\n".join(lines))
