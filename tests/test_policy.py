"""Flow-matching action-chunk policy: protocol, shapes, sampling, masking, errors, overfitting."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dreamsteer_jax.data.scenes import SceneBatches
from dreamsteer_jax.models import policy as P
from dreamsteer_jax.models import text
from dreamsteer_jax.train import policy_train as PT
from dreamsteer_jax.train import trainer
from dreamsteer_jax.types import Observation

CFG = P.PRESETS["tiny"]
H = CFG.horizon
TOK = text.Tokenizer.from_config(CFG.text)
K = 4


def make_obs(seed=0, **override) -> Observation:
    rng = np.random.default_rng(seed)
    fields = dict(
        images=jnp.asarray(rng.integers(0, 256, (CFG.num_views, CFG.image_size, CFG.image_size, 3), dtype=np.uint8)),
        view_mask=jnp.ones((CFG.num_views,), bool),
        joint_pos=jnp.asarray(rng.normal(0, 0.5, 7), jnp.float32),
        ee_pos=jnp.asarray([0.5, 0.0, 0.3], jnp.float32),
        ee_quat=jnp.asarray([1.0, 0.0, 0.0, 0.0], jnp.float32),
        gripper_width=jnp.asarray([0.04], jnp.float32),
    )
    fields.update(override)
    return Observation(**fields)


TOKENS = jnp.asarray(TOK.encode("Pick up the mug and place it into the bowl.")[0])


@pytest.fixture(scope="module")
def policy():
    pol = P.FlowPolicy(CFG)
    params = pol.init(jax.random.key(0))
    sample = jax.jit(pol.sample, static_argnames="K")
    return pol, params, sample


def test_fills_protocol(policy):
    pol, _, _ = policy
    assert isinstance(pol, P.Policy) and pol.horizon == H


def test_sample_shapes_and_row0(policy):
    _, params, sample = policy
    obs = make_obs()
    out = sample(params, obs, TOKENS, jax.random.key(1), K=K)
    assert out.shape == (K, H + 1, 8) and out.dtype == jnp.float32
    np.testing.assert_array_equal(out[:, 0, :7], np.broadcast_to(obs.joint_pos, (K, 7)))
    assert bool(((out[..., 7] >= 0) & (out[..., 7] <= 1)).all())
    assert bool(jnp.isfinite(out).all())


def test_samples_differ_and_are_reproducible(policy):
    _, params, sample = policy
    obs = make_obs()
    a = sample(params, obs, TOKENS, jax.random.key(1), K=K)
    b = sample(params, obs, TOKENS, jax.random.key(1), K=K)
    c = sample(params, obs, TOKENS, jax.random.key(2), K=K)
    np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(a - c).max()) > 1e-3
    for i in range(K):
        for j in range(i + 1, K):
            assert float(jnp.abs(a[i, 1:] - a[j, 1:]).max()) > 1e-3, (i, j)


def test_observation_encoded_once_per_call(policy, monkeypatch):
    pol, params, _ = policy
    calls = []
    original = P.FlowPolicyModel.encode

    def counting(self, *args):
        calls.append(1)
        return original(self, *args)

    monkeypatch.setattr(P.FlowPolicyModel, "encode", counting)
    jax.eval_shape(lambda p, o, t, r: pol.sample(p, o, t, r, 5), params, make_obs(), TOKENS, jax.random.key(0))
    assert len(calls) == 1


def test_masked_view_is_ignored(policy):
    _, params, sample = policy
    mask = jnp.ones((CFG.num_views,), bool).at[1].set(False)
    a = make_obs(view_mask=mask)
    other = a.images.at[1].set(255 - a.images[1])
    b = make_obs(view_mask=mask, images=other)
    c = make_obs(view_mask=jnp.ones((CFG.num_views,), bool), images=other)
    ra = sample(params, a, TOKENS, jax.random.key(3), K=2)
    np.testing.assert_allclose(ra, sample(params, b, TOKENS, jax.random.key(3), K=2), atol=1e-6)
    assert float(jnp.abs(ra - sample(params, c, TOKENS, jax.random.key(3), K=2)).max()) > 1e-4


@pytest.mark.parametrize(
    "override, exc, match",
    [
        (dict(images=jnp.zeros((3, 16, 16, 3), jnp.uint8)), ValueError, r"obs.images: expected shape \(3, 32, 32, 3\)"),
        (dict(images=jnp.zeros((3, 32, 32, 3), jnp.float32)), TypeError, "obs.images: expected dtype uint8"),
        (dict(view_mask=jnp.ones((2,), bool)), ValueError, r"obs.view_mask: expected shape \(3,\)"),
        (dict(joint_pos=jnp.zeros((6,))), ValueError, r"obs.joint_pos: expected shape \(7,\), got \(6,\)"),
        (dict(gripper_width=jnp.zeros(())), ValueError, r"obs.gripper_width: expected shape \(1,\)"),
        (dict(ee_quat=jnp.zeros((4,), jnp.int32)), TypeError, "obs.ee_quat: expected a float dtype"),
    ],
)
def test_bad_observation_raises(policy, override, exc, match):
    pol, params, _ = policy
    with pytest.raises(exc, match=match):
        pol.sample(params, make_obs(**override), TOKENS, jax.random.key(0), 2)


@pytest.mark.parametrize("k, exc", [(0, ValueError), (-1, ValueError), (2.0, TypeError), (True, TypeError)])
def test_bad_num_samples_raises(policy, k, exc):
    pol, params, _ = policy
    with pytest.raises(exc, match="K: expected"):
        pol.sample(params, make_obs(), TOKENS, jax.random.key(0), k)


def test_bad_tokens_raise(policy):
    pol, params, _ = policy
    with pytest.raises(ValueError, match="instruction_tokens: expected shape"):
        pol.sample(params, make_obs(), TOKENS[:5], jax.random.key(0), 2)


@settings(max_examples=30, deadline=None)
@given(
    hnp.arrays(np.float32, (H + 1, 8), elements=st.floats(-3, 3, width=32)),
    hnp.arrays(np.float32, (7,), elements=st.floats(-3, 3, width=32)),
)
def test_relative_roundtrip(chunk, q):
    chunk = chunk.copy()
    chunk[0, :7] = q
    chunk[:, 7] = np.clip(chunk[:, 7], 0, 1)
    back = P.relative_to_chunk(P.chunk_to_relative(jnp.asarray(chunk), jnp.asarray(q)), jnp.asarray(q))
    np.testing.assert_allclose(back, chunk, atol=1e-5)
    np.testing.assert_array_equal(back[0, :7], q)


def test_config_validation_and_presets():
    with pytest.raises(ValueError, match="PolicyConfig.width"):
        dataclasses.replace(CFG, width=66)
    with pytest.raises(ValueError, match="PolicyConfig.enc_channels/enc_strides"):
        dataclasses.replace(CFG, enc_strides=(2,))
    counts = {
        name: trainer.abstract_param_count(lambda c=c: P.FlowPolicyModel(c, rngs=nnx.Rngs(0)))
        for name, c in P.PRESETS.items()
    }
    assert counts["tiny"] < counts["sim"] < counts["paper"]


# ----- data preparation and training ---------------------------------------------------------
def test_policy_examples_alignment():
    raw = PT.fake_batch(6, H + 1, seed=3)
    raw["valid"][0, 4:] = False  # an episode ending inside the window
    ex = PT.policy_examples(raw, TOK, H)
    assert ex["chunk"].shape == (6, H + 1, 8) and ex["tokens"].shape == (6, CFG.text.max_len)
    np.testing.assert_array_equal(ex["chunk"][:, 0, :7], raw["joint_pos"][:, 0])
    np.testing.assert_array_equal(ex["chunk"][1:, 1:], raw["joint_targets"][1:, :H])
    np.testing.assert_array_equal(ex["chunk"][0, 1:5], raw["joint_targets"][0, :4])
    np.testing.assert_array_equal(ex["chunk"][0, 5:], np.repeat(raw["joint_targets"][0, 3:4], H - 4, 0))
    assert ex["weight"].tolist() == [1.0] * 6
    with pytest.raises(ValueError, match=f"expected T >= horizon={H}, got T=5"):
        PT.policy_examples(PT.fake_batch(2, 5), TOK, H)
    with pytest.raises(KeyError, match="joint_targets"):
        PT.policy_examples({k: v for k, v in raw.items() if k != "joint_targets"}, TOK, H)


@pytest.fixture(scope="module")
def overfit():
    raw = PT.fake_batch(8, H + 1, seed=0)
    tcfg = trainer.TrainConfig(
        steps=160, batch_size=8, lr=3e-3, warmup_steps=10, weight_decay=0.0, log_every=20, ckpt_every=10_000
    )
    model, history = PT.train_policy(CFG, lambda step: raw, tcfg, None, stats_batches=1, progress=False)
    examples = jax.tree.map(jnp.asarray, PT.policy_examples(raw, TOK, H))
    return raw, model, history, examples


def test_tiny_policy_overfits_demos(overfit):
    raw, model, history, examples = overfit
    losses = [row["loss"] for row in history]
    assert np.mean(losses[-3:]) < 0.4 * losses[0], losses
    err = float(jax.jit(PT.chunk_error)(model, examples, jax.random.key(0)))
    untrained = P.FlowPolicyModel(CFG, rngs=nnx.Rngs(0))
    untrained.set_stats(**PT.action_stats([jax.tree.map(np.asarray, examples)]))
    err0 = float(jax.jit(PT.chunk_error)(untrained, examples, jax.random.key(0)))
    still = float(jnp.abs(examples["chunk"][:, 1:, :7] - examples["joint_pos"][:, None]).mean())
    assert err < 0.3 * err0 and err < 0.5 * still, (err, err0, still)


def named_cube_position(raw) -> np.ndarray:
    """f32[B, 3]: where fake_batch draws the named cube in view 0 at window step 0 (read off its
    colour), as (x, y) in [0, 1) and z = 0: a label the localisation head can learn."""
    colours = np.array([PT._COLORS[i.split()[3]] for i in raw["instruction"]])
    hit = np.all(raw["images"][:, 0, 0] == colours[:, None, None], axis=-1)  # [B, h, w]
    ys, xs = [np.array([np.nonzero(m)[k].mean() for m in hit]) for k in (0, 1)]
    size = raw["images"].shape[-2]
    return np.stack([xs / size, ys / size, np.zeros_like(xs)], -1).astype(np.float32)


def test_auxiliary_target_head_learns_and_leaves_sampling_alone():
    cfg = dataclasses.replace(CFG, target_loss_weight=1.0)
    raw = PT.fake_batch(8, H + 1, seed=0)
    ex0 = PT.policy_examples({k: v for k, v in raw.items() if k != "target_pos"}, TOK, H)
    raw["target_pos"] = np.repeat(named_cube_position(raw)[:, None], H + 1, 1)
    tcfg = trainer.TrainConfig(steps=120, batch_size=8, lr=3e-3, warmup_steps=10, weight_decay=0.0, log_every=20,
                               ckpt_every=10_000)
    model, history = PT.train_policy(cfg, lambda step: raw, tcfg, None, stats_batches=1, progress=False)
    target = [row["target_mse"] for row in history]
    assert target[-1] < 0.3 * target[0], target
    # sampling is the same function with or without the head
    plain = P.FlowPolicyModel(CFG, rngs=nnx.Rngs(0))
    with_head = P.FlowPolicyModel(cfg, rngs=nnx.Rngs(0))
    obs = make_obs(1)
    a = plain.sample(obs, TOKENS, jax.random.key(2), 2)
    b = with_head.sample(obs, TOKENS, jax.random.key(2), 2)
    np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(KeyError, match="needs a 'target_pos' label"):
        PT.policy_loss(with_head, jax.tree.map(jnp.asarray, ex0), jax.random.key(0))
    with pytest.raises(ValueError, match="PolicyConfig.target_loss_weight"):
        dataclasses.replace(CFG, target_loss_weight=-1.0)


def test_label_only_scenes_train_the_localisation_head():
    """``scene_batch``: label-only scenes (no chunk, no proprio) enter the localisation loss of
    every step (their own metric falls as the head learns them) and need the head."""
    cfg = dataclasses.replace(CFG, target_loss_weight=1.0)
    raw = PT.fake_batch(8, H + 1, seed=0)
    target = named_cube_position(raw)
    raw["target_pos"] = np.repeat(target[:, None], H + 1, 1)
    scenes = dict(images=raw["images"][:, 0], view_mask=raw["view_mask"][:, 0], target_pos=target,
                  instruction=raw["instruction"])
    batches = SceneBatches(scenes, batch_size=4, seed=1)
    # deterministic in (seed, step), as a resumed run needs: a fresh sampler repeats the batch
    np.testing.assert_array_equal(batches(3)["target_pos"], SceneBatches(scenes, 4, seed=1)(3)["target_pos"])
    tcfg = trainer.TrainConfig(steps=120, batch_size=8, lr=3e-3, warmup_steps=10, weight_decay=0.0, log_every=20,
                               ckpt_every=10_000)
    _, history = PT.train_policy(cfg, lambda step: raw, tcfg, None, stats_batches=1, progress=False,
                                 scene_batch=batches)
    scene = [row["scene_target_mse"] for row in history]
    assert scene[-1] < 0.3 * scene[0], scene
    with pytest.raises(ValueError, match="set policy.target_loss_weight > 0"):
        PT.train_policy(CFG, lambda step: raw, tcfg, None, progress=False, scene_batch=batches)
    with pytest.raises(ValueError, match=r"SceneBatches.batch_size: expected in \[1, 8\]"):
        SceneBatches(scenes, batch_size=9)
    with pytest.raises(KeyError, match="missing fields \\['target_pos'\\]"):
        SceneBatches({k: v for k, v in scenes.items() if k != "target_pos"}, batch_size=2)


def test_stats_are_stored_with_the_params(overfit):
    _, model, _, examples = overfit
    stats = PT.action_stats([jax.tree.map(np.asarray, examples)])
    np.testing.assert_allclose(model.action_mean[...], stats["action_mean"], atol=1e-6)
    assert float(model.action_std[0, 0]) == 1.0  # row 0 joint deltas are always 0: std 1
    _, params = P.FlowPolicy.from_model(model)
    assert "action_std" in params and "proprio_mean" in params


def test_grid_view_tokens_sample_mask_views_and_learn():
    """``view_tokens="grid"``: the context gains V * g * g grid cells; an absent view's cells are
    ignored like its pooled token; the policy still fits a small demo set."""
    cfg = dataclasses.replace(CFG, view_tokens="grid")
    pol = P.FlowPolicy(cfg)
    params = pol.init(jax.random.key(0))
    sample = jax.jit(pol.sample, static_argnames="K")
    g = cfg.grid_size
    ctx = P.FlowPolicyModel(cfg, rngs=nnx.Rngs(0)).encode(make_obs(), TOKENS)
    assert ctx.mask.shape == (cfg.num_views * (g * g + 1) + 2,)
    mask = jnp.ones((cfg.num_views,), bool).at[1].set(False)
    a = make_obs(view_mask=mask)
    b = make_obs(view_mask=mask, images=a.images.at[1].set(255 - a.images[1]))
    ra = sample(params, a, TOKENS, jax.random.key(3), K=2)
    assert ra.shape == (2, H + 1, 8)
    np.testing.assert_allclose(ra, sample(params, b, TOKENS, jax.random.key(3), K=2), atol=1e-6)
    raw = PT.fake_batch(8, H + 1, seed=0)
    tcfg = trainer.TrainConfig(steps=60, batch_size=8, lr=3e-3, warmup_steps=5, weight_decay=0.0, log_every=10,
                               ckpt_every=10_000)
    _, history = PT.train_policy(cfg, lambda step: raw, tcfg, None, stats_batches=1, progress=False)
    losses = [row["loss"] for row in history]
    assert np.mean(losses[-2:]) < 0.5 * losses[0], losses
    with pytest.raises(ValueError, match="PolicyConfig.view_tokens: expected 'pooled' or 'grid', got 'cells'"):
        dataclasses.replace(CFG, view_tokens="cells")
