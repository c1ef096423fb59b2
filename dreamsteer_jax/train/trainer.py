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

Numerical health (every logged row): ``grad_norm`` (global norm before clipping) and its maximum
over the logging window ``grad_norm_max``; ``loss_spike``, the loss over its running mean (an
exponential moving average per objective, decay ``LOSS_EMA_DECAY``, of finite losses only; 1.0 on
an objective's first step; meant for non-negative losses) and the window maximum
``loss_spike_max``; ``nonfinite_steps`` (updates in the window whose loss, gradient norm or any
reported metric was NaN/inf) and ``nonfinite_total`` (since step 0: a resumed run continues the
count from the last row of ``metrics.jsonl``). These statistics ride beside the train state, not in
it, so checkpoints keep their structure and a run may resume with a different set of objectives.
``TrainConfig.nonfinite`` decides what such an update does: ``"off"`` applies it anyway (counted
only), ``"skip"`` drops it (parameters, optimizer and module state keep their previous values; the
step still advances, so the data order is unchanged), ``"raise"`` stops with ``NonFiniteError``
naming the offending metrics (one host sync per step; the last checkpoint stays the newest).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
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
LOSS_EMA_DECAY = 0.98  # running mean of each objective's loss, for ``loss_spike``
NONFINITE_POLICIES = ("off", "skip", "raise")
log = logging.getLogger(__name__)


class NonFiniteError(FloatingPointError):
    """A training update produced NaN/inf metrics with ``TrainConfig.nonfinite="raise"``."""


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
    # Wall-clock budget of one fit call (s): past it, training stops after the current step and
    # saves, so a job with a hard time limit keeps what it trained (a later call with the same
    # out_dir resumes from the saved step). None: no limit.
    time_limit_s: float | None = None
    # With a time limit: after a few timed steps, if the measured rate cannot reach ``steps`` in
    # time, end the run (and the cosine decay) at the step count that fits, so a cut run still
    # finishes annealed instead of stopping at a high lr (the schedule's end is an input of the
    # compiled update, so this costs no recompile). The fit is checked again twice, halfway to the
    # end each time, at the rate since the last check, so one slow start does not cut the run short.
    # Resuming such a run later continues toward ``steps`` on the full schedule (the lr rises again).
    fit_schedule_to_time_limit: bool = True
    nonfinite: str = "off"  # NaN/inf updates: "off" (apply, count), "skip" (drop, count), "raise"
    # Exponential moving average of the parameters (0: off). When on, ``fit`` returns the EMA
    # parameters; the decay warms up as min(ema_decay, (1 + step) / (10 + step)), so short runs
    # are not dominated by their first steps.
    ema_decay: float = 0.0

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints", "warmup_steps", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"TrainConfig.{name}: expected an int, got {type(v).__name__} {v!r}")
        for name in ("lr", "grad_clip", "weight_decay"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v):
                raise ValueError(f"TrainConfig.{name}: expected a finite number, got {v!r}")
        if self.nonfinite not in NONFINITE_POLICIES:
            raise ValueError(f"TrainConfig.nonfinite: expected one of {NONFINITE_POLICIES}, got {self.nonfinite!r}")
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name}: expected >= 1, got {getattr(self, name)}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise ValueError(f"TrainConfig.time_limit_s: expected > 0 or None, got {self.time_limit_s}")
        if isinstance(self.ema_decay, bool) or not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig.ema_decay: expected a float in [0, 1), got {self.ema_decay!r}")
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


def lr_at(cfg: TrainConfig, step, total) -> jax.Array:
    """The learning rate of update ``step`` (0-based) of a schedule ending at ``total``: linear
    warmup from 0 to ``cfg.lr``, then cosine decay to ``END_LR_FRACTION * lr`` at ``total``
    (optax's warmup_cosine_decay_schedule at ``total == cfg.steps``). A schedule ending before
    ``cfg.steps`` is the whole one compressed: its warmup shrinks in proportion
    (``warmup_steps * total / steps``, at most ``total - 1``), so a run cut to fit a time limit
    still anneals instead of spending its steps warming up. ``step`` and ``total`` may be traced:
    ``fit`` passes the schedule's end into the compiled update, so ending a run earlier needs no
    recompile."""
    step, total = jnp.asarray(step, jnp.float32), jnp.asarray(total, jnp.float32)
    warmup = jnp.minimum(cfg.warmup_steps * jnp.minimum(1.0, total / cfg.steps), total - 1.0)
    end_lr = cfg.lr * END_LR_FRACTION
    frac = jnp.clip((step - warmup) / (jnp.maximum(total, warmup + 1.0) - warmup), 0.0, 1.0)
    decayed = end_lr + (cfg.lr - end_lr) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    return jnp.where(step < warmup, cfg.lr * step / jnp.maximum(warmup, 1.0), decayed)


def _decay_mask(params):
    # Weight decay on matrices/kernels only; biases, norm scales and embeddings of rank 1 are exempt.
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping followed by AdamW at unit learning rate: its updates are the negative
    AdamW direction (Adam step plus decoupled weight decay), which ``fit``'s update scales by
    ``lr_at(cfg, step, end)``; that product is AdamW with the warmup-cosine schedule, with the
    schedule's end a traced input instead of a constant of the optimizer."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(1.0, weight_decay=cfg.weight_decay, mask=_decay_mask),
    )


def apply_optimizer(tx, cfg: TrainConfig, grads, opt_state, params, step, end):
    """One optimizer step of ``tx = make_optimizer(cfg)`` at learning rate ``lr_at(cfg, step, end)``:
    returns (new params, new optimizer state, lr)."""
    updates, opt_state = tx.update(grads, opt_state, params)
    lr = lr_at(cfg, step, end)
    return optax.apply_updates(params, jax.tree.map(lambda u: (lr * u).astype(u.dtype), updates)), opt_state, lr


def steps_that_fit(done: int, steps: int, rate: float, seconds_left: float, safety: float = 0.9) -> int:
    """How many steps a time-limited run should end at: ``steps`` if ``rate`` (steps/s) reaches
    it in ``seconds_left``, else ``done`` plus ``safety`` of what fits (at least ``done + 1``)."""
    projected = done + int(safety * rate * max(seconds_left, 0.0))
    return int(min(steps, max(projected, done + 1)))


@flax.struct.dataclass
class TrainState:
    """Everything an update reads and writes; a pytree (checkpointed as a whole)."""

    step: jax.Array  # int32[], completed updates
    params: nnx.State  # trainable nnx.Param variables (float32)
    opt_state: optax.OptState
    rest: nnx.State  # non-trainable module state (rng counters, statistics, ...)
    ema: nnx.State | None = None  # EMA of ``params`` (TrainConfig.ema_decay > 0), else None


def ema_decay_at(step: jax.Array, decay: float) -> jax.Array:
    """The EMA decay used for update number ``step`` (0-based): min(decay, (1 + step) / (10 + step))."""
    s = jnp.asarray(step, jnp.float32)
    return jnp.minimum(decay, (1.0 + s) / (10.0 + s))


def init_health(num_objectives: int, nonfinite_steps: int = 0) -> dict[str, jax.Array]:
    """Numerical-health statistics carried beside the train state (not checkpointed):
    ``loss_ema`` / ``ema_steps`` per objective (sorted name order) and ``nonfinite_steps``."""
    return {
        "loss_ema": jnp.zeros((num_objectives,), jnp.float32),
        "ema_steps": jnp.zeros((num_objectives,), jnp.int32),
        "nonfinite_steps": jnp.asarray(nonfinite_steps, jnp.int32),
    }


def _cast_floats(tree, dtype):
    return jax.tree.map(
        lambda x: x.astype(dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree
    )


def _make_update(graphdef, loss_fn: LossFn, tx, cfg: TrainConfig, index: int = 0):
    """The pure update for objective number ``index``, with ``tx = make_optimizer(cfg)``:
    (state, health, batch, rng, end) -> (state, health, metrics), ``end`` int32[] the step the
    learning-rate schedule ends at (``lr_at``)."""
    bf16, nonfinite, ema_decay = cfg.bf16, cfg.nonfinite, cfg.ema_decay

    def update(state: TrainState, health: dict, batch: dict, rng: jax.Array, end: jax.Array):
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
        params, opt_state, lr = apply_optimizer(tx, cfg, grads, state.opt_state, state.params, state.step, end)
        out = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        out.update(loss=loss, grad_norm=optax.tree.norm(grads), lr=lr)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in out.values()]))
        if nonfinite == "skip":  # drop the update; the step (and with it the data order) advances
            params, opt_state, rest = jax.lax.cond(
                finite, lambda: (params, opt_state, rest), lambda: (state.params, state.opt_state, state.rest)
            )
        ema, n = health["loss_ema"][index], health["ema_steps"][index]
        mean = ema / (1.0 - LOSS_EMA_DECAY ** n.astype(jnp.float32))
        spike = jnp.where(n > 0, loss / jnp.maximum(jnp.abs(mean), 1e-12), 1.0)
        ema = jnp.where(finite, LOSS_EMA_DECAY * ema + (1.0 - LOSS_EMA_DECAY) * loss, ema)
        nf_total = health["nonfinite_steps"] + (~finite).astype(jnp.int32)
        health = {
            "loss_ema": health["loss_ema"].at[index].set(ema),
            "ema_steps": health["ema_steps"].at[index].add(finite.astype(jnp.int32)),
            "nonfinite_steps": nf_total,
        }
        out.update(loss_spike=spike, nonfinite=(~finite).astype(jnp.float32),
                   nonfinite_total=nf_total.astype(jnp.float32))
        ema_params = state.ema
        if ema_decay > 0:
            d = ema_decay_at(state.step, ema_decay)
            ema_params = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema, params)
        new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, rest=rest, ema=ema_params)
        return new_state, health, out

    return update


class MetricsLogger:
    """Appends metric rows to ``out_dir/metrics.jsonl`` (and TensorBoard when tensorboardX is
    installed). On resume at ``start_step`` it drops rows logged after that step, so the file
    reads like one uninterrupted run."""

    def __init__(self, out_dir: str | None, start_step: int):
        self._file = None
        self._tb = None
        self.last_row: dict = {}  # the last row kept on resume
        if out_dir is None or jax.process_index() != 0:
            return
        path = os.path.join(out_dir, "metrics.jsonl")
        if os.path.exists(path):
            with open(path) as f:
                keep = []
                for ln in f:
                    try:
                        row = json.loads(ln)
                    except json.JSONDecodeError:  # a line cut short by a killed process
                        continue
                    if row.get("step", start_step + 1) <= start_step:
                        keep.append(json.dumps(row) + "\n")
                        self.last_row = row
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


def _check_batch(batch: Any, step: int) -> None:
    """Host-side check of one batch (the first of a run): a dict whose float leaves are finite."""
    if not isinstance(batch, Mapping):
        raise TypeError(f"get_batch({step}): expected a dict of arrays, got {type(batch).__name__}")
    for key, value in batch.items():
        if isinstance(value, jax.core.Tracer):
            continue
        arr = np.asarray(value) if not isinstance(value, jax.Array) else value
        if arr.dtype != object and jnp.issubdtype(arr.dtype, jnp.floating):
            finite = np.isfinite(np.asarray(arr))
            if not finite.all():
                idx = tuple(int(i) for i in np.argwhere(~finite)[0])
                raise ValueError(
                    f"get_batch({step})[{key!r}]: expected finite values, got {np.asarray(arr)[idx]} at index {idx}"
                )


def _nonfinite_message(step: int, name: str, host: dict[str, float]) -> str:
    bad = [k for k in ("loss", "grad_norm") if not np.isfinite(host[k])]
    bad += sorted(k for k, v in host.items() if k not in ("loss", "grad_norm") and not np.isfinite(v))
    return (f"non-finite training metric at step {step + 1} (objective {name!r}): "
            + ", ".join(f"{k}={host[k]}" for k in bad)
            + " (TrainConfig.nonfinite='raise'; 'skip' drops such updates and counts them)")


def _window_stats(window: list[dict]) -> dict[str, float]:
    """Maxima and counts over the metric dicts of the steps since the last logged row."""
    rows = jax.device_get(window)
    spikes = [r["loss_spike"] for r in rows if np.isfinite(r["loss_spike"])]
    norms = [r["grad_norm"] for r in rows if np.isfinite(r["grad_norm"])]
    return {
        "loss_spike_max": float(max(spikes)) if spikes else float("nan"),
        "grad_norm_max": float(max(norms)) if norms else float("nan"),
        "nonfinite_steps": float(sum(r["nonfinite"] for r in rows)),
    }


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

    The returned model (with the EMA parameters when ``cfg.ema_decay > 0``) is a new module (the
    input module is left at its initial parameters
    unless the run resumed from a checkpoint, in which case neither is touched).
    """
    _check_losses(losses)
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg: expected TrainConfig, got {type(cfg).__name__}")
    if not isinstance(model, nnx.Module):
        raise TypeError(f"model: expected an nnx.Module, got {type(model).__name__}")
    if not callable(schedule) or not callable(get_batch):
        raise TypeError("schedule and get_batch: expected callables step -> name / step -> batch dict")
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = make_optimizer(cfg)
    names = sorted(losses)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rest=rest,
                       ema=jax.tree.map(jnp.copy, params) if cfg.ema_decay > 0 else None)
    # Everything the update reads back is committed to its device(s) from step one. An update first
    # called with uncommitted arrays compiles a second time at step two, when its own (committed)
    # outputs come back: a whole extra compile, timed as a training step by the rate estimate.
    placement = jax.devices()[0] if mesh is None else shd.replicated(mesh)
    state_sharding = None if mesh is None else jax.tree.map(lambda _: placement, state)
    # own buffers (jnp.array copies): donation must not eat the module's
    state = jax.device_put(jax.tree.map(jnp.array, state), placement)

    manager = None
    start = 0
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        manager = ckpt.make_manager(os.path.join(out_dir, "checkpoints"), cfg.keep_checkpoints)
        restored = ckpt.restore_latest(manager, state)
        if restored is not None:
            start, state = restored  # laid out like the committed template (checkpoint.restore_latest)
            log.info("resumed from step %d of %s", start, out_dir)
            if start > cfg.steps:
                raise ValueError(
                    f"out_dir {out_dir!r} holds a checkpoint at step {start} beyond cfg.steps={cfg.steps}"
                )

    updates = {
        name: jax.jit(
            _make_update(graphdef, fn, tx, cfg, names.index(name)),
            donate_argnums=(0, 1),
            out_shardings=None if mesh is None else (state_sharding, shd.replicated(mesh), shd.replicated(mesh)),
        )
        for name, fn in losses.items()
    }
    end = cfg.steps  # the step the run (and its schedule) ends at; fitted to a time limit
    # The rate estimate times the steps since the last fit check, the first from the end of the
    # first (compiling) step. A step whose objective runs for the first time (a curriculum switching
    # objectives, e.g. a warm start past the teacher-forcing phase) compiles; its time is left out.
    rate_steps = max(5, min(50, (cfg.steps - start) // 20))
    fitting = cfg.time_limit_s is not None and cfg.fit_schedule_to_time_limit
    next_check, checks_left = start + 1 + rate_steps, 3
    t_mark, done_mark, t_first_step, t_compiling, n_compiling, compiled = None, start + 1, 0.0, 0.0, 0, set()
    # Multi-device CPU collectives abort with a rendezvous timeout if dispatch runs far ahead.
    sync_each_step = mesh is not None and mesh.size > 1 and mesh.devices.flat[0].platform == "cpu"
    base_key = jax.random.key(cfg.seed)
    logger = MetricsLogger(out_dir, start)
    health = jax.device_put(init_health(len(names), int(logger.last_row.get("nonfinite_total", 0)) if start else 0),
                            placement)
    history: list[dict] = []
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, dynamic_ncols=True)
    t_last, n_since = time.perf_counter(), 0
    t_begin = t_last
    deadline = None if cfg.time_limit_s is None else t_begin + cfg.time_limit_s
    window: list[dict] = []  # device metric dicts since the last logged row (no host sync per step)
    in_flight: dict | None = None  # the previous update's metrics, not yet waited for
    try:
        step = start
        while step < end:
            name = schedule(step)
            if name not in updates:
                raise KeyError(f"schedule({step}) returned {name!r}; expected one of {sorted(updates)}")
            raw = get_batch(step)
            if step == start:
                _check_batch(raw, step)
            batch = shd.shard_batch(raw, mesh)
            timing = fitting and t_mark is not None and checks_left > 0  # a rate is being timed
            first_call = name not in compiled
            if timing and first_call:
                jax.block_until_ready(state)
                t_first = time.perf_counter()
            state, health, metrics = updates[name](state, health, batch, jax.random.fold_in(base_key, step),
                                                   np.int32(end))
            if timing and first_call:
                metrics["loss"].block_until_ready()
                t_compiling += time.perf_counter() - t_first
                n_compiling += 1
            compiled.add(name)
            if sync_each_step:
                metrics["loss"].block_until_ready()
            elif in_flight is not None:
                # At most one update queued behind the running one: the device never waits for the
                # host, while the bar, the steps/s and the time limit count finished updates (an
                # unbounded queue let the CPU bar stall at each logged step and the limit overrun).
                in_flight["loss"].block_until_ready()
            in_flight = metrics
            if cfg.nonfinite == "raise" and float(metrics["nonfinite"]):
                raise NonFiniteError(_nonfinite_message(step, name, {k: float(v) for k, v in jax.device_get(metrics).items()}))
            window.append(metrics)
            n_since += 1
            done = step + 1
            if fitting and done == start + 1:
                metrics["loss"].block_until_ready()
                t_mark = time.perf_counter()
                t_first_step = t_mark - t_begin
            elif fitting and checks_left > 0 and done == next_check:
                metrics["loss"].block_until_ready()
                now = time.perf_counter()
                rate = max(done - done_mark - n_compiling, 1) / max(now - t_mark - t_compiling, 1e-6)
                # leave room for compiling each objective not run yet (about as long as step one took)
                reserve = t_first_step * (len(updates) - len(compiled))
                fit_end = steps_that_fit(done, cfg.steps, rate, deadline - now - reserve)
                if fit_end != end:
                    # bar.write, not print: a print lands on the bar's line, which log filters drop
                    bar.write(f"fit: at {rate:.1f} steps/s the time limit allows about "
                              f"{fit_end} of {cfg.steps} steps; the schedule now ends there (was {end})")
                    sys.stdout.flush()
                    end = fit_end
                    bar.total = end
                checks_left -= 1
                next_check = done + max(rate_steps, (end - done) // 2)
                t_mark, done_mark, t_compiling, n_compiling = now, done, 0.0, 0
            out_of_time = deadline is not None and time.perf_counter() > deadline
            if done % cfg.log_every == 0 or done == end or out_of_time:
                host = {k: float(v) for k, v in jax.device_get(metrics).items()}
                host.update(_window_stats(window))
                window = []
                now = time.perf_counter()
                row = {"step": done, "objective": name, **host, "steps_per_s": n_since / (now - t_last)}
                t_last, n_since = now, 0
                history.append(row)
                logger.log(row)
                bar.set_postfix(loss=f"{row['loss']:.4g}", obj=name, sps=f"{row['steps_per_s']:.2f}")
            bar.update(1)
            if manager is not None and (done % cfg.ckpt_every == 0 or done == end or out_of_time):
                ckpt.save_state(manager, done, state)
            if out_of_time:
                bar.write(f"fit: time limit {cfg.time_limit_s:.0f} s reached, stopped after step {done} of {end}")
                sys.stdout.flush()
                break
            step = done
    finally:
        bar.close()
        logger.close()
        if manager is not None:
            manager.wait_until_finished()
            manager.close()
    return nnx.merge(graphdef, state.ema if cfg.ema_decay > 0 else state.params, state.rest), history


def count_params(model: nnx.Module) -> int:
    """Number of scalar entries in the module's ``nnx.Param`` variables."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def abstract_param_count(make_model: Callable[[], nnx.Module]) -> int:
    """Parameter count of ``make_model()`` without allocating it (``nnx.eval_shape``)."""
    return count_params(nnx.eval_shape(make_model))


__all__ = [
    "END_LR_FRACTION",
    "LOSS_EMA_DECAY",
    "LossFn",
    "MetricsLogger",
    "NONFINITE_POLICIES",
    "NonFiniteError",
    "PRESETS",
    "TrainConfig",
    "TrainState",
    "abstract_param_count",
    "count_params",
    "ema_decay_at",
    "fit",
    "init_health",
    "apply_optimizer",
    "lr_at",
    "make_optimizer",
    "steps_that_fit",
]
