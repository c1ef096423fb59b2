"""Selectors: which candidate to execute, given scores over a masked candidate set.

All selectors share one signature ``select(scores[C], valid[C], rng) -> index`` so the pipeline
swaps them by name. ``policy`` is no steering (the first policy sample); the oracles differ from
``argmax`` only in where their scores come from (see steer.pipeline), not in how they select.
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


SELECTORS: dict[str, Selector] = {
    "argmax": argmax_select,
    "random": random_select,
    "policy": first_select,
    "oracle_world": argmax_select,
    "oracle_all": argmax_select,
}


def get_selector(name: str) -> Selector:
    if name not in SELECTORS:
        raise KeyError(f"selector '{name}' unknown; valid: {sorted(SELECTORS)}")
    return SELECTORS[name]
