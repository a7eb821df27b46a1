"""``EnvConfig`` subclasses registered with LeRobot (``--env.type=adroit`` / ``fdp_metaworld``).

Importing this module is cheap: it loads no MuJoCo model; envs are built in ``create_envs``.
Features (env-side keys -> LeRobot keys):
``agent_pos`` -> ``observation.state``, ``environment_state`` -> ``observation.environment_state``,
``pixels/<cam>`` -> ``observation.images.<cam>`` (``(H, W, 3)``), ``action`` -> ``action``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_fdp.envs.cues import check_cue
from lerobot_fdp.envs.mujoco_gl import choose_mujoco_gl
from lerobot_fdp.envs.specs import (
    ADROIT_CAMERA_NAMES,
    ADROIT_DIMS,
    ADROIT_FPS,
    ADROIT_MAX_EPISODE_STEPS,
    ADROIT_PLACEMENT_TASKS,
    SHIFTS,
    METAWORLD_CAMERA_NAMES,
    METAWORLD_DIMS,
    METAWORLD_FPS,
    METAWORLD_MAX_EPISODE_STEPS,
    check_choice,
    metaworld_task_names,
    placement_scale,
    require_sim,
)


def _parse_cameras(cameras: str | list[str] | tuple[str, ...]) -> list[str]:
    if isinstance(cameras, str):
        return [c.strip() for c in cameras.split(",") if c.strip()]
    return [str(c).strip() for c in cameras if str(c).strip()]


@dataclass
class _FDPSimEnvConfig(EnvConfig):
    """Shared fields: cameras (comma-separated), image size, episode length, visual shift, placement
    range (``narrow`` / ``default`` / ``wide`` or a factor of the suite's range, see ``specs.PLACEMENTS``)."""

    cameras: str = ""
    image_size: int = 96
    episode_length: int = 0  # 0: the suite's default
    terminate_on_success: bool = True
    shift: str = "none"
    shift_severity: float = 1.0
    render_size: int = 128  # lerobot-eval's videos: frame size
    # The videos' camera ("" = the suite's own). A policy camera with render_size == image_size makes
    # the videos show the policy's own frames, rendered once instead of twice a step.
    render_camera: str = ""
    placement: str = "default"
    # A cue in the cameras that the demonstrations make predictive (E5; lerobot_fdp.envs.cues):
    # none|as_trained|neutral|flipped|random, its side a fraction of the frame's.
    cue: str = "none"
    cue_size: float = 0.25

    def _finish(self, n_robot: int, n_env: int, action_dim: int, valid_cameras) -> None:
        check_choice("shift", self.shift, SHIFTS)
        check_cue(self.cue, self.cue_size)
        if self.cue != "none":  # any condition may be evaluated on any checkpoint (E5's test): say which
            logging.getLogger(__name__).info(
                "FDP env: the cameras show the %r cue (--env.cue, size %.2f; lerobot_fdp.envs.cues); a checkpoint's "
                "training cue is in its dataset's meta/recording.json.", self.cue, self.cue_size)
        placement_scale(self.placement)
        if self.shift_severity < 0:
            raise ValueError(f"shift_severity must be >= 0, got {self.shift_severity}")
        if self.image_size <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        self.camera_list = _parse_cameras(self.cameras)
        for cam in self.camera_list:
            check_choice("camera", cam, valid_cameras)
        if self.render_camera:
            check_choice("render_camera", self.render_camera, valid_cameras)
        if self.render_size <= 0:
            raise ValueError(f"render_size must be positive, got {self.render_size}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(n_robot,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(n_env,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
        for cam in self.camera_list:
            self.features[f"pixels/{cam}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            )
            self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"

    def _common_kwargs(self, default_length: int) -> dict:
        return {
            "task": self.task,
            "cameras": tuple(self.camera_list),
            "image_height": self.image_size,
            "image_width": self.image_size,
            "max_episode_steps": self.episode_length or default_length,
            "terminate_on_success": self.terminate_on_success,
            "shift": self.shift,
            "shift_severity": self.shift_severity,
            "render_size": self.render_size,
            "render_camera": self.render_camera or None,
            "placement": self.placement,
            "cue": self.cue,
            "cue_size": self.cue_size,
        }


@EnvConfig.register_subclass("adroit")
@dataclass
class AdroitEnvConfig(_FDPSimEnvConfig):
    """Adroit Door/Hammer/Pen/Relocate; ``--env.task=door|hammer|pen|relocate``.

    ``--env.cameras=top,front`` (valid: top, front, wide, corner; default none: state-only),
    ``--env.image_size=96``, ``--env.episode_length=475`` (the paper's max length; 0 means 475),
    ``--env.shift=none|color|distractor|occlusion|blackout``, ``--env.shift_severity=1.0``,
    ``--env.placement=narrow|default|wide`` (door and relocate: the door's / ball's and target's range),
    ``--env.render_camera=front --env.render_size=96`` (videos from a policy camera: no second render).
    """

    task: str = "door"
    fps: int = ADROIT_FPS
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        check_choice("adroit task", self.task, list(ADROIT_DIMS))
        if placement_scale(self.placement) != 1.0 and self.task not in ADROIT_PLACEMENT_TASKS:
            raise ValueError(
                f"--env.placement={self.placement} is not available for adroit task {self.task!r}; "
                f"tasks with a placement range: {', '.join(ADROIT_PLACEMENT_TASKS)}"
            )
        n_robot, n_env, action_dim = ADROIT_DIMS[self.task]
        self._finish(n_robot, n_env, action_dim, ADROIT_CAMERA_NAMES)

    @property
    def package_name(self) -> str:
        return "lerobot_fdp.envs"

    @property
    def gym_kwargs(self) -> dict:
        return self._common_kwargs(ADROIT_MAX_EPISODE_STEPS)

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        choose_mujoco_gl()  # before MuJoCo's first import (require_sim imports it)
        require_sim(self.type)
        from lerobot_fdp.envs.adroit import AdroitFDPEnv
        from lerobot_fdp.envs.vector import make_vector_env

        return {self.type: {0: make_vector_env(AdroitFDPEnv, self.gym_kwargs, n_envs, use_async_envs)}}


@EnvConfig.register_subclass("fdp_metaworld")
@dataclass
class FDPMetaworldEnvConfig(_FDPSimEnvConfig):
    """Metaworld v3 tasks (``--env.task=push-v3`` ...; all 50) with state / env-state / small cameras.

    ``--env.cameras=corner2`` (valid: corner, corner2, corner3, topview, behindGripper, gripperPOV),
    ``--env.image_size=96``, ``--env.episode_length=500`` (0 means 500, Metaworld's max path length),
    ``--env.shift=...``, ``--env.shift_severity=...``, ``--env.placement=narrow|default|wide`` (the
    task's object and goal range scaled about its centre), ``--env.render_camera=corner2
    --env.render_size=96`` (videos from a policy camera: no second render).
    """

    task: str = "push-v3"
    fps: int = METAWORLD_FPS
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        check_choice("metaworld task", self.task, metaworld_task_names())
        n_robot, n_env, action_dim = METAWORLD_DIMS
        self._finish(n_robot, n_env, action_dim, METAWORLD_CAMERA_NAMES)

    @property
    def package_name(self) -> str:
        return "lerobot_fdp.envs"

    @property
    def gym_kwargs(self) -> dict:
        return self._common_kwargs(METAWORLD_MAX_EPISODE_STEPS)

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        choose_mujoco_gl()  # before MuJoCo's first import (require_sim imports it)
        require_sim(self.type)
        from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv
        from lerobot_fdp.envs.vector import make_vector_env

        return {self.type: {0: make_vector_env(MetaworldFDPEnv, self.gym_kwargs, n_envs, use_async_envs)}}
