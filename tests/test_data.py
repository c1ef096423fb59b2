"""Shard writer / window loader: round trip, determinism, padding, bad input."""

import json

import numpy as np
import pytest

from dreamsteer_jax.data.loader import WindowLoader
from dreamsteer_jax.data.shards import ShardWriter, read_manifest
from dreamsteer_jax.types import VIEWS


def _episodes(n, t, lengths, v=2, hw=8, seed=0):
    rng = np.random.default_rng(seed)
    valid = np.arange(t)[None, :] < np.asarray(lengths)[:, None]
    step = np.broadcast_to(np.arange(t, dtype=np.float32)[None, :], (n, t))
    return {
        "images": rng.integers(0, 255, (n, t, v, hw, hw, 3), dtype=np.uint8),
        "view_mask": np.ones((n, t, v), bool),
        "joint_pos": np.repeat(step[..., None], 7, -1).astype(np.float32),
        "ee_pos": np.zeros((n, t, 3), np.float32),
        "ee_quat": np.tile(np.array([1, 0, 0, 0], np.float32), (n, t, 1)),
        "gripper_width": np.zeros((n, t, 1), np.float32),
        "actions": np.zeros((n, t, 7), np.float32),
        "joint_targets": np.zeros((n, t, 8), np.float32),
        "progress": (step / t).astype(np.float32),
        "success": np.zeros((n, t), bool),
        "valid": valid,
        "object_id": np.arange(n, dtype=np.int32),
        "episode_success": np.zeros((n,), bool),
    }


def _meta(n, kind="expert"):
    return [{"instruction": f"Pick up the cube {i}.", "task": "policy_train", "kind": kind, "object": "cube"}
            for i in range(n)]


@pytest.fixture()
def dataset(tmp_path):
    w = ShardWriter(tmp_path / "ds", config={"preset": "tiny"})
    w.add(_episodes(3, 12, [12, 5, 9]), _meta(3))
    w.add(_episodes(2, 12, [12, 12], seed=1), _meta(2, kind="play"))
    return tmp_path / "ds"


def test_manifest_round_trip(dataset):
    m = read_manifest(dataset)
    assert m["episodes"] == 5 and len(m["shards"]) == 2
    assert m["fields"]["images"]["shape"] == [12, 2, 8, 8, 3]
    assert m["config"] == {"preset": "tiny"}


def test_batches_deterministic_and_shaped(dataset):
    a = WindowLoader(dataset, window=6, batch_size=4, seed=3)
    b = WindowLoader(dataset, window=6, batch_size=4, seed=3)
    x, y = a.batch(7), b.batch(7)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    assert x["images"].shape == (4, 6, 2, 8, 8, 3) and x["images"].dtype == np.uint8
    assert x["instruction"].shape == (4,)
    assert not all(np.array_equal(a.batch(0)["joint_pos"], a.batch(s)["joint_pos"]) for s in range(1, 4))


def test_windows_are_contiguous_and_padded(dataset):
    loader = WindowLoader(dataset, window=8, batch_size=64, seed=0)
    batch = loader.batch(0)
    t = batch["joint_pos"][..., 0]  # joint_pos encodes the step index
    for row, valid in zip(t, batch["valid"]):
        n_valid = valid.sum()
        np.testing.assert_array_equal(np.diff(row[:n_valid]), 1.0)
        assert np.all(row[n_valid:] == row[n_valid - 1])  # edge padding
        assert valid[:n_valid].all() and not valid[n_valid:].any()
    assert (~batch["valid"]).any(), "episode of length 5 < window 8 must be padded"


def test_filter_and_errors(dataset, tmp_path):
    play = WindowLoader(dataset, window=2, batch_size=2, episode_filter=lambda m: m["kind"] == "play")
    assert play.num_episodes == 2
    with pytest.raises(ValueError, match="no episodes left"):
        WindowLoader(dataset, window=2, batch_size=2, episode_filter=lambda m: False)
    with pytest.raises(ValueError, match="window must be >= 1, got 0"):
        WindowLoader(dataset, window=0, batch_size=2)
    with pytest.raises(KeyError, match="unknown fields"):
        WindowLoader(dataset, window=2, batch_size=2, fields=["pixels"])
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        WindowLoader(tmp_path, window=2, batch_size=2)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text("{oops")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_manifest(tmp_path / "bad")


def test_optional_target_field_round_trips_and_is_required_only_when_asked(dataset, tmp_path):
    eps = _episodes(2, 6, [6, 4])
    eps["target_pos"] = np.random.default_rng(0).normal(size=(2, 6, 3)).astype(np.float32)
    ShardWriter(tmp_path / "sim", config={}).add(eps, _meta(2))
    fields = ("joint_pos", "valid", "target_pos")
    batch = WindowLoader(tmp_path / "sim", window=3, batch_size=5, fields=fields).batch(0)
    t = batch["joint_pos"][..., 0].astype(int)  # the step index
    episode = batch["object_id"]
    np.testing.assert_array_equal(batch["target_pos"], eps["target_pos"][episode[:, None], t])
    assert "target_pos" not in WindowLoader(tmp_path / "sim", window=3, batch_size=2).batch(0)
    # a dataset without it (imported data) still loads, but not when the label is asked for
    with pytest.raises(KeyError, match="has no field\\(s\\) \\['target_pos'\\]"):
        WindowLoader(dataset, window=2, batch_size=2, fields=fields)
    with pytest.raises(ValueError, match="'target_pos': expected leading shape"):
        ShardWriter(tmp_path / "bad").add({**eps, "target_pos": eps["target_pos"][:, :3]}, _meta(2))


def test_writer_rejects_bad_arrays(tmp_path):
    w = ShardWriter(tmp_path / "x")
    eps = _episodes(2, 4, [4, 4])
    with pytest.raises(TypeError, match="'actions': expected dtype float32, got float64"):
        w.add({**eps, "actions": eps["actions"].astype(np.float64)}, _meta(2))
    missing = dict(eps)
    del missing["progress"]
    with pytest.raises(KeyError, match="missing fields \\['progress'\\]"):
        w.add(missing, _meta(2))
    with pytest.raises(ValueError, match="expected 2 entries, got 1"):
        w.add(eps, _meta(1))


def test_prefetcher_returns_the_same_batches_in_any_order():
    from dreamsteer_jax.data.prefetch import Prefetcher

    calls = []

    def get_batch(step):
        calls.append(step)
        return {"x": np.full((2,), step)}

    with Prefetcher(get_batch, workers=2, depth=3) as pf:
        order = [0, 1, 2, 3, 0, 1, 7, 8, 2]  # in order, a restart and a jump
        got = [int(pf(s)["x"][0]) for s in order]
    assert got == order
    assert set(calls) >= set(order)
    with pytest.raises(ValueError, match="workers"):
        Prefetcher(get_batch, workers=0)


def test_generated_sim_data_records_the_target_grasp_point(tmp_path):
    import jax

    from dreamsteer_jax.data.generate import generate_dataset
    from dreamsteer_jax.data.shards import STEP_FIELDS
    from dreamsteer_jax.sim.env import make_env

    # the arguments of test_cli's and test_benchmarks' generation: one compiled recorder (persistent cache)
    m = generate_dataset("noisy_expert", "policy_train", 2, str(tmp_path / "g"), preset="tiny", seed=3, batch=2,
                         progress=False, steps=8)
    assert m["fields"]["valid"]["shape"] == [8] and m["config"]["steps"] == 8  # episodes cut to the steps asked
    assert m["fields"]["target_pos"] == {"shape": [m["fields"]["valid"]["shape"][0], 3], "dtype": "float32"}
    loader = WindowLoader(tmp_path / "g", window=1, batch_size=1, fields=(*STEP_FIELDS, "target_pos"))
    first = loader.episode(0)["target_pos"][0]
    env = make_env("policy_train", "tiny")
    # jitted: eager MJX dispatches op by op (tens of seconds on CPU); test_env compiles the same reset
    reset = jax.jit(env.reset)(jax.random.split(jax.random.key(3), 2)[0])  # the episode's key, as generate splits it
    np.testing.assert_allclose(first, np.asarray(jax.jit(env.privileged)(reset).grasp_point), atol=1e-5)
    # the other objects on the episode's table, named with its receptacle
    others = [int(o) for o in np.asarray(reset.slot_object) if o >= 0 and o != int(reset.target_object)]
    assert loader.episode(0)["distractor_instructions"] == tuple(
        env.task.instruction(o, int(reset.receptacle)) for o in others)
    assert loader.batch(0)["distractor_instructions"].shape == (1,)


def test_distractor_instructions_name_the_other_objects_on_the_table_once():
    from types import SimpleNamespace

    from dreamsteer_jax.data.generate import distractor_instructions

    names = ["red cube", "red cube", "mug", "apple"]  # objects 0 and 1: two instances of one name
    task = SimpleNamespace(objects=[SimpleNamespace(display_name=n) for n in names],
                           instruction=lambda o, r: f"{names[o]} -> {r}")
    assert distractor_instructions(task, 0, 5, np.array([2, -1, 1, 0, 3, 2])) == ["mug -> 5", "apple -> 5"]
    assert distractor_instructions(task, 2, 1, np.array([-1, 2, -1])) == []


def test_label_only_scenes_are_reset_renders_with_their_grasp_points():
    import jax

    from dreamsteer_jax.data.scenes import render_scenes
    from dreamsteer_jax.sim.env import make_env

    env = make_env("policy_train", "tiny")
    scenes = render_scenes(env, 3, seed=3, batch=2, progress=False)  # 2 batches, the last one wraps
    size = env.cfg.render.height
    assert scenes["images"].shape == (3, len(VIEWS), size, size, 3) and scenes["view_mask"].shape == (3, len(VIEWS))
    assert scenes["images"].dtype == np.uint8 and scenes["target_pos"].shape == (3, 3)
    key = jax.random.split(jax.random.fold_in(jax.random.key(3), 1), 3)[2]
    reset = jax.jit(env.reset)(key)
    np.testing.assert_allclose(scenes["target_pos"][2], np.asarray(jax.jit(env.privileged)(reset).grasp_point),
                               atol=1e-5)
    np.testing.assert_array_equal(scenes["images"][2], np.asarray(jax.jit(env.observe)(reset).images))
    assert scenes["instruction"][2] == env.instruction(reset)
    with pytest.raises(ValueError, match="count and batch must be >= 1"):
        render_scenes(env, 0)
