"""Orbax checkpointing: full train-state checkpoints for resuming, and parameter-only bundles.

* :func:`make_manager` / :func:`save_state` / :func:`restore_latest`: periodic, asynchronous and
  atomic (orbax writes to a temporary directory and renames it when complete) checkpoints of the
  whole train state pytree, used by ``trainer.fit`` to resume with identical continuation.
* :func:`save_model` / :func:`load_model`: a module's parameters alone (``nnx.to_pure_dict``),
  for bundled checkpoints that ship with the package.

Typed PRNG key arrays (from ``nnx.Rngs`` inside a module) are stored as their raw key data and
re-wrapped on restore, since orbax stores plain arrays.
"""

from __future__ import annotations

import os
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import nnx

M = TypeVar("M", bound=nnx.Module)

_PARAM_FILTER = nnx.Not(nnx.RngState)  # everything but rng counters/keys


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree):
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _from_storable(stored, template):
    return jax.tree.map(
        lambda s, t: jax.random.wrap_key_data(s, impl=jax.random.key_impl(t)) if _is_key(t) else s,
        stored,
        template,
    )


def _abstract(tree):
    """ShapeDtypeStructs (with shardings) of a concrete pytree, used as the restore target."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_storable(tree))


def make_manager(directory: str, keep: int, async_save: bool = True) -> ocp.CheckpointManager:
    """A CheckpointManager in ``directory`` keeping the latest ``keep`` steps."""
    if keep < 1:
        raise ValueError(f"keep_checkpoints: expected >= 1, got {keep}")
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, enable_async_checkpointing=async_save, create=True
    )
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def save_state(manager: ocp.CheckpointManager, step: int, state: Any) -> None:
    """Starts an asynchronous save of ``state`` under ``step``.

    Returns once the arrays are copied off the device, so the caller may donate ``state`` next.
    """
    manager.save(step, args=ocp.args.StandardSave(_to_storable(state)), force=True)


def restore_latest(manager: ocp.CheckpointManager, template: Any) -> tuple[int, Any] | None:
    """``(step, state)`` from the newest complete checkpoint, laid out like ``template``; or None."""
    step = manager.latest_step()
    if step is None:
        return None
    stored = manager.restore(step, args=ocp.args.StandardRestore(_abstract(template)))
    return int(step), _from_storable(stored, template)


def save_model(model: nnx.Module, path: str) -> None:
    """Saves ``model``'s parameters (all variables except rng state) to directory ``path``.

    Overwrites an existing checkpoint at ``path``.
    """
    pure = nnx.to_pure_dict(nnx.state(model, _PARAM_FILTER))
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(os.path.abspath(path), pure, force=True)


def load_model(model_template: M, path: str) -> M:
    """Loads parameters saved by :func:`save_model` into ``model_template`` (updated in place
    and returned). Raises FileNotFoundError if ``path`` is missing and ValueError if the saved
    tree does not match the template's structure or shapes."""
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"load_model: no checkpoint directory at {path!r}")
    state = nnx.state(model_template, _PARAM_FILTER)
    # An explicit local sharding: a checkpoint written on a GPU then restores on a CPU-only machine
    # (orbax otherwise looks for the saving device and fails with a topology mismatch).
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=local), nnx.to_pure_dict(state))
    with ocp.StandardCheckpointer() as ckptr:
        try:
            restored = ckptr.restore(path, target)
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(
                f"load_model: checkpoint at {path!r} does not match the template module: {err}"
            ) from err
    got = jax.tree.map(lambda x: x.shape, restored)
    want = jax.tree.map(lambda x: x.shape, target)
    if got != want:
        raise ValueError(f"load_model: parameter shapes differ: checkpoint {got}, template {want}")
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model_template, state)
    return model_template
