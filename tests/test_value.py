"""Pairwise progress critic: antisymmetry, trajectory score, errors, pair sampling, learning."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dreamsteer_jax.models import text
from dreamsteer_jax.models import value as V
from dreamsteer_jax.train import trainer
from dreamsteer_jax.train import value_train as VT

CFG = V.PRESETS["tiny"]
S = CFG.image_size
TOK = text.Tokenizer.from_config(CFG.text)
MUG = jnp.asarray(TOK.encode("Pick up the mug and place it into the bowl.")[0])
APPLE = jnp.asarray(TOK.encode("Pick up the apple and place it into the box.")[0])
images = hnp.arrays(np.uint8, (S, S, 3))


@pytest.fixture(scope="module")
def critic():
    c = V.ValueCritic(CFG)
    params = c.init(jax.random.key(0))
    return c, params, jax.jit(c.progress), jax.jit(c.trajectory_score)


@settings(max_examples=25, deadline=None)
@given(a=images, b=images)
def test_exactly_antisymmetric_and_zero_on_identical(critic, a, b):
    _, params, progress, _ = critic
    ab = float(progress(params, a, b, MUG))
    ba = float(progress(params, b, a, MUG))
    assert ab == -ba
    assert float(progress(params, a, a, MUG)) == 0.0
    assert -1.0 <= ab <= 1.0


def test_instruction_changes_progress(critic):
    _, params, progress, _ = critic
    rng = np.random.default_rng(0)
    a, b = (rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for _ in range(2))
    assert abs(float(progress(params, a, b, MUG)) - float(progress(params, a, b, APPLE))) > 1e-6


def test_trajectory_score_is_sum_of_consecutive_progress(critic):
    _, params, progress, score = critic
    frames = np.random.default_rng(1).integers(0, 256, (CFG.max_gap + 1, S, S, 3), dtype=np.uint8)
    total = float(score(params, frames, MUG))
    pairwise = sum(float(progress(params, frames[j - 1], frames[j], MUG)) for j in range(1, len(frames)))
    np.testing.assert_allclose(total, pairwise, atol=1e-5)
    reversed_total = float(score(params, frames[::-1].copy(), MUG))
    np.testing.assert_allclose(reversed_total, -total, atol=1e-5)
    assert float(score(params, np.repeat(frames[:1], 4, 0), MUG)) == 0.0


def test_progress_matrix_is_every_pair_of_progress(critic):
    c, params, progress, _ = critic
    images = np.random.default_rng(2).integers(0, 256, (3, S, S, 3), dtype=np.uint8)
    m = np.asarray(jax.jit(c.progress_matrix)(params, images, MUG))
    assert m.shape == (3, 3)
    for i in range(3):
        for j in range(3):
            np.testing.assert_allclose(m[i, j], float(progress(params, images[i], images[j], MUG)), atol=1e-5)
    np.testing.assert_array_equal(m, -m.T)
    np.testing.assert_array_equal(np.diagonal(m), 0.0)
    with pytest.raises(ValueError, match="images: expected shape"):
        c.progress_matrix(params, images[0], MUG)


def test_bad_inputs_raise(critic):
    c, params, _, _ = critic
    ok = jnp.zeros((S, S, 3), jnp.uint8)
    with pytest.raises(ValueError, match=rf"image_prev: expected shape \({S}, {S}, 3\), got \(16, 16, 3\)"):
        c.progress(params, jnp.zeros((16, 16, 3), jnp.uint8), ok, MUG)
    with pytest.raises(TypeError, match="image_next: expected dtype uint8, got float32"):
        c.progress(params, ok, jnp.zeros((S, S, 3), jnp.float32), MUG)
    with pytest.raises(ValueError, match="frames: expected shape"):
        c.trajectory_score(params, jnp.zeros((1, S, S, 3), jnp.uint8), MUG)
    with pytest.raises(ValueError, match="instruction_tokens: expected shape"):
        c.progress(params, ok, ok, MUG[:3])


def test_config_validation_and_presets():
    with pytest.raises(ValueError, match="ValueConfig.label_scale"):
        dataclasses.replace(CFG, label_scale=0.0)
    with pytest.raises(ValueError, match="ValueConfig.recon_fraction"):
        dataclasses.replace(CFG, recon_fraction=1.5)
    counts = {
        name: trainer.abstract_param_count(lambda c=c: V.ValueModel(c, rngs=nnx.Rngs(0)))
        for name, c in V.PRESETS.items()
    }
    assert counts["tiny"] < counts["sim"] < counts["paper"]


# ----- pairs -------------------------------------------------------------------------------------
def test_value_pairs_labels_and_gaps():
    raw = VT.fake_batch(32, 2 * CFG.max_gap + 1, seed=5)
    raw["view_mask"][0, :, CFG.view_index] = False  # scored view missing -> weight 0
    pairs = VT.value_pairs(raw, TOK, CFG, np.random.default_rng(0))
    assert pairs["image_prev"].shape == (32, S, S, 3) and pairs["image_prev"].dtype == np.uint8
    np.testing.assert_allclose(pairs["label"], np.clip(CFG.label_scale * pairs["gain"], -1, 1))
    usable = raw["valid"].sum(1) >= 2
    usable[0] = False
    np.testing.assert_array_equal(pairs["weight"], usable.astype(np.float32))
    assert (pairs["gain"][usable] >= 0).all() and (pairs["gain"][usable] > 0).any()  # i < j, progress rises
    again = VT.value_pairs(raw, TOK, CFG, np.random.default_rng(0))
    np.testing.assert_array_equal(pairs["label"], again["label"])


def test_reconstruct_applied_to_a_fraction():
    raw = VT.fake_batch(64, 12, seed=6)
    cfg = dataclasses.replace(CFG, recon_fraction=0.5)
    plain = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))
    inv = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1), reconstruct=lambda x: 255 - x)
    prev_changed = (inv["image_prev"] != plain["image_prev"]).any(axis=(1, 2, 3))
    next_changed = (inv["image_next"] != plain["image_next"]).any(axis=(1, 2, 3))
    assert not (prev_changed & ~next_changed).any()  # never the earlier frame alone
    assert 0.3 < next_changed.mean() < 0.7 and 0.05 < prev_changed.mean() < 0.45
    np.testing.assert_array_equal(inv["image_next"][next_changed], 255 - plain["image_next"][next_changed])
    with pytest.raises(ValueError, match="reconstruct: expected uint8"):
        VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1), reconstruct=lambda x: x.astype(np.float32))


def test_decoding_pairs_are_a_frame_and_its_reconstruction_at_label_zero():
    raw = VT.fake_batch(64, 12, seed=6)
    invert = lambda x: 255 - x  # noqa: E731
    cfg = dataclasses.replace(CFG, recon_fraction=0.5, decoding_pair_fraction=0.4)
    pairs = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1), reconstruct=invert)
    def decoding_pairs(p):  # a frame against its own reconstruction, labelled 0
        return ((p["image_next"] == 255 - p["image_prev"]).all(axis=(1, 2, 3)) & (p["weight"] > 0)
                & (p["gain"] == 0) & (p["label"] == 0))

    assert 0.2 < decoding_pairs(pairs).mean() < 0.6
    without = VT.value_pairs(raw, TOK, dataclasses.replace(cfg, decoding_pair_fraction=0.0), np.random.default_rng(1),
                             reconstruct=invert)
    assert decoding_pairs(without).mean() < 0.05
    # off (the default), the pairs are exactly those of the config without the field
    base = dataclasses.replace(CFG, recon_fraction=0.5)
    np.testing.assert_array_equal(VT.value_pairs(raw, TOK, base, np.random.default_rng(1), reconstruct=invert)["label"],
                                  VT.value_pairs(raw, TOK, dataclasses.replace(base, decoding_pair_fraction=0.0),
                                                 np.random.default_rng(1), reconstruct=invert)["label"])
    with pytest.raises(ValueError, match="ValueConfig.decoding_pair_fraction"):
        dataclasses.replace(CFG, decoding_pair_fraction=-0.1)


def test_mismatch_pairs_keep_their_frames_and_name_another_object_at_label_zero():
    raw = VT.fake_batch(64, 12, seed=6)
    cfg = dataclasses.replace(CFG, mismatch_pair_fraction=0.5)
    pairs = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))
    plain = VT.value_pairs(raw, TOK, dataclasses.replace(cfg, mismatch_pair_fraction=0.0), np.random.default_rng(1))
    for k in ("image_prev", "image_next", "weight"):  # the swap draws last: same frames as without it
        np.testing.assert_array_equal(pairs[k], plain[k])
    swapped = (pairs["tokens"] != plain["tokens"]).any(axis=1)
    assert 0.3 < swapped[plain["weight"] > 0].mean() < 0.7 and not swapped[plain["weight"] == 0].any()
    assert (pairs["label"][swapped] == 0).all() and (pairs["gain"][swapped] == 0).all()
    np.testing.assert_array_equal(pairs["label"][~swapped], plain["label"][~swapped])
    assert (plain["label"][swapped] != 0).any()  # some swapped pairs did show progress on their own object

    names = ["Pick up the red cube and place it into the bowl.", "Pick up the red cube and place it into the box.",
             "Pick up the blue cube and place it into the bowl."]
    out, was = VT._mismatch_instructions(names, np.ones(3, bool), np.random.default_rng(0))
    assert list(was) == [True, True, True]
    assert out[0] == out[1] == names[2]  # never the same object with another receptacle
    assert out[2] in names[:2]
    with pytest.raises(ValueError, match="expected the template"):
        VT._mismatch_instructions(["grab the cube"], np.ones(1, bool), np.random.default_rng(0))
    with pytest.raises(ValueError, match="ValueConfig.mismatch_pair_fraction"):
        dataclasses.replace(CFG, mismatch_pair_fraction=1.5)


def test_in_scene_mismatch_pairs_name_another_object_of_the_same_table():
    raw = VT.fake_batch(64, 12, seed=6)
    raw["distractor_instructions"][::4] = [()] * 16  # windows whose table held nothing else
    cfg = dataclasses.replace(CFG, mismatch_pair_fraction=0.5)
    batch_only = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))
    pairs = VT.value_pairs(raw, TOK, dataclasses.replace(cfg, mismatch_in_scene_prob=1.0), np.random.default_rng(1))
    for k in ("image_prev", "image_next", "weight"):  # the in-scene draws come last: same frames
        np.testing.assert_array_equal(pairs[k], batch_only[k])
    own = TOK.encode_batch(list(raw["instruction"]))[0]
    in_scene = np.stack([TOK.encode(d[0])[0] if d else np.full(own.shape[1], -1) for d in raw["distractor_instructions"]])
    took_in_scene = (pairs["tokens"] == in_scene).all(axis=1)
    has = np.array([len(d) > 0 for d in raw["distractor_instructions"]])
    mismatched = (batch_only["tokens"] != own).any(axis=1)  # the rows chosen for a mismatch (all found one)
    # every chosen row with a distractor on its table names that distractor, the others keep the batch's swap
    np.testing.assert_array_equal(took_in_scene, mismatched & has)
    np.testing.assert_array_equal(pairs["tokens"][~took_in_scene], batch_only["tokens"][~took_in_scene])
    assert took_in_scene.sum() >= 10 and (mismatched & ~has).any()
    assert (pairs["label"][took_in_scene] == 0).all() and (pairs["gain"][took_in_scene] == 0).all()
    np.testing.assert_array_equal(pairs["label"], batch_only["label"])
    # batches without the field (data recorded before it) keep the batch's swap
    del raw["distractor_instructions"]
    np.testing.assert_array_equal(VT.value_pairs(raw, TOK, dataclasses.replace(cfg, mismatch_in_scene_prob=1.0),
                                                 np.random.default_rng(1))["tokens"], batch_only["tokens"])
    with pytest.raises(ValueError, match="ValueConfig.mismatch_in_scene_prob"):
        dataclasses.replace(CFG, mismatch_in_scene_prob=2.0)


def test_target_pairs_carry_the_named_objects_grasp_point_where_it_is_named():
    raw = VT.fake_batch(64, 12, seed=6)
    cfg = dataclasses.replace(CFG, mismatch_pair_fraction=0.5, target_loss_weight=1.0)
    pairs = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))
    plain = VT.value_pairs(raw, TOK, dataclasses.replace(cfg, target_loss_weight=0.0), np.random.default_rng(1))
    assert "target_pos" not in plain
    for k in plain:  # the labels draw nothing: the same pairs as without them
        np.testing.assert_array_equal(pairs[k], plain[k])
    own = (pairs["tokens"] == TOK.encode_batch(list(raw["instruction"]))[0]).all(axis=1)
    np.testing.assert_array_equal(pairs["target_weight"], plain["weight"] * own)  # mismatched rows: no label
    assert 0 < pairs["target_weight"].sum() < plain["weight"].sum()
    # the label is the grasp point at the pair's FIRST frame: find that frame in the window
    frames = raw["images"][:, :, CFG.view_index]
    for r in np.flatnonzero(pairs["target_weight"] > 0)[:8]:
        t = [i for i in range(frames.shape[1]) if (frames[r, i] == pairs["image_prev"][r]).all()]
        assert any(np.allclose(raw["target_pos"][r, i], pairs["target_pos"][r]) for i in t), r
    del raw["target_pos"]
    with pytest.raises(KeyError, match="target_loss_weight > 0 needs 'target_pos'"):
        VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))
    with pytest.raises(ValueError, match="ValueConfig.target_loss_weight"):
        dataclasses.replace(CFG, target_loss_weight=-1.0)


def test_target_loss_adds_the_weighted_grasp_point_error_and_reaches_the_head():
    cfg = dataclasses.replace(CFG, target_loss_weight=0.5)
    model = V.ValueModel(cfg, rngs=nnx.Rngs(0))
    pairs = VT.value_pairs(VT.fake_batch(16, 12, seed=2), TOK, cfg, np.random.default_rng(0))
    batch = {k: jnp.asarray(v) for k, v in pairs.items()}
    loss, metrics = VT.value_loss(model, batch, jax.random.key(0))
    np.testing.assert_allclose(float(loss), float(metrics["value_mse"]) + 0.5 * float(metrics["target_mse"]), rtol=1e-5)
    grads = nnx.grad(lambda m: VT.value_loss(m, batch, jax.random.key(0))[0])(model)
    assert float(jnp.abs(grads.target_head.fc1.kernel[...]).sum()) > 0  # the head and, through it, the features
    no_head = V.ValueModel(CFG, rngs=nnx.Rngs(0))
    assert no_head.target_head is None
    with pytest.raises(ValueError, match="no target head"):
        no_head.progress_and_target_mse(pairs["image_prev"][0], pairs["image_next"][0], pairs["tokens"][0],
                                        pairs["target_pos"][0])
    # the progress it returns is progress(), bit for bit
    p, _ = model.progress_and_target_mse(pairs["image_prev"][0], pairs["image_next"][0], pairs["tokens"][0],
                                         pairs["target_pos"][0])
    assert float(p) == float(model.progress(pairs["image_prev"][0], pairs["image_next"][0], pairs["tokens"][0]))


def _indexed_clips(horizon: int):
    """A stand-in ``imagine`` whose clip frame k is uniformly 5 + 20 k (so a pair names its frames)."""
    seen = []

    def imagine(windows):
        seen.append({k: v.shape for k, v in windows.items()})
        n = windows["actions"].shape[0]
        values = (5 + 20 * np.arange(horizon + 1)).astype(np.uint8)
        return np.broadcast_to(values[None, :, None, None, None], (n, horizon + 1, S, S, 3)).copy()

    return imagine, seen


def test_imagined_pairs_take_the_clips_frames_and_the_windows_true_progress():
    raw = VT.fake_batch(64, 21, seed=6)
    cfg = dataclasses.replace(CFG, imagined_pair_fraction=0.25)
    imagine, seen = _indexed_clips(horizon=10)
    pairs = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1), imagine=imagine)
    assert seen == [{k: (16, *raw[k].shape[1:]) for k in VT.IMAGINE_FIELDS}]  # round(0.25 * 64) windows
    uniform = lambda im: (im == im[:, :1, :1, :1]).all(axis=(1, 2, 3)) & (im[:, 0, 0, 0] % 20 == 5)  # noqa: E731
    imagined = uniform(pairs["image_prev"]) & uniform(pairs["image_next"])
    rows = np.flatnonzero(imagined)
    assert 1 <= rows.size <= 16
    i, j = (pairs[k][rows, 0, 0, 0].astype(int) // 20 for k in ("image_prev", "image_next"))
    assert ((j - i >= 1) & (j - i <= 10)).all()
    assert raw["valid"][rows, :11].all()  # only windows with the whole clip valid
    gain = raw["progress"][rows, j] - raw["progress"][rows, i]
    np.testing.assert_allclose(pairs["gain"][rows], gain)
    np.testing.assert_allclose(pairs["label"][rows], np.clip(cfg.label_scale * gain, -1, 1))
    plain = VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1))  # no imagine given: real pairs only
    others = ~imagined
    np.testing.assert_array_equal(pairs["image_prev"][others], plain["image_prev"][others])
    np.testing.assert_array_equal(pairs["label"][others], plain["label"][others])
    off = VT.value_pairs(raw, TOK, dataclasses.replace(cfg, imagined_pair_fraction=0.0), np.random.default_rng(1),
                         imagine=imagine)
    np.testing.assert_array_equal(off["image_next"], plain["image_next"])  # off: the same pairs, imagine unused
    assert len(seen) == 1
    bad = lambda w: np.zeros((w["actions"].shape[0], 11, S, S, 3), np.float32)  # noqa: E731
    with pytest.raises(ValueError, match="imagine: expected uint8 clips"):
        VT.value_pairs(raw, TOK, cfg, np.random.default_rng(1), imagine=bad)
    with pytest.raises(ValueError, match="imagined_pair_fraction=0.25: needs an imagine function"):
        VT.train_value(cfg, lambda step: raw, trainer.TrainConfig(steps=1, batch_size=64), None, progress=False)
    with pytest.raises(ValueError, match="ValueConfig.imagined_pair_fraction"):
        dataclasses.replace(CFG, imagined_pair_fraction=2.0)


def test_imagined_pairs_per_clip_shares_each_clip_among_rows_labelled_by_its_window():
    raw = VT.fake_batch(64, 21, seed=6)
    raw["instruction"] = np.array([f"Pick up the {o} and place it into the bowl." for o in
                                   np.resize(["mug", "apple", "can", "sponge"], 64)], dtype=object)
    raw["joint_pos"] = raw["joint_pos"].copy()
    raw["joint_pos"][:, 0, 0] = np.arange(64)  # each window's index, for the stand-in imagine to draw
    one = dataclasses.replace(CFG, imagined_pair_fraction=0.25)
    three = dataclasses.replace(one, imagined_pairs_per_clip=3)
    assert VT.imagined_counts(one, 64) == (16, 16) and VT.imagined_counts(three, 64) == (16, 6)
    seen_windows = []

    def imagine(windows):  # clip frame k: channel 0 is 5 + 20 k, channel 1 the clip's window index
        n = windows["actions"].shape[0]
        seen_windows.append(n)
        clips = np.zeros((n, 11, S, S, 3), np.uint8)
        clips[..., 0] = (5 + 20 * np.arange(11))[None, :, None, None]
        clips[..., 1] = windows["joint_pos"][:, 0, 0].astype(np.uint8)[:, None, None, None]
        return clips

    pairs = VT.value_pairs(raw, TOK, three, np.random.default_rng(1), imagine=imagine)
    assert seen_windows == [6]
    first = lambda im, c: im[:, :1, :1, c]  # noqa: E731
    uniform = lambda im: ((im[..., 0] == first(im, 0)).all(axis=(1, 2)) & (im[..., 1] == first(im, 1)).all(axis=(1, 2))  # noqa: E731
                          & (im[:, 0, 0, 0] % 20 == 5) & (im[:, 0, 0, 2] == 0))
    rows = np.flatnonzero(uniform(pairs["image_prev"]) & uniform(pairs["image_next"]))
    source = pairs["image_prev"][rows, 0, 0, 1].astype(int)
    np.testing.assert_array_equal(source, pairs["image_next"][rows, 0, 0, 1])  # both frames from one clip
    assert 1 <= rows.size <= 16 and len(set(source)) <= 6 and (source != rows).any()  # clips are shared
    assert max(np.bincount(source)) <= 3
    i, j = (pairs[k][rows, 0, 0, 0].astype(int) // 20 for k in ("image_prev", "image_next"))
    assert ((j - i >= 1) & (j - i <= 10)).all() and raw["valid"][source, :11].all()
    gain = raw["progress"][source, j] - raw["progress"][source, i]
    np.testing.assert_allclose(pairs["gain"][rows], gain)  # labelled by the clip's window, not the row's
    np.testing.assert_array_equal(pairs["tokens"][rows], TOK.encode_batch(list(raw["instruction"][source]))[0])
    assert (pairs["weight"][rows] == 1).all()
    with pytest.raises(ValueError, match="ValueConfig.imagined_pairs_per_clip: expected >= 1, got 0"):
        dataclasses.replace(CFG, imagined_pairs_per_clip=0)


def test_pairwise_ranking_accuracy():
    gains = np.array([0.0, 0.1, 0.2, 0.3])
    groups = np.zeros(4)
    assert VT.pairwise_ranking_accuracy(gains * 2, gains, groups) == 1.0
    assert VT.pairwise_ranking_accuracy(-gains, gains, groups) == 0.0
    assert VT.pairwise_ranking_accuracy(np.zeros(4), gains, groups) == 0.5
    # two groups: cross-group pairs are not compared
    assert VT.pairwise_ranking_accuracy([0, 1, 5, -5], [0, 1, 0, 1], [0, 0, 1, 1]) == 0.5
    assert np.isnan(VT.pairwise_ranking_accuracy([1, 2, 3, 4], [1, 2, 3, 4], [0, 1, 2, 3]))  # no comparable pair
    with pytest.raises(ValueError, match="equal lengths"):
        VT.pairwise_ranking_accuracy([1, 2], [1, 2, 3], [0, 0, 0])


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=2, max_size=12))
def test_ranking_accuracy_of_scores_against_themselves(xs):
    xs = np.asarray(xs)
    acc = VT.pairwise_ranking_accuracy(xs, xs, np.zeros(len(xs)))
    assert np.isnan(acc) if np.unique(xs).size == 1 else acc == 1.0


# ----- learning ----------------------------------------------------------------------------------
def test_critic_learns_to_rank_named_object_progress():
    """Toy episodes move either the named cube (progress rises) or a distractor of another colour
    (progress stays 0), so ranking held-out pairs needs the instruction."""
    cfg = dataclasses.replace(CFG, label_scale=4.0)
    batches = [VT.fake_batch(16, 12, seed=s, distractor_prob=0.4) for s in range(8)]
    tcfg = trainer.TrainConfig(
        steps=200, batch_size=16, lr=2e-3, warmup_steps=10, weight_decay=0.0, log_every=20, ckpt_every=10_000
    )
    model, history = VT.train_value(cfg, lambda step: batches[step % 8], tcfg, None, progress=False)
    assert history[-1]["loss"] < 0.5 * history[0]["loss"], [r["loss"] for r in history]
    held_out = VT.value_pairs(VT.fake_batch(128, 12, seed=99, distractor_prob=0.5), TOK, cfg, np.random.default_rng(0))
    pred = jax.jit(
        lambda m, a, b, t: VT.vmap_module(m, lambda mm, x, y, z: mm.progress(x, y, z), a, b, t)
    )(model, held_out["image_prev"], held_out["image_next"], held_out["tokens"])
    pred, gain, keep = np.asarray(pred), held_out["gain"], held_out["weight"] > 0
    rho = VT.spearman(pred[keep], gain[keep])
    acc = VT.pairwise_ranking_accuracy(pred[keep], gain[keep], np.zeros(keep.sum()))
    assert rho > 0.5 and acc > 0.7, (rho, acc)
    moved = keep & (held_out["image_prev"] != held_out["image_next"]).any(axis=(1, 2, 3))
    named, distractor = pred[moved & (gain > 0)].mean(), pred[moved & (gain == 0)].mean()
    assert named > distractor + 0.2, (named, distractor)


def test_tokenizer_reconstruct_uses_the_scored_slot():
    class ShiftTokenizer:  # VisualTokenizer stand-in: view v's decode brightens by 10 * v
        def encode(self, params, images):
            return images.astype(jnp.float32) / 255.0

        def decode(self, params, z):
            return z + params * jnp.arange(z.shape[0])[:, None, None, None]

    images = np.random.default_rng(2).integers(0, 200, (5, S, S, 3), dtype=np.uint8)
    rec = VT.tokenizer_reconstruct(ShiftTokenizer(), jnp.float32(10.0 / 255.0), num_views=3, view_index=1)
    out = rec(images)
    assert out.dtype == np.uint8 and out.shape == images.shape
    np.testing.assert_array_equal(out, images + 10)
    with pytest.raises(ValueError, match="view_index"):
        VT.tokenizer_reconstruct(ShiftTokenizer(), 0.0, num_views=2, view_index=2)
