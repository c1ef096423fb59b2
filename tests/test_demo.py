"""``dreamsteer demo`` end to end on the tiny preset with a random bundle: the paired table and the video."""

from __future__ import annotations

import numpy as np
from PIL import Image

from dreamsteer_jax.bundle import save_random_bundle
from dreamsteer_jax.eval.demo import run_demo


def test_steering_demo_prints_the_paired_table_and_writes_the_video(tmp_path, capsys):
    bundle = tmp_path / "bundle"
    save_random_bundle(bundle, "tiny", seed=0)
    out = run_demo(preset="tiny", episodes=2, out=str(tmp_path / "demo"), checkpoints=str(bundle), max_steps=10)

    assert [r["method"] for r in out["rows"]] == ["policy", "full"]
    for row in out["rows"]:
        assert row["trials"] == 2 and 0 <= row["successes"] <= 2
        assert np.isfinite(row["mean_final_progress"])
    printed = capsys.readouterr().out
    assert "steered vs unsteered on heldout_ood (preset tiny, 2 paired episodes" in printed
    assert "| policy |" in printed and "| full |" in printed
    assert out["video"] == str(tmp_path / "demo" / "steering.gif")
    with Image.open(out["video"]) as gif:
        # one frame per steering step (10 control steps / execute_steps 5), the real view beside the
        # 13 candidates' grid; a GIF writer may merge identical consecutive frames
        assert 1 <= gif.n_frames <= 2
        assert gif.size[0] > gif.size[1]
