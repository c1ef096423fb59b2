"""LeRobot v2 folders -> our shards: a tiny synthetic dataset written in that layout (parquet
when pyarrow is installed, and the npz variant always), converted, then read back with
``data.loader.WindowLoader``."""

from __future__ import annotations

import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dreamsteer_jax.data import lerobot as lr
from dreamsteer_jax.data.loader import WindowLoader
from dreamsteer_jax.data.shards import read_manifest
from dreamsteer_jax.sim import kinematics as kin
from dreamsteer_jax.types import VIEWS

HAVE_ARROW = importlib.util.find_spec("pyarrow") is not None
FPS, LENGTHS, TASKS = 20, (9, 12, 7), ("put the red cube in the bowl", "open the drawer")
H, W = 20, 24  # source frames (not square: centre-cropped)


def synthetic_episode(i: int, n: int) -> dict[str, np.ndarray]:
    """Per-frame columns of one episode: a smooth joint motion around the home pose, the
    gripper closing halfway through, two cameras whose colour encodes (episode, frame)."""
    rng = np.random.default_rng(i)
    t = np.arange(n) / FPS
    q = kin.Q_HOME[None] + 0.15 * np.sin(t[:, None] * (1 + rng.random(7)) + rng.random(7))
    closure = (np.arange(n) >= n // 2).astype(np.float32)[:, None]
    state = np.concatenate([q, closure], axis=1).astype(np.float32)
    action = np.concatenate([np.roll(q, -1, axis=0), closure], axis=1).astype(np.float32)
    front = np.zeros((n, H, W, 3), np.uint8)
    front[..., 0] = 40 * i
    front[..., 1] = (np.arange(n) * 10)[:, None, None]
    front[:, :, : (W - H) // 2] = 255  # cropped away
    wrist = np.full((n, H, W, 3), 200 - 10 * i, np.uint8)
    return {
        "observation.state": state, "action": action, "observation.images.front": front,
        "observation.images.wrist": wrist, "timestamp": t.astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64), "episode_index": np.full(n, i, np.int64),
        "task_index": np.full(n, i % 2, np.int64),
    }


def write_dataset(root: Path, fmt: str, version: str = "v2.1") -> Path:
    """A LeRobot-layout folder with episodes in ``fmt`` ('parquet' or 'npz')."""
    (root / "meta").mkdir(parents=True)
    img = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
    info = {
        "codebase_version": version, "robot_type": "panda", "fps": FPS, "chunks_size": 1000,
        "total_episodes": len(LENGTHS), "total_frames": sum(LENGTHS), "total_tasks": len(TASKS),
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}." + fmt,
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [8], "names": None},
            "action": {"dtype": "float32", "shape": [8], "names": None},
            "observation.images.front": img, "observation.images.wrist": img,
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": k, "task": t}) + "\n"
                                                       for k, t in enumerate(TASKS)))
    (root / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, "tasks": [TASKS[i % 2]], "length": n}) + "\n" for i, n in enumerate(LENGTHS)))
    data = root / "data" / "chunk-000"
    data.mkdir(parents=True)
    for i, n in enumerate(LENGTHS):
        cols = synthetic_episode(i, n)
        path = data / f"episode_{i:06d}.{fmt}"
        if fmt == "npz":
            np.savez(path, **cols)
            continue
        import pyarrow as pa
        import pyarrow.parquet as pq

        def png(frame):
            buf = io.BytesIO()
            Image.fromarray(frame).save(buf, format="PNG")
            return {"bytes": buf.getvalue(), "path": None}

        table = {}
        for k, v in cols.items():
            if k.startswith("observation.images"):
                table[k] = pa.array([png(f) for f in v], pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            elif v.ndim == 2:
                table[k] = pa.array(list(v), pa.list_(pa.float32(), v.shape[1]))
            else:
                table[k] = pa.array(v)
        table["index"] = pa.array(np.arange(n, dtype=np.int64) + sum(LENGTHS[:i]))
        pq.write_table(pa.table(table), path)
    return root


FIELD_MAP = lr.FieldMap(views={"left": "observation.images.front", "wrist": "observation.images.wrist"})


def convert(tmp_path: Path, fmt: str, **kw) -> tuple[Path, dict]:
    src = write_dataset(tmp_path / f"src_{fmt}", fmt)
    out = tmp_path / f"out_{fmt}"
    manifest = lr.convert_lerobot(src, out, FIELD_MAP, image_size=16, shard_episodes=2, **kw)
    return out, manifest


FORMATS = ["npz", pytest.param("parquet", marks=pytest.mark.skipif(not HAVE_ARROW, reason="needs pyarrow"))]


@pytest.mark.parametrize("fmt", FORMATS)
def test_convert_and_read_back(tmp_path, fmt):
    out, manifest = convert(tmp_path, fmt)
    assert manifest["episodes"] == 3 and [s["episodes"] for s in manifest["shards"]] == [2, 1]
    cfg = manifest["config"]
    assert cfg["source"] == "lerobot" and cfg["stride"] == 2 and cfg["control_dt"] == pytest.approx(0.1)
    assert "progress" in cfg["defaults"] and "actions (from ee poses)" in cfg["defaults"]

    loader = WindowLoader(out, window=4, batch_size=5, seed=0)
    b = loader.batch(0)
    want = {"images": ((5, 4, 3, 16, 16, 3), np.uint8), "view_mask": ((5, 4, 3), np.bool_),
            "joint_pos": ((5, 4, 7), np.float32), "ee_pos": ((5, 4, 3), np.float32),
            "ee_quat": ((5, 4, 4), np.float32), "gripper_width": ((5, 4, 1), np.float32),
            "actions": ((5, 4, 7), np.float32), "joint_targets": ((5, 4, 8), np.float32),
            "progress": ((5, 4), np.float32), "success": ((5, 4), np.bool_), "valid": ((5, 4), np.bool_),
            "object_id": ((5,), np.int32)}
    for k, (shape, dtype) in want.items():
        assert b[k].shape == shape and b[k].dtype == dtype, k
    assert b["instruction"].shape == (5,) and set(b["instruction"]) <= set(TASKS)

    # episode 1 (12 frames at 20 Hz -> 6 steps at 10 Hz), field by field
    assert [m["episode_index"] for m in loader.meta] == [0, 1, 2]
    ep = loader.episode(1)
    src = synthetic_episode(1, 12)
    idx = np.arange(0, 12, 2)
    assert len(ep["valid"]) == 6 and ep["valid"].all()
    np.testing.assert_allclose(ep["joint_pos"], src["observation.state"][idx, :7], atol=1e-6)
    assert ep["view_mask"].tolist() == [[True, False, True]] * 6
    assert (ep["images"][:, VIEWS.index("right")] == 0).all()
    np.testing.assert_array_equal(ep["images"][:, 0, :, :, 0], 40)  # the white margin was cropped off
    np.testing.assert_allclose(ep["images"][:, 0, 8, 8, 1], idx * 10, atol=1)
    closure = src["observation.state"][idx, 7]
    np.testing.assert_allclose(ep["gripper_width"][:, 0], 0.08 * (1 - closure), atol=1e-6)
    fk_pos = np.stack([np.asarray(kin.fk(q)[0]) for q in ep["joint_pos"]])
    np.testing.assert_allclose(ep["ee_pos"], fk_pos, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(ep["ee_quat"], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(ep["actions"][:-1, :3], np.diff(ep["ee_pos"], axis=0), atol=1e-5)
    assert (np.abs(ep["actions"][:, :3]) <= 0.05).all() and (np.abs(ep["actions"][:, 3:6]) <= 0.25).all()
    np.testing.assert_array_equal(ep["actions"][-1], 0.0)
    np.testing.assert_allclose(ep["actions"][:-1, 6], closure[1:])
    # rotation deltas compose like the env applies them: q[t+1] = quat(rotvec) * q[t]
    for t in range(5):
        r = ep["actions"][t, 3:6]
        ang = np.linalg.norm(r)
        dq = np.r_[np.cos(ang / 2), np.sin(ang / 2) * r / max(ang, 1e-12)]
        nxt = lr._quat_mul(dq, ep["ee_quat"][t])
        assert min(np.abs(nxt - ep["ee_quat"][t + 1]).max(), np.abs(nxt + ep["ee_quat"][t + 1]).max()) < 1e-4
    np.testing.assert_allclose(ep["joint_targets"][:-1, :7], ep["joint_pos"][1:], atol=1e-6)
    np.testing.assert_allclose(ep["joint_targets"][-1, :7], ep["joint_pos"][-1], atol=1e-6)
    np.testing.assert_allclose(ep["progress"], np.linspace(0, 1, 6), atol=1e-6)
    assert ep["success"].tolist() == [False] * 5 + [True] and bool(ep["episode_success"])
    assert ep["instruction"] == TASKS[1] and int(ep["object_id"]) == -1
    assert loader.meta[1]["kind"] == "noisy_expert" and loader.meta[1]["source"] == "lerobot"

    # padding: the 7-frame episode (4 steps) is padded to its shard's 5 steps with valid False
    arrays = np.load(out / "shard_00000" / "valid.npy")
    assert arrays.shape == (2, 6) and arrays.sum(1).tolist() == [5, 6]


@pytest.mark.skipif(not HAVE_ARROW, reason="needs pyarrow")
def test_parquet_and_npz_agree(tmp_path):
    a, _ = convert(tmp_path, "npz")
    b, _ = convert(tmp_path, "parquet")
    for name in ("shard_00000", "shard_00001"):
        for f in (a / name).glob("*.npy"):
            np.testing.assert_array_equal(np.load(f), np.load(b / name / f.name), err_msg=f"{name}/{f.name}")


def test_options_and_errors(tmp_path):
    src = write_dataset(tmp_path / "src", "npz")
    # source actions at 20 Hz cannot be subsampled
    with pytest.raises(ValueError, match=r"source actions are per source frame \(20.0 Hz\)"):
        lr.convert_lerobot(src, tmp_path / "o1", lr.FieldMap(actions=("action", 0, 7)))
    # ... but at the source rate they are taken as they are (here: joint targets, as a demo)
    out = tmp_path / "o2"
    lr.convert_lerobot(src, out, lr.FieldMap(joint_targets=("action", 0, 7), views={}), image_size=8,
                       target_hz=None, episodes=[2], object_ids=lambda i, e: 5, fk=False)
    ep = WindowLoader(out, window=1, batch_size=1).episode(0)
    assert len(ep["valid"]) == 7 and int(ep["object_id"]) == 5 and not ep["view_mask"].any()
    np.testing.assert_allclose(ep["joint_targets"][:, :7], synthetic_episode(2, 7)["action"][:, :7], atol=1e-6)
    np.testing.assert_array_equal(ep["ee_pos"], 0.0)  # fk=False and no ee source: zeros
    assert "ee_pos" in read_manifest(out)["config"]["defaults"]
    with pytest.raises(KeyError, match=r"unknown view\(s\) \['top'\]"):
        lr.FieldMap(views={"top": "observation.images.front"})
    with pytest.raises(KeyError, match="'observation.images.cam' is not a feature"):
        lr.convert_lerobot(src, tmp_path / "o3", lr.FieldMap(views={"left": "observation.images.cam"}))
    with pytest.raises(ValueError, match=r"FieldMap.gripper = observation.state\[7:9\] but observation.state has width 8"):
        lr.convert_lerobot(src, tmp_path / "o4", lr.FieldMap(gripper=("observation.state", 7, 9)))
    with pytest.raises(KeyError, match=r"missing columns \['observation.effort'\]"):
        lr.convert_lerobot(src, tmp_path / "o5", lr.FieldMap(joint_pos="observation.effort"))
    with pytest.raises(KeyError, match=r"no episodes \[7\]"):
        lr.convert_lerobot(src, tmp_path / "o6", episodes=[0, 7])
    with pytest.raises(FileNotFoundError, match="no meta/info.json"):
        lr.convert_lerobot(tmp_path / "nothing", tmp_path / "o7")
    v3 = write_dataset(tmp_path / "v3", "npz", version="v3.0")
    with pytest.raises(ValueError, match="codebase_version v3.0 .* not supported"):
        lr.convert_lerobot(v3, tmp_path / "o8")
    if not HAVE_ARROW:
        pq_src = tmp_path / "pq"
        write_dataset(pq_src, "npz")
        info = json.loads((pq_src / "meta" / "info.json").read_text())
        info["data_path"] = info["data_path"].replace(".npz", ".parquet")
        (pq_src / "meta" / "info.json").write_text(json.dumps(info))
        for f in (pq_src / "data" / "chunk-000").glob("*.npz"):
            f.rename(f.with_suffix(".parquet"))
        with pytest.raises(ImportError, match="needs pyarrow"):
            lr.convert_lerobot(pq_src, tmp_path / "o9")


def test_convert_episodes_generic_source(tmp_path):
    """Any source (RLDS, HDF5, logs) through SourceEpisode; Cartesian actions passed through."""
    n = 5
    acts = np.tile(np.r_[0.01, 0, 0, 0, 0, 0.1, 1.0], (n, 1)).astype(np.float32)
    acts[0, 0] = 0.2  # beyond the 0.05 m bound: clipped
    ep = lr.SourceEpisode(images={"right": np.full((n, 8, 8, 3), 7, np.uint8)},
                          fields={"actions": acts, "gripper": np.full((n, 1), 0.03)}, instruction="wipe",
                          fps=10.0, success=False)
    manifest = lr.convert_episodes([ep], tmp_path / "o", image_size=8, gripper_kind="width", kind="play")
    assert manifest["config"]["kind"] == "play"
    e = WindowLoader(tmp_path / "o", window=2, batch_size=1).episode(0)
    assert e["view_mask"][0].tolist() == [False, True, False]
    np.testing.assert_allclose(e["actions"][0, 0], 0.05)
    np.testing.assert_allclose(e["actions"][1:-1], acts[1:-1])
    np.testing.assert_array_equal(e["actions"][-1], 0.0)
    np.testing.assert_allclose(e["gripper_width"], 0.03)
    assert not e["success"].any() and not bool(e["episode_success"])
    with pytest.raises(ValueError, match="different lengths"):
        lr.convert_episodes([lr.SourceEpisode(images={}, fields={"joint_pos": np.zeros((3, 7)),
                                                                  "progress": np.zeros(4)})], tmp_path / "o2")
    with pytest.raises(ValueError, match="no episodes"):
        lr.convert_episodes([], tmp_path / "o3")
    with pytest.raises(KeyError, match=r"unknown field\(s\) \['joint_positions'\]"):
        lr.convert_episodes([lr.SourceEpisode(images={}, fields={"joint_positions": np.zeros((3, 7))})], tmp_path / "o4")
    with pytest.raises(KeyError, match=r"unknown view\(s\) \['front'\]"):
        lr.convert_episodes([lr.SourceEpisode(images={"front": np.zeros((3, 8, 8, 3), np.uint8)}, fields={})],
                            tmp_path / "o5")
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        lr.convert_episodes([ep], tmp_path / "o", image_size=8)


def test_cli_import_data(tmp_path):
    from dreamsteer_jax import cli

    src = write_dataset(tmp_path / "src", "npz")
    cli.main(["import-data", "--src", str(src), "--out", str(tmp_path / "out"), "--image-size", "8",
              "--views", "left=observation.images.front", "--episodes", "0", "1"])
    loader = WindowLoader(tmp_path / "out", window=2, batch_size=2)
    assert loader.num_episodes == 2 and loader.batch(0)["images"].shape == (2, 2, 3, 8, 8, 3)
