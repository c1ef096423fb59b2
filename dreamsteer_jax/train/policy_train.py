"""Behaviour cloning of the flow-matching policy on window batches (docs/contracts.md).

Pipeline: ``get_batch(step)`` (a ``data.loader.WindowLoader.batch`` or ``fake_batch``; the
caller selects the data, e.g. noisy_expert demos of the policy_train objects) ->
``policy_examples`` (host side: tokenize, cut chunks) -> ``trainer.fit`` with ``policy_loss``.

Chunk alignment. ``joint_targets[t]`` is what the env reached for during the transition
t -> t+1, i.e. the configuration expected at t+1. So the chunk for an observation at window
step 0 is ``[joint_pos[0] (+ gripper), joint_targets[0], ..., joint_targets[H-1]]``: row j is
the configuration at t+j, and consecutive rows differ by one control step of motion, as
``sim.kinematics.joint_chunk_to_deltas`` assumes. (Row 0's gripper copies row 1's command.)
Steps past the episode end (``valid == False``) repeat the last valid row: a robot that has
finished stays put. Examples whose first step is invalid get weight 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.models.encoders import vmap_module
from dreamsteer_jax.models.policy import FlowPolicyModel, PolicyConfig
from dreamsteer_jax.train import checkpoint as ckpt
from dreamsteer_jax.train import trainer
from dreamsteer_jax.types import Observation

_OBS_FIELDS = ("images", "view_mask", "joint_pos", "ee_pos", "ee_quat", "gripper_width")
_COLORS = {"red": (220, 40, 40), "green": (40, 200, 60), "blue": (50, 80, 230), "yellow": (230, 210, 40)}


# ----- fake data (tests, smoke runs) ---------------------------------------------------------
def fake_batch(
    batch_size: int,
    window: int,
    image_size: int = 32,
    num_views: int = 3,
    seed: int = 0,
    episode_len: int = 30,
    distractor_prob: float = 0.0,
    present: tuple[bool, ...] | None = None,
) -> dict[str, np.ndarray]:
    """A window batch with the data contract's keys, shapes and dtypes from a toy 2-D world.

    Each episode names a coloured cube ("Pick up the red cube and place it into the bowl.");
    the cube slides from a random start to a fixed goal while progress rises linearly 0 -> 1.
    View 0 draws the named cube, a second (distractor) cube of another colour (named in
    ``distractor_instructions``) and the goal;
    further views draw the same scene mirrored. Joint positions move along a per-episode
    direction in proportion to progress; the gripper closes once progress passes 0.5. With
    probability ``distractor_prob`` an episode moves the distractor instead and its progress
    stays 0 (an instruction-following failure). Windows start anywhere in the episode, so some
    run past its end (``valid == False``, the last step repeated, as the loader pads).
    ``present`` (default: all) marks rendered views; absent ones are zeros with view_mask False.
    ``target_pos`` (the optional field) is the named cube's (x, y) in [0, 1] at height 0.05.
    """
    present = np.ones(num_views, bool) if present is None else np.asarray(present, bool)
    if present.shape != (num_views,):
        raise ValueError(f"present: expected {num_views} flags, got {present.shape}")
    rng = np.random.default_rng([seed, batch_size, window])
    s, colors = image_size, list(_COLORS)
    out: dict[str, list] = {k: [] for k in ("images", "joint_pos", "joint_targets", "ee_pos", "progress", "valid",
                                            "target_pos")}
    instructions, distractors, object_ids = [], [], []
    t_ep = np.arange(episode_len + 1) / (episode_len - 1)  # one extra step for targets
    for _ in range(batch_size):
        named, other = rng.choice(len(colors), size=2, replace=False)
        moves_named = rng.random() >= distractor_prob
        starts = np.stack([rng.uniform(0.15, 0.85, 2), rng.uniform(0.1, 0.45, 2)], axis=-1)  # [cube, xy]
        goal = np.array([0.8, 0.8])
        frac = np.clip(t_ep, 0.0, 1.0)
        path = starts[None, :, :].repeat(len(t_ep), 0)
        path[:, 0 if moves_named else 1] += frac[:, None] * (goal - starts[0 if moves_named else 1])
        progress = frac if moves_named else np.zeros_like(frac)
        q0, dq = rng.normal(0, 0.5, 7), rng.normal(0, 0.6, 7)
        q = q0[None] + frac[:, None] * dq[None]
        grip = (frac > 0.5).astype(np.float32)
        start = int(rng.integers(0, episode_len))
        t = np.arange(start, start + window)
        valid = t < episode_len
        t = np.minimum(t, episode_len - 1)
        frames = np.stack([_draw(path[i], goal, (colors[named], colors[other]), s, num_views) for i in t])
        out["images"].append(frames)
        out["joint_pos"].append(q[t])
        out["joint_targets"].append(np.concatenate([q[t + 1], grip[t + 1, None]], -1))
        out["ee_pos"].append(np.concatenate([path[t, 0], 0.1 + 0.2 * grip[t, None]], -1))
        out["progress"].append(progress[t])
        out["target_pos"].append(np.concatenate([path[t, 0], np.full((len(t), 1), 0.05)], -1))  # the named cube
        out["valid"].append(valid)
        instructions.append(text_lib.format_instruction(f"{colors[named]} cube", "bowl"))
        distractors.append((text_lib.format_instruction(f"{colors[other]} cube", "bowl"),))
        object_ids.append(named)
    b = {k: np.stack(v) for k, v in out.items()}
    b["images"][:, :, ~present] = 0
    b = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in b.items()}
    grip_w = (0.08 * (1.0 - b["joint_targets"][..., 7:])).astype(np.float32)
    actions = np.zeros((batch_size, window, 7), np.float32)
    actions[:, :-1, :3] = np.diff(b["ee_pos"], axis=1)
    actions[..., 6] = b["joint_targets"][..., 7]
    b.update(
        view_mask=np.broadcast_to(present, (batch_size, window, num_views)).copy(),
        ee_quat=np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (batch_size, window, 1)),
        gripper_width=grip_w,
        actions=actions,
        success=b["progress"] >= 1.0,
        instruction=np.asarray(instructions, dtype=object),
        object_id=np.asarray(object_ids, np.int32),
    )
    b["distractor_instructions"] = np.empty(batch_size, dtype=object)
    b["distractor_instructions"][:] = distractors
    return b


def _draw(positions: np.ndarray, goal: np.ndarray, names: tuple[str, str], size: int, num_views: int) -> np.ndarray:
    """Views [V, s, s, 3] of two cubes at ``positions`` [2, 2] (in [0, 1]) and a goal patch."""
    img = np.full((size, size, 3), 110, np.uint8)
    r = max(size // 10, 1)

    def box(p, color, half):
        cx, cy = (np.asarray(p) * (size - 1)).astype(int)
        img[max(cy - half, 0) : cy + half + 1, max(cx - half, 0) : cx + half + 1] = color

    box(goal, (40, 40, 40), r + 1)
    for p, name in zip(positions, names):
        box(p, _COLORS[name], r)
    views = [img] + [img[:, ::-1] for _ in range(num_views - 1)]
    return np.stack(views)


# ----- examples --------------------------------------------------------------------------------
def _forward_fill(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replaces invalid steps of x [B, T, ...] by the last valid one before them."""
    idx = np.where(valid, np.arange(valid.shape[1])[None], 0)
    idx = np.maximum.accumulate(idx, axis=1)
    return np.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)


def _require(raw: Mapping, keys: tuple[str, ...], ndim_t: int) -> None:
    for k in keys:
        if k not in raw:
            raise KeyError(f"batch: missing key {k!r}; got {sorted(raw)}")
        if np.ndim(raw[k]) < ndim_t:
            raise ValueError(f"batch[{k!r}]: expected a window batch [B, T, ...], got shape {np.shape(raw[k])}")


def policy_examples(raw: Mapping[str, np.ndarray], tokenizer: text_lib.Tokenizer, horizon: int) -> dict[str, np.ndarray]:
    """Window batch (T >= H) -> training examples (host side, numpy).

    Returns ``images [B,V,h,w,3]``, ``view_mask [B,V]``, ``joint_pos [B,7]``, ``ee_pos [B,3]``,
    ``ee_quat [B,4]``, ``gripper_width [B,1]`` (the observation at window step 0),
    ``tokens int32[B,L]``, ``chunk f32[B,H+1,8]`` and ``weight f32[B]``; with a ``target_pos``
    field in the window batch also ``target_pos f32[B,3]`` (the auxiliary loss's label at step 0).
    """
    _require(raw, _OBS_FIELDS + ("joint_targets", "valid"), 2)
    if "instruction" not in raw:
        raise KeyError(f"batch: missing key 'instruction'; got {sorted(raw)}")
    t = raw["valid"].shape[1]
    if t < horizon:
        raise ValueError(f"batch window: expected T >= horizon={horizon}, got T={t}")
    valid = np.asarray(raw["valid"][:, :horizon], bool)
    targets = _forward_fill(np.asarray(raw["joint_targets"][:, :horizon], np.float32), valid)
    q0 = np.asarray(raw["joint_pos"][:, 0], np.float32)
    row0 = np.concatenate([q0, targets[:, 0, 7:]], axis=-1)
    ex = {k: np.asarray(raw[k][:, 0]) for k in _OBS_FIELDS}
    ex["tokens"] = tokenizer.encode_batch(list(raw["instruction"]))[0]
    ex["chunk"] = np.concatenate([row0[:, None], targets], axis=1)
    ex["weight"] = valid[:, 0].astype(np.float32)
    if "target_pos" in raw:
        ex["target_pos"] = np.asarray(raw["target_pos"][:, 0], np.float32)
    return ex


def scene_examples(scenes: Mapping[str, np.ndarray], tokenizer: text_lib.Tokenizer) -> dict[str, np.ndarray]:
    """A batch of label-only scenes (``data.scenes.SceneBatches``) -> the ``scene_*`` keys
    ``policy_loss`` reads: ``scene_images [S,V,h,w,3]``, ``scene_view_mask [S,V]``,
    ``scene_tokens int32[S,L]``, ``scene_target_pos f32[S,3]``."""
    return {
        "scene_images": np.asarray(scenes["images"]),
        "scene_view_mask": np.asarray(scenes["view_mask"], bool),
        "scene_tokens": tokenizer.encode_batch(list(scenes["instruction"]))[0],
        "scene_target_pos": np.asarray(scenes["target_pos"], np.float32),
    }


def observation_of(batch: Mapping[str, jax.Array]) -> Observation:
    """The (batched) ``Observation`` inside an examples dict."""
    return Observation(**{k: batch[k] for k in _OBS_FIELDS})


def action_stats(examples: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Per-(row, dim) mean/std of relative chunks and per-dim mean/std of proprio (weighted)."""
    w = np.concatenate([e["weight"] for e in examples]) > 0
    if not w.any():
        raise ValueError("action_stats: no example with weight > 0")
    chunks = np.concatenate([e["chunk"] for e in examples])[w].copy()
    q0 = np.concatenate([e["joint_pos"] for e in examples])[w]
    chunks[..., :7] -= q0[:, None]
    proprio = np.concatenate(
        [np.concatenate([e[k] for e in examples])[w] for k in ("joint_pos", "ee_pos", "ee_quat", "gripper_width")],
        axis=-1,
    )
    return dict(
        action_mean=chunks.mean(0), action_std=chunks.std(0),
        proprio_mean=proprio.mean(0), proprio_std=proprio.std(0),
    )


# ----- loss and evaluation -----------------------------------------------------------------------
def policy_loss(model: FlowPolicyModel, batch: Mapping[str, jax.Array], rng: jax.Array) -> tuple[jax.Array, dict]:
    """``trainer.LossFn``: weighted mean flow-matching loss over the examples, plus
    ``cfg.target_loss_weight`` times the auxiliary grasp-point MSE when the model has that head
    (the examples must then carry ``target_pos``), averaged over the demonstration frames and,
    when the batch carries ``scene_*`` keys (``scene_examples``), the label-only scenes."""
    n = batch["chunk"].shape[0]
    aux = model.cfg.target_loss_weight > 0
    if aux and "target_pos" not in batch:
        raise KeyError("policy_loss: target_loss_weight > 0 needs a 'target_pos' label in the batch "
                       "(load the data with fields including 'target_pos'; simulated datasets record it)")
    labels = (batch["target_pos"],) if aux else ()
    per = vmap_module(
        model,
        lambda m, obs, tok, chunk, key, *target: m.bc_losses(obs, tok, chunk.astype(jnp.float32), key, *target),
        observation_of(batch), batch["tokens"], batch["chunk"], jax.random.split(rng, n), *labels,
    )
    w = batch["weight"].astype(jnp.float32)
    mean = {k: (v * w).sum() / jnp.maximum(w.sum(), 1.0) for k, v in per.items()}
    metrics = {"flow_mse": mean["flow"]}
    loss = mean["flow"]
    if aux:
        metrics["target_mse"] = target = mean["target"]
        if "scene_images" in batch:
            scene = vmap_module(model, lambda m, *x: m.localization_loss(*x), batch["scene_images"],
                                batch["scene_view_mask"], batch["scene_tokens"], batch["scene_target_pos"]).mean()
            metrics["scene_target_mse"] = scene
            s = batch["scene_images"].shape[0]
            target = (w.sum() * target + s * scene) / jnp.maximum(w.sum() + s, 1.0)
        loss = loss + model.cfg.target_loss_weight * target
    elif "scene_images" in batch:
        raise ValueError("policy_loss: label-only scenes (scene_* keys) train only the localisation head; "
                         "set policy.target_loss_weight > 0")
    return loss, metrics


def chunk_error(model: FlowPolicyModel, batch: Mapping[str, jax.Array], rng: jax.Array, K: int = 1) -> jax.Array:
    """Mean |sampled - demo| over joints of rows 1..H, averaged over K samples and the batch (rad)."""
    n = batch["chunk"].shape[0]
    chunks = vmap_module(
        model, lambda m, obs, tok, key: m.sample(obs, tok, key, K),
        observation_of(batch), batch["tokens"], jax.random.split(rng, n),
    )
    return jnp.abs(chunks[:, :, 1:, :7] - batch["chunk"][:, None, 1:, :7]).mean()


# ----- training --------------------------------------------------------------------------------
def train_policy(
    cfg: PolicyConfig,
    get_batch: Callable[[int], Mapping[str, np.ndarray]],
    train_cfg: trainer.TrainConfig,
    out_dir: str | None,
    stats_batches: int = 4,
    progress: bool = True,
    init: FlowPolicyModel | None = None,
    scene_batch: Callable[[int], Mapping[str, np.ndarray]] | None = None,
) -> tuple[FlowPolicyModel, list[dict]]:
    """Behaviour cloning through ``trainer.fit``; returns (trained model, metric rows).

    ``get_batch(step)`` returns window batches (T >= H) of the data contract, deterministic in
    step. Normalisation statistics come from the first ``stats_batches`` batches. With an
    ``out_dir`` the final parameters are also saved to ``out_dir/model`` (``checkpoint.save_model``).
    ``init``: a trained policy to continue from (warm start; its normalisation statistics are
    kept, since its weights were fit to them) instead of a fresh one.
    ``scene_batch(step)``: label-only scenes (``data.scenes.SceneBatches``) added to every step's
    localisation loss (needs ``cfg.target_loss_weight > 0``).
    """
    if scene_batch is not None and cfg.target_loss_weight <= 0:
        raise ValueError("train_policy: scene_batch trains the localisation head; set policy.target_loss_weight > 0")
    tokenizer = text_lib.Tokenizer.from_config(cfg.text)

    def demo_examples(step: int) -> dict[str, np.ndarray]:
        return policy_examples(get_batch(step), tokenizer, cfg.horizon)

    def examples(step: int) -> dict[str, np.ndarray]:
        ex = demo_examples(step)
        if scene_batch is not None:
            ex.update(scene_examples(scene_batch(step), tokenizer))
        return ex

    if init is None:
        model = FlowPolicyModel(cfg, rngs=nnx.Rngs(train_cfg.seed))
        model.set_stats(**action_stats([demo_examples(i) for i in range(stats_batches)]))
    else:
        model = init
    model, history = trainer.fit(
        model, {"flow": policy_loss}, lambda step: "flow", examples, train_cfg, out_dir, progress=progress
    )
    if out_dir is not None:
        ckpt.save_model(model, os.path.join(out_dir, "model"))
    return model, history


__all__ = [
    "action_stats",
    "chunk_error",
    "fake_batch",
    "observation_of",
    "policy_examples",
    "policy_loss",
    "scene_examples",
    "train_policy",
]
