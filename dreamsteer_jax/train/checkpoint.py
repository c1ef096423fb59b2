"""Orbax checkpointing: full train-state checkpoints for resuming, and parameter-only bundles.

* :func:`make_manager` / :func:`save_state` / :func:`restore_latest`: periodic, asynchronous and
  atomic checkpoints of the whole train state pytree, used by ``trainer.fit`` to resume with
  identical continuation. Atomic: orbax writes a step into ``<step>.orbax-checkpoint-tmp-*`` and
  renames it to ``<step>`` only once every file is written, so a process killed mid-save leaves a
  temporary folder that is ignored (and removed when the next manager opens the directory), never a
  half-written ``<step>``.
* :func:`restore_latest` walks the steps newest first. A step that cannot be read (a file deleted
  or truncated after the fact, a bad disk) is moved to ``<dir>_corrupt/<step>`` with a
  ``CorruptCheckpointWarning`` and the previous step is tried. A step that reads fine but whose
  tree differs from the template (the model or its config changed) raises
  :class:`CheckpointMismatchError` naming the first differing leaf: it is never skipped silently.
* :func:`save_model` / :func:`load_model`: a module's parameters alone (``nnx.to_pure_dict``),
  for bundled checkpoints that ship with the package; same error classes.

Typed PRNG key arrays (from ``nnx.Rngs`` inside a module) are stored as their raw key data and
re-wrapped on restore, since orbax stores plain arrays.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import warnings
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

M = TypeVar("M", bound=nnx.Module)

_PARAM_FILTER = nnx.Not(nnx.RngState)  # everything but rng counters/keys
log = logging.getLogger(__name__)


class CheckpointMismatchError(ValueError):
    """A readable checkpoint whose parameter tree does not match the model/config it is loaded into."""


class CorruptCheckpointError(ValueError):
    """A checkpoint that exists but cannot be read (missing or truncated files)."""


class CorruptCheckpointWarning(UserWarning):
    """``restore_latest`` skipped an unreadable checkpoint and fell back to an older one."""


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


def _match_commitment(stored, template):
    """Orbax returns arrays committed to a device. Where the template's array is uncommitted, a
    committed one changes the argument mapping of every jitted function fed the restored state,
    which then compiles again; give such leaves fresh uncommitted buffers (one host round trip at
    restore). Committed and sharded templates (``trainer.fit``'s state) keep orbax's arrays."""
    return jax.tree.map(
        lambda s, t: jnp.asarray(np.asarray(s)) if isinstance(t, jax.Array) and not t.committed else s, stored, template)


def _abstract(tree):
    """ShapeDtypeStructs (with shardings) of a concrete pytree, used as the restore target."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_storable(tree))


def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def _leaf_table(tree) -> dict[str, tuple[tuple[int, ...], str]]:
    """``"a.b.0.c" -> (shape, dtype)`` for every array leaf (attribute, dict and sequence keys
    all spelled by name, so a saved dict tree and a live dataclass tree compare equal)."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    out = {}
    for path, leaf in flat:
        name = ".".join(_key_name(k) for k in path)
        if name.endswith(".value"):  # nnx.Variable boxes
            name = name[: -len(".value")]
        out[name] = (tuple(getattr(leaf, "shape", ())), str(getattr(leaf, "dtype", type(leaf).__name__)))
    return out


def tree_difference(stored, template, what: str = "checkpoint") -> str | None:
    """First difference between a stored tree's metadata and a template tree, in words; or None."""
    got, want = _leaf_table(stored), _leaf_table(template)
    missing = [k for k in want if k not in got]  # in the template's order: params before opt_state
    extra = [k for k in got if k not in want]
    if missing:
        return f"leaf {missing[0]!r} expected by the model is missing from the {what} ({len(missing)} missing)"
    if extra:
        return f"leaf {extra[0]!r} in the {what} is not in the model ({len(extra)} extra)"
    for name in want:
        (ws, wd), (gs, gd) = want[name], got[name]
        if ws != gs:
            return f"leaf {name!r}: expected shape {ws}, got {gs} in the {what}"
        if wd != gd and not (_float(wd) and _float(gd)):  # float width may differ (bf16 bundles)
            return f"leaf {name!r}: expected dtype {wd}, got {gd} in the {what}"
    return None


def _float(dtype: str) -> bool:
    try:
        return bool(np.issubdtype(jnp.dtype(dtype), np.floating))
    except TypeError:
        return False


def _tree_metadata(md):
    """The pytree inside whatever orbax returns as metadata (TreeMetadata / StepMetadata)."""
    for attr in ("item_metadata", "tree"):
        if md is not None and hasattr(md, attr) and not isinstance(md, dict):
            md = getattr(md, attr)
    return md


def make_manager(directory: str, keep: int, async_save: bool = True) -> ocp.CheckpointManager:
    """A CheckpointManager in ``directory`` keeping the latest ``keep`` steps (temporary folders
    of interrupted saves are cleaned up on creation)."""
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"keep_checkpoints: expected an int >= 1, got {keep!r}")
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, enable_async_checkpointing=async_save, create=True, cleanup_tmp_directories=True
    )
    return ocp.CheckpointManager(
        os.path.abspath(directory), options=options, item_handlers=ocp.StandardCheckpointHandler()
    )


def save_state(manager: ocp.CheckpointManager, step: int, state: Any) -> None:
    """Starts an asynchronous save of ``state`` under ``step``.

    Returns once the arrays are copied off the device, so the caller may donate ``state`` next.
    """
    manager.save(step, args=ocp.args.StandardSave(_to_storable(state)), force=True)


def _quarantine(manager: ocp.CheckpointManager, step: int) -> str:
    """Moves an unreadable step out of the manager's directory (kept for inspection)."""
    src = os.path.join(str(manager.directory), str(step))
    dst_root = str(manager.directory).rstrip(os.sep) + "_corrupt"
    os.makedirs(dst_root, exist_ok=True)
    dst = os.path.join(dst_root, f"{step}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    shutil.move(src, dst)
    manager.reload()
    return dst


def restore_latest(manager: ocp.CheckpointManager, template: Any) -> tuple[int, Any] | None:
    """``(step, state)`` from the newest readable checkpoint, laid out like ``template``; or None
    when there is none. Unreadable steps are quarantined with a ``CorruptCheckpointWarning``;
    a readable step whose tree differs from ``template`` raises ``CheckpointMismatchError``."""
    target = _abstract(template)
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            stored = manager.restore(step, args=ocp.args.StandardRestore(target))
        except Exception as err:  # noqa: BLE001 - sorted into mismatch vs corrupt below
            try:
                md = _tree_metadata(manager.item_metadata(step))
            except Exception:  # noqa: BLE001
                md = None
            diff = tree_difference(md, target) if md is not None else None
            if diff is not None:
                raise CheckpointMismatchError(
                    f"checkpoint step {step} in {manager.directory} does not match the model/config being "
                    f"trained: {diff}. Use a fresh out_dir or the config the run was started with."
                ) from err
            moved = _quarantine(manager, step)
            msg = (f"checkpoint step {step} in {manager.directory} is unreadable "
                   f"({type(err).__name__}: {str(err)[:300]}); moved to {moved}, trying the previous one")
            log.warning(msg)
            warnings.warn(msg, CorruptCheckpointWarning, stacklevel=2)
            continue
        diff = tree_difference(stored, target)
        if diff is not None:  # orbax restored into the target's tree; shapes are checked by it too
            raise CheckpointMismatchError(f"checkpoint step {step} in {manager.directory}: {diff}")
        return int(step), _from_storable(_match_commitment(stored, template), template)
    return None


def save_model(model: nnx.Module, path: str) -> None:
    """Saves ``model``'s parameters (all variables except rng state) to directory ``path``.

    Overwrites an existing checkpoint at ``path``.
    """
    pure = nnx.to_pure_dict(nnx.state(model, _PARAM_FILTER))
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(os.path.abspath(path), pure, force=True)


def load_model(model_template: M, path: str) -> M:
    """Loads parameters saved by :func:`save_model` into ``model_template`` (updated in place
    and returned).

    Raises FileNotFoundError if ``path`` is missing or empty, ``CheckpointMismatchError`` (a
    ValueError) naming the first differing parameter if the saved tree does not match the
    template's structure or shapes, and ``CorruptCheckpointError`` (a ValueError) if the files
    cannot be read."""
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"load_model: no checkpoint directory at {path!r}")
    if not os.listdir(path):
        raise FileNotFoundError(f"load_model: checkpoint directory {path!r} is empty")
    state = nnx.state(model_template, _PARAM_FILTER)
    # An explicit local sharding: a checkpoint written on a GPU then restores on a CPU-only machine
    # (orbax otherwise looks for the saving device and fails with a topology mismatch).
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=local), nnx.to_pure_dict(state))
    with ocp.StandardCheckpointer() as ckptr:
        try:
            md = _tree_metadata(ckptr.metadata(path))
        except Exception as err:  # noqa: BLE001
            raise CorruptCheckpointError(
                f"load_model: checkpoint at {path!r} is corrupt or unreadable (metadata: {type(err).__name__}: "
                f"{str(err)[:300]})") from err
        if md is None or not jax.tree.leaves(md):
            raise CorruptCheckpointError(f"load_model: checkpoint at {path!r} is corrupt or unreadable (no metadata)")
        diff = tree_difference(md, target)
        if diff is not None:
            raise CheckpointMismatchError(f"load_model: checkpoint at {path!r} does not match the template module: {diff}")
        try:
            restored = ckptr.restore(path, target)
        except Exception as err:  # noqa: BLE001
            raise CorruptCheckpointError(
                f"load_model: checkpoint at {path!r} is corrupt or unreadable ({type(err).__name__}: {str(err)[:300]})"
            ) from err
    diff = tree_difference(restored, target)
    if diff is not None:
        raise CheckpointMismatchError(f"load_model: checkpoint at {path!r} does not match the template module: {diff}")
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model_template, state)
    return model_template


__all__ = [
    "CheckpointMismatchError",
    "CorruptCheckpointError",
    "CorruptCheckpointWarning",
    "load_model",
    "make_manager",
    "restore_latest",
    "save_model",
    "save_state",
    "tree_difference",
]
