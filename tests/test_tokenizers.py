"""Control tokenizers, the embodiment registry and the Franka state integrator."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.models import tokenizers as tk

FAST = settings(max_examples=20, deadline=None)


def franka_controls(t: int = 5, seed: int = 0) -> dict:
    rs = np.random.default_rng(seed)
    return {
        "actions": rs.normal(0, 0.02, (t, 7)).astype(np.float32),
        "ee_pos": rs.normal(0.4, 0.1, (t, 3)).astype(np.float32),
        "ee_quat": np.tile([1.0, 0.0, 0.0, 0.0], (t, 1)).astype(np.float32),
        "gripper_width": np.full((t, 1), 0.04, np.float32),
    }


@pytest.fixture(scope="module")
def tok():
    return tk.ControlTokenizer("franka", token_dim=16, hidden=32, rngs=nnx.Rngs(0))


def test_franka_registry_declares_components():
    emb = tk.get_embodiment("franka")
    assert [(c.name, c.width) for c in emb.actions] == [("cart_delta", 6), ("gripper", 1)]
    assert [(c.name, c.width) for c in emb.states] == [("ee_pose", 7), ("gripper_width", 1)]
    assert emb.num_tokens == 4 and emb.action_dim == 7


def test_tokens_shape_and_each_component_has_its_own_mlp(tok):
    c = tok(franka_controls())
    chex.assert_shape(c, (5, 4, 16))
    ctl = franka_controls()
    ctl["gripper_width"] = ctl["gripper_width"] + 0.01  # only the gripper-width token may move
    c2 = tok(ctl)
    np.testing.assert_allclose(c[:, :3], c2[:, :3])
    assert not np.allclose(c[:, 3], c2[:, 3])


def test_errors_name_the_field(tok):
    ctl = franka_controls()
    del ctl["ee_quat"]
    with pytest.raises(KeyError, match="ee_quat"):
        tok(ctl)
    ctl = franka_controls()
    ctl["actions"] = ctl["actions"][:, :6]
    with pytest.raises(ValueError, match=r"actions.*\[T, 7\]"):
        tok(ctl)
    ctl = franka_controls()
    ctl["ee_pos"] = ctl["ee_pos"][:3]
    with pytest.raises(ValueError, match="ee_pos.*5 time steps"):
        tok(ctl)
    with pytest.raises(KeyError, match="unknown 'ur5'"):
        tk.ControlTokenizer("ur5", token_dim=16, hidden=32, rngs=nnx.Rngs(0))


def test_second_embodiment_is_a_registry_entry(monkeypatch):
    toy = tk.Embodiment(
        name="toy",
        fields={"actions": 3, "joint_pos": 2},
        action_field="actions",
        actions=(tk.Component("move", (("actions", 0, 3),), (0.0,) * 3, (1.0,) * 3, num_tokens=2),),
        states=(tk.Component("joints", (("joint_pos", 0, 2),), (0.0, 0.0), (1.0, 1.0)),),
    )
    monkeypatch.setitem(tk.EMBODIMENTS, "toy", toy)
    tok = tk.ControlTokenizer("toy", token_dim=8, hidden=16, rngs=nnx.Rngs(0))
    c = tok({"actions": jnp.zeros((4, 3)), "joint_pos": jnp.ones((4, 2))})
    chex.assert_shape(c, (4, 3, 8))
    state = tk.imagine_states(toy, {"joint_pos": jnp.ones(2)}, jnp.ones((3, 3)))  # default: hold
    np.testing.assert_array_equal(state["joint_pos"], np.ones((3, 2)))


def test_component_normalisation_stats_must_match_width():
    with pytest.raises(ValueError, match="mean/std need 3"):
        tk.Component("bad", (("actions", 0, 3),), (0.0,), (1.0,))


def test_rotvec_quarter_turn_about_z():
    q = tk.rotvec_to_quat(jnp.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-6)
    np.testing.assert_allclose(tk.rotvec_to_quat(jnp.zeros(3)), [1, 0, 0, 0])
    assert np.all(np.isfinite(jax.grad(lambda r: tk.rotvec_to_quat(r).sum())(jnp.zeros(3))))


@given(
    r=st.lists(st.floats(-0.25, 0.25), min_size=3, max_size=3),
    q=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
)
@FAST
def test_integrate_then_reverse_returns(r, q):
    q = jnp.asarray(q) / jnp.linalg.norm(jnp.asarray(q))
    s0 = {"ee_pos": jnp.array([0.5, 0.0, 0.3]), "ee_quat": q, "gripper_width": jnp.array([0.02])}
    a = jnp.concatenate([jnp.array([0.01, -0.02, 0.03]), jnp.asarray(r), jnp.array([1.0])])
    back = a.at[:6].multiply(-1.0)
    s2 = tk.franka_integrate(tk.franka_integrate(s0, a), back)
    np.testing.assert_allclose(s2["ee_pos"], s0["ee_pos"], atol=1e-6)
    assert abs(abs(float(jnp.dot(s2["ee_quat"], q))) - 1.0) < 1e-5  # same rotation (q ~ -q)
    np.testing.assert_allclose(s2["gripper_width"], s0["gripper_width"])


def test_imagine_states_dead_reckons_position():
    emb = tk.get_embodiment("franka")
    ctl = franka_controls(6)
    s0 = {k: jnp.asarray(ctl[k][0]) for k in emb.state_fields}
    states = tk.imagine_states(emb, s0, jnp.asarray(ctl["actions"]))
    chex.assert_shape(states["ee_pos"], (6, 3))
    np.testing.assert_allclose(states["ee_pos"], ctl["ee_pos"][0] + np.cumsum(ctl["actions"][:, :3], 0), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(states["ee_quat"], axis=-1), 1.0, atol=1e-6)
