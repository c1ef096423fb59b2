"""Control tokenizers: per-embodiment MLPs turning actions and proprioceptive state into tokens.

An embodiment is a registry entry (``EMBODIMENTS``), not model code: it declares its action and
state *components*, each read from named data fields (the keys of docs/contracts.md's trajectory
data: ``actions``, ``ee_pos``, ``ee_quat``, ``gripper_width``), with a fixed normalisation and a
token count A_i. ``ControlTokenizer`` gives every component its own small MLP producing A_i tokens
of width Dc and concatenates them: controls -> c[T, A, Dc] with A = sum_i A_i.

The embodiment also says how to *imagine* its state for world-model steps whose true state is
unknown (``integrate``): for the Franka, dead reckoning from the commanded end-effector deltas
(position + cumulative dp, orientation composed with each rotation vector, gripper width held).
The world model uses it both when rolling out and in its open-loop training loss, so training and
inference see the same kind of state tokens.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float

Controls = Mapping[str, jax.Array]
"""Data-field name -> array with a leading time axis, e.g. {"actions": [T, 7], "ee_pos": [T, 3]}."""


@dataclasses.dataclass(frozen=True)
class Component:
    """One action or state component: the concatenation of ``sources`` (field, start, stop)
    slices, normalised as (x - mean) / std, mapped by its own MLP to ``num_tokens`` tokens."""

    name: str
    sources: tuple[tuple[str, int, int], ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    num_tokens: int = 1

    @property
    def width(self) -> int:
        return sum(stop - start for _, start, stop in self.sources)

    def __post_init__(self):
        if len(self.mean) != self.width or len(self.std) != self.width:
            raise ValueError(
                f"Component {self.name!r}: mean/std need {self.width} entries, got {len(self.mean)}/{len(self.std)}"
            )


def hold_state(state: Controls, action: jax.Array) -> dict:
    """State integrator that keeps the last known state (for embodiments without a model)."""
    del action
    return dict(state)


@dataclasses.dataclass(frozen=True)
class Embodiment:
    """Declares an embodiment's control components and its data fields' widths."""

    name: str
    fields: Mapping[str, int]  # data field -> last-axis width (all with a leading time axis)
    action_field: str
    actions: tuple[Component, ...]
    states: tuple[Component, ...]
    integrate: Callable[[Controls, jax.Array], dict] = hold_state  # state_t, action_t -> state_{t+1}

    @property
    def components(self) -> tuple[Component, ...]:
        return self.actions + self.states

    @property
    def num_tokens(self) -> int:
        return sum(c.num_tokens for c in self.components)

    @property
    def action_dim(self) -> int:
        return self.fields[self.action_field]

    @property
    def state_fields(self) -> tuple[str, ...]:
        return tuple(f for f in self.fields if f != self.action_field)


# ------------------------------------------------------------------------- Franka geometry


def quat_mul(a: Float[Array, "4"], b: Float[Array, "4"]) -> Float[Array, "4"]:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def rotvec_to_quat(r: Float[Array, "3"]) -> Float[Array, "4"]:
    """Rotation vector (axis * angle) -> unit (w, x, y, z) quaternion; smooth at 0."""
    angle = jnp.sqrt(jnp.sum(r * r) + 1e-24)
    half = 0.5 * angle
    # sin(half)/angle, with its Taylor series near 0 where the division is ill-conditioned
    k = jnp.where(angle < 1e-6, 0.5 - angle**2 / 48.0, jnp.sin(half) / angle)
    return jnp.concatenate([jnp.cos(half)[None], k * r])


def franka_integrate(state: Controls, action: Float[Array, "7"]) -> dict:
    """Dead reckoning of the Franka ee state under a world-frame Cartesian delta action."""
    q = quat_mul(rotvec_to_quat(action[3:6]), state["ee_quat"])
    return {
        "ee_pos": state["ee_pos"] + action[:3],
        "ee_quat": q / jnp.linalg.norm(q),
        "gripper_width": state["gripper_width"],
    }


_TRANS, _ROT = 0.05, 0.25  # action bounds per control step (docs/contracts.md)

EMBODIMENTS: dict[str, Embodiment] = {
    "franka": Embodiment(
        name="franka",
        fields={"actions": 7, "ee_pos": 3, "ee_quat": 4, "gripper_width": 1},
        action_field="actions",
        actions=(
            Component("cart_delta", (("actions", 0, 6),), (0.0,) * 6, (_TRANS,) * 3 + (_ROT,) * 3),
            Component("gripper", (("actions", 6, 7),), (0.5,), (0.5,)),
        ),
        states=(
            Component(
                "ee_pose",
                (("ee_pos", 0, 3), ("ee_quat", 0, 4)),
                (0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0),
                (0.2, 0.2, 0.2, 1.0, 1.0, 1.0, 1.0),
            ),
            Component("gripper_width", (("gripper_width", 0, 1),), (0.04,), (0.04,)),
        ),
        integrate=franka_integrate,
    ),
}


def get_embodiment(name: str) -> Embodiment:
    if name not in EMBODIMENTS:
        raise KeyError(f"embodiment: unknown {name!r}; registered: {sorted(EMBODIMENTS)}")
    return EMBODIMENTS[name]


def check_controls(emb: Embodiment, controls: Controls, lengths: Mapping[str, int] | None = None) -> None:
    """Raises KeyError for a missing field and ValueError for a wrong width or time length.

    ``lengths``: expected leading (time) length per field; fields not listed are unchecked.
    """
    if not isinstance(controls, Mapping):
        raise TypeError(f"controls: expected a dict of arrays, got {type(controls).__name__}")
    for field, width in emb.fields.items():
        if field not in controls:
            raise KeyError(f"controls[{field!r}]: missing for embodiment {emb.name!r} (needs {sorted(emb.fields)})")
        shape = np.shape(controls[field])
        if len(shape) != 2 or shape[1] != width:
            raise ValueError(f"controls[{field!r}]: expected shape [T, {width}] for {emb.name!r}, got {shape}")
        if lengths and field in lengths and shape[0] != lengths[field]:
            raise ValueError(f"controls[{field!r}]: expected {lengths[field]} time steps, got {shape[0]}")


def imagine_states(emb: Embodiment, state0: Controls, actions: Float[Array, "n A"]) -> dict:
    """States at times 1..n reached from ``state0`` (one step, no time axis) by integrating the
    actions 0..n-1 with the embodiment's integrator; each field [n, width]."""

    def body(state, a):
        nxt = emb.integrate(state, a)
        return nxt, nxt

    _, states = jax.lax.scan(body, {k: state0[k] for k in emb.state_fields}, actions)
    return states


class ComponentMLP(nnx.Module):
    """Normalise -> Linear -> GELU -> Linear to ``num_tokens * Dc`` -> [T, num_tokens, Dc]."""

    def __init__(self, comp: Component, hidden: int, token_dim: int, *, rngs: nnx.Rngs):
        self.comp = comp
        self.fc1 = nnx.Linear(comp.width, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, comp.num_tokens * token_dim, rngs=rngs)
        self.token_dim = token_dim

    def __call__(self, controls: Controls) -> Float[Array, "T Ai Dc"]:
        x = jnp.concatenate([controls[f][:, a:b] for f, a, b in self.comp.sources], axis=-1)
        x = (x - jnp.asarray(self.comp.mean, x.dtype)) / jnp.asarray(self.comp.std, x.dtype)
        y = self.fc2(jax.nn.gelu(self.fc1(x)))
        return y.reshape(x.shape[0], self.comp.num_tokens, self.token_dim)


class ControlTokenizer(nnx.Module):
    """controls (data fields, leading time axis T) -> control tokens c[T, A, Dc]."""

    def __init__(self, embodiment: str, token_dim: int, hidden: int, *, rngs: nnx.Rngs):
        self.embodiment_name = get_embodiment(embodiment).name  # static (hashable) attribute
        self.token_dim = token_dim
        self.mlps = nnx.Dict({c.name: ComponentMLP(c, hidden, token_dim, rngs=rngs) for c in self.embodiment.components})

    @property
    def embodiment(self) -> Embodiment:
        return get_embodiment(self.embodiment_name)

    @property
    def num_tokens(self) -> int:
        return self.embodiment.num_tokens

    def __call__(self, controls: Controls) -> Float[Array, "T A Dc"]:
        check_controls(self.embodiment, controls)
        t = np.shape(controls[self.embodiment.action_field])[0]
        check_controls(self.embodiment, controls, {f: t for f in self.embodiment.fields})
        tokens = [self.mlps[c.name](controls) for c in self.embodiment.components]
        return jnp.concatenate(tokens, axis=1)
