"""The open-loop probe (``eval.probe``) on the tiny preset with random weights: output shapes and
the definitions the quality reports rest on (copy-last baseline, scores of real and reconstructed
frames, progress gain)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamsteer_jax.bundle import random_bundle
from dreamsteer_jax.eval.closed_loop import instruction_table
from dreamsteer_jax.eval.probe import clip_scores, make_probe, probe_states
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.sim.env import make_env
from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE
from dreamsteer_jax.steer.pipeline import SteerConfig, decode_view, score_frames, true_rollouts

SAMPLES, STATES = 2, 2
pytestmark = pytest.mark.xdist_group("probe")  # one worker builds the module fixture once


@pytest.fixture(scope="module")
def probed():
    cfg, system, params = random_bundle("tiny")
    env = make_env("heldout_ood", dataclasses.replace(cfg.env, episode_length=20))
    steer_cfg = SteerConfig(max_samples=SAMPLES, horizon=cfg.policy.horizon)
    keys = jax.random.split(jax.random.key(0), 2 * STATES)
    states = probe_states(env, keys[:STATES], np.array([0, 2]))
    table = jnp.asarray(instruction_table(env, text_lib.Tokenizer.from_config(cfg.policy.text)))
    tokens = table[states.target_object, states.receptacle]
    probe = jax.jit(jax.vmap(make_probe(env, system, steer_cfg), in_axes=(None, 0, 0, 0)))
    out = jax.device_get(probe(params, states, tokens, keys[STATES:]))
    return dict(cfg=cfg, system=system, params=params, env=env, states=states, tokens=tokens, out=out,
                steer_cfg=steer_cfg)


def _state(states, i):
    return jax.tree.map(lambda x: x[i], states)


def test_shapes_and_sources(probed):
    out, h = probed["out"], probed["cfg"].policy.horizon
    c = SAMPLES + 8
    s = probed["cfg"].env.render.height
    for k in ("mse_world_model", "mse_copy_last"):
        assert out[k].shape == (STATES, c, h) and np.isfinite(out[k]).all() and (out[k] >= 0).all()
    for k in ("score_real", "score_imagined", "score_reconstructed", "gain"):
        assert out[k].shape == (STATES, c) and np.isfinite(out[k]).all(), k
    assert out["real"].shape == out["imagined"].shape == (STATES, c, h, s, s, 3)
    assert out["real"].dtype == out["imagined"].dtype == np.uint8
    assert ((out["source"] >= SOURCE_PRIMITIVE).sum(1) == 8).all()
    for k in ("final_mse_cross", "final_mse_true_pairs", "final_mse_imagined_pairs"):
        assert out[k].shape == (STATES, c, c) and np.isfinite(out[k]).all() and (out[k] >= 0).all(), k
    # the diagonals are the last step's world-model MSE and zero
    np.testing.assert_allclose(np.diagonal(out["final_mse_cross"], axis1=1, axis2=2), out["mse_world_model"][:, :, -1],
                               rtol=1e-4, atol=1e-6)
    for k in ("final_mse_true_pairs", "final_mse_imagined_pairs"):
        np.testing.assert_allclose(np.diagonal(out[k], axis1=1, axis2=2), 0.0, atol=1e-6)


def test_real_scores_and_gain_follow_their_definitions(probed):
    """Rolled out again from the probed state, the candidates give the same true frames;
    score_real scores them from the observed frame, score_reconstructed scores them through the
    tokenizer from the reconstructed observed frame; gain is the privileged progress change."""
    system, params, env, out = probed["system"], probed["params"], probed["env"], probed["out"]
    v = probed["steer_cfg"].score_view
    state, tokens = _state(probed["states"], 1), probed["tokens"][1]
    cands = np.array([0, SAMPLES])  # a policy sample and a primitive

    @jax.jit  # one program: eager MJX and model calls dispatch op by op (minutes on CPU)
    def recompute(state, actions):
        obs = env.observe(state)
        images, progress = true_rollouts(env, state, actions)
        encode = lambda im: system.vision.encode(params.vision, im)  # noqa: E731
        recon = decode_view(system, params, jax.vmap(jax.vmap(encode))(images), v)
        current_recon = decode_view(system, params, encode(obs.images)[None, None], v)[0, 0]
        real = jax.vmap(lambda clip: score_frames(system, params, obs.images[v], clip, tokens))(images[:, :, v])
        rec = jax.vmap(lambda clip: score_frames(system, params, current_recon, clip, tokens))(recon)
        return obs.images[v], images[:, :, v], progress[:, -1] - env.privileged(state).progress, real, rec

    current, real_frames, gain, real, rec = jax.device_get(recompute(state, jnp.asarray(out["actions"][1, cands])))
    # a separately compiled program may round a pixel differently
    np.testing.assert_allclose(np.asarray(current, int), np.asarray(out["current"][1], int), atol=1)
    np.testing.assert_allclose(np.asarray(real_frames, int), np.asarray(out["real"][1, cands], int), atol=1)
    np.testing.assert_allclose(out["gain"][1, cands], gain, atol=1e-6)
    np.testing.assert_allclose(out["score_real"][1, cands], real, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(out["score_reconstructed"][1, cands], rec, rtol=1e-3, atol=1e-3)


def test_score_horizon_clip_scores_sum_to_the_probe_scores(probed):
    """experiments/score_horizon.py on the probe's outputs: summed over H, the consecutive
    per-step scores are the probe's trajectory scores (imagined and real); the anchored score of
    the first frame is the consecutive one; the cross score is the mean progress from every
    candidate's frame of that step; the selection rows cover every (frames, rule, k, pool)."""
    from test_benchmarks import load_script

    sh = load_script("experiments/score_horizon.py")
    out, h = probed["out"], probed["cfg"].policy.horizon
    scores = clip_scores(probed["system"], probed["params"])(probed["tokens"], out)
    scores = {k: np.asarray(v) for k, v in scores.items()}
    for frames, probe_key in (("imagined", "score_imagined"), ("real", "score_real")):
        assert scores[frames, "consecutive"].shape == scores[frames, "anchored"].shape == (STATES, SAMPLES + 8, h)
        np.testing.assert_allclose(scores[frames, "consecutive"].sum(-1), out[probe_key], rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(scores[frames, "anchored"][..., 0], scores[frames, "consecutive"][..., 0],
                                   rtol=1e-5, atol=1e-6)
        # cross: candidate j's frame t against every candidate's frame t of the same state
        s, j, t = 1, 3, h - 1
        progress = lambda a, b: float(probed["system"].value.progress(probed["params"].value, a, b,  # noqa: E731
                                                                      probed["tokens"][s]))
        fr = out[frames][s, :, t]
        want = np.mean([progress(fr[i], fr[j]) for i in range(SAMPLES + 8)])
        np.testing.assert_allclose(scores[frames, "cross"][s, j, t], want, rtol=1e-4, atol=1e-5)
    rows = sh.selection_rows(out["gain"], out["source"], scores, (1, h))
    assert len(rows) == 6 * 2 * 2
    assert all(r["primitive_rate"] == 0.0 for r in rows if r["candidates"] == "policy_samples")


def test_candidate_action_stats(probed):
    """experiments/candidate_actions.py: a translation primitive moves exactly
    primitive_displacement / H per step without rotating, the gripper primitives not at all;
    the data-kind actions come back per step with the recorded width."""
    from test_benchmarks import load_script

    from dreamsteer_jax.steer.candidates import source_groups

    ca = load_script("experiments/candidate_actions.py")
    out, cfg, h = probed["out"], probed["steer_cfg"], probed["cfg"].policy.horizon
    groups = source_groups(out["source"], "policy_samples")
    up = ca.action_stats(out["actions"][groups["up"]])
    assert up["n"] == STATES * h and up["drot_mean"] < 1e-6
    assert up["dp_mean"] == pytest.approx(cfg.primitive_displacement / h, rel=1e-4)
    assert ca.action_stats(out["actions"][groups["gripper_close"]])["grip_mean"] == 1.0
    acts = ca.data_actions(probed["env"], "primitives", episodes=2, steps=3, seed=0)
    assert acts.shape == (2, 3, 7) and np.isfinite(np.asarray(acts)).all()
