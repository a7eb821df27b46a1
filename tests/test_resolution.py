"""Camera resolution: ``--policy.resize_shape`` (a bound on every camera, 96x96 by default) and
``--policy.crop_ratio``, applied by the preprocessor so that training and inference agree; the
block-wise residual's parameters do not depend on the camera's resolution; bad input fails early."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY, TINY_FLAGS
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors

from lerobot_fdp.policy.configuration_fdp import FDPConfig
from lerobot_fdp.policy.input_health import CONSTANT, InputMonitor
from lerobot_fdp.policy.modeling_fdp import FDPPolicy
from lerobot_fdp.policy.processor_fdp import FDPImageResizeProcessorStep, make_fdp_pre_post_processors, resize_images

CAMERAS = ("observation.images.front", "observation.images.wrist")
STATE_DIM = 6


def arm_features(height: int, width: int) -> dict[str, PolicyFeature]:
    """A 6-DoF arm with two cameras of one size."""
    return {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        **{key: PolicyFeature(FeatureType.VISUAL, (3, height, width)) for key in CAMERAS},
    }


def arm_config(height: int, width: int, **overrides) -> FDPConfig:
    return FDPConfig(
        input_features=arm_features(height, width),
        output_features={"action": PolicyFeature(FeatureType.ACTION, (STATE_DIM,))},
        **{"priority": "prop>vision", **TINY, **overrides},
    )


def arm_stats() -> dict:
    def vector():
        return {"min": -torch.ones(STATE_DIM), "max": torch.ones(STATE_DIM), "mean": torch.zeros(STATE_DIM),
                "std": torch.ones(STATE_DIM)}

    image = {k: torch.full((3, 1, 1), v) for k, v in (("mean", 0.5), ("std", 0.25), ("min", 0.0), ("max", 1.0))}
    return {"observation.state": vector(), "action": vector(), **{key: dict(image) for key in CAMERAS}}


def residual_over_a_base(tmp_path: Path, height: int, width: int, **overrides) -> FDPPolicy:
    """A block-wise residual policy over a freshly saved base, both on two cameras of this size."""
    base_config = arm_config(height, width, **overrides)
    directory = tmp_path / f"base-{height}x{width}"
    FDPPolicy(base_config).save_pretrained(directory)
    make_fdp_pre_post_processors(base_config, arm_stats())[0].save_pretrained(directory)
    return FDPPolicy(arm_config(height, width, phase="residual", base_path=str(directory)))


def capture_residual_inputs(policy: FDPPolicy) -> list[dict[str, torch.Tensor]]:
    """The observations the residual's tokenizer receives, one dict per call."""
    seen = []
    policy.model.residual.tokenizer.register_forward_pre_hook(lambda module, args: seen.append(dict(args[0])))
    return seen


def test_the_default_bound_resizes_large_cameras_only():
    config = FDPConfig(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.images.a": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.images.b": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.images.c": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
            "observation.images.d": PolicyFeature(FeatureType.VISUAL, (3, 480, 640)),
            "observation.images.e": PolicyFeature(FeatureType.VISUAL, (3, 200, 60)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (STATE_DIM,))},
        **TINY,
    )
    assert config.resize_shape == (96, 96) and config.crop_ratio == 1.0  # the paper's image size; no crop
    config.resolve_image_shapes()
    config.resolve_image_shapes()  # idempotent (run for the policy and for its processors)
    shapes = {key[-1]: tuple(f.shape) for key, f in config.input_features.items() if f.type is FeatureType.VISUAL}
    assert shapes == {"a": (3, 32, 32), "b": (3, 64, 64), "c": (3, 96, 96), "d": (3, 96, 96), "e": (3, 96, 60)}
    assert config.crop_shape is None


def test_an_explicit_bound_applies_to_every_camera():
    config = arm_config(480, 640, resize_shape=[240, 320])
    config.resolve_image_shapes()
    assert config.resize_shape == (240, 320)
    assert {tuple(config.input_features[key].shape) for key in CAMERAS} == {(3, 240, 320)}


def test_residual_parameters_do_not_depend_on_the_camera_resolution(tmp_path):
    small = residual_over_a_base(tmp_path, 96, 96)
    large = residual_over_a_base(tmp_path, 480, 640)
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    assert count(large.model.residual) == count(small.model.residual)
    assert count(large.model.base) == count(small.model.base)
    for policy in (small, large):  # the whole-image patch of a 96x96 camera, as in the paper
        assert tuple(policy.model.residual.tokenizer.embed["observation_images_front"].weight.shape) == (32, 3, 96, 96)
    # Without the bound the same cameras would cost the residual a 480x640 patch each.
    native = residual_over_a_base(tmp_path, 480, 640, resize_shape=(480, 640))
    assert count(native.model.residual) - count(small.model.residual) == 2 * 32 * 3 * (480 * 640 - 96 * 96)


def test_training_and_select_action_see_the_same_resized_frame(tmp_path):
    policy = residual_over_a_base(tmp_path, 480, 640)
    preprocessor, postprocessor = make_fdp_pre_post_processors(policy.config, arm_stats())
    assert [type(step).__name__ for step in preprocessor.steps][3:] == [
        "FDPImageResizeProcessorStep",
        "NormalizerProcessorStep",
    ]
    seen = capture_residual_inputs(policy)
    g = torch.Generator().manual_seed(0)
    frames = {key: torch.rand(2, 3, 480, 640, generator=g) for key in CAMERAS}  # two raw camera frames
    state = torch.rand(2, STATE_DIM, generator=g)

    # Training: a lerobot-train batch (B, T, ...) of those frames.
    batch = {key: frames[key].unsqueeze(0) for key in CAMERAS}
    batch |= {"observation.state": state.unsqueeze(0), "action": torch.zeros(1, 16, STATE_DIM)}
    policy.train()
    policy.forward(preprocessor(batch))
    trained = seen.pop()

    # Inference: the latest raw frame alone, as lerobot-eval/-rollout hand it to the preprocessor.
    policy.eval()
    policy.reset()
    frame = {key: frames[key][1] for key in CAMERAS} | {"observation.state": state[1]}
    action = postprocessor(policy.select_action(preprocessor(frame)))
    assert action.shape == (1, STATE_DIM)
    inferred = seen.pop()

    for key in CAMERAS:
        assert trained[key].shape == (1, 2, 3, 96, 96) and inferred[key].shape == (1, 2, 3, 96, 96)
        torch.testing.assert_close(inferred[key][:, -1], trained[key][:, -1], rtol=0, atol=1e-6)
        # ... which is the frame resized with antialiasing, then normalised (ImageNet-style mean/std)
        expected = (resize_images(frames[key][1], (96, 96)) - 0.5) / 0.25
        torch.testing.assert_close(trained[key][0, -1], expected, rtol=0, atol=1e-5)


def test_a_saved_preprocessor_resizes_through_lerobots_loader(tmp_path):
    policy = residual_over_a_base(tmp_path, 480, 640)
    preprocessor, postprocessor = make_fdp_pre_post_processors(policy.config, arm_stats())
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(tmp_path / "fdp")
    loaded_policy = FDPPolicy.from_pretrained(tmp_path / "fdp")
    assert {tuple(loaded_policy.config.input_features[key].shape) for key in CAMERAS} == {(3, 96, 96)}
    loaded, _ = make_pre_post_processors(loaded_policy.config, pretrained_path=str(tmp_path / "fdp"))
    step = next(step for step in loaded.steps if isinstance(step, FDPImageResizeProcessorStep))
    assert step.image_shapes == {key: [96, 96] for key in CAMERAS}
    frame = {key: torch.rand(3, 480, 640) for key in CAMERAS} | {"observation.state": torch.zeros(STATE_DIM)}
    assert loaded(frame)[CAMERAS[0]].shape == (1, 3, 96, 96)


def test_cameras_within_the_bound_pass_unchanged():
    config = arm_config(96, 96, priority="prop,vision")
    preprocessor, _ = make_fdp_pre_post_processors(config, arm_stats())
    step = next(step for step in preprocessor.steps if isinstance(step, FDPImageResizeProcessorStep))
    image = torch.rand(4, 2, 3, 96, 96)
    assert step.observation({CAMERAS[0]: image})[CAMERAS[0]] is image
    # Integer frames keep their dtype.
    frames = torch.randint(0, 256, (2, 3, 480, 640), dtype=torch.uint8)
    resized = resize_images(frames, (96, 96))
    assert resized.dtype == torch.uint8 and resized.shape == (2, 3, 96, 96)


def test_a_base_without_cameras_in_its_group_leaves_them_unresized():
    """prop>vision's base reads no camera: its preprocessor spends nothing on them."""
    config = arm_config(480, 640)
    preprocessor, _ = make_fdp_pre_post_processors(config, arm_stats())
    assert not any(isinstance(step, FDPImageResizeProcessorStep) for step in preprocessor.steps)
    dp_dit = arm_config(480, 640, priority="prop,vision")
    preprocessor, _ = make_fdp_pre_post_processors(dp_dit, arm_stats())
    assert any(isinstance(step, FDPImageResizeProcessorStep) for step in preprocessor.steps)


def test_crop_ratio_crops_the_resized_cameras():
    config = arm_config(480, 640, priority="prop,vision", crop_ratio=0.9)
    policy = FDPPolicy(config)
    assert config.crop_shape == (86, 86)  # int(96 * 0.9), LeRobot diffusion's rule
    seen = []
    policy.model.base.encoder.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    preprocessor, _ = make_fdp_pre_post_processors(config, arm_stats())
    batch = {key: torch.rand(1, 2, 3, 480, 640) for key in CAMERAS}
    batch |= {"observation.state": torch.zeros(1, 2, STATE_DIM), "action": torch.zeros(1, 16, STATE_DIM)}
    policy.forward(preprocessor(batch))
    assert seen[-1][CAMERAS[0]].shape == (1, 2, 3, 86, 86)


def test_the_residual_takes_the_base_resize_shape_and_refuses_another(tmp_path):
    policy = residual_over_a_base(tmp_path, 480, 640, resize_shape=(64, 80))
    assert policy.config.resize_shape == (64, 80)
    assert tuple(policy.config.input_features[CAMERAS[0]].shape) == (3, 64, 80)
    config = arm_config(480, 640, phase="residual", base_path=str(tmp_path / "base-480x640"), resize_shape=(96, 96))
    with pytest.raises(ValueError, match=r"--policy\.resize_shape=\[96, 96\] conflicts with the base checkpoint"):
        FDPPolicy(config)


def test_a_saved_residual_config_without_the_new_fields_gets_their_defaults():
    """A lerobot-fdp 0.1.0 residual checkpoint (tests/data/legacy_v0_1) has neither field."""
    config = arm_config(96, 96)
    fields = {name: getattr(config, name) for name in ("n_obs_steps", "horizon", "mlp_ratio", "dropout",
              "final_layer_init", "num_train_timesteps", "beta_schedule", "beta_start", "beta_end",
              "clip_sample", "clip_sample_range", "normalization_mapping")}
    legacy = arm_config(96, 96, phase="residual", base_source="somewhere", resize_shape=None, crop_ratio=None, **fields)
    assert (legacy.resize_shape, legacy.crop_ratio) == ((96, 96), 1.0)


@pytest.mark.parametrize(
    "value", [(0, 96), (96,), (96, 96, 3), (-1, 5), (96.5, 96), "96x96", (True, 96)], ids=str
)
def test_a_resize_shape_that_is_not_two_positive_integers_is_refused(value):
    with pytest.raises(ValueError, match=r"--policy\.resize_shape=.* must be two positive integers"):
        arm_config(480, 640, resize_shape=value)


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5])
def test_a_crop_ratio_outside_zero_one_is_refused(value):
    with pytest.raises(ValueError, match=r"--policy\.crop_ratio=.* must be in \(0, 1\]"):
        arm_config(480, 640, crop_ratio=value)


def test_crop_ratio_and_a_disagreeing_crop_shape_are_refused():
    with pytest.raises(ValueError, match=r"--policy\.crop_shape=\[80, 80\] disagrees with --policy\.crop_ratio=0\.9"):
        FDPPolicy(arm_config(480, 640, priority="prop,vision", crop_ratio=0.9, crop_shape=(80, 80)))


def test_a_crop_larger_than_the_resized_camera_is_refused():
    with pytest.raises(ValueError, match=r"--policy\.crop_shape=\[100, 100\] is larger than"):
        FDPPolicy(arm_config(480, 640, priority="prop,vision", crop_shape=(100, 100)))


def test_a_camera_the_priority_names_but_the_dataset_lacks_is_named():
    with pytest.raises(ValueError, match=r"'observation\.images\.side' is not an input of the dataset"):
        FDPPolicy(arm_config(480, 640, priority="prop>observation.images.side"))


# --- the same through lerobot-train: refused before any step, nothing written -----------------

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def lerobot_train(dataset: Path, output_dir: Path, *flags: str) -> subprocess.CompletedProcess:
    command = [
        str(BIN / "lerobot-train"), "--dataset.repo_id=local/tiny", f"--dataset.root={dataset}",
        "--policy.type=fdp", "--policy.push_to_hub=false", *TINY_FLAGS, "--steps=2", "--batch_size=2",
        "--num_workers=0", "--wandb.enable=false", f"--output_dir={output_dir}", *flags,
    ]
    return subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize(
    "flag, message",
    [
        ("--policy.resize_shape=[0,96]", "--policy.resize_shape=[0, 96] must be two positive integers"),
        ("--policy.resize_shape=[96]", "`resize_shape`: Could not decode"),
        ("--policy.crop_ratio=1.5", "--policy.crop_ratio=1.5 must be in (0, 1]"),
        ("--policy.priority=prop>observation.images.side", "'observation.images.side' is not an input of the dataset"),
    ],
    ids=["resize-zero", "resize-one-number", "crop-ratio", "missing-camera"],
)
def test_bad_resolution_input_fails_before_training_and_writes_nothing(tiny_dataset, tmp_path, flag, message):
    out = tmp_path / "out"
    result = lerobot_train(tiny_dataset, out, flag)
    assert result.returncode != 0
    assert message in result.stderr, result.stderr[-2000:]
    assert "Start offline training" not in result.stderr
    assert not out.exists()


def test_a_camera_stuck_on_any_level_stays_constant_through_the_resize():
    """A 480x640 camera stuck on each 8-bit level k/255, through FDP's preprocessor (resized to 96x96,
    normalised): every level is a constant frame to the monitor; one pixel a level off is not."""
    config = arm_config(480, 640, priority="prop,vision")  # a policy that reads its cameras
    preprocessor, _ = make_fdp_pre_post_processors(config, arm_stats())
    monitor = InputMonitor(CAMERAS[:1], CAMERAS[:1], frozen_steps=None, constant_check="any")
    levels = torch.arange(256) / 255
    flagged = []
    for chunk in levels.split(64):  # (64, 3, 480, 640) frames, float as LeRobot's env processors give them
        frames = chunk.view(-1, 1, 1, 1).expand(-1, 3, 480, 640).contiguous()
        batch = preprocessor({CAMERAS[0]: frames, CAMERAS[1]: frames, "observation.state": torch.zeros(len(chunk), 6)})
        found = monitor._failures_of(CAMERAS[0], batch[CAMERAS[0]].unsqueeze(1))
        flagged.append(found.get(CONSTANT, torch.zeros(len(chunk), dtype=torch.bool)))
    assert int(torch.cat(flagged).sum()) == 256
    for dtype in (torch.float32, torch.uint8):  # the same for integer frames
        grey = torch.full((1, 3, 480, 640), 128, dtype=dtype) / (255 if dtype == torch.float32 else 1)
        near = grey.clone()
        near[0, 1, 200, 300] += 1 / 255 if dtype == torch.float32 else 1
        for frame, constant in ((grey, True), (near, False)):
            resized = resize_images(frame, (96, 96))
            assert bool((resized.amin(dim=(-2, -1)) == resized.amax(dim=(-2, -1))).all()) is constant
