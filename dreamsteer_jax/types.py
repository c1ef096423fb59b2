"""Typed structs that cross module boundaries. Shapes are contracts (jaxtyping notation).

Conventions used everywhere:
  V  camera views, in the fixed order ``VIEWS`` = ("left", "right", "wrist")
  h, w  image height/width;  P patches per view;  Dx visual latent width
  H  action-chunk horizon (10);  C candidates per steering step
  Action: float32[7] = (dx, dy, dz, droll, dpitch, dyaw, gripper). Translation in metres and
    rotation as a rotation vector (radians), both in the robot base (= world) frame, applied to
    the end-effector (flange + gripper) site per control step; gripper in [0, 1], 0 = open.
  Joint chunk: float32[H+1, 8] = 7 arm joint targets (rad) + gripper command in [0, 1];
    row 0 is the current configuration.
"""

from __future__ import annotations

import chex
import jax
from jaxtyping import Array, Bool, Float, Int, UInt8

VIEWS: tuple[str, ...] = ("left", "right", "wrist")
ACTION_DIM = 7
JOINT_DIM = 8  # 7 arm joints + gripper


@chex.dataclass(frozen=True)
class Observation:
    """What a policy / world model sees at one control step (single instance; vmap outside)."""

    images: UInt8[Array, "V h w 3"]
    view_mask: Bool[Array, "V"]
    joint_pos: Float[Array, "7"]
    ee_pos: Float[Array, "3"]
    ee_quat: Float[Array, "4"]  # (w, x, y, z)
    gripper_width: Float[Array, "1"]  # metres between the fingers


@chex.dataclass(frozen=True)
class Candidates:
    """Action chunks scored at one steering step."""

    actions: Float[Array, "C H 7"]
    valid: Bool[Array, "C"]
    source: Int[Array, "C"]  # 0..K-1 policy sample index; K + i primitive i; see steer.primitives


@chex.dataclass(frozen=True)
class StepOut:
    """Result of one steering step."""

    chosen: Int[Array, ""]
    chosen_actions: Float[Array, "H 7"]
    candidates: Candidates
    scores: Float[Array, "C"]
    imagined: UInt8[Array, "C H h w 3"] | None = None  # decoded scored view, if requested


def tree_shapes(tree) -> dict:
    """Shapes of a pytree's leaves, for error messages."""
    return jax.tree_util.tree_map(lambda x: getattr(x, "shape", None), tree)
