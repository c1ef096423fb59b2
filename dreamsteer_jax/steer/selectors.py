"""Selectors: which candidate to execute, given scores over a masked candidate set.

All selectors share one signature ``select(scores[C], valid[C], rng) -> index``. The pipeline picks
one by a traced index (``select_by_index``), so every method that differs only in its selector
shares one compiled function. ``policy`` is no steering (the first policy sample); the oracles use
``argmax`` and differ only in where their scores come from (see steer.pipeline).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

Selector = Callable[[Float[Array, "C"], Bool[Array, "C"], jax.Array], Int[Array, ""]]


def argmax_select(scores, valid, rng):
    """DreamSteer: the highest-scoring valid candidate (ties -> lowest index)."""
    del rng
    return jnp.argmax(jnp.where(valid, scores, -jnp.inf)).astype(jnp.int32)


def random_select(scores, valid, rng):
    """Uniform over the valid candidates (the paper's "+ random" ablation)."""
    del scores
    logits = jnp.where(valid, 0.0, -jnp.inf)
    return jax.random.categorical(rng, logits).astype(jnp.int32)


def first_select(scores, valid, rng):
    """No steering: the first candidate slot, which is the first policy sample."""
    del scores, valid, rng
    return jnp.int32(0)


SELECTORS: dict[str, Selector] = {"argmax": argmax_select, "random": random_select, "policy": first_select}
SELECTOR_NAMES: tuple[str, ...] = tuple(SELECTORS)


def selector_index(name: str) -> int:
    """Index of a selector for ``select_by_index`` (a traced choice: one compile serves all)."""
    if name not in SELECTORS:
        raise KeyError(f"selector '{name}' unknown; valid: {sorted(SELECTORS)}")
    return SELECTOR_NAMES.index(name)


def get_selector(name: str) -> Selector:
    return SELECTORS[SELECTOR_NAMES[selector_index(name)]]


def select_by_index(index: Int[Array, ""], scores, valid, rng) -> Int[Array, ""]:
    """``lax.switch`` over the selectors in ``SELECTOR_NAMES`` order."""
    branches = [lambda s, v, r, f=f: f(s, v, r) for f in SELECTORS.values()]
    return jax.lax.switch(index, branches, scores, valid, rng)
