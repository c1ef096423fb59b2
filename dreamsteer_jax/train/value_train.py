"""Training and evaluation of the pairwise progress critic.

Pipeline: ``get_batch(step)`` (window batches of the data contract; train on BROAD data: the
world_train objects, every data kind, successes and failures) -> ``value_pairs`` (host side,
deterministic in step) -> ``trainer.fit`` with ``value_loss``.

Pairs: from each window, frames (o_i, o_j) of the scored view with j = i + gap, gap uniform in
1..max_gap (= H), or with probability ``long_gap_prob`` uniform up to the window's valid
length; label = clip(label_scale * (progress_j - progress_i), -1, 1). Reversed pairs need no
augmentation: the critic is exactly antisymmetric, so (o_j, o_i) with label -y gives the same
loss as (o_i, o_j) with y.

Decoded frames: at deployment the critic scores frames decoded by the world model's frozen
tokenizer. With ``reconstruct(images uint8[N, h, w, 3]) -> uint8[N, h, w, 3]`` given, a
``recon_fraction`` share of the pairs is passed through it: half of those in both frames, half
in the later frame only (the deployment case j = 1: a real o_t next to an imagined o_t+1).
``decoding_pair_fraction`` more of them pair a frame with its own reconstruction, label 0, so
that decoding itself does not read as progress.

Mismatched instructions: a ``mismatch_pair_fraction`` share of the pairs keeps its frames but takes
the instruction of another window of the batch that names a different object, label 0, so that
the critic reads the instruction (which object) and not only the motion. With probability
``mismatch_in_scene_prob`` a mismatched pair whose episode had other objects on the table
(``distractor_instructions``) takes one of theirs instead: the hard negative of an object that is
in view but is not the one moving.

``tokenizer_reconstruct(vision, vision_params, V)`` builds that function from the frozen visual
tokenizer (``models.vision.VisualTokenizer`` protocol).

Imagined clips: with ``imagine(windows) -> uint8[n, H+1, h, w, 3]`` given
(``world_model_imagine``: the world model rolled out from a window's first frame with the
window's own actions, decoded exactly as steering decodes its candidates), an
``imagined_pair_fraction`` share of the windows takes its pair (o_hat_i, o_hat_i+gap), gap in
1..H, from that clip, labelled by the window's true progress at steps i and i + gap. The critic
then learns to score what the world model draws as the real clip it stands for, which is what
steering needs of it (method.md step 4 scores imagined frames only). With
``imagined_pairs_per_clip`` = c > 1, c of those rows share one window's clip (each its own i, gap),
taking that window's instruction and progress: 1/c as many rollouts per step.

Evaluation: ``spearman`` (re-exported from ``eval.metrics``), ``pairwise_ranking_accuracy`` and
``score_windows`` (trajectory scores of H+1-frame windows against their progress gains).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamsteer_jax.eval.metrics import spearman
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.models.encoders import vmap_module
from dreamsteer_jax.models.value import ValueConfig, ValueModel
from dreamsteer_jax.train import checkpoint as ckpt
from dreamsteer_jax.train import trainer
from dreamsteer_jax.train.policy_train import fake_batch

Reconstruct = Callable[[np.ndarray], np.ndarray]
Imagine = Callable[[Mapping[str, np.ndarray]], np.ndarray]
# the window fields ``imagine`` reads: the first frame's observation and the actions after it
IMAGINE_FIELDS = ("images", "view_mask", "joint_pos", "ee_pos", "ee_quat", "gripper_width", "actions")


def _scored_view(raw: Mapping[str, np.ndarray], cfg: ValueConfig) -> tuple[np.ndarray, np.ndarray]:
    for k in ("images", "view_mask", "progress", "valid", "instruction"):
        if k not in raw:
            raise KeyError(f"batch: missing key {k!r}; got {sorted(raw)}")
    images = np.asarray(raw["images"])
    if images.ndim != 6 or images.shape[-3:] != (cfg.image_size, cfg.image_size, 3):
        raise ValueError(
            f"batch['images']: expected [B, T, V, {cfg.image_size}, {cfg.image_size}, 3], got {images.shape}"
        )
    if cfg.view_index >= images.shape[2]:
        raise ValueError(f"ValueConfig.view_index: expected < V={images.shape[2]}, got {cfg.view_index}")
    return images[:, :, cfg.view_index], np.asarray(raw["view_mask"])[:, :, cfg.view_index]


def _apply_reconstruct(reconstruct: Reconstruct, images: np.ndarray) -> np.ndarray:
    out = np.asarray(reconstruct(images))
    if out.shape != images.shape or out.dtype != np.uint8:
        raise ValueError(
            f"reconstruct: expected uint8 images of shape {images.shape}, got {out.dtype} {out.shape}"
        )
    return out


def tokenizer_reconstruct(vision, vision_params, num_views: int, view_index: int = 0) -> Reconstruct:
    """A ``reconstruct`` for ``train_value`` from a frozen ``models.vision.VisualTokenizer``:
    each frame is placed in all ``num_views`` view slots (the tokenizer takes whole frames),
    encoded, decoded, and the ``view_index`` slot is returned as uint8. Jitted; host in/out."""
    if not 0 <= view_index < num_views:
        raise ValueError(f"view_index: expected in [0, {num_views}), got {view_index}")

    def one(image: jax.Array) -> jax.Array:
        views = jnp.broadcast_to(image, (num_views, *image.shape))
        decoded = vision.decode(vision_params, vision.encode(vision_params, views))[view_index]
        return jnp.clip(jnp.round(decoded * 255.0), 0, 255).astype(jnp.uint8)

    batched = jax.jit(jax.vmap(one))
    return lambda images: np.asarray(batched(jnp.asarray(images)))


def world_model_imagine(vision, vision_params, world_model_params, steer) -> Imagine:
    """An ``imagine`` for ``train_value``: a window batch (``IMAGINE_FIELDS``: images
    uint8[n, T, V, h, w, 3], view_mask, the state fields and actions f32[n, T, 7], T > H)
    -> uint8[n, H+1, h, w, 3], each window's clip as the steering step configured by ``steer``
    (a ``steer.pipeline.SteerConfig``) scores it: its ``score_view`` of the first frame (through
    the tokenizer when ``reconstruct_current``), then the world model's decoded rollout of the
    window's first ``horizon`` actions from that frame, at its ``world_model_dtype`` and
    ``rollout_unroll``. Jitted (one compile per n); host in/out."""
    from dreamsteer_jax.steer.pipeline import SteerParams, SteerSystem, decode_frame_view, imagine_latents
    from dreamsteer_jax.types import Observation

    system = SteerSystem(policy=None, vision=vision, value=None)
    params = SteerParams(policy=None, vision=vision_params, world_model=world_model_params, value=None)
    view, horizon = steer.score_view, steer.horizon

    def one(images, view_mask, joint_pos, ee_pos, ee_quat, gripper_width, actions):
        obs = Observation(images=images, view_mask=view_mask, joint_pos=joint_pos, ee_pos=ee_pos,
                          ee_quat=ee_quat, gripper_width=gripper_width)
        z0 = vision.encode(vision_params, images)
        z = imagine_latents(system, params, obs, z0, actions[None], steer.world_model_dtype,
                            steer.rollout_unroll)[0]  # [H, V, P, Dx]
        decoded = jax.vmap(lambda zt: decode_frame_view(system, params, zt, view))(z)
        current = decode_frame_view(system, params, z0, view) if steer.reconstruct_current else images[view]
        return jnp.concatenate([current[None], decoded], axis=0)

    batched = jax.jit(jax.vmap(one))

    def imagine(raw: Mapping[str, np.ndarray]) -> np.ndarray:
        missing = [k for k in IMAGINE_FIELDS if k not in raw]
        if missing:
            raise KeyError(f"imagine: window batch lacks fields {missing}")
        t = np.asarray(raw["actions"]).shape[1]
        if t < horizon + 1:
            raise ValueError(f"imagine: expected windows of T >= horizon + 1 = {horizon + 1} steps, got {t}")
        first = {k: jnp.asarray(np.asarray(raw[k])[:, 0]) for k in IMAGINE_FIELDS if k != "actions"}
        return np.asarray(batched(**first, actions=jnp.asarray(np.asarray(raw["actions"])[:, :horizon])))

    return imagine


def imagined_counts(cfg: ValueConfig, batch: int) -> tuple[int, int]:
    """(imagined pairs, imagined windows) of a ``batch``-window step: ``round(imagined_pair_fraction
    * batch)`` pairs (at least one), from ``ceil(pairs / imagined_pairs_per_clip)`` clips."""
    n = min(batch, max(1, round(cfg.imagined_pair_fraction * batch)))
    return n, -(-n // cfg.imagined_pairs_per_clip)


def _imagined_pairs(raw: Mapping[str, np.ndarray], valid: np.ndarray, cfg: ValueConfig, rng: np.random.Generator,
                    imagine: Imagine) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows whose pair comes from imagination: (rows [m], source windows [m], i [m], j [m],
    prev, next uint8[m, h, w, 3]).

    ``round(imagined_pair_fraction * B)`` rows (at least one) are drawn, a fixed count so that
    ``imagine`` compiles once. With ``imagined_pairs_per_clip`` = c, each run of c consecutive drawn
    rows shares the clip of its first row's window (its source), so ``ceil(rows / c)`` windows are
    imagined; with c = 1 every row is its own source. Rows whose source lacks H+1 valid steps keep
    their real pair."""
    b = valid.shape[0]
    n, _ = imagined_counts(cfg, b)
    rows = np.sort(rng.choice(b, n, replace=False))
    clip_of = np.arange(n) // cfg.imagined_pairs_per_clip  # which imagined clip each drawn row takes
    sources = rows[:: cfg.imagined_pairs_per_clip]
    clips = np.asarray(imagine({k: np.asarray(raw[k])[sources] for k in IMAGINE_FIELDS}))
    h = clips.shape[1] - 1
    if clips.ndim != 5 or clips.shape[0] != sources.size or h < 1 or clips.dtype != np.uint8:
        raise ValueError(f"imagine: expected uint8 clips [{sources.size}, H+1 >= 2, h, w, 3], got {clips.dtype} "
                         f"{clips.shape}")
    gap = rng.integers(1, h + 1, n)
    i = rng.integers(0, h - gap + 1)
    source = sources[clip_of]
    ok = valid[source, : h + 1].all(axis=1)
    return (rows[ok], source[ok], i[ok], (i + gap)[ok], clips[clip_of, i][ok], clips[clip_of, i + gap][ok])


def value_pairs(
    raw: Mapping[str, np.ndarray],
    tokenizer: text_lib.Tokenizer,
    cfg: ValueConfig,
    rng: np.random.Generator,
    reconstruct: Reconstruct | None = None,
    imagine: Imagine | None = None,
) -> dict[str, np.ndarray]:
    """Window batch -> one training pair per window (host side, numpy).

    Returns ``image_prev``/``image_next`` uint8[B,h,w,3], ``tokens`` int32[B,L], ``label``
    f32[B] (in [-1, 1]), ``gain`` f32[B] (raw progress difference) and ``weight`` f32[B]
    (0 where the window has < 2 valid steps or the scored view is missing).
    """
    frames, present = _scored_view(raw, cfg)
    valid = np.asarray(raw["valid"], bool) & present
    progress = np.asarray(raw["progress"], np.float32)
    b = frames.shape[0]
    i_idx, j_idx, weight = np.zeros(b, int), np.zeros(b, int), np.zeros(b, np.float32)
    for e in range(b):
        steps = np.flatnonzero(valid[e])
        n = steps.size
        if n < 2:
            continue
        long = rng.random() < cfg.long_gap_prob
        gap = int(rng.integers(1, (n - 1 if long else min(cfg.max_gap, n - 1)) + 1))
        p = int(rng.integers(0, n - gap))
        i_idx[e], j_idx[e], weight[e] = steps[p], steps[p + gap], 1.0
    rows = np.arange(b)
    use_reconstruct = reconstruct is not None and (cfg.recon_fraction > 0 or cfg.decoding_pair_fraction > 0)
    if use_reconstruct:
        u = rng.random(b)
        both = u < cfg.recon_fraction / 2
        next_only = ~both & (u < cfg.recon_fraction)
        if cfg.decoding_pair_fraction > 0:  # drawn only when on: other configs keep their pairs
            same = (rng.random(b) < cfg.decoding_pair_fraction) & (weight > 0)
            j_idx = np.where(same, i_idx, j_idx)
            both, next_only = both & ~same, next_only | same
    prev, nxt = frames[rows, i_idx], frames[rows, j_idx]
    if use_reconstruct:
        prev = np.where(both[:, None, None, None], _apply_reconstruct(reconstruct, prev), prev)
        nxt = np.where((both | next_only)[:, None, None, None], _apply_reconstruct(reconstruct, nxt), nxt)
    source = rows.copy()  # the window whose instruction and progress label each row's pair
    if imagine is not None and cfg.imagined_pair_fraction > 0:  # drawn only when on, as above
        r, source[r], i_imag, j_imag, prev_imag, next_imag = _imagined_pairs(raw, valid, cfg, rng, imagine)
        i_idx[r], j_idx[r], prev[r], nxt[r], weight[r] = i_imag, j_imag, prev_imag, next_imag, 1.0
    gain = progress[source, j_idx] - progress[source, i_idx]
    instructions = [raw["instruction"][e] for e in source]
    if cfg.mismatch_pair_fraction > 0:  # drawn only when on: other configs keep their pairs
        chosen = (rng.random(b) < cfg.mismatch_pair_fraction) & (weight > 0)
        instructions, mismatched = _mismatch_instructions(instructions, chosen, rng)
        if cfg.mismatch_in_scene_prob > 0:  # drawn only when on, as above
            instructions, in_scene = _in_scene_instructions(
                instructions, _distractors_of(raw, source), chosen & (rng.random(b) < cfg.mismatch_in_scene_prob), rng)
            mismatched = mismatched | in_scene
        gain = np.where(mismatched, 0.0, gain)
    else:
        mismatched = np.zeros(b, bool)
    target = {}
    if cfg.target_loss_weight > 0:  # the named object's grasp point at the first frame, where it is named
        if "target_pos" not in raw:
            raise KeyError("batch: value.target_loss_weight > 0 needs 'target_pos' (load the windows with fields "
                           "including 'target_pos'; simulated datasets record it)")
        target = dict(target_pos=np.asarray(raw["target_pos"], np.float32)[source, i_idx],
                      target_weight=(weight * ~mismatched).astype(np.float32))
    return dict(
        image_prev=prev,
        image_next=nxt,
        tokens=tokenizer.encode_batch(instructions)[0],
        label=np.clip(cfg.label_scale * gain, -1.0, 1.0).astype(np.float32),
        gain=gain.astype(np.float32),
        weight=weight,
        **target,
    )


def _mismatch_instructions(instructions: list[str], chosen: np.ndarray, rng: np.random.Generator
                           ) -> tuple[list[str], np.ndarray]:
    """For each chosen window, the instruction of a random other window of the batch naming a
    different object (``models.text.parse_instruction``); windows without one keep theirs.
    Returns (instructions, bool[B] which were swapped)."""
    objects = np.array([text_lib.parse_instruction(s)[0] for s in instructions], dtype=object)
    out, swapped = list(instructions), np.zeros(len(instructions), bool)
    for e in np.flatnonzero(chosen):
        others = np.flatnonzero(objects != objects[e])
        if others.size:
            out[e], swapped[e] = instructions[int(rng.choice(others))], True
    return out, swapped


def _distractors_of(raw: Mapping[str, np.ndarray], source: np.ndarray) -> list[tuple[str, ...]]:
    """Per row: the ``distractor_instructions`` of its source window (empty where the batch has none)."""
    texts = raw.get("distractor_instructions")
    return [() if texts is None else tuple(texts[e]) for e in source]


def _in_scene_instructions(instructions: list[str], distractors: list[tuple[str, ...]], chosen: np.ndarray,
                           rng: np.random.Generator) -> tuple[list[str], np.ndarray]:
    """Each chosen row with other objects on its table takes the instruction of one of them
    (uniformly); the rest keep ``instructions``. Returns (instructions, bool[B] which took one)."""
    out, swapped = list(instructions), np.zeros(len(instructions), bool)
    for e in np.flatnonzero(chosen):
        if distractors[e]:
            out[e], swapped[e] = distractors[e][int(rng.integers(len(distractors[e])))], True
    return out, swapped


def value_loss(model: ValueModel, batch: Mapping[str, jax.Array], rng: jax.Array) -> tuple[jax.Array, dict]:
    """``trainer.LossFn``: weighted MSE between progress(prev, next) and the label, plus
    ``value.target_loss_weight`` times the auxiliary grasp-point MSE (``target_pos`` /
    ``target_weight``, from ``value_pairs``) when the critic has that head."""
    del rng  # deterministic objective
    frames = (batch["image_prev"], batch["image_next"], batch["tokens"])
    aux = model.cfg.target_loss_weight > 0
    if aux:
        pred, target_mse = vmap_module(model, lambda m, a, b, tok, p: m.progress_and_target_mse(a, b, tok, p),
                                       *frames, batch["target_pos"])
    else:
        pred = vmap_module(model, lambda m, a, b, tok: m.progress(a, b, tok), *frames)
    label = batch["label"].astype(jnp.float32)
    w = batch["weight"].astype(jnp.float32)
    denom = jnp.maximum(w.sum(), 1.0)
    mse = (jnp.square(pred - label) * w).sum() / denom
    moving = w * (jnp.abs(label) > 0.05)
    sign_acc = ((jnp.sign(pred) == jnp.sign(label)) * moving).sum() / jnp.maximum(moving.sum(), 1.0)
    metrics = {"value_mse": mse, "sign_acc": sign_acc}
    if not aux:
        return mse, metrics
    wt = batch["target_weight"].astype(jnp.float32)
    metrics["target_mse"] = target = (target_mse * wt).sum() / jnp.maximum(wt.sum(), 1.0)
    return mse + model.cfg.target_loss_weight * target, metrics


def train_value(
    cfg: ValueConfig,
    get_batch: Callable[[int], Mapping[str, np.ndarray]],
    train_cfg: trainer.TrainConfig,
    out_dir: str | None,
    reconstruct: Reconstruct | None = None,
    progress: bool = True,
    init: ValueModel | None = None,
    imagine: Imagine | None = None,
) -> tuple[ValueModel, list[dict]]:
    """Trains the critic through ``trainer.fit``; returns (trained model, metric rows).

    Pair sampling is deterministic in ``(train_cfg.seed, step)``, so resumed runs see the same
    pairs. With an ``out_dir`` the final parameters are also saved to ``out_dir/model``.
    ``init``: a trained critic to continue from (warm start) instead of a fresh one.
    ``imagine``: the world model's clips of a window (``world_model_imagine``), needed when
    ``cfg.imagined_pair_fraction > 0``.
    """
    if cfg.imagined_pair_fraction > 0 and imagine is None:
        raise ValueError(f"ValueConfig.imagined_pair_fraction={cfg.imagined_pair_fraction}: needs an imagine function "
                         "(world_model_imagine from a trained world model); got imagine=None")
    tokenizer = text_lib.Tokenizer.from_config(cfg.text)

    def pairs(step: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([train_cfg.seed, step])
        return value_pairs(get_batch(step), tokenizer, cfg, rng, reconstruct, imagine)

    model = init if init is not None else ValueModel(cfg, rngs=nnx.Rngs(train_cfg.seed))
    model, history = trainer.fit(
        model, {"value": value_loss}, lambda step: "value", pairs, train_cfg, out_dir, progress=progress
    )
    if out_dir is not None:
        ckpt.save_model(model, os.path.join(out_dir, "model"))
    return model, history


# ----- evaluation ------------------------------------------------------------------------------
def pairwise_ranking_accuracy(scores, gains, group_ids) -> float:
    """Share of within-group pairs with different gains that the scores order the same way.

    Ties in scores count one half. Pools the pairs of all groups; NaN when no group holds two
    items with different gains.
    """
    scores, gains, groups = (np.asarray(x).reshape(-1) for x in (scores, gains, group_ids))
    if not scores.shape == gains.shape == groups.shape:
        raise ValueError(
            f"pairwise_ranking_accuracy: expected equal lengths, got scores {scores.shape}, "
            f"gains {gains.shape}, group_ids {groups.shape}"
        )
    correct, total = 0.0, 0
    for g in np.unique(groups):
        s, y = scores[groups == g], gains[groups == g]
        ds = np.sign(s[:, None] - s[None, :])
        dy = np.sign(y[:, None] - y[None, :])
        upper = np.triu(np.ones_like(dy, bool), k=1) & (dy != 0)
        correct += float(((ds == dy) + 0.5 * (ds == 0))[upper].sum())
        total += int(upper.sum())
    return correct / total if total else float("nan")


def score_windows(
    model: ValueModel, raw: Mapping[str, np.ndarray], tokenizer: text_lib.Tokenizer, horizon: int
) -> dict[str, np.ndarray]:
    """Trajectory scores of each window's first H+1 frames of the scored view, with the progress
    gain over them. Returns ``scores``, ``gains`` f32[B] and ``valid`` bool[B] (all H+1 steps valid)."""
    frames, present = _scored_view(raw, model.cfg)
    if frames.shape[1] < horizon + 1:
        raise ValueError(f"batch window: expected T >= horizon + 1 = {horizon + 1}, got {frames.shape[1]}")
    tokens = tokenizer.encode_batch(list(raw["instruction"]))[0]
    graphdef, state = nnx.split(model)
    score = jax.jit(
        lambda st, f, t: vmap_module(nnx.merge(graphdef, st), lambda m, ff, tt: m.trajectory_score(ff, tt), f, t)
    )
    scores = np.asarray(score(state, jnp.asarray(frames[:, : horizon + 1]), jnp.asarray(tokens)))
    progress = np.asarray(raw["progress"], np.float32)
    ok = (np.asarray(raw["valid"], bool) & present)[:, : horizon + 1].all(axis=1)
    return dict(scores=scores, gains=progress[:, horizon] - progress[:, 0], valid=ok)


__all__ = [
    "fake_batch",
    "pairwise_ranking_accuracy",
    "score_windows",
    "spearman",
    "tokenizer_reconstruct",
    "train_value",
    "value_loss",
    "value_pairs",
    "world_model_imagine",
]
