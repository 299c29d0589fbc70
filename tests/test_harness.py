"""The scripts' frame: every run plans from a cache of its own unless told to share one."""

import os
from pathlib import Path

from mi_opacorr import harness, planner


def test_a_run_plans_in_a_new_empty_cache_unless_one_is_named(monkeypatch, tmp_path):
    monkeypatch.delenv(planner.CACHE_DIR_VARIABLE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "user"))
    assert harness.own_plan_cache() == "fresh (this run's own)"
    own = planner.cache_dir()
    assert own.is_dir() and not any(own.iterdir())
    assert not own.is_relative_to(tmp_path / "user")
    named = tmp_path / "shared-plans"
    monkeypatch.setenv(planner.CACHE_DIR_VARIABLE, str(named))
    assert harness.own_plan_cache() == str(named) and planner.cache_dir() == named


def test_a_plan_cache_folder_is_new_for_the_block_and_restores_the_runs(monkeypatch, tmp_path):
    monkeypatch.setenv(planner.CACHE_DIR_VARIABLE, str(tmp_path))
    with harness.plan_cache_folder() as folder:
        assert planner.cache_dir() == Path(folder) != tmp_path
        assert not any(Path(folder).iterdir())
    assert planner.cache_dir() == tmp_path and not Path(folder).exists()
    monkeypatch.delenv(planner.CACHE_DIR_VARIABLE)
    with harness.plan_cache_folder():
        pass
    assert planner.CACHE_DIR_VARIABLE not in os.environ
