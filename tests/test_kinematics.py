"""sim.kinematics: FK/Jacobian against MuJoCo on the bundled MJCF, IK, chunk deltas, rotations."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.sim import kinematics as K
from dreamsteer_jax.sim.scene import PANDA_XML


@pytest.fixture(scope="module")
def mj():
    m = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    return m, mujoco.MjData(m)


@pytest.fixture(scope="module")
def fk_batch():
    return jax.jit(jax.vmap(K.fk))


@pytest.fixture(scope="module")
def ik_fn():
    return jax.jit(jax.vmap(lambda q, p, r: K.ik(q, p, r, iters=60)))


def _random_q(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(K.Q_LOW, K.Q_HIGH, size=(n, 7)).astype(np.float32)


def test_fk_matches_mujoco_site(mj, fk_batch):
    m, d = mj
    qs = _random_q(200, 0)
    pos, rot = jax.device_get(fk_batch(jnp.asarray(qs)))
    site = m.site("ee").id
    for q, p, r in zip(qs, pos, rot):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(p, d.site_xpos[site], atol=1e-5)
        np.testing.assert_allclose(r, d.site_xmat[site].reshape(3, 3), atol=1e-5)


def test_flange_at_zero_matches_real_robot(mj):
    m, d = mj
    d.qpos[:] = 0
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.xpos[m.body("hand").id], [0.088, 0.0, 0.926], atol=1e-6)
    pos, _ = K.fk(jnp.zeros(7))
    np.testing.assert_allclose(pos, [0.088, 0.0, 0.926 - K.EE_OFFSET], atol=1e-6)


def test_jacobian_matches_mujoco(mj):
    m, d = mj
    jac = jax.jit(K.jacobian)
    for q in _random_q(5, 1):
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, m.site("ee").id)
        np.testing.assert_allclose(jac(jnp.asarray(q)), np.concatenate([jp, jr])[:, :7], atol=1e-5)


def test_ik_reaches_targets_and_respects_limits(fk_batch, ik_fn):
    # Reachable targets: FK of configurations near home, solved from home.
    rng = np.random.default_rng(2)
    q_goal = np.clip(K.Q_HOME + rng.uniform(-0.4, 0.4, (16, 7)), K.Q_LOW, K.Q_HIGH).astype(np.float32)
    p_goal, r_goal = fk_batch(jnp.asarray(q_goal))
    q0 = jnp.broadcast_to(jnp.asarray(K.Q_HOME), (16, 7))
    q = ik_fn(q0, p_goal, r_goal)
    p, r = fk_batch(q)
    assert float(jnp.max(jnp.linalg.norm(p - p_goal, axis=-1))) < 1e-3
    rot_err = jax.vmap(lambda a, b: jnp.linalg.norm(K.mat_to_rotvec(a @ b.T)))(r_goal, r)
    assert float(jnp.max(rot_err)) < 1e-2
    # An unreachable target leaves a configuration inside the joint limits.
    far = ik_fn(q0[:1], jnp.array([[2.0, 0.0, 0.5]]), r_goal[:1])
    assert np.all(np.asarray(far) >= K.Q_LOW - 1e-6) and np.all(np.asarray(far) <= K.Q_HIGH + 1e-6)


def test_joint_chunk_to_deltas_consistent_with_fk(fk_batch):
    rng = np.random.default_rng(3)
    h = 10
    q = K.Q_HOME + np.cumsum(rng.normal(0, 0.03, (h + 1, 7)), axis=0)
    chunk = np.concatenate([q, rng.uniform(0, 1, (h + 1, 1))], -1).astype(np.float32)
    deltas = jax.jit(K.joint_chunk_to_deltas)(jnp.asarray(chunk))
    assert deltas.shape == (h, 7)
    pos, rot = fk_batch(jnp.asarray(chunk[:, :7]))
    # Integrating the deltas from row 0 reproduces every FK pose.
    np.testing.assert_allclose(pos[0] + jnp.cumsum(deltas[:, :3], 0), pos[1:], atol=1e-5)
    r = rot[0]
    for t in range(h):
        r = K.rotvec_to_mat(deltas[t, 3:6]) @ r
        np.testing.assert_allclose(r, rot[t + 1], atol=1e-4)
    np.testing.assert_allclose(deltas[:, 6], chunk[1:, 7])


@pytest.mark.parametrize("shape", [(11, 7), (8,), (1, 8)])
def test_joint_chunk_bad_shape(shape):
    with pytest.raises(ValueError, match=r"chunk: expected shape \(H\+1, 8\)"):
        K.joint_chunk_to_deltas(jnp.zeros(shape))


def test_fk_bad_shape():
    with pytest.raises(ValueError, match=r"q: expected shape \(7,\).*got \(2, 7\)"):
        K.fk(jnp.zeros((2, 7)))


vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)


@settings(max_examples=40, deadline=None)
@given(axis=vec3, angle=st.floats(0.0, 3.1))
def test_rotvec_roundtrip(axis, angle):
    a = np.asarray(axis, np.float32)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, 1.0], np.float32)
    v = jnp.asarray(a / np.linalg.norm(a) * angle, jnp.float32)
    r = K.rotvec_to_mat(v)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(K.mat_to_rotvec(r), v, atol=2e-4)


@settings(max_examples=40, deadline=None)
@given(q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))
def test_quat_mat_roundtrip(q):
    q = np.asarray(q, np.float32)
    if np.linalg.norm(q) < 1e-2:
        q = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    q = q / np.linalg.norm(q)
    back = np.asarray(K.mat_to_quat(K.quat_to_mat(jnp.asarray(q))))
    assert back[0] >= 0
    np.testing.assert_allclose(back * np.sign(back @ q), q, atol=1e-4)  # q and -q: same rotation
    # Agrees with MuJoCo's conversion.
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q.astype(np.float64))
    np.testing.assert_allclose(K.quat_to_mat(jnp.asarray(q)), mat.reshape(3, 3), atol=1e-5)
