"""sim.scene + sim.env: model structure, reset randomisation, vmap == single steps, predicates on
hand-set states, observations, action checks. Compiled functions are shared per module."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dreamsteer_jax.sim import env as E
from dreamsteer_jax.sim import kinematics as K
from dreamsteer_jax.sim.catalogue import load_catalogue
from dreamsteer_jax.sim.scene import PAD_GEOMS, PANDA_XML, build_scene
from dreamsteer_jax.sim.tasks import get_task
from dreamsteer_jax.types import VIEWS

# test_closed_loop (collected first, same worker) compiles this env's reset, step and observe: here
# they load from the persistent compilation cache instead of compiling again.
pytestmark = pytest.mark.xdist_group("closed_loop")


@pytest.fixture(scope="module")
def env():
    return E.make_env("policy_train", "tiny")


@pytest.fixture(scope="module")
def fns(env):
    return dict(
        vreset=jax.jit(jax.vmap(env.reset)),
        step=jax.jit(env.step),
        vstep=jax.jit(jax.vmap(env.step)),
        joint=jax.jit(env.step_joint_targets),
        priv=jax.jit(env.privileged),
        forward=jax.jit(env.recompute_positions),
        observe=jax.jit(env.observe),
        rollout=jax.jit(functools.partial(E.rollout, env)),
    )


@pytest.fixture(scope="module")
def states(fns):
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    return fns["vreset"](jnp.stack([keys[0], keys[0], keys[1], keys[2]]))


def _one(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


# ----------------------------------------------------------------------------- the model


def test_scene_contacts_are_explicit_pairs_of_supported_types():
    cat = load_catalogue()
    task = get_task("instruction_following", cat)
    m, info = build_scene(task.slots[0], task.receptacles)
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    in_pairs = set(m.pair_geom1) | set(m.pair_geom2)
    allowed = {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE,
               mujoco.mjtGeom.mjGEOM_CAPSULE}
    assert {mujoco.mjtGeom(int(m.geom_type[g])) for g in in_pairs} <= allowed  # MJX: no cylinder-box
    # Collision-only helpers (group 3) all collide; every drawn geom outside the pairs is visual only.
    assert all(g in in_pairs for g in np.flatnonzero(m.geom_group == 3))
    pads = {m.geom(n).id for n in PAD_GEOMS}
    obj_geoms = info.obj_geoms[info.obj_geoms >= 0]
    n_walls = sum(1 for i in range(m.ngeom) if "_wall" in m.geom(i).name)
    n_obj = len(obj_geoms)
    cross = sum(len(a[a >= 0]) * len(b[b >= 0]) for i, a in enumerate(info.obj_geoms) for b in info.obj_geoms[i + 1:])
    assert m.npair == 2 + n_obj * (2 + 1 + n_walls) + cross
    assert pads <= in_pairs
    assert {m.camera(i).name for i in range(m.ncam)} == set(VIEWS)


def test_panda_mjcf_loads_alone_with_franka_limits():
    m = mujoco.MjModel.from_xml_path(str(PANDA_XML))
    lo, hi = m.jnt_range[:7].T
    np.testing.assert_allclose(lo, K.Q_LOW, atol=1e-4)
    np.testing.assert_allclose(hi, K.Q_HIGH, atol=1e-4)
    assert m.nu == 9 and m.site("ee").id >= 0


# ----------------------------------------------------------------------------- reset


def test_reset_deterministic_per_rng_and_random_across(env, states):
    q = np.asarray(states.data.qpos)
    np.testing.assert_array_equal(q[0], q[1])
    np.testing.assert_array_equal(np.asarray(states.geom_rgba[0]), np.asarray(states.geom_rgba[1]))
    assert not np.allclose(q[0], q[2]) and not np.allclose(q[2], q[3])
    # One cube on the table, the other slot parked (invisible); its colour is the object's.
    active = np.asarray(states.slot_object) >= 0
    assert np.all(active.sum(1) == 1)
    for b in range(4):
        k, obj = int(states.target_slot[b]), int(states.target_object[b])
        g = env.info.colour_geoms[k, 0]
        np.testing.assert_allclose(states.geom_rgba[b, g], env.task.objects[obj].rgba)
        parked = env.info.colour_geoms[1 - k, 0]
        assert float(states.geom_rgba[b, parked, 3]) == 0.0
    assert not bool(np.any(np.asarray(states.success))) and not bool(np.any(np.asarray(states.contact)))


def test_world_named_colours_jitter_around_each_category():
    named = E.make_env("world_named", "tiny")
    s = jax.jit(jax.vmap(named.reset))(jax.random.split(jax.random.PRNGKey(1), 4))
    j = named.task.colour_jitter
    assert j > 0
    slot_object = np.asarray(s.slot_object)
    assert np.all((slot_object >= 0).sum(1) >= 1)
    offsets = []
    for b, k in zip(*np.nonzero(slot_object >= 0)):
        base = np.asarray(named.task.objects[slot_object[b, k]].rgba[:3])
        got = np.asarray(s.geom_rgba[b, named.info.colour_geoms[k, 0], :3])
        assert np.all(np.abs(got - base) <= j + 1e-6)
        offsets.append(got - base)
    assert np.abs(np.asarray(offsets)).max() > 0.1 * j  # jittered, not the catalogue colour


def test_reset_positions_match_a_full_forward(env, fns):
    """reset computes poses and contacts only (Env._positions); a full mjx.forward of the same state
    gives the same poses, contacts and observation, and stepping either gives the same state (up to
    float32 round-off: the two are different compiled programs). Single environments: MJX's
    collision returns a different contact set for a vmapped batch (box-on-plane contacts)."""
    from mujoco import mjx

    s = jax.jit(env.reset)(jax.random.key(3))  # the reset test_expert and notebook 01 compile
    full = jax.jit(lambda st: st.replace(data=mjx.forward(env.mjx_model, st.data)))(s)
    for field in ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat", "xpos"):
        np.testing.assert_allclose(getattr(s.data, field), getattr(full.data, field), atol=1e-6, err_msg=field)
    np.testing.assert_allclose(s.data._impl.contact.dist, full.data._impl.contact.dist, atol=1e-6)
    np.testing.assert_array_equal(s.data._impl.contact.geom1, full.data._impl.contact.geom1)
    img = [np.asarray(fns["observe"](x).images, int) for x in (s, full)]
    diff = np.abs(img[0] - img[1])
    assert diff.max() <= 2 and (diff > 0).mean() < 1e-3, (diff.max(), (diff > 0).mean())
    a = jnp.array([0.02, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0], jnp.float32)
    np.testing.assert_allclose(fns["step"](s, a).data.qpos, fns["step"](full, a).data.qpos, atol=1e-5)


def test_layout_footprints_do_not_overlap():
    env_if = E.make_env("instruction_following", "tiny")
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    layout = jax.jit(jax.vmap(lambda k: env_if._layout(k, env_if._sample_episode(k)[3] >= 0)))
    rec_xy, rec_yaw, obj_xy, obj_yaw, ok = jax.device_get(layout(keys))
    assert ok.mean() >= 0.99
    # Independent check on a 2 mm raster: no point lies in two footprints.
    xs, ys = np.meshgrid(np.arange(0.2, 0.85, 0.002), np.arange(-0.45, 0.45, 0.002))
    halves = np.concatenate([env_if.info.slot_half_extents[:, :2], env_if.info.rec_footprint])
    for b in np.flatnonzero(ok)[:40]:
        active = np.concatenate([np.asarray(env_if._sample_episode(keys[b])[3]) >= 0, [True, True]])
        centres = np.concatenate([obj_xy[b], rec_xy[b]])
        yaws = np.concatenate([obj_yaw[b], rec_yaw[b]])
        count = np.zeros_like(xs, int)
        for c, h, a, on in zip(centres, halves, yaws, active):
            if on:
                dx, dy = xs - c[0], ys - c[1]
                u, v = np.cos(a) * dx + np.sin(a) * dy, -np.sin(a) * dx + np.cos(a) * dy
                count += (np.abs(u) <= h[0]) & (np.abs(v) <= h[1])
        assert count.max() <= 1


def test_rectangles_clear():
    clear = jax.jit(E.rectangles_clear)
    h = jnp.array([0.1, 0.02])
    assert not clear(jnp.zeros(2), h, 0.0, jnp.array([0.0, 0.03]), h, 0.0, 0.0)
    assert clear(jnp.zeros(2), h, 0.0, jnp.array([0.0, 0.05]), h, 0.0, 0.0)
    # A bar rotated by 90 degrees through the first one's end overlaps; shifted past it, it clears.
    assert not clear(jnp.zeros(2), h, 0.0, jnp.array([0.09, 0.0]), h, np.pi / 2, 0.0)
    assert clear(jnp.zeros(2), h, 0.0, jnp.array([0.13, 0.0]), h, np.pi / 2, 0.0)


# ----------------------------------------------------------------------------- step


def test_vmapped_batch_equals_single_env_steps(fns, states):
    actions = jnp.asarray(np.random.default_rng(0).uniform(-0.04, 0.04, (4, 7)), jnp.float32).at[:, 6].set(1.0)
    batch = fns["vstep"](states, actions)
    for b in (0, 2):
        single = fns["step"](_one(states, b), actions[b])
        # Arm joints agree to float32 round-off; resting objects within 0.1 mm (contact solver).
        np.testing.assert_allclose(batch.data.qpos[b, :9], single.data.qpos[:9], atol=2e-5)
        np.testing.assert_allclose(batch.data.qpos[b], single.data.qpos, atol=1e-4)
        np.testing.assert_allclose(batch.joint_target[b], single.joint_target, atol=2e-5)
        assert int(single.step) == 1


def test_actions_move_the_end_effector_and_gripper(fns, states):
    s0 = _one(states, 2)
    p0 = fns["priv"](s0)
    s1 = fns["step"](s0, jnp.array([0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.0]))
    p1 = fns["priv"](s1)
    dz = float(p1.ee_pos[2] - p0.ee_pos[2])
    assert 0.025 < dz < 0.045, dz
    assert float(jnp.linalg.norm(p1.ee_pos[:2] - p0.ee_pos[:2])) < 0.004
    # Out-of-bounds translation is clipped to 0.05 per axis.
    s2 = fns["step"](s1, jnp.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0]))
    assert float(fns["priv"](s2).ee_pos[2] - p1.ee_pos[2]) > -0.055
    # The joint-target path: hold the arm, close the gripper.
    target = jnp.concatenate([s2.data.qpos[:7], jnp.ones(1)])
    s3 = fns["joint"](s2, target)
    assert float(fns["priv"](s3).gripper_width) < 0.01
    np.testing.assert_allclose(s3.joint_target, target, atol=1e-6)


def test_nan_action_is_sanitised_inside_jit(fns, states):
    s = fns["step"](_one(states, 0), jnp.full((7,), jnp.nan, jnp.float32))  # not weakly typed: reuses the compiled step
    assert np.all(np.isfinite(np.asarray(s.data.qpos)))


def test_rollout_equals_repeated_steps(fns, states):
    s0 = _one(states, 3)
    actions = jnp.array([[0.02, 0.0, -0.03, 0.0, 0.0, 0.1, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 1.0]])
    final, info = fns["rollout"](s0, actions)
    manual = fns["step"](fns["step"](s0, actions[0]), actions[1])
    np.testing.assert_allclose(final.data.qpos, manual.data.qpos, atol=1e-4)
    assert info.progress.shape == (2,) and info.ee_pos.shape == (2, 3)
    with pytest.raises(ValueError, match=r"actions: expected shape \(T, 7\)"):
        E.rollout(None, s0, actions[0])


# ----------------------------------------------------------------------------- predicates


def _set_object(env, state, pos, fingers=None):
    k = int(state.target_slot)
    qpos = np.asarray(state.data.qpos).copy()
    a = env.info.obj_qpos[k]
    qpos[a:a + 7] = np.concatenate([pos, [1.0, 0.0, 0.0, 0.0]])
    if fingers is not None:
        qpos[env.info.finger_qpos] = fingers
    return state.replace(data=state.data.replace(qpos=jnp.asarray(qpos), qvel=jnp.zeros_like(state.data.qvel)))


def test_success_and_progress_on_hand_set_states(env, fns, states):
    s = _one(states, 2)
    r = int(s.receptacle)
    k = int(s.target_slot)
    half = float(env.info.slot_half_extents[k, 2])
    rec = np.asarray(s.data.mocap_pos[r])

    resting = fns["priv"](fns["forward"](_set_object(env, s, rec + [0.0, 0.0, half])))
    assert bool(resting.inside) and bool(resting.success_now) and float(resting.progress) == 1.0

    on_table = fns["priv"](fns["forward"](_set_object(env, s, np.array([0.35, 0.0, half]))))
    assert not bool(on_table.inside) and not bool(on_table.success_now)
    assert 0.0 <= float(on_table.progress) <= 0.2

    other = fns["priv"](fns["forward"](_set_object(env, s, np.asarray(s.data.mocap_pos[1 - r]) + [0, 0, half])))
    assert not bool(other.success_now)  # inside the wrong receptacle

    # Held between the pads (fingers closed 1 mm into it) above the receptacle: not a success.
    ee, _ = K.fk(s.data.qpos[:7])
    width = float(env.info.slot_grasp_half[k, 1])
    held = _set_object(env, s, np.asarray(ee), fingers=width - 0.001)
    held = fns["priv"](fns["forward"](held))
    assert bool(held.grasped) and np.all(np.asarray(held.touching))
    assert not bool(held.success_now) and 0.4 <= float(held.progress) < 0.8
    assert float(jnp.linalg.norm(held.grasp_point - ee)) < 0.01


def test_contact_latches(env, fns, states):
    s = _one(states, 2)
    k = int(s.target_slot)
    ee, _ = K.fk(s.data.qpos[:7])
    held = _set_object(env, s, np.asarray(ee), fingers=float(env.info.slot_grasp_half[k, 1]) - 0.001)
    s1 = fns["joint"](held, jnp.concatenate([held.data.qpos[:7], jnp.ones(1)]))
    assert bool(s1.contact)
    s2 = fns["joint"](s1, jnp.concatenate([s1.data.qpos[:7], jnp.zeros(1)]))  # open: the cube drops
    assert bool(s2.contact) and not bool(jnp.any(fns["priv"](s2).touching))


# ----------------------------------------------------------------------------- observations


def test_observe_shapes_and_view_mask(env, fns, states):
    obs = fns["observe"](_one(states, 0))
    h, w = env.cfg.render.height, env.cfg.render.width
    assert obs.images.shape == (len(VIEWS), h, w, 3) and obs.images.dtype == jnp.uint8
    mask = np.asarray(obs.view_mask)
    assert mask.tolist() == [v in env.cfg.render.views for v in VIEWS] == [True, False, True]
    imgs = np.asarray(obs.images)
    assert imgs[1].max() == 0 and imgs[0].std() > 10 and imgs[2].std() > 5
    np.testing.assert_allclose(np.linalg.norm(obs.ee_quat), 1.0, atol=1e-5)
    np.testing.assert_allclose(obs.gripper_width, [0.08], atol=1e-3)
    pos, _ = K.fk(obs.joint_pos)
    np.testing.assert_allclose(obs.ee_pos, pos, atol=1e-6)


def test_instruction_text(env, states):
    texts = env.instruction(states)
    assert len(texts) == 4 and texts[0] == texts[1]
    assert all(t.startswith("Pick up the ") and t.endswith((" the brown box.", " the black bowl.")) for t in texts)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("action, err, message", [
    (np.zeros(6, np.float32), ValueError, r"action: expected shape \(7,\) or \(\.\.\., 7\).*got \(6,\)"),
    (np.zeros(7, np.int32), TypeError, r"action: expected a float dtype, got int32"),
    (np.array([[0, 0, 0, 0, 0, 0, 0], [0, 0, np.nan, 0, 0, 0, 0]], np.float32), ValueError,
     r"expected finite values, got nan at index \(1, 2\)"),
    (np.full((2, 7), np.inf, np.float64), ValueError, r"expected finite values, got inf at index \(0, 0\)"),
])
def test_check_action_errors(action, err, message):
    with pytest.raises(err, match=message):
        E.check_action(action)


def test_check_action_accepts_float_batches():
    out = E.check_action(np.zeros((3, 7)).tolist())
    assert out.dtype == np.float32 and out.shape == (3, 7)


def test_check_action_rejects_tracers():
    with pytest.raises(TypeError, match="check_action runs outside jit"):
        jax.jit(E.check_action)(jnp.zeros(7))


def test_reset_rejects_a_batch_of_keys(env):
    with pytest.raises(ValueError, match=r"rng: expected one PRNG key .*vmap for batches\), got \(3, 2\)"):
        env.reset(jax.random.split(jax.random.PRNGKey(0), 3))


def test_make_env_bad_names():
    with pytest.raises(KeyError, match=r"unknown task 'nope'; valid tasks: policy_train"):
        E.make_env("nope", "tiny")
    with pytest.raises(KeyError, match=r"unknown env preset 'huge'; valid presets: \['paper', 'sim', 'tiny'\]"):
        E.make_env("policy_train", "huge")
    with pytest.raises(ValueError, match=r"control_dt \(0.1\) must be a positive multiple of physics_dt"):
        E.EnvConfig(physics_dt=0.03)
