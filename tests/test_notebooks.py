"""The jupytext notebooks execute top to bottom (tiny preset with random weights, short episodes).

Each notebook reads its sizes from environment variables (``DREAMSTEER_PRESET``,
``DREAMSTEER_NOTEBOOK_*``); the values below keep every notebook to one or two compiled programs.
"""

import runpy
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))
# Files each notebook must write (a notebook not listed must write at least one file).
EXPECTED = {
    "02_world_model.py": ("imagined_vs_real.png", "latent_mse.png"),
    "03_steering.py": ("steering_step.png", "steering_scores.png", "steering_episode.gif", "episodes.png"),
}


# 02 and 03 each compile the world model's imagination (and 03 a closed-loop episode) for minutes on a
# cold CPU cache: opt-in (DREAMSTEER_SLOW_TESTS=1); 01 always runs, in test_expert's xdist group
# (--dist loadgroup): both reset and step the policy_train scene.
MARKS = {
    "01_scene.py": pytest.mark.xdist_group("policy_train_scene"),
    "02_world_model.py": pytest.mark.slow,
    "03_steering.py": pytest.mark.slow,
}


@pytest.mark.parametrize("path", [pytest.param(p, marks=MARKS.get(p.name, ())) for p in NOTEBOOKS],
                         ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("DREAMSTEER_PRESET", "tiny")
    monkeypatch.delenv("DREAMSTEER_CHECKPOINTS", raising=False)  # tiny: random weights, never a bundle
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_STEPS", "12")  # 01: expert steps; 03: 2 steering steps
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_TASKS", "policy_train")  # 01: one scene, one env compile
    monkeypatch.setenv("DREAMSTEER_NOTEBOOK_ADVANCE", "0")  # 02: imagine from the initial state
    monkeypatch.setenv("MPLBACKEND", "Agg")
    runpy.run_path(str(path), run_name="__main__")
    written = {p.name for p in tmp_path.iterdir()}
    assert written, f"{path.name} wrote no figures or videos"
    missing = [f for f in EXPECTED.get(path.name, ()) if f not in written]
    assert not missing, f"{path.name} did not write {missing} (wrote {sorted(written)})"
