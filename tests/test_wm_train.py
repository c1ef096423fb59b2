"""World-model losses, curriculum, fake data, and training (loss falls, resume, bundles)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.models import vision
from dreamsteer_jax.models import world_model as wm
from dreamsteer_jax.train import wm_losses as L
from dreamsteer_jax.train import wm_train as wt
from dreamsteer_jax.train.trainer import TrainConfig

VCFG, WCFG = vision.PRESETS["tiny"], wm.PRESETS["tiny"]
TOK = vision.ConvTokenizer(VCFG)
LOSS_CFG = L.WMLossConfig(h_rollout=4, tf_only_steps=6, ramp_steps=10, max_open_loop_fraction=0.5)
TRAIN_CFG = TrainConfig(steps=60, batch_size=4, lr=1.5e-3, warmup_steps=5, log_every=1, ckpt_every=10, seed=0)
TINY_VIEWS = (True, False, True)  # tiny renders ("left", "wrist"); "right" is masked
DATA = [wt.fake_batch(WCFG, VCFG, seed, batch_size=4, window=6, views_present=TINY_VIEWS) for seed in range(3)]


def get_batch(step: int) -> dict:
    return DATA[step % len(DATA)]


@pytest.fixture(scope="module")
def vision_params():
    return TOK.init(jax.random.key(42))  # frozen, untrained: random but fixed features


@pytest.fixture(scope="module")
def module(vision_params):
    m = wt.WMTrainModule(wm.WorldModel(WCFG, rngs=nnx.Rngs(0)), TOK, vision_params)
    m.wm.out_proj.kernel[...] = 0.1 * jax.random.normal(jax.random.key(1), m.wm.out_proj.kernel.shape)
    return m


@pytest.fixture(scope="module")
def losses():
    fns = wt.make_losses(LOSS_CFG)
    graphdef, state = nnx.split(wt.WMTrainModule(wm.WorldModel(WCFG, rngs=nnx.Rngs(0)), TOK, TOK.init(jax.random.key(0))))
    del state
    return {k: jax.jit(lambda s, b, f=f: f(nnx.merge(graphdef, s), b, None)) for k, f in fns.items()}


def jbatch(b):
    return {k: jnp.asarray(v) for k, v in b.items() if v.dtype != object}


def test_fake_batch_follows_the_data_contract():
    b = wt.fake_batch(WCFG, VCFG, 0, batch_size=3, window=5, p_truncated=1.0, views_present=TINY_VIEWS)
    shapes = {"images": (3, 5, 3, 32, 32, 3), "view_mask": (3, 5, 3), "joint_pos": (3, 5, 7), "ee_pos": (3, 5, 3),
              "ee_quat": (3, 5, 4), "gripper_width": (3, 5, 1), "actions": (3, 5, 7), "joint_targets": (3, 5, 8),
              "progress": (3, 5), "success": (3, 5), "valid": (3, 5), "instruction": (3,), "object_id": (3,)}
    assert {k: v.shape for k, v in b.items()} == shapes
    assert b["images"].dtype == np.uint8 and b["valid"].dtype == bool and b["actions"].dtype == np.float32
    assert not b["view_mask"][..., 1].any() and b["view_mask"][..., [0, 2]].all()
    assert not b["images"][:, :, 1].any() and b["images"][:, :, 0].any()
    for i in range(3):
        n = int(b["valid"][i].sum())
        assert b["valid"][i, :n].all() and not b["valid"][i, n:].any()
        np.testing.assert_allclose(b["ee_pos"][i, 1:n], b["ee_pos"][i, : n - 1] + b["actions"][i, : n - 1, :3], atol=1e-5)
        np.testing.assert_array_equal(b["actions"][i, n - 1 :], 0.0)  # last step of an episode: zeros
        np.testing.assert_array_equal(b["images"][i, n:], np.broadcast_to(b["images"][i, n - 1], b["images"][i, n:].shape))
    np.testing.assert_array_equal(wt.fake_batch(WCFG, VCFG, 7)["images"], wt.fake_batch(WCFG, VCFG, 7)["images"])


def test_curriculum_is_deterministic_and_ramps():
    sched = L.curriculum(L.WMLossConfig(tf_only_steps=100, ramp_steps=200, max_open_loop_fraction=0.5))
    names = [sched(s) for s in range(2000)]
    assert set(names[:100]) == {L.TEACHER_FORCING}
    assert names == [sched(s) for s in range(2000)]
    late = names[300:]
    assert abs(late.count(L.OPEN_LOOP) / len(late) - 0.5) < 0.02
    assert names[100:200].count(L.OPEN_LOOP) < names[200:300].count(L.OPEN_LOOP)
    with pytest.raises(ValueError, match="max_open_loop_fraction"):
        L.WMLossConfig(max_open_loop_fraction=1.5)


@given(steps=st.integers(0, 50), ramp=st.integers(0, 50), frac=st.floats(0, 1), step=st.integers(0, 500))
@settings(max_examples=50, deadline=None)
def test_open_loop_fraction_bounds(steps, ramp, frac, step):
    cfg = L.WMLossConfig(tf_only_steps=steps, ramp_steps=ramp, max_open_loop_fraction=frac)
    f = L.open_loop_fraction(cfg, step)
    assert 0.0 <= f <= frac + 1e-12
    assert (f == 0.0) if step < steps else True


def test_zero_head_teacher_forcing_equals_copy_baseline(losses, vision_params):
    fresh = wt.WMTrainModule(wm.WorldModel(WCFG, rngs=nnx.Rngs(5)), TOK, vision_params)
    loss, metrics = losses[L.TEACHER_FORCING](nnx.state(fresh), jbatch(DATA[0]))
    np.testing.assert_allclose(loss, metrics["copy_mse"], rtol=1e-5)
    assert float(loss) > 0


@pytest.mark.parametrize("objective", [L.TEACHER_FORCING, L.OPEN_LOOP])
def test_masked_views_and_invalid_steps_do_not_change_the_loss(losses, module, objective):
    fn, state = losses[objective], nnx.state(module)
    b = dict(DATA[1])
    b["valid"] = b["valid"].copy()
    b["valid"][0, 4:] = False
    b["view_mask"] = b["view_mask"].copy()
    b["view_mask"][1, :, 2] = False
    base = fn(state, jbatch(b))[0]
    noisy = dict(b, images=b["images"].copy())
    noisy["images"][0, 4:] = 255 - noisy["images"][0, 4:]  # frames past the episode's end
    noisy["images"][1, :, 2] = 0  # window 1's absent view
    np.testing.assert_allclose(fn(state, jbatch(noisy))[0], base, rtol=1e-5)
    present = dict(noisy, view_mask=np.ones_like(b["view_mask"]))
    assert not np.isclose(float(fn(state, jbatch(present))[0]), float(base), rtol=1e-3)


def test_open_loop_needs_a_long_enough_window(module):
    short = wt.fake_batch(WCFG, VCFG, 0, batch_size=2, window=4)
    z, ctl, vm, valid = wt._inputs(module, jbatch(short))
    with pytest.raises(ValueError, match="h_rollout=4 needs >= 6"):
        L.open_loop_loss(module.wm, z, ctl, vm, valid, 4)
    with pytest.raises(KeyError, match="ee_quat"):
        wt._inputs(module, {k: v for k, v in jbatch(short).items() if k != "ee_quat"})


def test_tokenizer_is_frozen(module):
    params = nnx.split(module, nnx.Param, ...)[1]
    n_wm = len(jax.tree.leaves(nnx.state(module.wm, nnx.Param)))
    assert len(jax.tree.leaves(params)) == n_wm  # nothing of the tokenizer is trainable

    def loss_of_vision(vparams):
        m = wt.WMTrainModule(module.wm, TOK, vparams)
        return L.teacher_forcing_loss(m.wm, *wt._inputs(m, jbatch(DATA[0])))[0]

    grads = jax.grad(loss_of_vision)(module.vision.get_value())
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, vision_params):
    out = str(tmp_path_factory.mktemp("wm"))
    params, hist = wt.train_world_model(WCFG, TOK, vision_params, get_batch, TRAIN_CFG, out, loss_cfg=LOSS_CFG, progress=False)
    return dict(out=out, params=params, hist=hist)


def eval_losses(losses, module) -> dict:
    """Objective -> mean loss over the training batches (and TF's copy baseline)."""
    state = nnx.state(module)
    out = {}
    for name, fn in losses.items():
        vals = [fn(state, jbatch(b)) for b in DATA]
        out[name] = float(np.mean([v[0] for v in vals]))
        if name == L.TEACHER_FORCING:
            out["copy"] = float(np.mean([v[1]["copy_mse"] for v in vals]))
    return out


def test_loss_falls_on_a_tiny_dataset(trained, losses, vision_params):
    hist = trained["hist"]
    assert {r["objective"] for r in hist} == {L.TEACHER_FORCING, L.OPEN_LOOP}
    initial = wt.WMTrainModule(wm.WorldModel(WCFG, rngs=nnx.Rngs(TRAIN_CFG.seed)), TOK, vision_params)
    before = eval_losses(losses, initial)
    after = eval_losses(losses, wt.WMTrainModule(trained["params"].merge(), TOK, vision_params))
    assert before[L.TEACHER_FORCING] == pytest.approx(before["copy"], rel=1e-5)  # zero head: "nothing moves"
    assert after[L.TEACHER_FORCING] < 0.95 * before[L.TEACHER_FORCING], (before, after)
    assert after[L.OPEN_LOOP] < 0.9 * before[L.OPEN_LOOP], (before, after)
    rows = [json.loads(ln) for ln in open(f"{trained['out']}/metrics.jsonl")]
    assert rows[-1]["step"] == TRAIN_CFG.steps and len(rows) == TRAIN_CFG.steps


def test_bundle_roundtrip_gives_identical_predictions(trained, vision_params):
    loaded = wt.load_world_model(WCFG, f"{trained['out']}/world_model")
    b = jbatch(DATA[2])
    m = wt.WMTrainModule(wm.WorldModel(WCFG, rngs=nnx.Rngs(0)), TOK, vision_params)
    z = m.encode(b["images"][0])
    ctl = {f: b[f][0] for f in ("actions", "ee_pos", "ee_quat", "gripper_width")}
    fwd = jax.jit(wm.forward)
    np.testing.assert_array_equal(fwd(loaded, z, ctl, jnp.ones(3, bool)), fwd(trained["params"], z, ctl, jnp.ones(3, bool)))


class Crash(Exception):
    pass


def test_training_resumes_at_the_saved_step(tmp_path, trained, vision_params):
    def crashing(step):
        if step == 13:
            raise Crash
        return get_batch(step)

    with pytest.raises(Crash):
        wt.train_world_model(WCFG, TOK, vision_params, crashing, TRAIN_CFG, str(tmp_path), loss_cfg=LOSS_CFG, progress=False)
    params, hist = wt.train_world_model(WCFG, TOK, vision_params, get_batch, TRAIN_CFG, str(tmp_path), loss_cfg=LOSS_CFG, progress=False)
    assert hist[0]["step"] == 11  # resumed from the step-10 checkpoint
    a = jax.tree.leaves(nnx.filter_state(params.state, nnx.Param))
    b = jax.tree.leaves(nnx.filter_state(trained["params"].state, nnx.Param))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_warm_start_continues_the_weights_and_the_curriculum(trained, losses, vision_params):
    cfg = dataclasses.replace(TRAIN_CFG, steps=6)
    run = lambda **warm: wt.train_world_model(WCFG, TOK, vision_params, get_batch, cfg, None,  # noqa: E731
                                              loss_cfg=LOSS_CFG, progress=False, **warm)[1]
    fresh = run()
    warm = run(init=trained["params"].merge(), init_step=TRAIN_CFG.steps)
    assert {r["objective"] for r in fresh} == {L.TEACHER_FORCING}  # steps < tf_only_steps
    assert L.OPEN_LOOP in {r["objective"] for r in warm}  # the curriculum went on at step 60
    # step 1's loss is the initial weights' loss on batch 0: the trained ones, not a fresh init
    start = nnx.state(wt.WMTrainModule(trained["params"].merge(), TOK, vision_params))
    expected = float(losses[warm[0]["objective"]](start, jbatch(get_batch(0)))[0])
    assert warm[0]["loss"] == pytest.approx(expected, rel=1e-4)
    assert fresh[0]["loss"] != pytest.approx(warm[0]["loss"], rel=1e-2)
