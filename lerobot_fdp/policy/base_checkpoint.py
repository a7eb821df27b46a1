"""The residual phase over a base checkpoint, in one place.

A residual-phase ``FDPConfig`` names its base with ``base_path``. This module

1. resolves it to a checkpoint folder (``BaseCheckpoint.resolve``): a ``pretrained_model`` folder
   or the folder above it (``out/checkpoints/last``), a ``lerobot-train`` run folder whose last
   checkpoint is taken (``base_selection=last``, the default) or the one with the lowest held-out
   loss (``base_selection=validation``), or a hub id; the checkpoint taken from a run folder is logged;
2. adopts the base's architecture and normalisation mapping into the config, refusing explicit
   values that disagree (``adopt_architecture``, run when the dataset window or the policy is first
   built);
3. checks the run's features against the base's: the same keys, shapes and order (the encoders
   concatenate features in priority order, so another order would scramble the conditioning);
4. loads the weights: the base, to freeze it; or base and residual of a residual checkpoint, whose
   residual is then fine-tuned (few-shot adaptation); or every level of a residual checkpoint whose
   priority has one group fewer than the run's, all frozen under a new residual level (chained
   priorities) (``load_base``);
5. pins the base's normalisation statistics in the processors (``pinned_base_stats``), and refuses
   ``lerobot-train --policy.path=<residual checkpoint>``, which would not
   (``refuse_generic_fine_tuning``).

It reads the saved config through LeRobot's config registry and never imports the config module,
which imports it.
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from huggingface_hub import snapshot_download
from lerobot.configs import NormalizationMode, PreTrainedConfig, parser
from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, PRETRAINED_MODEL_DIR
from safetensors.torch import load_file

from lerobot_fdp.policy.checkpoint_files import (
    CONFIG_NAME,
    PREPROCESSOR_CONFIG,
    WEIGHTS_NAME,
    find_checkpoint_file,
    last_checkpoint_folder,
)
from lerobot_fdp.policy.validation import best_checkpoint

# The defaults of the fields the frozen base defines (the paper's DiT-S, noise schedule and
# normalisation). A field left unset (None) takes this value in the base and cfg phases, and the base
# checkpoint's value in the residual phase; a value set explicitly must then agree with the base.
# The one source: ``configuration_fdp`` imports it to fill an ``FDPConfig``'s unset fields.
BASE_DEFAULTS = {
    "n_obs_steps": 2,
    "horizon": 16,
    "dim_model": 384,
    "n_layers": 12,
    "n_heads": 6,
    "mlp_ratio": 4.0,
    "dropout": 0.0,
    "final_layer_init": "gaussian",
    "lowdim_hidden_dim": 256,
    "lowdim_embed_dim": 64,
    "resize_shape": (96, 96),
    "crop_ratio": 1.0,
    "num_train_timesteps": 100,
    "beta_schedule": "squaredcos_cap_v2",
    "beta_start": 0.0001,
    "beta_end": 0.02,
    "clip_sample": True,
    "clip_sample_range": 1.0,
    "normalization_mapping": {
        "VISUAL": NormalizationMode.MEAN_STD,
        "STATE": NormalizationMode.MIN_MAX,
        "ENV": NormalizationMode.MIN_MAX,
        "ACTION": NormalizationMode.MIN_MAX,
    },
}
# The fields that define the frozen base network; a residual phase takes them from the base. Those of
# BASE_DEFAULTS, and ``crop_shape``, whose None is no default to fill: no crop in the base and cfg
# phases, the base's crop in the residual phase.
BASE_DEFINED_FIELDS = (*BASE_DEFAULTS, "crop_shape")


def last_checkpoint_of_run(path_or_repo: str) -> str | None:
    """The ``pretrained_model`` folder of a ``lerobot-train`` run folder's last checkpoint
    (``run/checkpoints/last``, named by the numbered step it links to), or None when ``path_or_repo``
    is not a run folder (a checkpoint folder, a hub id). Logs the checkpoint taken."""
    path = Path(path_or_repo).expanduser()
    found = find_checkpoint_file(path, CONFIG_NAME)
    if found is None or found.parent != last_checkpoint_folder(path):
        return None  # a checkpoint folder itself, or no local folder
    last = found.parent.parent  # run/checkpoints/last
    if last.is_symlink() and not Path(os.readlink(last)).is_absolute():  # LeRobot links `last` to a step
        last = last.parent / os.readlink(last)
    chosen = last / PRETRAINED_MODEL_DIR
    logging.info(
        "FDP base checkpoint: --policy.base_path='%s' is a lerobot-train run folder: taking its last checkpoint, "
        "%s (--policy.base_selection=validation takes the one with the lowest held-out loss).",
        path_or_repo,
        chosen,
    )
    return str(chosen)


def resolve_checkpoint_dir(path_or_repo: str, marker: str = CONFIG_NAME) -> Path:
    """The folder holding ``marker`` for a local checkpoint folder (``out/checkpoints/last`` or its
    ``pretrained_model``), a ``lerobot-train`` run folder (its last checkpoint) or a hub repo id
    (downloaded to the cache)."""
    path = Path(path_or_repo).expanduser()
    if path.is_dir():
        found = find_checkpoint_file(path, marker)
        if found is not None:
            return found.parent
        raise FileNotFoundError(
            f"--policy.base_path='{path_or_repo}' holds no {marker} (looked in it, in its pretrained_model/ and, "
            f"as a lerobot-train run folder, in its checkpoints/last/pretrained_model/)."
        )
    if path.exists() or "/" not in path_or_repo or path_or_repo.startswith((".", "/", "~")):
        raise FileNotFoundError(
            f"--policy.base_path='{path_or_repo}' is neither a checkpoint folder nor a hub repo id."
        )
    return _download(path_or_repo)


@functools.cache
def _download(repo_id: str) -> Path:
    return Path(snapshot_download(repo_id=repo_id))


@dataclass(frozen=True)
class BaseCheckpoint:
    """A checkpoint a residual phase trains over: a base-phase FDP checkpoint (its base is frozen)
    or a residual-phase one (its base is frozen, its residual fine-tuned)."""

    source: str  # what it was resolved from: a folder or hub id (after validation-based choice)
    directory: Path  # the local folder holding config.json and model.safetensors
    config: PreTrainedConfig  # its FDPConfig

    @classmethod
    def resolve(cls, base_path: str, selection: str = "last") -> BaseCheckpoint:
        if selection == "validation":
            source = str(best_checkpoint(base_path))
        else:  # a run folder: its last checkpoint, named concretely so that later reads take the same one
            source = last_checkpoint_of_run(str(base_path)) or str(base_path)
        directory = resolve_checkpoint_dir(source)
        config = PreTrainedConfig.from_pretrained(directory)
        if config.type != "fdp":
            raise ValueError(f"--policy.base_path='{source}' is a '{config.type}' policy, not an 'fdp' one.")
        if config.phase == "cfg":
            raise ValueError(f"--policy.base_path='{source}' is a cfg-phase checkpoint; train a base phase first.")
        return cls(source, directory, config)

    @property
    def is_residual(self) -> bool:
        return self.config.phase == "residual"

    def role_in(self, config) -> str:
        """What the checkpoint is to the residual run ``config``: ``base`` (a base checkpoint: the
        run's base), ``adapted`` (a residual checkpoint with the run's groups: its top residual is
        fine-tuned) or ``lower_levels`` (a residual checkpoint with one group fewer: frozen whole
        under the run's new level). Raises for any other pairing, naming both priorities."""
        ours, theirs = len(config.resolved_priority.groups), len(self.config.resolved_priority.groups)
        if not self.is_residual:
            if ours == 2:
                return "base"
            previous = ">".join(config.priority.split(">")[:-1])
            raise ValueError(
                f"--policy.priority='{config.priority}' has {ours} groups: each residual level trains over the "
                f"level below it, so --policy.base_path must be a residual checkpoint of priority '{previous}', "
                f"not the base checkpoint '{self.source}'. Train '{previous}' over this base first."
            )
        if ours == theirs:
            return "adapted"
        if ours == theirs + 1:
            return "lower_levels"
        raise ValueError(
            f"--policy.priority='{config.priority}' ({ours} groups) cannot train over '{self.source}' "
            f"(priority '{self.config.priority}', {theirs} groups): give the same groups to fine-tune its "
            f"residual, or exactly one group more to add a residual level over it."
        )

    def adopt_architecture_into(self, config) -> None:
        """Set ``config``'s unset base-defined fields to the base's; raise for an explicit value that
        differs (``crop_shape=None`` counts as unset)."""
        for name in BASE_DEFINED_FIELDS:
            ours, theirs = _comparable(getattr(config, name)), _comparable(getattr(self.config, name))
            if ours is None:
                if theirs is not None:
                    logging.info("FDP residual phase: %s=%s taken from the base checkpoint.", name, theirs)
                setattr(config, name, getattr(self.config, name))
            elif ours != theirs:
                raise ValueError(
                    f"--policy.{name}={ours} conflicts with the base checkpoint '{self.source}' "
                    f"({name}={theirs}); the frozen base defines it, so drop the flag."
                )

    def check_features(self, config) -> None:
        """The run must feed the checkpoint the features it was trained on: same keys, shapes, order
        (for lower levels: the same groups too, each level reading what it was trained on)."""
        role = self.role_in(config)
        priority = config.resolved_priority
        keys = {"base": config.base_keys, "adapted": config.used_keys, "lower_levels": priority.levels[-2]}[role]
        theirs_groups = self.config.resolved_priority.groups
        if role != "base" and priority.groups[: len(theirs_groups)] != theirs_groups:
            what = "adds a level to" if role == "lower_levels" else "adapts"
            raise ValueError(
                f"--policy.priority='{config.priority}' must start with the groups of the checkpoint it {what}, "
                f"'{self.source}' (priority '{self.config.priority}' = {[list(g) for g in theirs_groups]}); "
                f"got {[list(g) for g in priority.groups]}."
            )
        ours = {key: list(config.input_features[key].shape) for key in keys}
        theirs = {key: list(self.config.input_features[key].shape) for key in self.config.used_keys}
        if list(ours) != list(theirs) and sorted(ours.items()) == sorted(theirs.items()):
            raise ValueError(
                f"--policy.priority='{config.priority}' orders the base's features as {list(ours)}, but the "
                f"base checkpoint '{self.source}' (priority '{self.config.priority}') concatenates them as "
                f"{list(theirs)}; write them in the base's order."
            )
        ours[ACTION], theirs[ACTION] = list(config.action_feature.shape), list(self.config.action_feature.shape)
        if ours != theirs:
            what = "input" if self.is_residual else "prioritised"
            raise ValueError(
                f"The base checkpoint '{self.source}' does not match this run: it was trained on {theirs}, "
                f"this run's {what} features are {ours}."
            )
        if self.is_residual and (self.config.composition, self.config.zero_layer) != (
            config.composition,
            config.zero_layer,
        ):
            what = "Adapting" if role == "adapted" else "Adding a residual level to"
            raise ValueError(
                f"{what} '{self.source}' needs --policy.composition={self.config.composition} and "
                f"--policy.zero_layer={self.config.zero_layer}; got {config.composition} and {config.zero_layer}."
            )

    def load_weights_into(self, policy: torch.nn.Module) -> None:
        """The checkpoint's weights into ``policy``: a base's into ``policy.model.base``; an adapted
        residual checkpoint's into the whole policy; lower levels' into the base and the frozen
        residual levels (the checkpoint's trained residual becomes the top frozen one), leaving the
        new level as initialised."""
        state = load_file(self.directory / WEIGHTS_NAME)
        role = self.role_in(policy.config)
        model = policy.model  # its networks; the policy's own keys are the checkpoint's (base., residual.)
        new_level = ()
        if role == "adapted":
            target = policy
        elif role == "base":
            target, state = model.base, {k.removeprefix("base."): v for k, v in state.items() if k.startswith("base.")}
        else:
            target, top = policy, f"frozen_residuals.{len(model.frozen_residuals) - 1}."
            state = {top + k.removeprefix("residual.") if k.startswith("residual.") else k: v for k, v in state.items()}
            new_level = tuple(f"residual.{name}" for name in model.residual.state_dict())
        if role != "adapted":  # what this run's cameras show in training is recorded afresh (ConstantFrames)
            state = {k: v for k, v in state.items() if not k.startswith(CONSTANT_FRAMES)}
        missing, unexpected = target.load_state_dict(state, strict=False)
        missing = [name for name in missing if name not in new_level and not name.startswith(CONSTANT_FRAMES)]
        if missing or unexpected:
            raise ValueError(
                f"The base checkpoint '{self.source}' does not fit this architecture: "
                f"missing {sorted(missing)}, unexpected {sorted(unexpected)}."
            )


# The policy's record of the constant frames its de-prioritised cameras showed in training: absent
# from checkpoints saved before it existed.
CONSTANT_FRAMES = "constant_frames."


def adopt_architecture(config) -> None:
    """Resolve ``config.base_path`` (choosing by validation loss if asked) and take the base's
    architecture into ``config``; afterwards ``base_path`` names the chosen checkpoint."""
    base = BaseCheckpoint.resolve(config.base_path, config.base_selection)
    base.adopt_architecture_into(config)
    config.base_path, config.base_selection = base.source, "last"


def load_base(policy: torch.nn.Module) -> str:
    """Check ``policy.config`` against its base checkpoint and load the base's weights; returns the
    checkpoint loaded. The config is left as it is (a second policy built from it loads the base too):
    the policy saves its config self-contained (``FDPConfig.self_contained``)."""
    config = policy.config
    base = BaseCheckpoint.resolve(config.base_path)
    base.check_features(config)
    base.load_weights_into(policy)
    return base.source


def load_normalizer_stats(path_or_repo: str) -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics of a checkpoint's preprocessor, keyed by feature."""
    directory = resolve_checkpoint_dir(path_or_repo, marker=PREPROCESSOR_CONFIG)
    pipeline = PolicyProcessorPipeline.from_pretrained(directory, config_filename=PREPROCESSOR_CONFIG)
    for step in pipeline.steps:
        if isinstance(step, NormalizerProcessorStep):
            return {key: dict(stats) for key, stats in (step.stats or {}).items()}
    raise ValueError(f"The preprocessor of '{path_or_repo}' has no normalizer step.")


def pinned_base_stats(config, dataset_stats):
    """``dataset_stats`` with the base checkpoint's statistics for the action and every feature the
    base was trained on, so the frozen base sees exactly what it was trained on (also when the
    residual is trained on another dataset)."""
    source = config.base_path or config.base_source
    if config.phase != "residual" or source is None or dataset_stats is None:
        return dataset_stats
    base = BaseCheckpoint.resolve(source)
    base_stats = load_normalizer_stats(source)
    stats = dict(dataset_stats)
    for key in (ACTION, *base.config.used_keys):
        stats[key] = base_stats[key]
    return stats


def refuse_generic_fine_tuning(config, dataset_stats) -> None:
    """Raise inside ``lerobot-train --policy.path=<residual checkpoint>``, before any training step.

    On that route LeRobot loads the checkpoint's processors with this dataset's statistics in place
    of the saved ones (its overrides replace the normaliser's statistics whole and never call this
    plugin's processor factory), so the frozen base would see inputs and actions normalised unlike
    in its training. The supported route, ``--policy.phase=residual --policy.base_path=<checkpoint>``,
    fine-tunes the same residual and keeps the base's statistics (``pinned_base_stats``). Detected
    as LeRobot's own train config does, by ``--policy.path`` on the command line: a resumed run
    (``--resume=true --config_path=...``) keeps its saved statistics and passes, and so do
    ``lerobot-eval`` and ``lerobot-rollout``, which pass no dataset statistics.
    """
    if config.phase != "residual" or config.pretrained_path is None or dataset_stats is None:
        return
    if parser.get_path_arg("policy") is None:
        return
    raise ValueError(
        f"--policy.path={config.pretrained_path} is an FDP residual checkpoint: fine-tuning it this way "
        "would re-normalise its frozen base with this dataset's statistics. Fine-tune it with "
        f"--policy.type=fdp --policy.phase=residual --policy.base_path={config.pretrained_path} "
        f"'--policy.priority={config.priority}' --policy.composition={config.composition} "
        f"--policy.zero_layer={config.zero_layer} instead: that fine-tunes its residual over the same "
        "frozen base and keeps the base's normalisation statistics."
    )


def _comparable(value):
    """A field's value as compared and shown: tuples as lists, enum members as their values."""
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return {key: getattr(item, "value", item) for key, item in value.items()}
    return value
