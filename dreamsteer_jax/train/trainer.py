"""The shared training loop (API fixed in docs/contracts.md).

``fit`` splits an NNX module once into (graphdef, params, other state), compiles ONE jitted update
per objective name that donates the train state and returns a metrics dict (``loss``,
``grad_norm``, ``lr`` plus whatever the loss function reports), and runs the curriculum
``schedule(step) -> objective name``. Batches are sharded over the mesh's ``"data"`` axis with
parameters replicated (see ``train.sharding``; multi-host notes there). Checkpoints are orbax,
asynchronous and atomic, every ``ckpt_every`` steps and at the end; a rerun with the same
``out_dir`` resumes from the newest one and continues exactly as an uninterrupted run would
(the per-step rng is ``fold_in(key(seed), step)`` and ``get_batch`` is deterministic in step).

Step numbering: ``step`` in logs and checkpoints counts completed updates (1..steps); the
update that produces step ``s`` consumes ``get_batch(s - 1)`` and ``fold_in(key, s - 1)``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from dreamsteer_jax.train import checkpoint as ckpt
from dreamsteer_jax.train import sharding as shd

LossFn = Callable[[nnx.Module, dict, jax.Array], tuple[jax.Array, dict]]
"""(model, batch, rng) -> (scalar loss, metrics dict of scalars)."""

END_LR_FRACTION = 0.05  # cosine decays to 5% of the peak lr


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and bookkeeping settings shared by every model."""

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 100
    grad_clip: float = 1.0
    bf16: bool = False
    log_every: int = 10
    ckpt_every: int = 200
    keep_checkpoints: int = 3
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}: expected >= 1, got {getattr(self, name)}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError(
                "TrainConfig.weight_decay / warmup_steps: expected >= 0, got "
                f"{self.weight_decay} / {self.warmup_steps}"
            )


PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(steps=40, batch_size=4, lr=1e-3, warmup_steps=5, log_every=5, ckpt_every=20),
    "sim": TrainConfig(steps=20_000, batch_size=32, lr=3e-4, warmup_steps=500, ckpt_every=1000),
    "paper": TrainConfig(steps=200_000, batch_size=384, lr=1e-4, warmup_steps=2000, ckpt_every=2000),
}


def make_lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warmup from 0 to ``cfg.lr`` over ``warmup_steps``, then cosine decay to
    ``END_LR_FRACTION * lr`` at ``cfg.steps``."""
    warmup = min(cfg.warmup_steps, cfg.steps - 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.lr,
        warmup_steps=warmup,
        decay_steps=max(cfg.steps, warmup + 1),
        end_value=cfg.lr * END_LR_FRACTION,
    )


def _decay_mask(params):
    # Weight decay on matrices/kernels only; biases, norm scales and embeddings of rank 1 are exempt.
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping followed by AdamW with the warmup-cosine schedule."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(make_lr_schedule(cfg), weight_decay=cfg.weight_decay, mask=_decay_mask),
    )


@flax.struct.dataclass
class TrainState:
    """Everything an update reads and writes; a pytree (checkpointed as a whole)."""

    step: jax.Array  # int32[], completed updates
    params: nnx.State  # trainable nnx.Param variables (float32)
    opt_state: optax.OptState
    rest: nnx.State  # non-trainable module state (rng counters, statistics, ...)


def _cast_floats(tree, dtype):
    return jax.tree.map(
        lambda x: x.astype(dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree
    )


def _make_update(graphdef, loss_fn: LossFn, tx, lr_schedule, bf16: bool):
    """The pure update for one objective: (state, batch, rng) -> (state, metrics)."""

    def update(state: TrainState, batch: dict, rng: jax.Array):
        def objective(params):
            if bf16:  # compute in bf16; the cast is differentiated, so grads arrive in f32
                params, batch_c = _cast_floats(params, jnp.bfloat16), _cast_floats(batch, jnp.bfloat16)
            else:
                batch_c = batch
            model = nnx.merge(graphdef, params, state.rest)
            loss, metrics = loss_fn(model, batch_c, rng)
            _, _, rest = nnx.split(model, nnx.Param, ...)
            rest = jax.tree.map(lambda new, old: new.astype(old.dtype), rest, state.rest)
            return jnp.asarray(loss, jnp.float32), (metrics, rest)

        (loss, (metrics, rest)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        out = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        out.update(loss=loss, grad_norm=optax.tree.norm(grads), lr=lr_schedule(state.step))
        new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, rest=rest)
        return new_state, out

    return update


class MetricsLogger:
    """Appends metric rows to ``out_dir/metrics.jsonl`` (and TensorBoard when tensorboardX is
    installed). On resume at ``start_step`` it drops rows logged after that step, so the file
    reads like one uninterrupted run."""

    def __init__(self, out_dir: str | None, start_step: int):
        self._file = None
        self._tb = None
        if out_dir is None or jax.process_index() != 0:
            return
        path = os.path.join(out_dir, "metrics.jsonl")
        if os.path.exists(path):
            with open(path) as f:
                keep = [ln for ln in f if ln.strip() and json.loads(ln)["step"] <= start_step]
            with open(path, "w") as f:
                f.writelines(keep)
        self._file = open(path, "a")
        try:
            from tensorboardX import SummaryWriter  # optional dependency

            self._tb = SummaryWriter(os.path.join(out_dir, "tb"))
        except ImportError:
            pass

    def log(self, row: dict) -> None:
        if self._file is not None:
            self._file.write(json.dumps(row) + "\n")
            self._file.flush()
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != "step":
                    self._tb.add_scalar(k, v, row["step"])

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


def _check_losses(losses: Mapping[str, LossFn]) -> None:
    if not isinstance(losses, Mapping) or not losses:
        raise ValueError(f"losses: expected a non-empty dict name -> loss fn, got {losses!r}")
    for name, fn in losses.items():
        if not callable(fn):
            raise TypeError(f"losses[{name!r}]: expected a callable LossFn, got {type(fn).__name__}")


def fit(
    model: nnx.Module,
    losses: dict[str, LossFn],
    schedule: Callable[[int], str],
    get_batch: Callable[[int], dict],
    cfg: TrainConfig,
    out_dir: str | None,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
) -> tuple[nnx.Module, list[dict]]:
    """Trains ``model`` and returns ``(trained model, logged metric rows of this run)``.

    Args:
      model: any NNX module; its ``nnx.Param`` variables are trained, other state is carried.
      losses: objective name -> ``LossFn``; each is compiled once (lazily, on first use).
      schedule: ``step -> objective name`` (0-based step index), deterministic.
      get_batch: ``step -> dict`` of numpy/jax arrays, deterministic in step. Leaves that cannot
        enter jit (str/object arrays such as ``instruction``) are dropped.
      cfg: optimisation settings.
      out_dir: where ``metrics.jsonl`` and ``checkpoints/`` go; None disables both (no resume).
      mesh: optional mesh with a ``"data"`` axis; batch rows must divide by its size.
      progress: show a tqdm bar with the loss and steps/s.

    The returned model is a new module (the input module is left at its initial parameters
    unless the run resumed from a checkpoint, in which case neither is touched).
    """
    _check_losses(losses)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = make_optimizer(cfg)
    lr_schedule = make_lr_schedule(cfg)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rest=rest)
    state_sharding = None
    if mesh is not None:
        state_sharding = jax.tree.map(lambda _: shd.replicated(mesh), state)
        state = jax.device_put(state, state_sharding)
    else:
        state = jax.tree.map(jnp.array, state)  # own buffers: donation must not eat the module's

    manager = None
    start = 0
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        manager = ckpt.make_manager(os.path.join(out_dir, "checkpoints"), cfg.keep_checkpoints)
        restored = ckpt.restore_latest(manager, state)
        if restored is not None:
            start, state = restored
            if start > cfg.steps:
                raise ValueError(
                    f"out_dir {out_dir!r} holds a checkpoint at step {start} beyond cfg.steps={cfg.steps}"
                )

    updates = {
        name: jax.jit(
            _make_update(graphdef, fn, tx, lr_schedule, cfg.bf16),
            donate_argnums=0,
            out_shardings=None if mesh is None else (state_sharding, shd.replicated(mesh)),
        )
        for name, fn in losses.items()
    }
    # Multi-device CPU collectives abort with a rendezvous timeout if dispatch runs far ahead.
    sync_each_step = mesh is not None and mesh.size > 1 and mesh.devices.flat[0].platform == "cpu"
    base_key = jax.random.key(cfg.seed)
    logger = MetricsLogger(out_dir, start)
    history: list[dict] = []
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, dynamic_ncols=True)
    t_last, n_since = time.perf_counter(), 0
    try:
        for step in range(start, cfg.steps):
            name = schedule(step)
            if name not in updates:
                raise KeyError(f"schedule({step}) returned {name!r}; expected one of {sorted(updates)}")
            batch = shd.shard_batch(get_batch(step), mesh)
            state, metrics = updates[name](state, batch, jax.random.fold_in(base_key, step))
            if sync_each_step:
                metrics["loss"].block_until_ready()
            n_since += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                host = {k: float(v) for k, v in jax.device_get(metrics).items()}
                now = time.perf_counter()
                row = {"step": done, "objective": name, **host, "steps_per_s": n_since / (now - t_last)}
                t_last, n_since = now, 0
                history.append(row)
                logger.log(row)
                bar.set_postfix(loss=f"{row['loss']:.4g}", obj=name, sps=f"{row['steps_per_s']:.2f}")
            bar.update(1)
            if manager is not None and (done % cfg.ckpt_every == 0 or done == cfg.steps):
                ckpt.save_state(manager, done, state)
    finally:
        bar.close()
        logger.close()
        if manager is not None:
            manager.wait_until_finished()
            manager.close()
    return nnx.merge(graphdef, state.params, state.rest), history


def count_params(model: nnx.Module) -> int:
    """Number of scalar entries in the module's ``nnx.Param`` variables."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def abstract_param_count(make_model: Callable[[], nnx.Module]) -> int:
    """Parameter count of ``make_model()`` without allocating it (``nnx.eval_shape``)."""
    return count_params(nnx.eval_shape(make_model))


__all__ = [
    "END_LR_FRACTION",
    "LossFn",
    "MetricsLogger",
    "PRESETS",
    "TrainConfig",
    "TrainState",
    "abstract_param_count",
    "count_params",
    "fit",
    "make_lr_schedule",
    "make_optimizer",
]
