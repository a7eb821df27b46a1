"""The package's shape: what importing it registers, its import graph, and what the library may not do."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "lerobot_fdp"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in PACKAGE.rglob("*.py")}


def imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from`` statement in ``path`` imports, at any depth (so imports
    inside functions count too). ``from package import module`` imports the module."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                found.add(submodule if submodule in MODULES else node.module)
    return found


def internal_import_graph() -> dict[str, set[str]]:
    return {name: imported_modules(path) & set(MODULES) - {name} for name, path in MODULES.items()}


@pytest.mark.slow  # a fresh interpreter
def test_importing_the_package_registers_policy_envs_robot_and_teleoperators():
    code = (
        "import lerobot_policy_fdp\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.robots import RobotConfig\n"
        "from lerobot.teleoperators import TeleoperatorConfig\n"
        "print(PreTrainedConfig.get_choice_class('fdp').__module__)\n"
        "print(sorted({'adroit', 'fdp_metaworld'} & set(EnvConfig.get_known_choices())))\n"
        "print(RobotConfig.get_choice_class('fr3').__name__)\n"
        "print(sorted(c for c in TeleoperatorConfig.get_known_choices() if c.startswith('fr3')))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split("\n")[:4] == [
        "lerobot_fdp.policy.configuration_fdp",
        "['adroit', 'fdp_metaworld']",
        "FR3Config",
        "['fr3_keyboard', 'fr3_spacemouse']",
    ]


def test_the_library_has_no_import_cycle():
    graph = internal_import_graph()
    assert "lerobot_fdp.policy.configuration_fdp" in graph["lerobot_fdp.policy.processor_fdp"]  # the graph is real
    state: dict[str, str] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = "open"
        for target in sorted(graph[name]):
            if state.get(target) == "open":
                pytest.fail("import cycle: " + " -> ".join([*path[path.index(target) :], target]))
            if target not in state:
                visit(target, [*path, target])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_the_base_checkpoint_module_does_not_import_the_config():
    """configuration_fdp imports base_checkpoint; the other way round would be a cycle."""
    graph = internal_import_graph()
    assert "lerobot_fdp.policy.base_checkpoint" in graph["lerobot_fdp.policy.configuration_fdp"]
    assert not {"lerobot_fdp.policy.configuration_fdp", "lerobot_fdp.policy"} & graph["lerobot_fdp.policy.base_checkpoint"]


# The one library module that starts processes: the priority search drives lerobot-train and lerobot-eval.
# robots/safety.py handles no process: its sigint_deferred holds a Ctrl-C back until the command under way
# is checked, sent and counted (the robot's and the guard's counts then agree), then delivers it.
PROCESS_RUNNERS = {"subprocess": ["search/runs.py"], "signal": ["robots/safety.py", "search/runs.py"]}


@pytest.mark.parametrize("module", ["subprocess", "fcntl", "signal", "multiprocessing"])
def test_the_library_spawns_no_process_and_takes_no_file_lock(module):
    """Process management and file locks belong to the benchmark runner (``benchmarks/``) and to the
    priority search's runs module, nowhere else."""
    offenders = sorted(str(path.relative_to(PACKAGE)) for path in PACKAGE.rglob("*.py") if module in imported_modules(path))
    assert offenders == PROCESS_RUNNERS.get(module, []), offenders


def test_fdp_config_documents_each_of_its_fields():
    import re
    from dataclasses import fields

    from lerobot.configs import PreTrainedConfig

    from lerobot_fdp.policy import FDPConfig

    every = {f.name for f in fields(FDPConfig)}
    own = every - {f.name for f in fields(PreTrainedConfig)}  # PreTrainedConfig documents the rest
    args = FDPConfig.__doc__.split("Args:")[1]
    documented = set(re.findall(r"^ {8}(\w+):", args, flags=re.MULTILINE))
    assert own <= documented, sorted(own - documented)
    assert documented <= every, sorted(documented - every)


def test_base_defaults_cover_every_base_defined_field_but_the_crop():
    from lerobot_fdp.policy.base_checkpoint import BASE_DEFINED_FIELDS
    from lerobot_fdp.policy.configuration_fdp import BASE_DEFAULTS

    assert set(BASE_DEFINED_FIELDS) == {*BASE_DEFAULTS, "crop_shape"}  # crop_shape's base default is None: no crop


@pytest.mark.slow  # a subprocess
def test_no_module_uses_an_undefined_or_unused_name():
    """Pyflakes' rules (ruff's ``F``) over every Python file: an undefined name fails only when its line
    runs (``benchmarks/experiments/evidence.py`` once printed its final table with functions moved to another module)."""
    root = PACKAGE.parent
    folders = ["lerobot_fdp", "lerobot_policy_fdp", "benchmarks", "examples", "tests"]
    result = subprocess.run([sys.executable, "-m", "ruff", "check", "--select", "F", "--no-cache", *folders],
                            cwd=root, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-1000:]
