"""End to end on a video dataset as ``lerobot-record`` writes it, through LeRobot 0.6.1's own CLIs:

lerobot-record (a simulated 6-DoF arm with two 480x640 cameras, a scripted leader arm, 10 Hz, mp4
video) -> lerobot-train base (``prop>vision``) -> lerobot-train residual (block-wise, over the base)
-> lerobot-rollout of the residual on the simulated arm, its cameras still at 480x640.

The arm and its leader are LeRobot devices defined in a package written next to the data
(``fake_arm``) and loaded with ``--robot.discover_packages_path``. Video is decoded with PyAV
(``--dataset.video_backend=pyav``); no log may hold a traceback (``scripts/ensure_venv.sh`` removes a
torchcodec that cannot load FFmpeg, whose import failure LeRobot would print in full).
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
import torch
from safetensors import safe_open

pytestmark = pytest.mark.slow  # LeRobot's CLIs as subprocesses

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("front", "wrist")
TINY = ["--policy.dim_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.lowdim_hidden_dim=32",
        "--policy.lowdim_embed_dim=16", "--policy.device=cpu", "--policy.push_to_hub=false"]

FAKE_ARM = textwrap.dedent('''
    """A simulated 6-DoF arm with two 480x640 RGB cameras, and a scripted leader arm."""
    import json
    from dataclasses import dataclass

    import numpy as np
    from lerobot.robots import Robot, RobotConfig
    from lerobot.teleoperators import Teleoperator, TeleoperatorConfig

    JOINTS = [f"joint{i}.pos" for i in range(6)]
    CAMERAS = ("front", "wrist")
    HEIGHT, WIDTH = 480, 640


    def render(q, camera):
        """A bright square whose place follows two joints, on a gradient background. (480, 640, 3) uint8."""
        image = np.empty((HEIGHT, WIDTH, 3), dtype=np.uint8)
        image[..., 0] = np.linspace(0, 255, WIDTH, dtype=np.uint8)[None, :]
        image[..., 1] = np.linspace(0, 255, HEIGHT, dtype=np.uint8)[:, None]
        image[..., 2] = 60 + 80 * camera
        a, b = q[2 * camera], q[2 * camera + 1]
        row, col = int((0.5 + 0.4 * np.tanh(a)) * (HEIGHT - 80)), int((0.5 + 0.4 * np.tanh(b)) * (WIDTH - 80))
        image[row : row + 80, col : col + 80] = 255
        return image


    @RobotConfig.register_subclass("fake_arm")
    @dataclass
    class FakeArmConfig(RobotConfig):
        log: str | None = None  # a JSON summary of the run, written at disconnect


    class FakeArm(Robot):
        config_class = FakeArmConfig
        name = "fake_arm"

        def __init__(self, config):
            super().__init__(config)
            self.config = config
            self.q = np.zeros(6)
            self.cameras = dict.fromkeys(CAMERAS)
            self._connected = False
            self.observations = self.actions = 0

        @property
        def observation_features(self):
            return {**dict.fromkeys(JOINTS, float), **{c: (HEIGHT, WIDTH, 3) for c in CAMERAS}}

        @property
        def action_features(self):
            return dict.fromkeys(JOINTS, float)

        @property
        def is_connected(self):
            return self._connected

        def connect(self, calibrate=True):
            self._connected = True

        @property
        def is_calibrated(self):
            return True

        def calibrate(self):
            pass

        def configure(self):
            pass

        def get_observation(self):
            self.observations += 1
            observation = {joint: float(value) for joint, value in zip(JOINTS, self.q)}
            return observation | {c: render(self.q, i) for i, c in enumerate(CAMERAS)}

        def send_action(self, action):
            target = np.array([float(action[joint]) for joint in JOINTS])
            self.q = self.q + np.clip(target - self.q, -0.2, 0.2)
            self.actions += 1
            return action

        def disconnect(self):
            self._connected = False
            if self.config.log:
                with open(self.config.log, "w") as f:
                    json.dump({"observations": self.observations, "actions": self.actions,
                               "image_shape": list(render(self.q, 0).shape)}, f)


    @TeleoperatorConfig.register_subclass("fake_leader")
    @dataclass
    class FakeLeaderConfig(TeleoperatorConfig):
        pass


    class FakeLeader(Teleoperator):
        """Joint targets along a smooth path."""

        config_class = FakeLeaderConfig
        name = "fake_leader"

        def __init__(self, config):
            super().__init__(config)
            self.t, self._connected = 0, False

        @property
        def action_features(self):
            return dict.fromkeys(JOINTS, float)

        @property
        def feedback_features(self):
            return {}

        @property
        def is_connected(self):
            return self._connected

        def connect(self, calibrate=True):
            self._connected = True

        @property
        def is_calibrated(self):
            return True

        def calibrate(self):
            pass

        def configure(self):
            pass

        def get_action(self):
            self.t += 1
            return {joint: float(np.sin(0.15 * self.t + i)) for i, joint in enumerate(JOINTS)}

        def send_feedback(self, feedback):
            pass

        def disconnect(self):
            self._connected = False
''')


def run(args, env, timeout=300):
    proc = subprocess.run([str(a) for a in args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """The fake_arm package, the environment that finds it, and the device flags."""
    root = tmp_path_factory.mktemp("arm")
    (root / "fake_arm").mkdir()
    (root / "fake_arm" / "__init__.py").write_text(FAKE_ARM)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled",
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    robot = ["--robot.type=fake_arm", "--robot.discover_packages_path=fake_arm", "--robot.id=sim",
             f"--robot.calibration_dir={root / 'calibration'}"]
    return root, env, robot


@pytest.fixture(scope="module")
def recorded(arm):
    """Two 3 s episodes at 10 Hz recorded by lerobot-record, cameras stored as mp4."""
    root, env, robot = arm
    data = root / "data"
    rc, log = run([BIN / "lerobot-record", *robot, "--teleop.type=fake_leader", "--teleop.id=sim",
                   f"--teleop.calibration_dir={root / 'calibration'}", "--dataset.repo_id=local/arm",
                   f"--dataset.root={data}", "--dataset.fps=10", "--dataset.single_task=reach",
                   "--dataset.num_episodes=2", "--dataset.episode_time_s=3", "--dataset.reset_time_s=0",
                   "--dataset.video=true", "--dataset.push_to_hub=false", "--play_sounds=false"], env)
    assert rc == 0, log[-3000:]
    return data


def train(data, env, out, *flags, priority="prop>vision"):
    return run([BIN / "lerobot-train", "--dataset.repo_id=local/arm", f"--dataset.root={data}",
                "--dataset.video_backend=pyav", "--policy.type=fdp", f"--policy.priority={priority}", *TINY,
                "--steps=4", "--batch_size=4", "--save_freq=4", "--log_freq=2", "--num_workers=1",
                "--wandb.enable=false", f"--output_dir={out}", *flags], env)


def test_record_video_train_base_and_residual_then_roll_out_at_480x640(arm, recorded):
    root, env, robot = arm
    info = json.loads((recorded / "meta" / "info.json").read_text())
    assert info["robot_type"] == "fake_arm" and info["total_episodes"] == 2
    for camera in CAMERAS:
        feature = info["features"][f"observation.images.{camera}"]
        assert feature["dtype"] == "video" and feature["shape"] == [480, 640, 3]
        assert list((recorded / "videos" / f"observation.images.{camera}").rglob("*.mp4"))
    assert info["features"]["observation.state"]["shape"] == [6] == info["features"]["action"]["shape"]

    # Base: proprioception only (the cameras are decoded, not read by the network).
    rc, log = train(recorded, env, root / "base", "--policy.phase=base")
    assert rc == 0, log[-3000:]
    assert "'video_backend': 'pyav'" in log and "Traceback" not in log
    # Residual: both cameras, read at the default bound of 96x96.
    base = root / "base" / "checkpoints" / "last"
    rc, log = train(recorded, env, root / "fdp", "--policy.phase=residual", f"--policy.base_path={base}")
    assert rc == 0, log[-3000:]
    assert "Traceback" not in log
    checkpoint = root / "fdp" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["resize_shape"] == [96, 96] and config["crop_ratio"] == 1.0
    for camera in CAMERAS:
        assert config["input_features"][f"observation.images.{camera}"]["shape"] == [3, 96, 96]
    with safe_open(str(checkpoint / "model.safetensors"), framework="pt") as weights:
        assert weights.get_slice("residual.tokenizer.embed.observation_images_front.weight").get_shape() == [
            32, 3, 96, 96
        ]

    check_training_and_inference_see_the_same_frames(recorded, checkpoint)

    # The trained policy on the simulated arm through lerobot-rollout, raw 480x640 frames in.
    summary = root / "rollout.json"
    rc, log = run([BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={checkpoint}", *robot,
                   f"--robot.log={summary}", "--fps=10", "--duration=4", "--task=reach",
                   "--return_to_initial_position=false", "--play_sounds=false"], env)
    assert rc == 0, log[-3000:]
    assert "Traceback" not in log
    ran = json.loads(summary.read_text())
    # The loop is LeRobot's and timed (10 Hz for 4 s, ~40 cycles alone, a few under a loaded CI):
    # assert that it closed more than once and that every observation it read produced an action
    # (the one extra observation is the rollout's setup read), not a throughput.
    assert ran["image_shape"] == [480, 640, 3]
    assert ran["actions"] >= 2 and ran["observations"] - ran["actions"] == 1, ran


def check_training_and_inference_see_the_same_frames(data: Path, checkpoint: Path) -> None:
    """A dataset frame as lerobot-train batches it (uint8 video frames, /255, preprocessor) and the
    same frame as lerobot-record/-rollout hand it to the policy (``predict_action`` on an HWC uint8
    camera image) reach the networks as the same 96x96 tensor."""
    from lerobot.common.control_utils import predict_action
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_fdp.policy.modeling_fdp import FDPPolicy

    policy = FDPPolicy.from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    seen = []
    policy.model.residual.tokenizer.register_forward_pre_hook(lambda module, args: seen.append(dict(args[0])))
    meta = LeRobotDataset("local/arm", root=data).meta
    dataset = LeRobotDataset("local/arm", root=data, delta_timestamps=resolve_delta_timestamps(policy.config, meta),
                             video_backend="pyav", return_uint8=True)
    item = dataset[5]
    keys = [f"observation.images.{camera}" for camera in CAMERAS]
    assert item[keys[0]].shape == (2, 3, 480, 640) and item[keys[0]].dtype == torch.uint8

    batch = {key: value.unsqueeze(0) for key, value in item.items() if isinstance(value, torch.Tensor)}
    for key in keys:  # what lerobot-train does to uint8 camera batches
        batch[key] = batch[key].to(torch.float32) / 255.0
    policy.train()
    policy.forward(preprocessor(batch))
    trained = seen.pop()

    policy.eval()
    policy.reset()
    observation = {key: item[key][-1].permute(1, 2, 0).numpy() for key in keys}  # the camera's HWC uint8 frame
    observation["observation.state"] = item["observation.state"][-1].numpy()
    action = predict_action(observation, policy, torch.device("cpu"), preprocessor, postprocessor, use_amp=False,
                            task="reach", robot_type="fake_arm")
    assert action.shape == (1, 6) and np.isfinite(action.numpy()).all()
    inferred = seen.pop()
    for key in keys:
        assert trained[key].shape == (1, 2, 3, 96, 96)
        torch.testing.assert_close(inferred[key][:, -1], trained[key][:, -1], rtol=0, atol=1e-6)


def test_a_base_trained_on_the_camera_free_view_serves_the_residual_on_the_full_data(arm, recorded):
    """LeRobot decodes every video key of a dataset it reads, also those a prop-only base never
    reads: the README's recipe trains the base on a view without the cameras, written by LeRobot's own
    lerobot-edit-dataset, and the residual on the full dataset over that base."""
    root, env, _ = arm
    view = root / "state_only"
    cameras = ",".join(f"observation.images.{camera}" for camera in CAMERAS)
    rc, log = run([BIN / "lerobot-edit-dataset", "--repo_id=local/arm", f"--root={recorded}",
                   "--new_repo_id=local/arm-state", f"--new_root={view}", "--operation.type=remove_feature",
                   f"--operation.feature_names=[{cameras}]"], env)
    assert rc == 0, log[-3000:]
    info = json.loads((view / "meta" / "info.json").read_text())
    assert not any(key.startswith("observation.images.") for key in info["features"])
    assert not (view / "videos").exists() or not list((view / "videos").rglob("*.mp4"))

    rc, log = train(view, env, root / "base_view", "--policy.phase=base", priority="prop")  # no camera to name
    assert rc == 0, log[-3000:]
    base = root / "base_view" / "checkpoints" / "last"
    rc, log = train(recorded, env, root / "fdp_view", "--policy.phase=residual", f"--policy.base_path={base}")
    assert rc == 0, log[-3000:]
    checkpoint = root / "fdp_view" / "checkpoints" / "last" / "pretrained_model"
    with (safe_open(str(base / "pretrained_model" / "model.safetensors"), framework="pt") as trained_base,
          safe_open(str(checkpoint / "model.safetensors"), framework="pt") as residual):
        names = list(trained_base.keys())
        assert names and all(torch.equal(trained_base.get_tensor(n), residual.get_tensor(n)) for n in names)
    config = json.loads((checkpoint / "config.json").read_text())
    assert set(config["input_features"]) == {"observation.state", *cameras.split(",")}
