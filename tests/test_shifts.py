"""Visual shifts change the image, never the simulated state, and are seeded."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from lerobot_fdp.envs.adroit import AdroitFDPEnv
from lerobot_fdp.envs.metaworld_env import MetaworldFDPEnv
from lerobot_fdp.envs.rendering import FastCameraRenderer


def _rollout(env, steps, seed=5):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    images, states = [obs["pixels"]["front"]], []
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        images.append(obs["pixels"]["front"])
        states.append(np.concatenate([env.data.qpos, env.data.qvel]).copy())
    return np.stack(images), np.stack(states)


@pytest.fixture(scope="module")
def baseline():
    env = AdroitFDPEnv("door", cameras=("front",), image_height=64, image_width=64, terminate_on_success=False)
    out = _rollout(env, 40)
    env.close()
    return out


@pytest.mark.parametrize("shift", ["color", "distractor", "occlusion", "blackout"])
def test_shift_changes_image_not_state(shift, baseline):
    env = AdroitFDPEnv("door", cameras=("front",), image_height=64, image_width=64, shift=shift,
                       shift_severity=1.0, terminate_on_success=False)
    images, states = _rollout(env, 40)
    np.testing.assert_array_equal(states, baseline[1])
    assert (images != baseline[0]).any(axis=(1, 2, 3)).sum() >= (1 if shift in ("occlusion", "blackout") else 41)
    images2, _ = _rollout(env, 40)  # same seed -> same shifted frames
    np.testing.assert_array_equal(images, images2)
    env.close()


def test_occlusion_is_intermittent(baseline):
    env = AdroitFDPEnv("door", cameras=("front",), image_height=64, image_width=64, shift="occlusion",
                       shift_severity=2.0, terminate_on_success=False)
    images, _ = _rollout(env, 40)
    occluded = (images != baseline[0]).any(axis=(1, 2, 3))
    assert 0 < occluded.sum() < len(occluded)
    env.close()


def test_blackout_is_one_black_stretch_of_the_stated_length_per_camera(baseline):
    env = AdroitFDPEnv("door", cameras=("front",), image_height=64, image_width=64, shift="blackout",
                       shift_severity=0.2, terminate_on_success=False)  # 20 steps
    images, _ = _rollout(env, 80)
    black = (images == 0).all(axis=(1, 2, 3))
    steps = np.flatnonzero(black)
    assert len(steps) == 20 and (np.diff(steps) == 1).all() and steps[0] < 50  # one stretch, from a step < 50
    np.testing.assert_array_equal(images[~black], baseline_frames(80)[~black])  # the rest untouched
    env.close()


def baseline_frames(steps):
    env = AdroitFDPEnv("door", cameras=("front",), image_height=64, image_width=64, terminate_on_success=False)
    images, _ = _rollout(env, steps)
    env.close()
    return images


@pytest.mark.parametrize(
    "make_env",
    [lambda: AdroitFDPEnv("door", cameras=("front",), image_height=32, image_width=32, render_size=32),
     lambda: MetaworldFDPEnv("push-v3", cameras=("corner2",), image_height=32, image_width=32, render_size=32)],
    ids=["adroit", "metaworld"],
)
def test_none_shift_is_identity(make_env):
    """``shift="none"`` frames (observations and ``render()``) equal frames rendered with no shift at all:
    a bare ``FastCameraRenderer`` on the same model and data, with no scene hook and no image edit."""
    env = make_env()
    assert env.shift.name == "none"
    cam = env.cameras[0]
    bare = FastCameraRenderer(env.model, 32, 32, {cam: env.camera_specs[cam]})
    bare_video = FastCameraRenderer(env.model, 32, 32, {env.render_camera: env.camera_specs[env.render_camera]})

    def unshifted(renderer, camera):
        return env._upright(renderer.render(env.data, camera), camera)  # the suite's flip, not a shift

    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(0)
    for t in range(4):
        if t:
            obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        image = obs["pixels"][cam]
        assert image.std() > 5  # a real frame, not a blank one
        np.testing.assert_array_equal(image, unshifted(bare, cam))
        np.testing.assert_array_equal(env.render(), unshifted(bare_video, env.render_camera))
    bare.close()
    bare_video.close()
    env.close()


def test_metaworld_color_shift_state_identical():
    def run(shift):
        env = MetaworldFDPEnv("push-v3", cameras=("corner2",), image_height=48, image_width=48, shift=shift)
        obs, _ = env.reset(seed=2)
        for _ in range(10):
            obs, *_ = env.step(np.array([0.5, 0.2, -0.1, 1.0], np.float32))
        out = obs["pixels"]["corner2"], np.concatenate([env.data.qpos, env.data.qvel])
        env.close()
        return out

    (img_a, s_a), (img_b, s_b) = run("none"), run("color")
    np.testing.assert_array_equal(s_a, s_b)
    assert not np.array_equal(img_a, img_b)
