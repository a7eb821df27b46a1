"""The LeRobot versions the version-specific parts admit: the data-path fixes and the eval seeds' wrapper apply where LeRobot's code they
replace is the code they were checked on (0.6.1, and main at 0.6.2, where neither bug is fixed), and stay
off where it changed; the async commands run on the versions they were checked on (``docs/lerobot-versions.md``)."""

from __future__ import annotations

import logging

import lerobot
import pytest
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.sampler import EpisodeAwareSampler

from lerobot_fdp import lerobot_version
from lerobot_fdp.datasets import delta_query, resume_epoch
from lerobot_fdp.deploy import policy_server, robot_client
from lerobot_fdp.deploy.checks import check_lerobot_version
from lerobot_fdp.policy import rollout_seeds


@pytest.mark.parametrize("program", [policy_server.PROGRAM, robot_client.PROGRAM])
def test_the_async_commands_admit_0_6_1_and_main_at_0_6_2_only(program):
    check_lerobot_version(program, "0.6.1")
    check_lerobot_version(program, "0.6.2")
    for other in ("0.6.0", "0.6.3", "0.7.0"):
        with pytest.raises(RuntimeError, match=rf"checked on LeRobot 0\.6\.1, 0\.6\.2 only, which {other} may not"):
            check_lerobot_version(program, other)


@pytest.mark.parametrize("version", ["0.6.1", "0.6.2"])
def test_the_fixes_apply_on_both_checked_versions(version, monkeypatch):
    monkeypatch.setattr(lerobot, "__version__", version)
    assert delta_query.install() and DatasetReader._query_hf_dataset is delta_query.query_hf_dataset
    assert resume_epoch.install() and EpisodeAwareSampler.set_epoch is resume_epoch.set_epoch
    from lerobot.scripts import lerobot_eval

    assert rollout_seeds.install() and lerobot_eval.rollout._fdp_wraps is not None


def test_the_checked_sources_are_the_installed_lerobots():
    """What was checked still holds for this LeRobot: its methods the fixes replace are the checked code.
    Fails on a LeRobot that changed them: read the change (did it fix huggingface/lerobot#4392 or #4692?),
    then add the new digest to ``CHECKED_SOURCES`` or leave the fix off there."""
    assert lerobot_version.changed_sources(delta_query.__name__, [delta_query._lerobot_query_hf_dataset]) == []
    originals = [EpisodeAwareSampler, resume_epoch.compute_sampler_state]
    assert lerobot_version.changed_sources(resume_epoch.__name__, originals) == []
    from lerobot.scripts import lerobot_eval

    rollout = getattr(lerobot_eval.rollout, "_fdp_wraps", lerobot_eval.rollout)
    assert lerobot_version.changed_sources(rollout_seeds.__name__, [rollout]) == []


def test_a_fix_stays_off_where_lerobot_changed_the_code_it_replaces(monkeypatch, caplog):
    """A LeRobot of a checked version whose ``_query_hf_dataset`` is not the checked code (e.g. fixed
    upstream) keeps its own method, with one warning naming it."""

    def _query_hf_dataset(self, query_indices):  # LeRobot's, changed
        return {}

    _query_hf_dataset.__module__ = DatasetReader.__module__
    _query_hf_dataset.__qualname__ = "DatasetReader._query_hf_dataset"
    monkeypatch.setattr(lerobot_version, "_warned", set())
    try:
        with monkeypatch.context() as changed, caplog.at_level(logging.WARNING, logger=lerobot_version.__name__):
            changed.setattr(delta_query, "_lerobot_query_hf_dataset", _query_hf_dataset)
            assert not delta_query.install() and not delta_query.install()
            assert DatasetReader._query_hf_dataset is _query_hf_dataset
        warnings = [r.getMessage() for r in caplog.records if r.name == lerobot_version.__name__]
        assert warnings == [
            "lerobot_fdp.datasets.delta_query replaces LeRobot's lerobot.datasets.dataset_reader.DatasetReader."
            f"_query_hf_dataset, whose code in LeRobot {lerobot.__version__} is not the code it was checked on "
            "(LeRobot may have fixed what it fixes): leaving LeRobot's own methods in place."
        ]
    finally:
        assert delta_query.install()  # LeRobot's own method back under the fix, as every FDP run has it


def test_the_source_tree_script_refuses_a_folder_without_lerobot_and_builds_into_an_ignored_folder(tmp_path):
    import subprocess
    from pathlib import Path

    root = Path(__file__).parents[1]
    script = root / "scripts" / "test_against_lerobot_source.sh"
    result = subprocess.run(["bash", str(script), str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "usage:" in result.stderr and "src/lerobot/" in result.stderr
    assert "build/lerobot-overlay/" in script.read_text()
    if not (root / ".git").exists():
        return  # not a checkout: nothing to commit by accident
    ignored = subprocess.run(["git", "check-ignore", "-q", "build/lerobot-overlay/0123/lerobot/__init__.py"], cwd=root)
    assert ignored.returncode == 0  # not committed by accident
