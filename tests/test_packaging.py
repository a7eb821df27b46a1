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
from packaging.requirements import Requirement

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


def self_extras(requirements: list[str]) -> set[str]:
    """The plugin's own extras a list of requirements pulls in (``lerobot_policy_fdp[sim,async]``)."""
    return {extra for req in map(Requirement, requirements) if req.name == "lerobot_policy_fdp" for extra in req.extras}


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
    assert "sim" in self_extras(project["optional-dependencies"]["test"])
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


# The plugin's extras for users and the LeRobot 0.6.1 extra each mirrors (`async`: LeRobot's grpcio-dep).
LEROBOT_EXTRA = {"pusht": "pusht", "aloha": "aloha", "async": "grpcio-dep"}


def test_the_users_extras_state_lerobots_ranges_not_versions():
    """Installing `[sim]`, `[async]`, `[pusht]` or `[aloha]` into a LeRobot environment must not pin what LeRobot
    gives a range for; the exact versions tested live in constraints.txt, which pins all of them."""
    from importlib.metadata import requires

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    lerobot = [Requirement(r) for r in requires("lerobot")]
    core = {r.name: r.specifier for r in lerobot if r.marker is None}
    sim = {r.name: r.specifier for r in map(Requirement, extras["sim"])}
    for ours, theirs in LEROBOT_EXTRA.items():
        wanted = {r.name: r.specifier for r in lerobot if r.marker is not None and r.marker.evaluate({"extra": theirs})}
        assert {r.name for r in map(Requirement, extras[ours])} >= set(wanted) - {"lerobot"}
        for req in map(Requirement, extras[ours]):
            assert "==" not in str(req.specifier), f"[{ours}] pins {req}"
            # LeRobot's range, or sim's for mujoco; opencv-python, the other cv2, held to LeRobot's range for cv2.
            expected = {**sim, **wanted, "opencv-python": core["opencv-python-headless"]}
            assert req.specifier == expected[req.name], (ours, str(req))
    for req in map(Requirement, extras["sim"]):
        assert "==" not in str(req.specifier), f"[sim] pins {req}"
    assert self_extras(extras["test"]) == {"sim", "async", "pusht", "aloha", "fr3"}
    constraints = (ROOT / "constraints.txt").read_text().splitlines()
    pinned = {Requirement(line).name.lower().replace("_", "-") for line in constraints if line and line[0] != "#"}
    for extra in ("sim", "async", "pusht", "aloha", "fr3", "test"):
        for req in map(Requirement, extras[extra]):
            name = req.name.lower().replace("_", "-")
            assert name == "lerobot-policy-fdp" or name in pinned, f"constraints.txt lacks {req.name}"


def test_every_console_script_of_the_wheel_resolves():
    """[project.scripts] (what a wheel's entry_points.txt lists) names a callable `main` in a module that imports."""
    import importlib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"lerobot-fdp-record", "lerobot-fdp-inspect", "lerobot-fdp-search",
                            "lerobot-fdp-policy-server", "lerobot-fdp-robot-client"}
    for name, target in scripts.items():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function)), name


FAKE_PYTHON = """#!/bin/sh
echo "$*" >> "$(dirname "$0")/../calls.log"
[ "$1" = -c ] && exit 1  # the torchcodec probe: not installed
exit 0
"""


def test_ensure_venv_installs_the_extras_asked_and_the_test_venv_serves_the_demo(tmp_path):
    """`./demo.sh` asks `sim` (installs on macOS and ARM Linux), `./test.sh` `test`; a venv installed with
    `test` serves the demo as it is, and a `sim` venv is completed for the tests."""
    (tmp_path / "scripts").mkdir()
    for name in ("scripts/ensure_venv.sh", "pyproject.toml", "constraints.txt"):
        (tmp_path / name).write_text((ROOT / name).read_text())
    (tmp_path / ".venv/bin").mkdir(parents=True)
    (tmp_path / ".venv/bin/python").write_text(FAKE_PYTHON)
    (tmp_path / ".venv/bin/python").chmod(0o755)
    log = tmp_path / ".venv/calls.log"

    def ensure(*extras: str) -> list[str]:
        log.write_text("")
        result = subprocess.run(["bash", str(tmp_path / "scripts/ensure_venv.sh"), *extras], capture_output=True,
                                text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == str(tmp_path / ".venv/bin/python")
        return [line for line in log.read_text().splitlines() if line.startswith("-m pip install -q -e")]

    assert ensure("sim") == ['-m pip install -q -e .[sim] -c constraints.txt']
    assert ensure("sim") == []
    assert ensure() == ['-m pip install -q -e .[test] -c constraints.txt']
    assert ensure("sim") == [] and ensure() == []
    bad = subprocess.run(["bash", str(tmp_path / "scripts/ensure_venv.sh"), "fr"], capture_output=True, text=True)
    assert bad.returncode == 2 and "EXTRAS is 'test' or 'sim'" in bad.stderr


@pytest.mark.slow  # builds the wheel (pip, setuptools from this environment, no network)
def test_the_wheel_holds_every_module_and_the_console_scripts(tmp_path):
    """What `python -m build --wheel` gives a user: every file of the two packages, the console scripts of
    [project.scripts], and extras without exact pins for LeRobot's packages."""
    import zipfile

    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True,
                           check=True, timeout=60).stdout.split()
    source = tmp_path / "src"
    for name in files:
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            (source / name).write_bytes((ROOT / name).read_bytes())
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                             "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("lerobot_policy_fdp-*-py3-none-any.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        info = next(name.split("/")[0] for name in names if name.endswith(".dist-info/METADATA"))
        entry_points = archive.read(f"{info}/entry_points.txt").decode()
        metadata = archive.read(f"{info}/METADATA").decode()
    packaged = [name for name in files if name.startswith(("lerobot_fdp/", "lerobot_policy_fdp/"))
                and (ROOT / name).is_file()]
    assert packaged and not [name for name in packaged if name not in names]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert sorted(line for line in entry_points.splitlines() if " = " in line) == sorted(
        f"{name} = {target}" for name, target in scripts.items())
    for extra in ("sim", "async", "pusht", "aloha"):
        requirements = [line.split(";")[0] for line in metadata.splitlines() if f'extra == "{extra}"' in line]
        assert requirements and not [req for req in requirements if "==" in req], requirements
