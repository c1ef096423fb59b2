"""The speed benchmarks, CPU-sized: they run end to end on the tiny preset, write results files of
the shared shape, and their variants agree numerically (no timing assertions)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the benchmarks import each other as plain modules


def load_script(rel: str):
    path = ROOT / rel
    spec = importlib.util.spec_from_file_location(path.stem + "_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def read(results: Path, name: str) -> dict:
    data = json.loads((results / f"{name}.json").read_text())
    assert {"meta", "rows", "summary"} <= set(data) and (results / f"{name}.md").exists()
    for row in data["rows"]:
        assert {"variant", "median_ms", "calls"} <= set(row)
    return data


def test_steer_latency_variants_agree(tmp_path):
    sl = load_script("benchmarks/steer_latency.py")
    args = sl.Args(preset="tiny", views=(1, 2), candidates=3, horizon=4, calls=1, warmup=0, dtype="float32",
                   variants=("cached", "recompute", "sequential"), results=str(tmp_path))
    sl.main(args)
    data = read(tmp_path, "steer_latency")
    rows = data["rows"]
    assert {(r["variant"], r["views"]) for r in rows} == {(v, n) for v in args.variants for n in (1, 2)}
    for r in rows:
        assert set(sl.VARIANTS) >= {r["variant"]} and r["p90_ms"] >= 0 and r["tflops"] > 0
        scale = next(i["max_abs_output"] for i in data["summary"]["per_views"] if i["views"] == r["views"])
        assert r["max_abs_diff_vs_first"] <= 1e-4 * max(scale, 1.0), r
    assert set(data["summary"]["floor_ms"]) == {"1", "2"}


def test_analytic_flops_scale_as_expected():
    from dreamsteer_jax.models import world_model as wm

    cfg = dataclasses.replace(wm.PRESETS["paper"], num_views=1)
    cached = wm.rollout_flops(cfg, 13, 1, 10)
    assert 2.0e13 < cached < 2.8e13  # ~23.5 TFLOP per steering step at the paper's sizes, 1 view
    assert wm.rollout_flops(cfg, 13, 1, 10, "recompute") == pytest.approx(10 * cached, rel=0.01)
    assert wm.rollout_flops(cfg, 13, 1, 10, "sequential") == cached  # one context frame: nothing to share
    assert wm.rollout_flops(cfg, 13, 3, 10, "sequential") > wm.rollout_flops(cfg, 13, 3, 10)
    two = dataclasses.replace(cfg, num_views=2)
    assert 2.0 < wm.rollout_flops(two, 13, 1, 10) / cached < 2.1  # linear in tokens + the N^2 spatial term
    assert wm.train_flops(cfg, 2, 16) == 3 * 2 * sum(sum(wm.frame_flops(cfg, t).values()) for t in range(16))


def test_torch_port_matches_jax():
    torch = pytest.importorskip("torch")
    import torch_world_model as twm
    from flax import nnx

    from dreamsteer_jax.models import ModelParams
    from dreamsteer_jax.models import world_model as wm

    cfg = dataclasses.replace(wm.PRESETS["tiny"], num_views=2)
    model = wm.WorldModel(cfg, rngs=nnx.Rngs(0))
    model.out_proj.kernel[...] = 0.2 * jax.random.normal(jax.random.key(1), model.out_proj.kernel.shape)
    rng = np.random.default_rng(0)
    z0 = jnp.asarray(rng.normal(size=(1, 2, cfg.num_patches, cfg.latent_dim)), jnp.float32)
    ctx = {"actions": jnp.zeros((0, 7)), "ee_pos": jnp.asarray([[0.45, 0.0, 0.3]]),
           "ee_quat": jnp.asarray([[0.0, 1.0, 0.0, 0.0]]), "gripper_width": jnp.asarray([[0.04]])}
    chunks = jnp.asarray(np.concatenate([rng.uniform(-0.02, 0.02, (3, 5, 6)), rng.uniform(0, 1, (3, 5, 1))], -1),
                         jnp.float32)
    vm = jnp.asarray([True, False])  # a masked view exercises the key mask too
    emb = wm.get_embodiment(cfg.embodiment)
    full = jax.vmap(lambda ch: wm.imagined_controls(emb, dict(ctx, actions=ch), 1))(chunks)
    for dtype, tdtype, tol in ((jnp.float32, torch.float32, 1e-4), (jnp.bfloat16, torch.bfloat16, 0.05)):
        params = wm.cast_params(ModelParams.of(model), dtype)
        ref = jax.jit(wm.rollout_candidates)(params, z0.astype(dtype), ctx, chunks, vm)
        port = twm.TorchWorldModel(cfg, twm.weights_from_params(params), dtype=tdtype)
        out = port.rollout_candidates(torch.as_tensor(np.asarray(z0)), twm.to_torch_controls(full, "cpu"),
                                      torch.as_tensor(np.asarray(vm)))
        diff, scale = twm.max_abs_diff(out, ref.astype(jnp.float32))
        assert diff <= tol * scale, (dtype, diff, scale)


def test_wm_train_throughput_runs(tmp_path):
    tt = load_script("benchmarks/wm_train_throughput.py")
    tt.main(tt.Args(preset="tiny", batch=2, window=4, warmup=1, steps=2, results=str(tmp_path)))
    (row,) = read(tmp_path, "wm_train_throughput")["rows"]
    assert row["visual_tokens_per_s"] > 0 and np.isfinite(row["final_loss"]) and row["calls"] == 2


def test_latency_runs(tmp_path):
    lat = load_script("experiments/latency.py")
    lat.main(lat.Args(preset="tiny", calls=1, warmup=0, envs=(2,), episode_length=5, results=str(tmp_path)))
    data = read(tmp_path, "latency")
    stages = {r["variant"] for r in data["rows"] if "envs" not in r}
    assert stages == {"policy_sample", "encode", "rollout", "decode", "value", "select", "steer_step"}
    (ep,) = [r for r in data["rows"] if "envs" in r]
    assert ep["envs"] == 2 and ep["episodes_per_s"] > 0
    assert "2" in data["summary"]["episodes_per_s"]
