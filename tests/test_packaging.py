"""Packaging: the plugin imports without the simulators, the env types name the `sim` extra when they are
missing, and ``scripts/check_install_keeps_env.py`` catches an install that would change a version."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]

# A fresh interpreter in which the simulator packages cannot be imported, as in an environment
# that installed the plugin without its `sim` extra.
BLOCK_SIMULATORS = """
import importlib.abc, sys
class Missing(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"mujoco", "metaworld", "gymnasium_robotics"}:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Missing())
"""


def load_check_script():
    path = ROOT / "scripts/check_install_keeps_env.py"
    spec = importlib.util.spec_from_file_location("check_install_keeps_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_simulators_are_an_extra_not_a_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {dep.split("[")[0].split(">")[0].split("<")[0].split("=")[0].strip() for dep in project["dependencies"]}
    assert not names & {"metaworld", "gymnasium-robotics", "mujoco"}
    sim = {dep.split(">")[0].split("=")[0] for dep in project["optional-dependencies"]["sim"]}
    assert sim == {"metaworld", "gymnasium-robotics", "mujoco"}
    assert "lerobot_policy_fdp[sim]" in project["optional-dependencies"]["test"]
    # No hard pin of LeRobot's stack: a range each, so that installing the plugin keeps the user's.
    for dep in project["dependencies"]:
        assert "==" not in dep, dep


@pytest.mark.slow  # a fresh interpreter
def test_without_the_simulators_the_plugin_imports_and_the_env_types_name_the_extra():
    code = BLOCK_SIMULATORS + (
        "import lerobot_fdp\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert not {'mujoco', 'metaworld', 'gymnasium_robotics'} & set(sys.modules)\n"
        "for env_type in ('fdp_metaworld', 'adroit'):\n"
        "    try:\n"
        "        EnvConfig.get_choice_class(env_type)().create_envs(1)\n"
        "    except ImportError as err:\n"
        "        print(err)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines() == [
        f"--env.type={env_type} needs the simulator package 'mujoco', which is not installed: "
        "install the plugin's `sim` extra, `pip install 'lerobot_policy_fdp[sim]'`"
        for env_type in ("fdp_metaworld", "adroit")
    ]


def test_check_install_fails_on_a_version_change_only(tmp_path, monkeypatch, capsys):
    check = load_check_script()
    installed = {"torch": "2.11.0", "numpy": "2.2.6", "huggingface-hub": "1.33.0"}
    monkeypatch.setattr(check, "installed_versions", lambda python: dict(installed))

    def run(plan: dict[str, str]) -> int:
        report = {"install": [{"metadata": {"name": name, "version": v}} for name, v in plan.items()]}
        (tmp_path / "report.json").write_text(json.dumps(report))
        return check.main(["--report", str(tmp_path / "report.json")])

    # New packages and reinstalls at the installed version are fine.
    assert run({"lerobot_policy_fdp": "0.1.0", "diffusers": "0.43.0", "Huggingface_Hub": "1.33.0"}) == 0
    assert "no installed package changes version" in capsys.readouterr().out
    # A different version of an installed package fails, whichever way it goes.
    assert run({"lerobot_policy_fdp": "0.1.0", "numpy": "2.2.5", "torch": "2.12.0"}) == 1
    out = capsys.readouterr().out
    assert "CHANGED numpy: 2.2.6 -> 2.2.5" in out and "CHANGED torch: 2.11.0 -> 2.12.0" in out
