"""World-model losses (MSE in the frozen tokenizer's latent space) and their curriculum.

* teacher forcing: one-step prediction of every z[t+1] from the true z[<=t].
* open loop (sampling): from the single true frame z[0], imagine z_hat[1..h] with the cached
  rollout (h = ``h_rollout``, states dead-reckoned exactly as at inference), then run ONE more
  teacher-forced pass over the generated context [z[0], z_hat[1..h]] and supervise its
  predictions of frames 1..h+1 against the truth. Gradients flow through that last pass only
  (the imagined context is a stop-gradient sample, as in scheduled sampling).

Both are masked by view validity (absent views) and by episode validity (padded steps past an
episode's end), and normalised by the number of supervised latent entries in the batch.

The curriculum picks ONE objective per optimizer step, deterministically in the step:
teacher forcing only for ``tf_only_steps``, then open-loop steps whose fraction ramps linearly
to ``max_open_loop_fraction`` over ``ramp_steps``; within the ramp, step s is open loop when
the Weyl sequence frac(s * phi) falls below the current fraction (evenly spread, no rng).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from dreamsteer_jax.models.tokenizers import Controls
from dreamsteer_jax.models.world_model import WorldModel, imagined_controls

TEACHER_FORCING = "teacher_forcing"
OPEN_LOOP = "open_loop"
_PHI = (math.sqrt(5.0) - 1.0) / 2.0


@dataclasses.dataclass(frozen=True)
class WMLossConfig:
    h_rollout: int = 4
    tf_only_steps: int = 1000
    ramp_steps: int = 2000
    max_open_loop_fraction: float = 0.5

    def __post_init__(self):
        if self.h_rollout < 1:
            raise ValueError(f"WMLossConfig.h_rollout: expected >= 1, got {self.h_rollout}")
        if not 0.0 <= self.max_open_loop_fraction <= 1.0:
            raise ValueError(f"WMLossConfig.max_open_loop_fraction: expected in [0, 1], got {self.max_open_loop_fraction}")
        if self.tf_only_steps < 0 or self.ramp_steps < 0:
            raise ValueError(f"WMLossConfig.tf_only_steps/ramp_steps: expected >= 0, got {self.tf_only_steps}/{self.ramp_steps}")

    @property
    def window(self) -> int:
        """Frames an open-loop sample needs: z[0] + h imagined + the supervised frame h+1."""
        return self.h_rollout + 2


PRESETS: dict[str, WMLossConfig] = {
    "tiny": WMLossConfig(h_rollout=4, tf_only_steps=4, ramp_steps=8, max_open_loop_fraction=0.5),
    # the shipped sim world model was trained on this one (1,692 steps: half open loop after 1,600)
    "sim": WMLossConfig(h_rollout=4, tf_only_steps=800, ramp_steps=800, max_open_loop_fraction=0.5),
    "paper": WMLossConfig(h_rollout=4, tf_only_steps=20_000, ramp_steps=40_000, max_open_loop_fraction=0.5),
}


def open_loop_fraction(cfg: WMLossConfig, step: int) -> float:
    if step < cfg.tf_only_steps:
        return 0.0
    if cfg.ramp_steps == 0:
        return cfg.max_open_loop_fraction
    return cfg.max_open_loop_fraction * min(1.0, (step - cfg.tf_only_steps + 1) / cfg.ramp_steps)


def curriculum(cfg: WMLossConfig, offset: int = 0) -> Callable[[int], str]:
    """``step -> objective name`` (the trainer's ``schedule``); ``offset``: curriculum steps
    already done before this run's step 0 (a warm start)."""

    def schedule(step: int) -> str:
        s = step + offset
        return OPEN_LOOP if (s * _PHI) % 1.0 < open_loop_fraction(cfg, s) else TEACHER_FORCING

    return schedule


def masked_sq_error(
    pred: Float[Array, "T V P Dx"], target: Float[Array, "T V P Dx"], view_mask: Bool[Array, "V"], step_mask: Bool[Array, "T"]
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(sum of squared errors, number of entries) over present views and supervised steps."""
    w = (step_mask[:, None] & view_mask[None, :]).astype(jnp.float32)[:, :, None, None]
    err = (pred.astype(jnp.float32) - target.astype(jnp.float32)) ** 2
    return jnp.sum(err * w), jnp.sum(w) * pred.shape[2] * pred.shape[3]


def teacher_forcing_terms(model: WorldModel, z, controls: Controls, view_mask, valid):
    """Single window: z[T, V, P, Dx], controls fields [T, .], view_mask[V], valid[T] ->
    (sum_sq, count) of the model's and of the copy-last-frame baseline's errors."""
    pred = model.forward(z, controls, view_mask)[:-1]
    step_mask = valid[1:] & valid[:-1]
    model_terms = masked_sq_error(pred, z[1:], view_mask, step_mask)
    copy_terms = masked_sq_error(z[:-1], z[1:], view_mask, step_mask)
    return model_terms, copy_terms


def open_loop_terms(model: WorldModel, z, controls: Controls, view_mask, valid, h_rollout: int):
    """Single window (T >= h_rollout + 2): the open-loop sampling loss terms (see module doc)."""
    emb = model.embodiment
    n = h_rollout + 2
    if z.shape[0] < n:
        raise ValueError(f"open-loop loss: window of {z.shape[0]} frames; h_rollout={h_rollout} needs >= {n}")
    acts = controls[emb.action_field]
    first_state = {f: controls[f][:1] for f in emb.state_fields}
    imagined = model.rollout(z[:1], {emb.action_field: acts[:h_rollout], **first_state}, view_mask, h_rollout)
    context = jnp.concatenate([z[:1], jax.lax.stop_gradient(imagined)], axis=0)  # [h + 1]
    ctl = imagined_controls(emb, {emb.action_field: acts[: h_rollout + 1], **first_state}, 1)
    pred = model.forward(context, ctl, view_mask)
    step_mask = valid[1:n] & valid[0]
    return masked_sq_error(pred, z[1:n], view_mask, step_mask)


def _ratio(terms):
    s, c = terms
    return jnp.sum(s) / jnp.maximum(jnp.sum(c), 1.0)


def teacher_forcing_loss(model: WorldModel, z, controls: Controls, view_mask, valid):
    """Batched (leading B on every argument) teacher-forcing loss and metrics."""
    model_terms, copy_terms = jax.vmap(lambda *a: teacher_forcing_terms(model, *a))(z, controls, view_mask, valid)
    loss = _ratio(model_terms)
    return loss, {"tf_mse": loss, "copy_mse": _ratio(copy_terms)}


def open_loop_loss(model: WorldModel, z, controls: Controls, view_mask, valid, h_rollout: int):
    """Batched open-loop sampling loss and metrics."""
    terms = jax.vmap(lambda *a: open_loop_terms(model, *a, h_rollout))(z, controls, view_mask, valid)
    loss = _ratio(terms)
    return loss, {"ol_mse": loss}
