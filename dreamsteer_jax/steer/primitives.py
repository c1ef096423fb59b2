"""The fixed primitive library added to the policy's proposals (method.md, step 2).

Eight primitives: +x, -x, +y, -y, +z, -z translations (a fixed displacement spread evenly over the
H steps of a chunk, orientation held) and gripper open / close (no motion). Translation primitives
keep the gripper as it is. Primitives alone never solve a task; they add coverage when the
policy's samples stall.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

PRIMITIVE_NAMES: tuple[str, ...] = (
    "forward", "backward", "left", "right", "up", "down", "gripper_open", "gripper_close",
)
NUM_PRIMITIVES = len(PRIMITIVE_NAMES)
# Unit displacement direction per translation primitive, world frame (x forward, y left, z up).
_DIRECTIONS = jnp.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, 0, 0], [0, 0, 0]],
    dtype=jnp.float32,
)


def primitive_chunks(horizon: int, displacement: float, gripper_now: Float[Array, ""]) -> Float[Array, "8 H 7"]:
    """The 8 primitives as Cartesian delta chunks [8, H, 7].

    Args:
      horizon: H, control steps per chunk.
      displacement: total translation of a translation primitive over the chunk (metres).
      gripper_now: the gripper command to hold during translations (0 open, 1 closed).
    """
    per_step = _DIRECTIONS * (displacement / horizon)  # [8, 3]
    trans = jnp.broadcast_to(per_step[:, None, :], (NUM_PRIMITIVES, horizon, 3))
    rot = jnp.zeros((NUM_PRIMITIVES, horizon, 3), jnp.float32)
    grip = jnp.full((NUM_PRIMITIVES,), gripper_now, jnp.float32)
    grip = grip.at[PRIMITIVE_NAMES.index("gripper_open")].set(0.0)
    grip = grip.at[PRIMITIVE_NAMES.index("gripper_close")].set(1.0)
    grip = jnp.broadcast_to(grip[:, None, None], (NUM_PRIMITIVES, horizon, 1))
    return jnp.concatenate([trans, rot, grip], axis=-1)
