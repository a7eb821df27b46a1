"""Installing the plugin changes nothing for a LeRobot user who trains another policy: ``import lerobot_fdp``
(which LeRobot's CLIs do for every installed ``lerobot_policy_*``) sets no environment variable beyond those
the CLI's own LeRobot imports set before (``docs/lerobot-fixes.md``), imports no
simulator and leaves LeRobot's data path alone; only a run that trains an FDP policy gets the fixes of
``lerobot_fdp.datasets`` (``tests/test_delta_query.py``, ``tests/test_resume_epoch.py``, ``tests/test_resume.py``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_fdp.envs import mujoco_gl

TESTS = Path(__file__).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
ENV.pop("MUJOCO_GL", None)  # the plugin must not set it either

# What importing LeRobot's modules sets (cv2's, gymnasium's, lerobot.configs'): docs/lerobot-fixes.md.
LEROBOT_MODULES_SET = ("LD_LIBRARY_PATH", "QT_QPA_FONTDIR", "QT_QPA_PLATFORM_PLUGIN_PATH", "PYGAME_HIDE_SUPPORT_PROMPT",
                       "TORCHINDUCTOR_CACHE_DIR")

# What a CLI has imported when LeRobot's plugin discovery imports the plugin (lerobot-train's and
# lerobot-eval's modules set a few variables of their own: cv2's LD_LIBRARY_PATH, pygame's, torch's).
IMPORT_CHECK = """
import json, os, random, sys
import numpy, torch
import lerobot.scripts.lerobot_eval, lerobot.scripts.lerobot_train
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.sampler import EpisodeAwareSampler
environ, rng = dict(os.environ), (random.getstate(), numpy.random.get_state()[1].tolist(), torch.get_rng_state().tolist())
import lerobot_policy_fdp
print(json.dumps({
    "changed": sorted(k for k in set(environ) | set(os.environ) if environ.get(k) != os.environ.get(k)),
    "rng_unchanged": rng == (random.getstate(), numpy.random.get_state()[1].tolist(), torch.get_rng_state().tolist()),
    "simulators": sorted(m for m in ("mujoco", "metaworld", "gymnasium_robotics") if m in sys.modules),
    "methods": [DatasetReader._query_hf_dataset.__module__, EpisodeAwareSampler.set_epoch.__module__,
                EpisodeAwareSampler.load_state_dict.__module__],
    "fdp_registered": "fdp" in lerobot.configs.PreTrainedConfig.get_known_choices(),
    "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
}))
import lerobot_fdp.envs.rendering  # where the project's env types build MuJoCo: the renderer is chosen
print(json.dumps(os.environ.get("MUJOCO_GL")))
"""


@pytest.mark.slow  # a fresh interpreter each
@pytest.mark.parametrize("cli, added", [
    ("lerobot_rollout", []),
    ("lerobot_teleoperate", ["PYGAME_HIDE_SUPPORT_PROMPT"]),
    ("lerobot_calibrate", ["PYGAME_HIDE_SUPPORT_PROMPT", "TORCHINDUCTOR_CACHE_DIR"]),
])
def test_in_a_cli_the_plugin_adds_only_the_variables_of_the_lerobot_modules_it_registers_with(cli, added):
    """Every CLI that discovers plugins has imported cv2 (and its LD_LIBRARY_PATH / QT_QPA_* variables)
    before the plugin. A CLI that imports no gymnasium (``lerobot-teleoperate``) gets gymnasium's
    ``PYGAME_HIDE_SUPPORT_PROMPT`` from the plugin's ``lerobot.envs.configs``; one that imports no
    ``lerobot.configs`` either (``lerobot-calibrate``) also gets its ``TORCHINDUCTOR_CACHE_DIR``
    (``docs/lerobot-fixes.md``)."""
    code = (
        "import json, os\n"
        f"import lerobot.scripts.{cli}\n"
        "environ = dict(os.environ)\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "import sys; assert 'lerobot_policy_fdp' in sys.modules\n"
        "print(json.dumps(sorted(k for k in set(environ) | set(os.environ) if environ.get(k) != os.environ.get(k))))\n"
    )
    # A shell where none of the LeRobot modules has run yet (this test process may have set them all).
    shell = {k: v for k, v in ENV.items() if k not in LEROBOT_MODULES_SET}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=shell, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads(result.stdout.strip().splitlines()[-1]) == added


@pytest.mark.slow  # a fresh interpreter
def test_importing_the_plugin_changes_no_environment_variable_rng_or_lerobot_method():
    result = subprocess.run([sys.executable, "-c", IMPORT_CHECK], capture_output=True, text=True, env=ENV,
                            timeout=180, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    *_, seen, renderer = (json.loads(line) for line in result.stdout.strip().splitlines())
    assert seen == {
        "changed": [],
        "rng_unchanged": True,
        "simulators": [],
        "methods": ["lerobot.datasets.dataset_reader", "lerobot.datasets.sampler", "lerobot.datasets.sampler"],
        "fdp_registered": True,
        "MUJOCO_GL": None,
    }
    assert renderer == "egl"  # this Linux host loads libEGL (tests/test_plugin_hygiene.py's unit tests: the rules)


@pytest.fixture
def no_renderer_chosen(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)  # restored after the test
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(mujoco_gl.ctypes, "CDLL", lambda name: name)  # libEGL loads


def test_the_renderer_is_egl_on_linux_with_libegl(no_renderer_chosen):
    assert mujoco_gl.choose_mujoco_gl() == "egl" and os.environ["MUJOCO_GL"] == "egl"


def test_a_renderer_the_user_chose_is_kept(no_renderer_chosen, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert mujoco_gl.choose_mujoco_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"


def test_the_renderer_is_osmesa_on_linux_without_libegl(no_renderer_chosen, monkeypatch):
    def osmesa_only(name):
        if not name.startswith("libOSMesa"):
            raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setattr(mujoco_gl.ctypes, "CDLL", osmesa_only)
    assert mujoco_gl.choose_mujoco_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"


@pytest.mark.parametrize("host", ["darwin", "win32", "linux without libEGL or libOSMesa", "mujoco already imported"])
def test_mujocos_default_is_left_elsewhere(no_renderer_chosen, monkeypatch, host):
    if host == "linux without libEGL or libOSMesa":
        def no_gl(name):
            raise OSError(f"{name}: cannot open shared object file")

        monkeypatch.setattr(mujoco_gl.ctypes, "CDLL", no_gl)
    elif host == "mujoco already imported":
        monkeypatch.setitem(sys.modules, "mujoco", object())
    else:
        monkeypatch.setattr(sys, "platform", host)
    assert mujoco_gl.choose_mujoco_gl() is None and "MUJOCO_GL" not in os.environ


def test_the_shell_scripts_get_the_choice_from_the_module_without_importing_the_package():
    """``./demo.sh`` and ``./test.sh`` export what ``python -P lerobot_fdp/envs/mujoco_gl.py`` prints: the
    host's backend when MUJOCO_GL is unset (EGL on this Linux host), the user's when set."""
    script = Path(mujoco_gl.__file__)
    env = {key: value for key, value in ENV.items() if key != "MUJOCO_GL"}
    for user_choice, printed in ((None, "egl"), ("glfw", "glfw")):
        run_env = env if user_choice is None else {**env, "MUJOCO_GL": user_choice}
        result = subprocess.run([sys.executable, "-P", "-X", "importtime", str(script)], capture_output=True,
                                text=True, env=run_env, timeout=60, check=True)
        assert result.stdout == printed + "\n"
        assert "lerobot_fdp" not in result.stderr and "torch" not in result.stderr  # no package import
    root = TESTS.parent
    for shell_script in ("demo.sh", "test.sh"):
        text = (root / shell_script).read_text()
        assert "lerobot_fdp/envs/mujoco_gl.py" in text and "MUJOCO_GL:-egl" not in text, shell_script


def write_state_dataset(root: Path) -> Path:
    """2 episodes of 8 frames: state, env-state and action of 2 dims."""
    from lerobot.datasets import LeRobotDataset

    vector = {"dtype": "float32", "shape": (2,), "names": None}
    features = {"observation.state": vector, "observation.environment_state": vector, "action": vector}
    dataset = LeRobotDataset.create("local/hygiene", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _ in range(8):
            dataset.add_frame({key: rng.standard_normal(2).astype(np.float32) for key in features} | {"task": "t"})
        dataset.save_episode()
    dataset.finalize()
    return root


# LeRobot's diffusion policy, tiny: 8 - 4 - 2 + 1 = 3 last frames of an episode are not sampled, so an
# epoch is 2 x 5 = 10 frames, 3 batches of 4. Step 4 is inside epoch 1, where a resumed run's order
# depends on the sampler's epoch bookkeeping (lerobot_fdp.datasets.resume_epoch changes it for FDP runs).
STEPS, SAVED_AT = 8, 4
DIFFUSION = [
    "--policy.type=diffusion", "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.horizon=8",
    "--policy.n_action_steps=4", "--policy.drop_n_last_frames=3", "--policy.down_dims=[16,32]",
    "--policy.kernel_size=3", "--policy.n_groups=4", "--policy.diffusion_step_embed_dim=16",
    "--policy.num_train_timesteps=10",
]


def record(dataset: Path, run: Path, hide_plugin: bool) -> subprocess.Popen:
    """An uninterrupted 8-step run (checkpoints at 4 and 8), then the same run resumed from step 4, in one
    process (tests/train_recorder.py)."""
    checkpoint = run / "train" / "checkpoints" / f"{SAVED_AT:06d}" / "pretrained_model" / "train_config.json"
    first = ["--dataset.repo_id=local/hygiene", f"--dataset.root={dataset}", *DIFFUSION, f"--steps={STEPS}",
             "--batch_size=4", f"--save_freq={SAVED_AT}", "--log_freq=100", "--num_workers=0", "--seed=3",
             "--wandb.enable=false", f"--output_dir={run / 'train'}"]
    resumed = [f"--config_path={checkpoint}", "--resume=true", f"--output_dir={run / 'train'}"]
    command = [sys.executable, str(TESTS / "train_recorder.py"), str(run / "record.json"),
               *(["--hide-plugin"] if hide_plugin else []), "--", *first, "--next-run", *resumed]
    run.mkdir()
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)


@pytest.mark.slow  # two lerobot-train processes
def test_a_diffusion_run_sees_the_same_batches_and_resumed_order_with_and_without_the_plugin(tmp_path):
    dataset = write_state_dataset(tmp_path / "data")
    processes = {hidden: record(dataset, tmp_path / f"hidden_{hidden}", hidden) for hidden in (False, True)}
    records = {}
    for hidden, process in processes.items():
        try:
            log, _ = process.communicate(timeout=240)
        finally:
            process.kill()
        assert process.returncode == 0, log[-3000:]
        records[hidden] = json.loads((tmp_path / f"hidden_{hidden}" / "record.json").read_text())
    installed, hidden = records[False], records[True]
    assert installed["plugin_imported"] and not hidden["plugin_imported"]  # discovery did import it
    for record_ in (installed, hidden):
        assert [len(run["batches"]) for run in record_["runs"]] == [STEPS, STEPS - SAVED_AT]
        for run in record_["runs"]:
            assert (run["query"], run["set_epoch"], run["load_state_dict"]) == (
                "lerobot.datasets.dataset_reader", "lerobot.datasets.sampler", "lerobot.datasets.sampler")
        assert not record_["mujoco_imported"] and record_["MUJOCO_GL"] is None
    assert installed["runs"] == hidden["runs"]  # the same batches, bit for bit, and the same resumed order
    uninterrupted, resumed = (run["batches"] for run in hidden["runs"])
    # The test can tell the orders apart: LeRobot 0.6.1 resumes inside epoch 1 with epoch 0's order.
    assert [b["index"] for b in resumed] != [b["index"] for b in uninterrupted[SAVED_AT:]]
    assert [len(b["index"]) for b in uninterrupted] == [4, 4, 2] * 2 + [4, 4]
    shutil.rmtree(tmp_path / "hidden_False" / "train")  # checkpoints: keep the tmp folder small
