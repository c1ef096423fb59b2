"""Candidate sets: K policy samples (joint chunks -> Cartesian deltas by FK) plus the primitives.

Slot layout of a candidate set with ``max_samples`` policy slots (static, one compile) and
``num_samples`` of them live (a traced value, so K can vary without recompiling):

    [0, max_samples)                       policy samples, valid iff index < num_samples
    [max_samples, max_samples + 8)         primitives (steer.primitives order), valid iff enabled

``source`` holds the slot's origin: i for policy sample i, ``SOURCE_PRIMITIVE + j`` for primitive j.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dreamsteer_jax.sim.kinematics import joint_chunk_to_deltas
from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES, PRIMITIVE_NAMES, primitive_chunks
from dreamsteer_jax.types import Candidates

SOURCE_PRIMITIVE = 100  # source ids >= this are primitives (id - SOURCE_PRIMITIVE = primitive index)


def source_groups(source, policy_label: str = "policy") -> dict:
    """Boolean masks over ``source`` ids (any shape, numpy or jax): ``policy_label`` for the policy
    samples, then one per primitive by its ``steer.primitives`` name, in that order."""
    groups = {policy_label: source < SOURCE_PRIMITIVE}
    groups.update({name: source == SOURCE_PRIMITIVE + i for i, name in enumerate(PRIMITIVE_NAMES)})
    return groups


def source_histogram(source) -> dict[str, int]:
    """How many entries of ``source`` (any shape) fall in each ``source_groups`` group."""
    return {name: int(mask.sum()) for name, mask in source_groups(source).items()}


def gripper_command_of(gripper_width: Float[Array, "1"], open_width: float, closed_below: float = 0.9) -> Float[Array, ""]:
    """The gripper command a translation primitive holds: closed (1) when the fingers are not
    (nearly) fully open, i.e. while something is grasped or the gripper was commanded shut."""
    return (gripper_width[0] < closed_below * open_width).astype(jnp.float32)


def build_candidates(
    joint_chunks: Float[Array, "K H+1 8"],
    num_samples: Int[Array, ""],
    use_policy: Bool[Array, ""],
    use_primitives: Bool[Array, ""],
    primitive_displacement: float,
    gripper_now: Float[Array, ""],
) -> Candidates:
    """Stacks policy samples (as FK deltas) and primitives into one masked candidate set."""
    k_max, h1, _ = joint_chunks.shape
    horizon = h1 - 1
    policy_actions = jax.vmap(joint_chunk_to_deltas)(joint_chunks)  # [K, H, 7]
    prims = primitive_chunks(horizon, primitive_displacement, gripper_now)
    actions = jnp.concatenate([policy_actions, prims], axis=0)
    policy_valid = (jnp.arange(k_max) < num_samples) & use_policy
    prim_valid = jnp.full((NUM_PRIMITIVES,), use_primitives)
    source = jnp.concatenate([jnp.arange(k_max), SOURCE_PRIMITIVE + jnp.arange(NUM_PRIMITIVES)]).astype(jnp.int32)
    return Candidates(actions=actions, valid=jnp.concatenate([policy_valid, prim_valid]), source=source)
