"""Shared input validation: one helper for the shape / dtype / finiteness / range checks at public
entry points, with messages that name the field, what was expected and what arrived.

``check_array`` runs at trace time inside ``jax.jit`` too: shapes and dtypes are static, so those
checks raise before anything compiles. Value checks (``finite``, ``low`` / ``high``) need concrete
values and are skipped for tracers (inside jit, the callee's documented sanitising applies).

    check_array(action, "action", shape=(7,), dtype="float", finite=True)
    check_array(images, "obs.images", shape=(3, 32, 32, 3), dtype=np.uint8)
    check_array(z, "z_context", shape=(None, 3, 16, 32))   # None: any size on that axis
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

DTYPE_KINDS = {"float": jnp.floating, "int": jnp.integer, "bool": jnp.bool_, "number": jnp.number}


def is_traced(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)


def max_traces(n: int):
    """Decorator: the function raises AssertionError once it has been traced (called with traced
    arguments) more than ``n`` times, i.e. it is recompiling. Unlike ``chex.assert_max_traces``,
    whose counter is keyed by the function's source text and so shared by every closure one factory
    returns, the count belongs to the decorated function object: each program that a script builds
    on purpose from its own factory call (another config, another table) has its own budget."""

    def wrap(fn):
        count = 0

        @functools.wraps(fn)
        def guarded(*args, **kwargs):
            nonlocal count
            if any(is_traced(x) for x in jax.tree.leaves((args, kwargs))):
                count += 1
                if count > n:
                    raise AssertionError(f"{fn.__qualname__}: traced {count} times, expected at most {n} "
                                         "(something recompiles it: a new shape or static value per call?)")
            return fn(*args, **kwargs)

        return guarded

    return wrap


def _shape_str(shape: Sequence[int | None]) -> str:
    inner = ", ".join("*" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"


def check_array(
    x: Any,
    name: str,
    shape: Sequence[int | None] | None = None,
    dtype: str | np.dtype | type | None = None,
    finite: bool = False,
    low: float | None = None,
    high: float | None = None,
    hint: str = "",
) -> None:
    """Raises ``ValueError`` (shape, non-finite, out of range) or ``TypeError`` (dtype, not an
    array) naming ``name``. ``dtype``: a dtype, or one of "float", "int", "bool", "number".
    ``hint`` is appended to shape errors (e.g. the meaning of each axis)."""
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        if isinstance(x, (list, tuple, int, float, bool, np.generic)):
            x = np.asarray(x)
        else:
            raise TypeError(f"{name}: expected an array, got {type(x).__name__}")
    got = tuple(x.shape)
    if shape is not None:
        ok = len(got) == len(shape) and all(w is None or w == g for w, g in zip(shape, got))
        if not ok:
            raise ValueError(f"{name}: expected shape {_shape_str(tuple(shape))}{hint}, got {got}")
    if dtype is not None:
        if isinstance(dtype, str) and dtype in DTYPE_KINDS:
            if not jnp.issubdtype(x.dtype, DTYPE_KINDS[dtype]) or (dtype != "bool" and x.dtype == jnp.bool_):
                raise TypeError(f"{name}: expected a {dtype} dtype, got {x.dtype}")
        elif x.dtype != jnp.dtype(dtype):
            raise TypeError(f"{name}: expected dtype {jnp.dtype(dtype)}, got {x.dtype}")
    if is_traced(x) or not (finite or low is not None or high is not None):
        return
    arr = np.asarray(x)
    if finite and jnp.issubdtype(arr.dtype, jnp.inexact):
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name}: expected finite values, got {arr[idx]} at index {idx}")
    for bound, op, word in ((low, np.less, ">="), (high, np.greater, "<=")):
        if bound is None:
            continue
        bad = op(arr, bound)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name}: expected values {word} {bound}, got {arr[idx]} at index {idx}")


def check_int(value: Any, name: str, low: int | None = None, high: int | None = None) -> int:
    """A Python int (not bool) within [low, high]; returns it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ValueError(f"{name}: expected an int in [{lo}, {hi}], got {value}")
    return int(value)


def check_choice(value: Any, name: str, choices: Sequence[str], error: type[Exception] = ValueError) -> str:
    """``value`` must be one of ``choices`` (KeyError-style lookups pass ``error=KeyError``)."""
    if value not in choices:
        raise error(f"{name}: expected one of {sorted(choices)}, got {value!r}")
    return value


__all__ = ["DTYPE_KINDS", "check_array", "check_choice", "check_int", "is_traced"]
