"""Results files (../shared/docs/results.md shape) and the commit they name."""

import json

from dreamsteer_jax.eval import report


def test_write_results_has_the_shared_shape(tmp_path):
    meta = report.run_meta("demo_table", "tiny", 3, wall_s=1.5, config={"trials": 2})
    rows = [{"method": "policy", "object": "phone", "trials": 2, "successes": 1, "rate": 0.5, "ci95": [0.09, 0.91]}]
    path = report.write_results("demo_table", rows, {"policy": 0.5}, meta, tmp_path)
    payload = json.loads(path.read_text())
    assert set(payload) == {"meta", "rows", "summary"}
    for key in ("name", "commit", "dirty", "device", "backend", "versions", "preset", "seed", "date", "command",
                "wall_s"):
        assert key in payload["meta"], key
    assert payload["meta"]["seed"] == 3 and payload["rows"] == rows
    md = (tmp_path / "demo_table.md").read_text()
    assert "| policy | phone | 2 | 1 | 0.5 | [0.090, 0.910] |" in md


def test_commit_is_read_once_and_the_environment_overrides_it(monkeypatch):
    first = report.source_version()
    monkeypatch.setenv("DREAMSTEER_COMMIT", "abc123")
    monkeypatch.setenv("DREAMSTEER_DIRTY", "1")
    assert report.source_version() == first  # pinned: a later checkout change does not leak in
    report.source_version.cache_clear()
    try:
        assert report.source_version() == ("abc123", True)
        assert report.run_meta("x", "tiny", 0)["commit"] == "abc123"
    finally:
        report.source_version.cache_clear()
