"""The jupytext notebooks execute top to bottom (tiny preset, short episodes)."""

import runpy
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("DREAMSTEER_PRESET", "tiny")
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_STEPS", "12")
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_TASKS", "policy_train")  # one scene: one env compile
    monkeypatch.setenv("MPLBACKEND", "Agg")
    runpy.run_path(str(path), run_name="__main__")
    assert any(tmp_path.iterdir()), f"{path.name} wrote no figures or videos"
