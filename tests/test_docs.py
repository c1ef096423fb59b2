"""The documentation generators run: API pages from the docstrings, the data-flow figure."""

import importlib.util
from pathlib import Path

DOCS = Path(__file__).parent.parent / "docs"


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_pages_generate(tmp_path):
    make_api = _load(DOCS / "make_api.py")
    assert make_api.main(["--out", str(tmp_path)]) == 0
    pages = {p.name for p in tmp_path.glob("*.md")}
    for mod in make_api.module_names():
        assert make_api.page_name(mod) + ".md" in pages, mod
    index = (tmp_path / "index.md").read_text()
    assert "[`dreamsteer_jax.steer.pipeline`](steer.pipeline.md)" in index
    pipeline = (tmp_path / "steer.pipeline.md").read_text()
    assert "### `make_steer`" in pipeline and "make_steer(system: SteerSystem, cfg: SteerConfig)" in pipeline
    assert "| `max_samples` | `int` | `5` |" in pipeline  # dataclass fields with defaults
    # a module may need an optional extra (torch, ...); any other import failure is a bug
    broken = [ln for ln in index.splitlines() if "could not import" in ln
              and not ("ModuleNotFoundError" in ln and "No module named 'dreamsteer_jax" not in ln)]
    assert not broken, f"modules failed to import while generating the API pages: {broken}"
    assert make_api.main(["--out", str(tmp_path), "--check"]) == 0  # deterministic: a rerun matches


def test_docstring_rendering():
    make_api = _load(DOCS / "make_api.py")
    text = make_api.render_docstring("Summary with <tag> and `<code>`.\n\nArgs:\n  x: one.\n  y: two.\n")
    assert "&lt;tag>" in text and "`<code>`" in text
    assert "```text\nArgs:\n  x: one.\n  y: two.\n```" in text


def test_dataflow_figure_draws(tmp_path):
    figure = _load(DOCS / "figures" / "make_dataflow.py")
    out = figure.draw("sim", tmp_path / "dataflow.png")
    assert out.stat().st_size > 10_000
    s = figure.shapes("sim")
    assert s["C"] == s["K"] + s["NP"]
