"""Cheap, import-free facts about the simulated suites (used by configs and the recorder CLI).

Dims are ``(n_robot, n_env, action_dim)``: robot state -> ``observation.state``, object/task state ->
``observation.environment_state``.
"""

from __future__ import annotations

from collections.abc import Iterable

SHIFTS = ("none", "color", "distractor", "occlusion", "blackout")

# Placement range: how far the task's objects and goals may lie from the centre of the suite's own
# randomisation range, as a factor of its half-width (``default`` is the suite's range unchanged).
# The paper's block-pick S/M/L study: a small range favours ``prop>vision``, a large one ``vision>prop``.
PLACEMENTS = {"narrow": 0.25, "default": 1.0, "wide": 1.5}

# Paper, appendix table "Environment specifications": Env. Obs. Dim. / Rob. Obs. Dim. / Action Dim.
ADROIT_DIMS = {"door": (27, 12, 28), "hammer": (33, 13, 26), "pen": (24, 21, 24), "relocate": (30, 9, 30)}
# Adroit cameras: a camera of the MJCF model (its name) or a free viewpoint (``rendering.FreeCamera``'s
# fields), so that new viewpoints never change the model.
ADROIT_CAMERAS = {
    "top": {"lookat": (0.0, 0.05, 0.15), "distance": 1.15, "azimuth": 90.0, "elevation": -89.0},
    "front": "fixed",  # the model's 45-degree front camera
    "wide": "vil_camera",  # the same direction, further back
    "corner": {"lookat": (0.0, 0.0, 0.2), "distance": 1.2, "azimuth": 45.0, "elevation": -30.0},
}
ADROIT_CAMERA_NAMES = tuple(ADROIT_CAMERAS)
ADROIT_PLACEMENT_TASKS = ("door", "relocate")  # the tasks whose reset draws object positions
ADROIT_MAX_EPISODE_STEPS = 475  # the paper's "Max. Len." (gymnasium-robotics registers 200)
ADROIT_FPS = 100  # 5 physics steps of 2 ms

# Metaworld v3: 39-dim observation = hand xyz + gripper (4), two object poses (14), previous frame's
# copy of those (18), goal (3). State = hand + gripper; env-state = object poses + goal.
METAWORLD_DIMS = (4, 17, 4)
METAWORLD_CAMERA_NAMES = ("corner", "corner2", "corner3", "topview", "behindGripper", "gripperPOV")
METAWORLD_MAX_EPISODE_STEPS = 500  # Metaworld's max_path_length
METAWORLD_FPS = 80  # 5 physics steps of 2.5 ms
METAWORLD_TASKS = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3",
    "door-lock-v3", "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3",
    "drawer-open-v3", "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3",
    "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "pick-place-wall-v3",
    "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3", "plate-slide-side-v3",
    "plate-slide-back-v3", "plate-slide-back-side-v3", "peg-insert-side-v3", "peg-unplug-side-v3",
    "soccer-v3", "stick-push-v3", "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3",
    "reach-v3", "reach-wall-v3", "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3",
    "window-close-v3",
)  # == metaworld.env_dict.ALL_V3_ENVIRONMENTS (checked by a test)


def metaworld_task_names() -> tuple[str, ...]:
    return METAWORLD_TASKS


def placement_scale(placement: str | float) -> float:
    """``--env.placement``: a name of ``PLACEMENTS`` or a positive factor (``"0.5"``) -> the factor."""
    if isinstance(placement, str) and placement in PLACEMENTS:
        return PLACEMENTS[placement]
    try:
        scale = float(placement)
    except (TypeError, ValueError):
        scale = float("nan")
    if not scale > 0 or scale == float("inf"):
        raise ValueError(
            f"Unknown placement {placement!r}; valid: {', '.join(PLACEMENTS)} or a positive factor such as 0.5"
        )
    return scale


def check_choice(what: str, value: str, valid: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``valid``, else raise a ``ValueError`` naming both."""
    valid = tuple(valid)
    if value not in valid:
        raise ValueError(f"Unknown {what} {value!r}; valid: {', '.join(valid)}")
    return value


# The simulator packages each env type imports (the `sim` extra of pyproject.toml): they are not in
# the plugin's own dependencies, so that installing it into a LeRobot environment adds no simulator.
SIM_MODULES = {
    "adroit": ("mujoco", "gymnasium_robotics"),
    "fdp_metaworld": ("mujoco", "metaworld"),
}


def require_sim(env_type: str) -> None:
    """Import ``SIM_MODULES[env_type]``; if one is missing, raise an ``ImportError`` naming the extra."""
    import importlib

    for module in SIM_MODULES[env_type]:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name is None or err.name.split(".")[0] != module:
                raise  # the package is there; something it imports is not
            raise ImportError(
                f"--env.type={env_type} needs the simulator package {module!r}, which is not installed: "
                "install the plugin's `sim` extra, `pip install 'lerobot_policy_fdp[sim]'`"
            ) from err
