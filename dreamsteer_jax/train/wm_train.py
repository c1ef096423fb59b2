"""Training the world model in the frozen tokenizer's latent space, with ``trainer.fit``.

The trained module is ``WMTrainModule``: the world model (trainable ``nnx.Param``s) plus the
frozen visual tokenizer, whose parameters sit in a ``Frozen`` variable. ``fit`` optimises
``nnx.Param`` only, so the tokenizer is carried (replicated, checkpointed with the run) but never
updated, and ``encode`` wraps it in ``stop_gradient``. Images are encoded inside the loss.

Batches follow docs/contracts.md ("Trajectory data"): ``images`` [B, T, V, h, w, 3] uint8,
``view_mask`` [B, T, V], ``valid`` [B, T], the control fields of the embodiment (``actions``,
``ee_pos``, ``ee_quat``, ``gripper_width``). A view counts for a window when it is present at
every valid step. ``fake_batch`` makes such batches from a tiny synthetic world (a square that
moves with the end effector, coloured by the gripper) for tests and smoke runs.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.tokenizers import franka_integrate, get_embodiment
from dreamsteer_jax.models.vision import VisionConfig, VisualTokenizer
from dreamsteer_jax.models.world_model import WorldModel, WorldModelConfig
from dreamsteer_jax.train import checkpoint
from dreamsteer_jax.train import wm_losses as L
from dreamsteer_jax.train.wm_losses import WMLossConfig
from dreamsteer_jax.train.trainer import LossFn, TrainConfig, fit


class Frozen(nnx.Variable):
    """Non-trainable state: carried through training, never differentiated or updated."""


class WMTrainModule(nnx.Module):
    """World model + frozen tokenizer, the module ``fit`` trains."""

    def __init__(self, wm: WorldModel, tokenizer: VisualTokenizer, vision_params: ModelParams):
        wm.cfg.matches(tokenizer.cfg)
        self.wm = wm
        self.tokenizer = tokenizer  # static: a frozen dataclass
        self.vision = Frozen(vision_params)

    def encode(self, images: jax.Array) -> jax.Array:
        """images [..., V, h, w, 3] uint8 -> z [..., V, P, Dx] in the world model's dtype."""
        params = jax.lax.stop_gradient(self.vision.get_value())
        lead = images.shape[:-4]
        flat = images.reshape(-1, *images.shape[-4:])
        z = jax.vmap(lambda im: self.tokenizer.encode(params, im))(flat)
        return z.reshape(*lead, *z.shape[1:]).astype(self.wm.vis_in.kernel.dtype)


def window_view_mask(view_mask: jax.Array, valid: jax.Array) -> jax.Array:
    """[B, T, V] per-step view presence -> [B, V]: present at every valid step."""
    return jnp.all(view_mask | ~valid[..., None], axis=1)


def _inputs(module: WMTrainModule, batch: dict, frames: int | None = None):
    emb = module.wm.embodiment
    missing = sorted({"images", "view_mask", "valid", *emb.fields} - set(batch))
    if missing:
        raise KeyError(f"world-model batch: missing fields {missing}")
    sl = slice(None, frames)
    z = module.encode(batch["images"][:, sl])
    controls = {f: batch[f][:, sl] for f in emb.fields}
    valid = batch["valid"][:, sl]
    return z, controls, window_view_mask(batch["view_mask"][:, sl], valid), valid


def make_losses(loss_cfg: WMLossConfig) -> dict[str, LossFn]:
    """The two objectives, keyed by the curriculum's names."""

    def teacher_forcing(module, batch, rng):
        del rng
        return L.teacher_forcing_loss(module.wm, *_inputs(module, batch))

    def open_loop(module, batch, rng):
        del rng
        return L.open_loop_loss(module.wm, *_inputs(module, batch, loss_cfg.window), loss_cfg.h_rollout)

    return {L.TEACHER_FORCING: teacher_forcing, L.OPEN_LOOP: open_loop}


def train_world_model(
    wm_cfg: WorldModelConfig,
    tokenizer: VisualTokenizer,
    vision_params: ModelParams,
    get_batch: Callable[[int], dict],
    train_cfg: TrainConfig,
    out_dir: str | None,
    *,
    loss_cfg: WMLossConfig | None = None,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
    init: WorldModel | None = None,
    init_step: int = 0,
) -> tuple[ModelParams, list[dict]]:
    """Trains a fresh ``wm_cfg`` world model (init from ``train_cfg.seed``), or continues ``init``
    (a trained one: warm start), on the curriculum. ``init_step``: the steps ``init`` was already
    trained; the curriculum continues from there (a warm start does not repeat teacher forcing only).

    Returns the world model's ``ModelParams`` (tokenizer not included) and the logged metrics.
    With ``out_dir``: resumable (orbax checkpoints under ``out_dir/checkpoints``), metrics in
    ``out_dir/metrics.jsonl`` and the final parameters bundled in ``out_dir/world_model``.
    """
    loss_cfg = loss_cfg or WMLossConfig()
    probe = get_batch(0)
    t = np.shape(probe["valid"])[1]
    if t < 2:
        raise ValueError(f"get_batch: windows of {t} frames; teacher forcing needs >= 2")
    if loss_cfg.max_open_loop_fraction > 0 and t < loss_cfg.window:
        raise ValueError(f"get_batch: windows of {t} frames; h_rollout={loss_cfg.h_rollout} needs >= {loss_cfg.window}")
    wm = init if init is not None else WorldModel(wm_cfg, rngs=nnx.Rngs(train_cfg.seed))
    module = WMTrainModule(wm, tokenizer, vision_params)
    trained, history = fit(
        module, make_losses(loss_cfg), L.curriculum(loss_cfg, init_step), get_batch, train_cfg, out_dir, mesh=mesh, progress=progress
    )
    params = ModelParams.of(trained.wm)
    if out_dir is not None:
        save_world_model(params, os.path.join(out_dir, "world_model"))
    return params, history


def save_world_model(params: ModelParams, path: str) -> None:
    checkpoint.save_model(params.merge(), path)


def load_world_model(cfg: WorldModelConfig, path: str) -> ModelParams:
    """World-model parameters bundled by ``save_world_model`` for config ``cfg``."""
    template = nnx.eval_shape(lambda: WorldModel(cfg, rngs=nnx.Rngs(0)))  # nothing allocated
    return ModelParams.of(checkpoint.load_model(template, path))


# ----------------------------------------------------------------------------- fake data


def _render_square(size: int, rows, cols, colours, side: int) -> np.ndarray:
    """[n] centres (pixels) and colours [n, 3] -> uint8 [n, size, size, 3] on a fixed gradient."""
    yy, xx = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    bg = np.stack([40 + 100 * xx / size, 40 + 100 * yy / size, np.full_like(xx, 90.0)], axis=-1)
    inside = (np.abs(yy[None] - rows[:, None, None]) <= side / 2) & (np.abs(xx[None] - cols[:, None, None]) <= side / 2)
    img = np.where(inside[..., None], colours[:, None, None, :], bg[None])
    return img.astype(np.uint8)


def fake_batch(
    wm_cfg: WorldModelConfig,
    vision_cfg: VisionConfig,
    rng: np.random.Generator | int,
    batch_size: int = 4,
    window: int = 8,
    p_truncated: float = 0.25,
    views_present: tuple[bool, ...] | None = None,
) -> dict[str, np.ndarray]:
    """A data-contract batch from a toy world where the ee moves by the actions and each view
    sees a square at a fixed projection of the ee position (red open / green closed gripper).
    A ``p_truncated`` fraction of windows run past their episode's end (edge-padded, invalid).
    ``views_present`` (default: all) marks rendered views; the others are zeros with
    ``view_mask=False``, as the data contract has it (tiny renders ("left", "wrist"))."""
    wm_cfg.matches(vision_cfg)
    present = np.ones(vision_cfg.num_views, bool) if views_present is None else np.asarray(views_present, bool)
    if present.shape != (vision_cfg.num_views,):
        raise ValueError(f"views_present: expected {vision_cfg.num_views} entries, got {present.shape}")
    get_embodiment(wm_cfg.embodiment)
    rs = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    b, t, v, s = batch_size, window, vision_cfg.num_views, vision_cfg.image_size
    dp = rs.uniform(-0.03, 0.03, size=(b, 1, 3)) + rs.normal(0.0, 0.008, size=(b, t, 3))
    drot = rs.normal(0.0, 0.05, size=(b, t, 3))
    grip = (rs.uniform(size=(b, 1, 1)) < 0.5) ^ (np.arange(t)[None, :, None] >= rs.integers(1, t + 1, size=(b, 1, 1)))
    actions = np.concatenate([dp, drot, grip.astype(np.float64)], axis=-1).astype(np.float32)
    pos = np.zeros((b, t, 3), np.float32)
    quat = np.zeros((b, t, 4), np.float32)
    state = {
        "ee_pos": rs.uniform([0.35, -0.15, 0.15], [0.65, 0.15, 0.35], size=(b, 3)).astype(np.float32),
        "ee_quat": np.tile(np.array([0.0, 1.0, 0.0, 0.0], np.float32), (b, 1)),
        "gripper_width": np.zeros((b, 1), np.float32),
    }
    step = jax.jit(jax.vmap(franka_integrate))
    lengths = np.where(rs.uniform(size=b) < p_truncated, rs.integers(min(2, t), t + 1, size=b), t)
    for i in range(t):
        pos[:, i], quat[:, i] = state["ee_pos"], state["ee_quat"]
        if i + 1 < t:
            nxt = step(state, jnp.asarray(actions[:, i]))
            state = {k: np.asarray(x) for k, x in nxt.items()}
    width = (0.08 * (1.0 - np.concatenate([grip[:, :1], grip[:, :-1]], axis=1))).astype(np.float32)
    # per view: which two ee coordinates it sees (a fixed linear projection to pixels)
    axes = [(0, 1), (1, 2), (0, 2)]
    centre = np.array([0.5, 0.0, 0.25])
    images = np.zeros((b, t, v, s, s, 3), np.uint8)
    closed = width[..., 0] < 0.04  # the gripper command of step t shows at t + 1
    colours = np.where(closed[..., None], [[40, 220, 60]], [[230, 40, 40]]).reshape(-1, 3)
    for j in range(v):
        a0, a1 = axes[j % len(axes)]
        rows = (s / 2 + (pos[..., a0] - centre[a0]) * s * 1.5).reshape(-1)
        cols = (s / 2 + (pos[..., a1] - centre[a1]) * s * 1.5).reshape(-1)
        if present[j]:
            images[:, :, j] = _render_square(s, rows, cols, colours, side=max(2, s // 5)).reshape(b, t, s, s, 3)
    steps = np.arange(t)[None, :]
    valid = steps < lengths[:, None]
    last = np.minimum(steps, lengths[:, None] - 1)  # edge padding, as the loader does
    pad = lambda x: np.take_along_axis(x, last.reshape(b, t, *([1] * (x.ndim - 2))), axis=1)  # noqa: E731
    actions = np.where(valid[..., None] & (steps < lengths[:, None] - 1)[..., None], actions, 0.0).astype(np.float32)
    return {
        "images": pad(images),
        "view_mask": np.broadcast_to(present, (b, t, v)).copy(),
        "joint_pos": np.zeros((b, t, 7), np.float32),
        "ee_pos": pad(pos),
        "ee_quat": pad(quat),
        "gripper_width": pad(width),
        "actions": actions,
        "joint_targets": np.zeros((b, t, 8), np.float32),
        "progress": np.zeros((b, t), np.float32),
        "success": np.zeros((b, t), bool),
        "valid": valid,
        "instruction": np.array(["put the cube in the box"] * b, dtype=object),
        "object_id": np.zeros((b,), np.int32),
    }
