"""The speed benchmarks (and the encoder localisation diagnostic), CPU-sized: they run end to end on the tiny preset, write results files of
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
    sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


def read(results: Path, name: str, row_keys=("variant", "median_ms", "calls")) -> dict:
    data = json.loads((results / f"{name}.json").read_text())
    assert {"meta", "rows", "summary"} <= set(data) and (results / f"{name}.md").exists()
    for row in data["rows"]:
        assert set(row_keys) <= set(row)
    return data


def test_steer_latency_variants_agree(tmp_path):
    sl = load_script("benchmarks/steer_latency.py")
    # cached not first: every variant's difference is still taken against the cached output
    args = sl.Args(preset="tiny", views=(2,), candidates=3, horizon=4, calls=1, warmup=0, dtype="float32",
                   variants=("recompute", "cached", "sequential"), results=str(tmp_path))
    sl.main(args)
    data = read(tmp_path, "steer_latency")
    rows = data["rows"]
    assert {(r["variant"], r["views"]) for r in rows} == {(v, 2) for v in args.variants}
    for r in rows:
        assert set(sl.VARIANTS) >= {r["variant"]} and r["p90_ms"] >= 0 and r["tflops"] > 0
        scale = next(i["max_abs_output"] for i in data["summary"]["per_views"] if i["views"] == r["views"])
        assert r["max_abs_diff_vs_cached"] <= 1e-4 * max(scale, 1.0), r
    assert set(data["summary"]["floor_ms"]) == {"2"}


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
    emb = wm.get_embodiment(cfg.embodiment)
    full = jax.vmap(lambda ch: wm.imagined_controls(emb, dict(ctx, actions=ch), 1))(chunks)
    # fp32: a masked view (the port's key-mask path); bf16: all views (its unmasked path)
    for dtype, tdtype, tol, vm in ((jnp.float32, torch.float32, 1e-4, jnp.asarray([True, False])),
                                   (jnp.bfloat16, torch.bfloat16, 0.05, jnp.asarray([True, True]))):
        params = wm.cast_params(ModelParams.of(model), dtype)
        ref = jax.jit(wm.rollout_candidates)(params, z0.astype(dtype), ctx, chunks, vm)
        port = twm.TorchWorldModel(cfg, twm.weights_from_params(params), dtype=tdtype)
        out = port.rollout_candidates(torch.as_tensor(np.asarray(z0)), twm.to_torch_controls(full, "cpu"),
                                      torch.as_tensor(np.asarray(vm)))
        diff, scale = twm.max_abs_diff(out, ref.astype(jnp.float32))
        assert diff <= tol * scale, (dtype, diff, scale)


def test_wm_train_throughput_runs(tmp_path):
    tt = load_script("benchmarks/wm_train_throughput.py")
    tt.main(tt.Args(preset="tiny", batch=1, window=3, warmup=1, steps=2, results=str(tmp_path)))
    res = read(tmp_path, "wm_train_throughput")
    train, forward = res["rows"]
    assert train["visual_tokens_per_s"] > 0 and np.isfinite(train["final_loss"]) and train["calls"] == 2
    assert forward["variant"] == "forward" and forward["median_ms"] > 0 and forward["calls"] == 2
    assert res["summary"]["params"] > 0


def test_step_memory_reports_every_stage(tmp_path):
    sm = load_script("benchmarks/step_memory.py")
    sm.main(sm.Args(preset="tiny", envs=(1, 2), results=str(tmp_path)))
    data = read(tmp_path, "step_memory", row_keys=("variant", "envs", "temp_mib"))  # not a timing file
    assert [(r["variant"], r["world_model_dtype"], r["envs"]) for r in data["rows"]] == [
        ("decode", "-", 1), ("value", "-", 1),
        ("rollout", "float32", 1), ("steer_step", "float32", 1), ("steer_step", "float32", 2),
        ("rollout", "bfloat16", 1), ("steer_step", "bfloat16", 1), ("steer_step", "bfloat16", 2)]
    assert all(r["temp_mib"] >= 0 and r["output_mib"] >= 0 for r in data["rows"])
    per_env = data["summary"]["steer_step_mib_per_env"]
    assert per_env["float32"] > 0 and per_env["bfloat16"] > 0  # a second environment costs memory
    rollout = {r["world_model_dtype"]: r["temp_mib"] for r in data["rows"] if r["variant"] == "rollout"}
    assert rollout["bfloat16"] < rollout["float32"]  # bf16 KV rings and activations
    with pytest.raises(ValueError, match="--envs: expected counts >= 1"):
        sm.Args(envs=(0,))
    with pytest.raises(ValueError, match="--world-model-dtypes: expected some of"):
        sm.Args(world_model_dtypes=("float16",))


def test_latency_runs(tmp_path, monkeypatch):
    """The stages on the tiny preset; the closed-loop part with ``run_episodes`` stubbed (the real
    one is tested in test_closed_loop; its CPU compile alone takes minutes). The one-jit
    ``steer_step`` stage is left out here for the same reason (test_pipeline compiles it)."""
    from dreamsteer_jax.eval import closed_loop

    calls = []

    def fake_run_episodes(env, system, params, steer_cfg, execute_steps, tokenizer, meth, n, seed=0, batch=256,
                          env_chunk=None):
        calls.append((n, batch, env_chunk))
        return closed_loop.EpisodeResult(
            success=np.zeros(n, bool), contact=np.zeros(n, bool), steps_to_success=np.zeros(n, np.int32),
            final_progress=np.zeros(n), target_object=np.zeros(n, np.int32), chosen_source=np.zeros((n, 1), np.int32),
            scores=np.zeros((n, 1, steer_cfg.num_candidates)))

    monkeypatch.setattr(closed_loop, "run_episodes", fake_run_episodes)
    lat = load_script("experiments/latency.py")
    stages = tuple(s for s in lat.STAGES if s != "steer_step")
    lat.main(lat.Args(preset="tiny", calls=1, warmup=0, envs=(2, 3), episode_length=5, stages=stages,
                      env_chunk=2, results=str(tmp_path)))
    data = read(tmp_path, "latency")
    assert {r["variant"] for r in data["rows"] if "envs" not in r} == set(stages)
    eps = [r for r in data["rows"] if "envs" in r]
    assert [r["envs"] for r in eps] == [2, 3] and all(r["episodes_per_s"] > 0 for r in eps)
    assert calls == [(2, 2, 2), (2, 2, 2), (3, 3, 2), (3, 3, 2)]  # one compiling run + one timed run per batch size
    assert all(r["env_chunk"] == 2 for r in eps)
    assert set(data["summary"]["episodes_per_s"]) == {"2", "3"}
    with pytest.raises(ValueError, match="stages"):
        lat.main(lat.Args(preset="tiny", stages=("warp_drive",), envs=(), results=str(tmp_path)))


def test_encoder_localization_runs_and_reports_the_heldout_error(tmp_path):
    el = load_script("experiments/encoder_localization.py")
    el.main(el.Args(preset="tiny", scenes=80, holdout=16, steps=4, batch=8, eval_every=2, results=str(tmp_path)))
    data = json.loads((tmp_path / "encoder_localization.json").read_text())
    assert [r["step"] for r in data["rows"]] == [2, 4] and (tmp_path / "encoder_localization.md").exists()
    final = data["summary"]["final"]
    assert final["train_scenes"] == 64 and np.isfinite(final["heldout_xy_error_m"])
    assert final["mean_position_error_m"] > 0
    with pytest.raises(ValueError, match="holdout: expected in"):
        el.main(el.Args(preset="tiny", scenes=8, holdout=8, results=str(tmp_path)))


def test_offline_selectors_pick_by_their_scores_and_the_policy_sample_ones_skip_primitives():
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    iq = load_script("experiments/imagination_quality.py")
    # two states, candidates: 2 policy samples then 2 primitives
    source = np.array([[0, 1, SOURCE_PRIMITIVE, SOURCE_PRIMITIVE + 1]] * 2)
    gain = np.array([[0.1, 0.3, 0.9, 0.0], [0.2, 0.0, 0.0, 0.5]])
    imagined = np.array([[0.0, 1.0, 2.0, 0.0], [1.0, 0.0, 0.0, 3.0]])  # prefers the primitives
    res = dict(gain=gain, source=source, score_real=gain, score_reconstructed=gain, score_imagined=imagined)
    rows = {r["selector"]: r for r in iq.selection_rows(res)}
    assert rows["best"]["value"] == pytest.approx(0.7) and rows["best"]["primitive_rate"] == 1.0
    assert rows["best_policy_samples"]["value"] == pytest.approx(0.25)  # 0.3 and 0.2
    assert rows["argmax_imagined"]["value"] == pytest.approx(0.7)
    assert rows["argmax_imagined_policy_samples"]["value"] == pytest.approx(0.25)
    assert rows["argmax_imagined_policy_samples"]["primitive_rate"] == 0.0
    assert rows["policy"]["value"] == pytest.approx(0.15) and rows["random"]["value"] == pytest.approx(gain.mean())


def test_proposal_probe_curve_picks_among_the_first_k_samples_and_optionally_the_primitives():
    from dreamsteer_jax.eval.probe import candidate_subset, masked_argmax
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    pp = load_script("experiments/proposal_probe.py")
    # two states, candidates: 3 policy samples then 1 primitive
    source = np.array([[0, 1, 2, SOURCE_PRIMITIVE]] * 2)
    gain = np.array([[0.1, 0.3, 0.5, 0.9], [0.4, 0.2, 0.0, -0.1]])
    imagined = np.array([[0.0, 2.0, 1.0, 3.0], [0.0, 1.0, 2.0, 5.0]])  # prefers the primitive, then late samples
    assert candidate_subset(source, 2, False)[0].tolist() == [True, True, False, False]
    assert candidate_subset(source, 1, True)[0].tolist() == [True, False, False, True]
    with pytest.raises(ValueError, match="no candidate"):
        masked_argmax(gain, np.zeros_like(gain, bool))
    rows = pp.selection_curve(dict(gain=gain, source=source, score_real=gain, score_imagined=imagined), (1, 2, 3))
    by = {(r["k"], r["primitives"], r["selector"]): r for r in rows}
    assert len(rows) == 3 * 2 * len(pp.SELECTORS)
    for name in pp.SELECTORS:  # one sample: every selector is the unsteered policy
        assert by[1, False, name]["value"] == pytest.approx(0.25) and by[1, False, name]["primitive_rate"] == 0.0
    assert by[3, False, "best"]["value"] == pytest.approx(0.45)  # 0.5 and 0.4
    assert by[3, False, "best"]["over_policy"] == pytest.approx(0.2)  # paired with the first sample: +0.4, +0
    assert by[1, False, "best"]["over_policy"] == 0.0 and by[1, False, "best"]["over_policy_se"] == 0.0
    assert by[2, False, "argmax_imagined"]["value"] == pytest.approx(0.25)  # 0.3 and 0.2
    assert by[3, False, "argmax_imagined"]["value"] == pytest.approx(0.15)  # 0.3 and 0.0: more samples, worse pick
    assert by[1, True, "argmax_imagined"]["value"] == pytest.approx(0.4) and by[1, True, "argmax_imagined"][
        "primitive_rate"] == 1.0
    assert by[3, True, "best"]["value"] == pytest.approx(0.65) and by[3, True, "best"]["se"] > 0


def test_within_state_spearman_ranks_inside_each_state_and_skips_constant_ones():
    from dreamsteer_jax.eval.probe import within_state_spearman
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    b = np.array([[0.0, 1.0, 2.0, 3.0, 9.0], [5.0, 6.0, 7.0, 8.0, 9.0], [1.0, 1.0, 1.0, 1.0, 0.0]])
    a = np.array([[0.0, 1.0, 2.0, 3.0, -9.0], [8.0, 7.0, 6.0, 5.0, 0.0], [0.0, 1.0, 2.0, 3.0, 0.0]])
    mask = np.array([[True] * 4 + [False]] * 3)  # the last candidate is out of the pool
    # state 0 agrees (rho 1) and state 1 is reversed (-1): pooled over states both would look alike
    # (both increase with the state's level); state 2's b is constant over the pool: no ranking
    out = within_state_spearman(a, b, mask)
    assert out["n"] == 2 and out["mean"] == pytest.approx(0.0) and out["se"] == pytest.approx(1.0)
    pp = load_script("experiments/proposal_probe.py")
    source = np.array([[0, 1, 2, 3, SOURCE_PRIMITIVE]] * 3)
    agree = pp.rank_agreement(dict(gain=b, score_real=b, score_imagined=a, source=source))
    assert agree["real~gain/policy_samples"]["mean"] == pytest.approx(1.0)
    assert agree["imagined~real/policy_samples"] == out
    assert agree["imagined~real/all"]["n"] == 3  # with the primitive, state 2 has a ranking
    two = within_state_spearman(a[:, :2], b[:, :2], mask[:, :2])  # two candidates still rank (tiny K)
    assert two["n"] == 2 and two["mean"] == pytest.approx(0.0)


def test_proposal_probe_phases_split_the_states_as_probe_batches_advanced_them():
    from dreamsteer_jax.eval.probe import ADVANCE_CYCLE, PHASES, probe_advance
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    pp = load_script("experiments/proposal_probe.py")
    assert probe_advance(6).tolist() == [*ADVANCE_CYCLE, *ADVANCE_CYCLE[:2]]
    # 6 states: phases reach, grasp, transport, place, reach, grasp; 2 policy samples + 1 primitive
    source = np.array([[0, 1, SOURCE_PRIMITIVE]] * 6)
    gain = np.tile([[0.0, 0.2, 0.1]], (6, 1))
    real = gain.copy()  # true frames rank every state as the gain does
    imagined = np.tile([[0.0, 0.2, 0.1]], (6, 1))
    imagined[[1, 5]] = [0.0, 0.1, 0.9]  # on the grasp states imagination prefers the primitive
    out = pp.phase_breakdown(dict(gain=gain, source=source, score_real=real, score_imagined=imagined))
    assert list(out) == list(PHASES) and [out[p]["states"] for p in PHASES] == [2, 2, 1, 1]
    assert out["reach"]["real/all"]["rho"] == pytest.approx(1.0) and out["reach"]["real/all"]["lift"] == pytest.approx(0.2)
    assert out["grasp"]["imagined/all"]["lift"] == pytest.approx(0.1)  # the primitive: 0.1 over the first sample's 0
    assert out["grasp"]["imagined/all"]["rho"] == pytest.approx(0.5)
    assert out["grasp"]["imagined/policy_samples"]["lift"] == pytest.approx(0.2)
    assert out["place"]["policy_gain"] == 0.0 and out["place"]["real/all"]["rho_n"] == 1


def test_critic_readout_recovers_a_linear_ranking_within_states():
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    cr = load_script("experiments/critic_readout.py")
    rng = np.random.default_rng(0)
    s, c, f = 64, 6, 5
    w_true = rng.normal(size=f)
    x = rng.normal(size=(s, c, f)) + 3.0 * rng.normal(size=(s, 1, f))  # a per-state offset the centring removes
    gain = x @ w_true + 0.01 * rng.normal(size=(s, c)) + 5.0 * rng.normal(size=(s, 1))
    every = np.ones((s, c), bool)
    w = cr.fit_ridge(x, gain, 1e-6, every)
    assert np.allclose(w, w_true, atol=0.01)
    ridge, cv = cr.choose_ridge(x, gain, (1e-3, 100.0), every)
    assert ridge == 1e-3 and cv[1e-3] > 0.95 and set(cv) == {1e-3, 100.0}
    # masked-out candidates are left out of the fit: corrupting them changes nothing
    some = every.copy()
    some[:, -2:] = False
    x_bad, gain_bad = x.copy(), gain.copy()
    x_bad[:, -2:], gain_bad[:, -2:] = 1e3, -1e3
    assert np.allclose(cr.fit_ridge(x_bad, gain_bad, 1e-2, some), cr.fit_ridge(x, gain, 1e-2, some))
    source = np.array([[0, 1, 2, 3, SOURCE_PRIMITIVE, SOURCE_PRIMITIVE + 1]] * s)
    rows = cr.readout_rows({"gain": gain, "source": source},
                           {("real", "readout"): x @ w, ("real", "critic"): rng.normal(size=(s, c))})
    by = {(r["score"], r["candidates"]): r for r in rows}
    assert len(rows) == 4 and by["readout", "all"]["spearman"] > 0.95
    assert by["readout", "all"]["selection_gain"] == pytest.approx(gain.max(1).mean(), abs=0.01)  # noise 0.01
    assert by["readout", "policy_samples"]["primitive_rate"] == 0.0
    assert by["critic", "all"]["spearman"] < 0.5


def test_critic_readout_refits_from_its_arrays(tmp_path):
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    cr = load_script("experiments/critic_readout.py")
    rng = np.random.default_rng(1)
    source = np.array([[0, 1, 2, SOURCE_PRIMITIVE]])
    arrays = {}
    for split, s in (("train", 16), ("test", 4)):
        feats = {f: rng.normal(size=(s, 4, 3)).astype(np.float32) for f in cr.FRAMES}
        arrays.update({f"{split}_gain": feats["real"] @ np.array([1.0, 0.0, 0.0], np.float32),
                       f"{split}_source": np.repeat(source, s, 0),
                       **{f"{split}_score_{f}": rng.normal(size=(s, 4)).astype(np.float32) for f in cr.FRAMES},
                       **{f"{split}_features_{f}": v for f, v in feats.items()}})
    np.savez(tmp_path / "arrays.npz", **arrays)
    cr.main(cr.Args(from_arrays=str(tmp_path / "arrays.npz"), results=str(tmp_path)))
    data = json.loads((tmp_path / "critic_readout.json").read_text())
    by = {(r["frames"], r["score"], r["candidates"]): r for r in data["rows"]}
    assert len(by) == 2 * 3 * 2 and data["summary"]["train_states"] == 16
    assert by["real", "readout", "all"]["spearman"] == pytest.approx(1.0)  # the gain is one feature


@pytest.mark.slow  # two tasks' probe programs compile for minutes on the CPU
def test_critic_readout_runs_on_the_tiny_preset(tmp_path):
    from dreamsteer_jax.bundle import save_random_bundle

    save_random_bundle(tmp_path / "bundle", "tiny")
    cr = load_script("experiments/critic_readout.py")
    with pytest.raises(ValueError, match="train_states, test_states"):
        cr.main(cr.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", train_states=4, results=str(tmp_path)))
    cr.main(cr.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", train_states=8, test_states=2, batch=4,
                    results=str(tmp_path)))
    data = json.loads((tmp_path / "critic_readout.json").read_text())
    assert {(r["frames"], r["score"], r["candidates"]) for r in data["rows"]} == {
        (f, s, c) for f in ("imagined", "real") for s in ("critic", "readout", "readout_policy")
        for c in ("all", "policy_samples")}
    assert data["summary"]["ridge"]["real/readout"]["ridge"] in cr.Args().ridges
    assert data["summary"]["train_states"] == 8
    arrays = np.load(tmp_path / "critic_readout_arrays.npz")
    assert arrays["train_features_imagined"].shape[:2] == arrays["train_gain"].shape == (8, 13)


@pytest.mark.slow  # the probe program compiles for minutes on the CPU, as test_score_horizon's
def test_proposal_probe_runs_on_the_tiny_preset(tmp_path):
    from dreamsteer_jax.bundle import fingerprint, save_random_bundle

    save_random_bundle(tmp_path / "bundle", "tiny")
    pp = load_script("experiments/proposal_probe.py")
    with pytest.raises(ValueError, match="ks: expected positive"):
        pp.main(pp.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", ks=(0, 2), results=str(tmp_path)))
    pp.main(pp.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", states=2, batch=2, ks=(1, 3),
                    results=str(tmp_path)))
    data = json.loads((tmp_path / "proposal_probe.json").read_text())
    assert {(r["k"], r["primitives"]) for r in data["rows"]} == {(1, False), (3, False), (1, True), (3, True)}
    assert all(np.isfinite(r["value"]) for r in data["rows"]) and data["summary"]["policy"] == data["summary"]["best@1"]
    assert data["summary"]["best@3"] >= data["summary"]["best@1"]
    arrays = np.load(tmp_path / "proposal_probe_arrays.npz")
    assert arrays["gain"].shape == arrays["score_imagined"].shape == (2, 3 + 8)
    with pytest.raises(ValueError, match="ks: expected values <= 3"):
        pp.main(pp.Args(from_arrays=str(tmp_path / "proposal_probe_arrays.npz"), ks=(1, 4), results=str(tmp_path)))
    pp.main(pp.Args(from_arrays=str(tmp_path / "proposal_probe_arrays.npz"), ks=(1, 3), results=str(tmp_path / "re")))
    rerun = json.loads((tmp_path / "re" / "proposal_probe.json").read_text())
    assert [r["value"] for r in rerun["rows"]] == pytest.approx([r["value"] for r in data["rows"]])
    # the probed weights are named; a report from arrays alone cannot know them
    assert data["meta"]["bundle"] == fingerprint(tmp_path / "bundle", "tiny") and rerun["meta"]["bundle"] is None


def test_imagination_quality_refuses_a_negative_video_count_before_probing():
    iq = load_script("experiments/imagination_quality.py")
    with pytest.raises(ValueError, match="Args.videos: expected >= 0"):
        iq.main(iq.Args(checkpoints="/nonexistent", videos=-1))


def test_action_sensitivity_separates_a_faithful_from_an_action_blind_model():
    iq = load_script("experiments/imagination_quality.py")
    rng = np.random.default_rng(0)
    true_last = rng.normal(size=(3, 5, 4))  # [S, C, features]
    pair = lambda a, b: ((a[:, :, None] - b[:, None]) ** 2).mean(-1)  # noqa: E731
    tt = pair(true_last, true_last)
    faithful = true_last + 0.01 * rng.normal(size=true_last.shape)
    blind = np.broadcast_to(true_last.mean(1, keepdims=True), true_last.shape)
    for imagined, ident, spread in ((faithful, 1.0, 1.0), (blind, None, 0.0)):
        sens = iq.action_sensitivity(dict(final_mse_cross=pair(imagined, true_last), final_mse_true_pairs=tt,
                                          final_mse_imagined_pairs=pair(imagined, imagined)))
        assert sens["outcome_spread_ratio"] == pytest.approx(spread, abs=0.05)
        if ident is not None:
            assert sens["action_identification"] == ident
    # the blind model's every candidate matches the same true outcome: one in C is right
    assert sens["action_identification"] == pytest.approx(1 / 5)


def test_scores_by_source_groups_policy_samples_and_each_primitive():
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE
    from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES

    iq = load_script("experiments/imagination_quality.py")
    source = np.concatenate([[0, 1], SOURCE_PRIMITIVE + np.arange(NUM_PRIMITIVES)])[None].repeat(2, 0)
    real = np.arange(source.size, dtype=float).reshape(source.shape)
    rows = {r["source"]: r for r in iq.scores_by_source(dict(source=source, score_real=real, score_imagined=-real,
                                                             gain=real / 10))}
    assert rows["policy_samples"]["n"] == 4 and rows["policy_samples"]["score_real"] == pytest.approx(
        np.mean([0, 1, 10, 11]))
    assert rows["left"]["n"] == 2 and rows["left"]["score_imagined"] == pytest.approx(-np.mean([4, 14]))
    assert len(rows) == 1 + NUM_PRIMITIVES


def test_warm_start_step_count_follows_the_chain_of_base_bundles():
    """A component copied through several rebuilds is recorded only in the bundle that trained it
    (the shipped world model sits three bases down); warm-started steps add up."""
    bsb = load_script("experiments/build_sim_bundle.py")
    trained = {"steps": {"world_model": 600, "policy": 1500}}
    chain = {"steps": {"policy": 2283}, "base": {"steps": {"policy": 1800}, "base": trained}}
    assert bsb._trained_steps(chain, "world_model") == 600
    assert bsb._trained_steps(chain, "policy") == 2283
    warm = {"steps": {"world_model": 310}, "warm_started": {"world_model": 600}, "base": chain}
    assert bsb._trained_steps(warm, "world_model") == 910
    assert bsb._trained_steps(chain, "value") == 0


def test_build_rejects_unknown_world_kinds_before_generating(tmp_path):
    bsb = load_script("experiments/build_sim_bundle.py")
    args = bsb.Args(out=str(tmp_path / "b"), data=str(tmp_path / "d"), results=str(tmp_path), preset="tiny",
                    world_kinds=("expert", "dance"))
    with pytest.raises(ValueError, match=r"--world-kinds: expected data kinds among .*got \['expert', 'dance'\]"):
        bsb.main(args)
    assert not (tmp_path / "d").exists()


@pytest.fixture(scope="module")
def tiny_expert_data(tmp_path_factory):
    """Two tiny noisy-expert policy_train episodes of 8 steps and a random tiny bundle, shared by the
    diagnostics below (one generation compile instead of one per test, and the same recorder as
    test_cli's and test_data's, so the persistent cache serves it): ``(data, bundle)`` dirs."""
    from dreamsteer_jax.bundle import save_random_bundle
    from dreamsteer_jax.data.generate import generate_dataset

    root = tmp_path_factory.mktemp("tiny_expert")
    generate_dataset("noisy_expert", "policy_train", 2, str(root / "data"), preset="tiny", seed=0, batch=2, steps=8,
                     progress=False)
    save_random_bundle(root / "bundle", "tiny")
    return root / "data", root / "bundle"


@pytest.mark.xdist_group("tiny_expert_data")  # one worker builds the fixture once
def test_value_degradation_scores_every_clip_kind_and_a_static_clip_near_zero(tmp_path, tiny_expert_data):
    data, bundle = tiny_expert_data
    vd = load_script("experiments/value_degradation.py")
    args = vd.Args(data=str(data), checkpoints=str(bundle), preset="tiny",
                   frames=3, horizon=4, drift=(0.5,), noise=(0.1,), results=str(tmp_path))
    vd.main(args)
    rows = json.loads((tmp_path / "value_degradation.json").read_text())["rows"]
    assert [r["method"] for r in rows] == ["true_future", "static", "drift_to_mean", "latent_noise"]
    assert all(r["n"] == 3 and np.isfinite(r["mean_score"]) for r in rows)
    assert abs(rows[1]["mean_score"]) < 1e-3
    with pytest.raises(ValueError, match="--frames"):
        vd.main(dataclasses.replace(args, frames=1000))


@pytest.mark.xdist_group("tiny_expert_data")
def test_wm_action_use_reports_swap_and_moving_patch_figures(tmp_path, tiny_expert_data):
    data, bundle = tiny_expert_data
    wau = load_script("experiments/wm_action_use.py")
    wau.main(wau.Args(data=str(data), checkpoints=str(bundle), preset="tiny", batches=1,
                      batch_size=3, horizon=4, results=str(tmp_path)))
    rows = json.loads((tmp_path / "wm_action_use.json").read_text())["rows"]
    by = {(r["metric"], r.get("actions")): r for r in rows}
    assert set(by) == {("tf_mse", "own"), ("tf_mse", "swapped"), ("tf_mse", "copy_last"), ("ol_mse", "own"),
                       ("ol_mse", "swapped"), ("copy_error_share_top", None), ("model_over_copy_top", None),
                       ("model_over_copy_rest", None)}
    # a random bundle's residual head is zero: it predicts "no change" whatever the actions
    np.testing.assert_allclose(by["tf_mse", "own"]["value"], by["tf_mse", "copy_last"]["value"], rtol=1e-5)
    np.testing.assert_allclose(by["tf_mse", "swapped"]["value"], by["tf_mse", "own"]["value"], rtol=1e-5)
    np.testing.assert_allclose(by["model_over_copy_top", None]["value"], 1.0, rtol=1e-4)
    assert 0.1 <= by["copy_error_share_top", None]["value"] <= 1.0


def test_moving_patch_figures_split_the_error_by_change():
    wau = load_script("experiments/wm_action_use.py")
    copy = np.array([[1.0] * 9 + [11.0]])  # one patch changes most and carries 11 / 20 of the change
    model = np.array([[0.5] * 9 + [2.2]])
    out = wau.moving_patch_figures(model, copy)
    np.testing.assert_allclose([out["copy_error_share_top"], out["model_over_copy_top"], out["model_over_copy_rest"]],
                               [11 / 20, 0.2, 0.5])


def test_trace_summary_reads_device_streams(tmp_path):
    """A synthetic GPU trace: two calls, each a gemm, an attention kernel, a fusion and a copy on the
    compute stream, a copy overlapping on a second stream, a 100 us host gap between the calls, and a
    derived "XLA Ops" line that repeats the kernels (it must not be counted)."""
    import gzip

    ts = load_script("benchmarks/trace_summary.py")
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7(Compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 8, "args": {"name": "Stream #8(MemcpyD2D)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 9, "args": {"name": "XLA Ops"}}]
    kernels = [("sm90_xmma_gemm_bf16bf16_bf16f32", 50.0), ("cudnn_generated_fort_native_sdpa_sm90", 30.0),
               ("loop_add_fusion", 10.0), ("dynamic_update_slice_fusion", 10.0)]
    events, t = [], 0.0
    for _ in range(2):
        for name, dur in kernels:
            events.append({"ph": "X", "pid": 1, "tid": 7, "ts": t, "dur": dur, "name": name})
            events.append({"ph": "X", "pid": 1, "tid": 9, "ts": t, "dur": dur, "name": name})
            t += dur
        events.append({"ph": "X", "pid": 1, "tid": 8, "ts": t - 15.0, "dur": 10.0, "name": "Memcpy DtoD"})
        events.append({"ph": "X", "pid": 2, "tid": 3, "ts": t, "dur": 100.0, "name": "PjitFunction(f)"})
        t += 100.0
    folder = tmp_path / "plugins" / "profile" / "run"
    folder.mkdir(parents=True)
    with gzip.open(folder / "host.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": meta + events}, f)

    s = ts.summarize_trace(tmp_path, calls=2, flops=1e9)
    assert s["device_events"] == 10 and s["kernels_per_call"] == 5
    assert s["kernel_ms_per_call"] == pytest.approx(0.110)  # 100 us + the 10 us overlapping copy
    assert s["busy_ms_per_call"] == pytest.approx(0.100)  # the overlap counted once
    assert s["span_ms_per_call"] == pytest.approx(0.150)  # 100 + 100 + 100 (gap) us over 2 calls
    assert s["idle_fraction"] == pytest.approx(1 / 3)
    cats = s["by_category"]
    assert cats["gemm"]["ms_per_call"] == pytest.approx(0.050) and cats["attention"]["ms_per_call"] == pytest.approx(0.030)
    assert cats["copy"]["kernels_per_call"] == 2 and cats["other"]["ms_per_call"] == pytest.approx(0.010)
    assert s["matmul_tflops"] == pytest.approx(1e9 / 80e-6 / 1e12)
    assert s["limit"].startswith("launch/host bound") and s["top_kernels"][0]["name"].startswith("sm90_xmma_gemm")
    with pytest.raises(FileNotFoundError, match="no \\*.trace.json.gz"):
        ts.summarize_trace(tmp_path / "plugins" / "none", calls=2)
    with pytest.raises(ValueError, match="calls: expected >= 1, got 0"):
        ts.summarize_events([], 0)


def test_score_horizon_selection_rows_truncate_and_anchor():
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    sh = load_script("experiments/score_horizon.py")
    source = np.array([[0, 1, SOURCE_PRIMITIVE]])
    gain = np.array([[0.1, 0.2, 0.5]])
    # per-step pair scores [S=1, C=3, H=2]: the primitive leads at step 1, policy sample 1 overall
    per_step = np.array([[[0.0, 0.0], [0.1, 0.9], [0.5, -0.5]]])
    rows = sh.selection_rows(gain, source, {("imagined", "consecutive"): per_step, ("imagined", "anchored"): per_step},
                             (1, 2))
    by = {(r["rule"], r["k"], r["candidates"]): r for r in rows}
    assert len(rows) == 8
    assert by["consecutive", 1, "all"]["selection_gain"] == pytest.approx(0.5)
    assert by["consecutive", 1, "all"]["primitive_rate"] == 1.0
    assert by["consecutive", 2, "all"]["selection_gain"] == pytest.approx(0.2)  # sums 0, 1.0, 0
    assert by["anchored", 2, "all"]["selection_gain"] == pytest.approx(0.2)  # step 2 alone: 0, 0.9, -0.5
    assert by["consecutive", 1, "policy_samples"]["selection_gain"] == pytest.approx(0.2)
    assert by["consecutive", 1, "policy_samples"]["primitive_rate"] == 0.0
    assert by["consecutive", 1, "all"]["over_policy"] == pytest.approx(0.4)  # the primitive over slot 0


def test_score_horizon_from_arrays_and_paired_baseline(tmp_path):
    """--from-arrays reports from saved arrays; --baseline adds this run's gain over the baseline's pick,
    state by state, and refuses arrays of other states."""
    from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE

    sh = load_script("experiments/score_horizon.py")
    gain = np.array([[0.1, 0.2, 0.5], [0.3, 0.0, 0.0]])
    source = np.array([[0, 1, SOURCE_PRIMITIVE]] * 2)
    # per-step scores [S=2, C=3, H=2]; the new bundle picks candidate 2 then 0, the baseline 1 then 1
    new = np.array([[[0, 0], [0, 0], [1, 1]], [[1, 1], [0, 0], [0, 0]]], float)
    old = np.array([[[0, 0], [1, 1], [0, 0]], [[0, 0], [1, 1], [0, 0]]], float)
    real = np.array([[[0, 0], [1, 0], [2, 0]], [[0, 0], [1, 1], [0, 0]]], float)  # ranks 0 < 1 < 2, then 1 top
    np.savez(tmp_path / "new.npz", gain=gain, source=source, imagined_consecutive=new, real_consecutive=real)
    np.savez(tmp_path / "old.npz", gain=gain, source=source, imagined_consecutive=old, real_consecutive=real)
    sh.main(sh.Args(from_arrays=str(tmp_path / "new.npz"), baseline=str(tmp_path / "old.npz"), horizons=(2,),
                    results=str(tmp_path / "out")))
    out = json.loads((tmp_path / "out" / "score_horizon.json").read_text())
    rows = {r["candidates"]: r for r in out["rows"] if r["frames"] == "imagined"}
    assert rows["all"]["selection_gain"] == pytest.approx(0.4)  # picks 0.5 and 0.3
    assert rows["all"]["over_baseline"] == pytest.approx(((0.5 - 0.2) + (0.3 - 0.0)) / 2)
    assert rows["policy_samples"]["over_baseline"] == pytest.approx(((0.1 - 0.2) + (0.3 - 0.0)) / 2)
    agree = out["summary"]["within_state_spearman"]
    assert agree["imagined/all"]["mean"] == pytest.approx((np.sqrt(3) / 2 + 1) / 2)  # ties rank 1.5, 1.5
    assert agree["imagined/policy_samples"]["n"] == 1  # state 0's two samples score alike: no ranking
    im_real = out["summary"]["imagined_real_spearman"]
    # state 0: imagined (0, 0, 2) against real (0, 1, 2) -> sqrt(3)/2; state 1: (2, 0, 0) against (0, 2, 0) -> -1/2
    assert im_real["all"]["mean"] == pytest.approx((np.sqrt(3) / 2 - 0.5) / 2)
    assert im_real["policy_samples"]["n"] == 1  # state 0's imagined samples tie again
    np.savez(tmp_path / "other.npz", gain=gain[:1], source=source[:1], imagined_consecutive=old[:1])
    with pytest.raises(ValueError, match="not the same probe states"):
        sh.main(sh.Args(from_arrays=str(tmp_path / "new.npz"), baseline=str(tmp_path / "other.npz"), horizons=(2,),
                        results=str(tmp_path / "out")))
    with pytest.raises(ValueError, match="horizons: expected values in 1..2"):
        sh.main(sh.Args(from_arrays=str(tmp_path / "new.npz"), horizons=(3,), results=str(tmp_path / "out")))


@pytest.mark.slow  # ~230 s of CPU compilation (the probe program again); test_probe covers clip_scores
def test_score_horizon_runs_on_the_tiny_preset(tmp_path):
    from dreamsteer_jax.bundle import save_random_bundle
    from dreamsteer_jax.configs import get_config

    save_random_bundle(tmp_path / "bundle", "tiny")
    h = get_config("tiny").steer.horizon
    sh = load_script("experiments/score_horizon.py")
    with pytest.raises(ValueError, match=f"horizons: expected values in 1..{h}"):
        sh.main(sh.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", horizons=(h + 1,), results=str(tmp_path)))
    sh.main(sh.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", states=2, batch=2, horizons=(1, h),
                    results=str(tmp_path)))
    data = json.loads((tmp_path / "score_horizon.json").read_text())
    rows = data["rows"]
    assert len(rows) == 2 * 3 * 2 * 2 and {r["frames"] for r in rows} == {"imagined", "real"}  # frames, rules, k, pools
    assert {r["rule"] for r in rows} == {"consecutive", "anchored", "cross"}
    by = {(r["frames"], r["rule"], r["k"], r["candidates"]): r for r in rows}
    for frames in ("imagined", "real"):  # one pair: both rules score the first frame alike
        for cands in ("all", "policy_samples"):
            assert by[frames, "anchored", 1, cands]["selection_gain"] == by[frames, "consecutive", 1, cands][
                "selection_gain"]
            assert by[frames, "consecutive", 1, "policy_samples"]["primitive_rate"] == 0.0
    s = data["summary"]
    assert s["random"] <= s["best"] and s["best_policy_sample"] <= s["best"] and s["states"] == 2


def test_instruction_contrast_names_other_objects_and_scores_every_clip(tmp_path):
    """Each clip is scored under its own instruction and those naming its scene's distractors (or,
    outside the instruction-following scenes, the task's other objects); with a random critic the
    figures exist and accuracy is a share of the scored clips."""
    from dreamsteer_jax.bundle import save_random_bundle
    from dreamsteer_jax.models.text import parse_instruction
    from dreamsteer_jax.sim.tasks import IF_SCENES, get_task

    ic = load_script("experiments/instruction_contrast.py")
    task = get_task("instruction_following")
    own = task.instruction(task.object_names.index("apple"), task.receptacle_names.index("brown_box"))
    alts = ic.other_instructions(own, task)
    assert [parse_instruction(a) for a in alts] == [(task.objects[task.object_names.index(d)].display_name, "brown box")
                                                    for d in IF_SCENES["apple"][0]]
    world = get_task("world_train")
    others = ic.other_instructions(world.instruction(1, 1), world)
    assert sorted(parse_instruction(a)[0] for a in others) == sorted(
        o.display_name for i, o in enumerate(world.objects) if i != 1)
    assert ic.clip_starts(np.array([[1, 1, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0]], bool), 2, 1) == [(0, 0), (0, 1), (0, 2)]

    save_random_bundle(tmp_path / "bundle", "tiny")
    args = ic.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", episodes=2, horizon=2, stride=2,
                   min_gain=-1.0, results=str(tmp_path))
    ic.main(args)
    out = json.loads((tmp_path / "instruction_contrast.json").read_text())
    total = out["rows"][-1]
    assert total["scene"] == "all" and total["clips"] == sum(r["clips"] for r in out["rows"][:-1]) > 0
    assert 0.0 <= out["summary"]["instruction_accuracy"] <= 1.0 and out["summary"]["chance_accuracy"] == 0.25
    assert out["meta"]["bundle"]
    scenes = out["rows"][:-1]
    assert all(len(r["correct_bits"]) == r["clips"] for r in scenes)
    assert sum(r["correct_bits"].count("1") for r in scenes) == round(out["summary"]["instruction_accuracy"] * total["clips"])
    # the same critic on the same clips, as an ensemble with itself (the mean of equal scores is each of them),
    # paired with the first run: no clip changes
    first = tmp_path / "first.json"
    (tmp_path / "instruction_contrast.json").rename(first)
    ic.main(dataclasses.replace(args, paired_with=str(first), ensemble_with=(str(tmp_path / "bundle"),)))
    again = json.loads((tmp_path / "instruction_contrast.json").read_text())["summary"]
    paired = again["paired_vs"]
    assert paired["all"]["diff"] == 0.0 and paired["all"]["pairs"] == total["clips"] and paired["bundle"] == out["meta"]["bundle"]
    assert again["ensemble"] == [out["meta"]["bundle"]] * 2 and "ensemble" not in out["summary"]
    # a member that scores another view is refused before any clip is probed
    save_random_bundle(tmp_path / "other_view", "tiny", overrides=("steer.score_view=1",))
    with pytest.raises(ValueError, match="steer.score_view expected 0 .*got 1"):
        ic.main(dataclasses.replace(args, ensemble_with=(str(tmp_path / "other_view"),)))
    assert len(out["summary"]["clips_sha1"]) == 40  # the same clips in both runs, or the pairing above is refused


def test_instruction_contrast_pairs_two_critics_clip_by_clip_and_refuses_other_clips(tmp_path):
    ic = load_script("experiments/instruction_contrast.py")
    new = [{"scene": "apple", "correct_bits": "1100"}, {"scene": "banana", "correct_bits": "10"}, {"scene": "all"}]
    old = [{"scene": "apple", "correct_bits": "0100"}, {"scene": "banana", "correct_bits": "01"}, {"scene": "all"}]
    out = ic.paired_accuracy(new, old)
    assert (out["all"]["diff"], out["all"]["only_first"], out["all"]["only_second"]) == (pytest.approx(1 / 6), 2, 1)
    assert out["apple"]["diff"] == 0.25 and out["banana"]["diff"] == 0.0
    with pytest.raises(ValueError, match="other clips"):
        ic.paired_accuracy(new, [{**old[0], "correct_bits": "010"}, old[1]])
    with pytest.raises(ValueError, match="clips_sha1 ab here, cd"):  # same counts, other pixels
        ic.paired_accuracy(new, old, "ab", "cd")
    assert ic.paired_accuracy(new, old, "ab", None) == out  # an earlier file without a digest: counts only
    with pytest.raises(ValueError, match="no correct_bits"):
        ic.paired_accuracy(new, [{"scene": "apple", "clips": 4}])
    # a --paired-with file without bits is refused before anything is probed (no bundle at that path)
    (tmp_path / "old.json").write_text(json.dumps({"meta": {}, "rows": [{"scene": "apple", "clips": 4}]}))
    with pytest.raises(ValueError, match="--paired-with"):
        ic.main(ic.Args(checkpoints=str(tmp_path / "no_bundle"), paired_with=str(tmp_path / "old.json")))


def test_value_train_cost_times_each_part_of_a_critic_step(tmp_path):
    vc = load_script("benchmarks/value_train_cost.py")
    vc.main(vc.Args(preset="tiny", checkpoints=str(tmp_path / "none"), steps=2, results=str(tmp_path)))
    data = read(tmp_path, "value_train_cost")
    rows = {r["variant"]: r for r in data["rows"]}
    assert list(rows) == ["host_pairs", "reconstruct", "imagine", "fit_cached", "fit_inline"]
    assert all(r["median_ms"] > 0 and r["calls"] == 2 for r in rows.values())
    summary = data["summary"]
    assert summary["weights"] == "random" and summary["imagined_windows"] == max(1, round(0.3 * summary["batch"]))
    assert summary["imagined_pairs"] == summary["imagined_windows"]  # one pair per clip by default
    assert summary["pair_share"] == pytest.approx(1 - rows["fit_cached"]["median_ms"] / rows["fit_inline"]["median_ms"])
    with pytest.raises(ValueError, match="Args.steps: expected >= 1, got 0"):
        vc.main(vc.Args(preset="tiny", steps=0, results=str(tmp_path)))


def test_overlay_draws_runs_of_one_table_as_labelled_series(tmp_path, monkeypatch):
    plot_tables = load_script("experiments/plot_tables.py")

    drawn = {}
    monkeypatch.setattr(plot_tables, "plot_table", lambda name, rows, summary, path: drawn.update(name=name, rows=rows))
    paths = []
    for label, ks in (("H200", (1, 7)), ("H100", (7, 32))):
        path = tmp_path / f"{label}.json"
        path.write_text(json.dumps({"meta": {"name": "proposal_count"},
                                    "rows": [{"method": "policy+steer", "object": "blue_tape", "k": k, "rate": 0.2} for k in ks]}))
        paths.append(f"{path}={label}")
    plot_tables.overlay(tuple(paths), tmp_path / "k.png")
    assert drawn["name"] == "proposal_count"
    assert [(r["method"], r["k"]) for r in drawn["rows"]] == [
        ("policy+steer (H200)", 1), ("policy+steer (H200)", 7), ("policy+steer (H100)", 7), ("policy+steer (H100)", 32)]
    (tmp_path / "if.json").write_text(json.dumps({"meta": {"name": "instruction_following"}, "rows": []}))
    with pytest.raises(ValueError, match=r"files of one table, got tables \['instruction_following', 'proposal_count'\]"):
        plot_tables.overlay((paths[0], f"{tmp_path / 'if.json'}=x"), tmp_path / "k.png")
    with pytest.raises(ValueError, match=r"expected PATH=LABEL, got 'nolabel'"):
        plot_tables.overlay(("nolabel",), tmp_path / "k.png")
