"""Franka Panda kinematics in pure JAX: FK of the ``ee`` site, Jacobian, damped least-squares IK,
joint chunk -> Cartesian delta conversion, and rotation helpers.

All functions are single-instance (``q: f32[7]``); batch with ``jax.vmap``. Frames follow Franka's
modified DH parameters (see assets/panda.xml, which is built from the same numbers and is checked
against this module by tests/test_kinematics.py). Quaternions are (w, x, y, z); rotation vectors
are axis * angle (rad); rotation deltas are in the world frame: R_next = exp(drot) @ R.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# Modified DH: a_{i-1}, d_i, alpha_{i-1} for joints 1..7.
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088], np.float32)
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0], np.float32)
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2], np.float32)
FLANGE_D = 0.107
HAND_YAW = -np.pi / 4  # hand rotation about the flange z
EE_OFFSET = 0.1034  # ee site below the flange, along the hand z (between the finger pads)

Q_LOW = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], np.float32)
Q_HIGH = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], np.float32)
Q_HOME = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398], np.float32)


# ----------------------------------------------------------------------------- rotations


def skew(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=v.dtype)


def rot_x(a) -> Float[Array, "3 3"]:
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([one, zero, zero]), jnp.stack([zero, c, -s]), jnp.stack([zero, s, c])])


def rot_z(a) -> Float[Array, "3 3"]:
    c, s = jnp.cos(a), jnp.sin(a)
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])


def quat_to_mat(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def mat_to_quat(r: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """(w, x, y, z) quaternion with w >= 0 of a rotation matrix (Shepperd's method, branch-free)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    # Four candidate solutions; the one with the largest pivot is numerically stable.
    piv = jnp.stack([1 + tr, 1 + r[0, 0] - r[1, 1] - r[2, 2], 1 - r[0, 0] + r[1, 1] - r[2, 2],
                     1 - r[0, 0] - r[1, 1] + r[2, 2]])
    s = 0.5 * jnp.sqrt(jnp.maximum(piv, 1e-12))
    f = 0.25 / s
    cands = jnp.stack([
        jnp.stack([s[0], (r[2, 1] - r[1, 2]) * f[0], (r[0, 2] - r[2, 0]) * f[0], (r[1, 0] - r[0, 1]) * f[0]]),
        jnp.stack([(r[2, 1] - r[1, 2]) * f[1], s[1], (r[0, 1] + r[1, 0]) * f[1], (r[0, 2] + r[2, 0]) * f[1]]),
        jnp.stack([(r[0, 2] - r[2, 0]) * f[2], (r[0, 1] + r[1, 0]) * f[2], s[2], (r[1, 2] + r[2, 1]) * f[2]]),
        jnp.stack([(r[1, 0] - r[0, 1]) * f[3], (r[0, 2] + r[2, 0]) * f[3], (r[1, 2] + r[2, 1]) * f[3], s[3]]),
    ])
    q = cands[jnp.argmax(piv)]
    q = jnp.where(q[0] < 0, -q, q)
    return q / jnp.linalg.norm(q)


def rotvec_to_mat(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues' formula, exact at zero."""
    th2 = jnp.sum(v * v)
    small = th2 < 1e-8
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    k = skew(v)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def quat_to_rotvec(q: Float[Array, "4"]) -> Float[Array, "3"]:
    q = q / jnp.linalg.norm(q)
    q = jnp.where(q[0] < 0, -q, q)
    w, v = q[0], q[1:]
    n2 = jnp.sum(v * v)
    small = n2 < 1e-12
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    scale = jnp.where(small, 2.0 / jnp.maximum(w, 1e-6), 2.0 * jnp.arctan2(n, w) / n)
    return v * scale


def mat_to_rotvec(r: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """Log map SO(3) -> axis * angle, angle in [0, pi]."""
    return quat_to_rotvec(mat_to_quat(r))


def yaw_of(r: Float[Array, "3 3"]) -> Float[Array, ""]:
    """Heading of a frame's x axis in the world xy plane."""
    return jnp.arctan2(r[1, 0], r[0, 0])


# ----------------------------------------------------------------------------- forward kinematics


def _frames(q: Float[Array, "7"]):
    """Joint axes, joint origins (world) and the final link-7 frame."""

    def body(carry, x):
        rot, pos = carry
        qi, a, d, alpha = x
        rot_pre = rot @ rot_x(alpha)
        origin = pos + rot[:, 0] * a  # RotX(alpha) keeps the x axis, so R @ (a, 0, 0) = a * R[:, 0]
        axis = rot_pre[:, 2]
        return (rot_pre @ rot_z(qi), origin + axis * d), (axis, origin)

    init = (jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype))
    xs = (q, jnp.asarray(DH_A, q.dtype), jnp.asarray(DH_D, q.dtype), jnp.asarray(DH_ALPHA, q.dtype))
    (rot7, pos7), (axes, origins) = jax.lax.scan(body, init, xs)
    return axes, origins, rot7, pos7


def _check_q(q) -> None:
    if q.shape != (7,):
        raise ValueError(f"q: expected shape (7,) (one arm configuration; vmap for batches), got {q.shape}")


def fk(q: Float[Array, "7"]) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Position and rotation matrix of the ``ee`` site for arm joints ``q``."""
    _check_q(q)
    _, _, rot7, pos7 = _frames(q)
    rot = rot7 @ rot_z(jnp.asarray(HAND_YAW, q.dtype))
    return pos7 + rot7[:, 2] * (FLANGE_D + EE_OFFSET), rot


def fk_and_jacobian(q: Float[Array, "7"]):
    """(pos[3], rot[3,3], J[6,7]); J rows: linear velocity of ``ee`` then angular velocity (world)."""
    _check_q(q)
    axes, origins, rot7, pos7 = _frames(q)
    pos = pos7 + rot7[:, 2] * (FLANGE_D + EE_OFFSET)
    rot = rot7 @ rot_z(jnp.asarray(HAND_YAW, q.dtype))
    jv = jnp.cross(axes, pos[None, :] - origins)
    return pos, rot, jnp.concatenate([jv.T, axes.T], axis=0)


def jacobian(q: Float[Array, "7"]) -> Float[Array, "6 7"]:
    return fk_and_jacobian(q)[2]


# ----------------------------------------------------------------------------- inverse kinematics


def ik(q: Float[Array, "7"], target_pos: Float[Array, "3"], target_rot: Float[Array, "3 3"],
       iters: int = 8, damping: float = 0.03, rot_weight: float = 0.5, posture_gain: float = 0.05,
       max_step: float = 0.3, q_rest: Float[Array, "7"] | None = None) -> Float[Array, "7"]:
    """Damped least-squares IK from ``q`` towards the ``ee`` pose, ``iters`` fixed iterations.

    Rotation error is weighted by ``rot_weight`` (m per rad). A null-space term pulls the redundant
    joint motion towards ``q_rest`` (default: home), which keeps the elbow where it belongs. Each
    iteration's step is clipped to ``max_step`` rad per joint and the result to the joint limits.
    """
    _check_q(q)
    q_rest = jnp.asarray(Q_HOME if q_rest is None else q_rest, q.dtype)
    w = jnp.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight], q.dtype)
    lo, hi = jnp.asarray(Q_LOW, q.dtype), jnp.asarray(Q_HIGH, q.dtype)

    def body(_, qi):
        pos, rot, jac = fk_and_jacobian(qi)
        err = jnp.concatenate([target_pos - pos, mat_to_rotvec(target_rot @ rot.T)]) * w
        jw = jac * w[:, None]
        a = jw @ jw.T + damping**2 * jnp.eye(6, dtype=q.dtype)
        dq = jw.T @ jnp.linalg.solve(a, err)
        null = jnp.eye(7, dtype=q.dtype) - jw.T @ jnp.linalg.solve(a, jw)
        dq = dq + null @ (posture_gain * (q_rest - qi))
        return jnp.clip(qi + jnp.clip(dq, -max_step, max_step), lo, hi)

    return jax.lax.fori_loop(0, iters, body, q)


# ----------------------------------------------------------------------------- joint chunks


def joint_chunk_to_deltas(chunk: Float[Array, "H1 8"]) -> Float[Array, "H 7"]:
    """Cartesian delta actions of a joint chunk (row 0 = current configuration).

    Row t: (FK_pos(q_{t+1}) - FK_pos(q_t), rotvec(R_{t+1} R_t^T), gripper = chunk[t+1, 7]).
    """
    if chunk.ndim != 2 or chunk.shape[-1] != 8 or chunk.shape[0] < 2:
        raise ValueError(f"chunk: expected shape (H+1, 8) with H >= 1 (vmap for batches), got {chunk.shape}")
    pos, rot = jax.vmap(fk)(chunk[:, :7])
    dp = pos[1:] - pos[:-1]
    drot = jax.vmap(mat_to_rotvec)(rot[1:] @ jnp.swapaxes(rot[:-1], -1, -2))
    return jnp.concatenate([dp, drot, chunk[1:, 7:8]], axis=-1)
