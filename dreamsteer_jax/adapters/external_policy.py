"""Filling the ``models.policy.Policy`` protocol with an external, host-side policy.

An external policy is anything you can call from Python with one observation and get an action
chunk back: openpi's ``WebsocketClientPolicy.infer(obs_dict)["actions"]`` (pi0 / pi0-FAST
behind a policy server), a PyTorch model, a ROS service proxy. ``ExternalPolicy`` wraps such a
callable so that the steering code can call

    policy.sample(params, obs, instruction_tokens, rng, K) -> float32[K, H+1, 8]

inside ``jax.jit`` exactly like ``FlowPolicy``: the call goes through ``jax.pure_callback``,
which runs the callable on the host K times (or once, ``batched=True``) with K seeds drawn
from ``rng``, and returns the stacked joint chunks to the compiled computation. No network code
lives here: the callable owns the connection.

What the callable sees and returns (all numpy, host side):
  request = to_request(obs, instruction, seed)      # default: ``default_request`` below
  response = fn(request)                             # anything; ``from_response`` maps it to
  rows = from_response(response, obs)                # float32[N, 8] joint targets + gripper
``rows`` are the targets for the next N >= H control steps (``includes_current=False``, the
openpi convention) or start with the current configuration (``includes_current=True``). The
adapter keeps the first H future rows, prepends the current configuration as row 0 (joints =
``obs.joint_pos`` exactly, gripper = the first future row's), clips the gripper to [0, 1] and
raises a ``ValueError`` naming the sample for a wrong shape or a non-finite value.

The instruction text: ``instruction_tokens`` are decoded with ``tokenizer`` (a
``models.text.Tokenizer``) when given; otherwise ``policy.instruction`` (set it per episode on
the host; it is read at call time, so changing it needs no recompilation).

Seeds: sample k gets ``seed_k`` (from ``rng``) in its request; a server that ignores seeds gives
identical or irreproducible samples, and steering then has less to choose from.

Outside jit: ``policy.sample_host(obs, instruction, seed, K)`` returns the same numpy array
without tracing, e.g. to fill the K policy slots of a steering step from a separate process.

Example, openpi DROID policy server (pi0-FAST-DROID emits joint *velocities* + gripper)::

    from openpi_client import websocket_client_policy
    client = websocket_client_policy.WebsocketClientPolicy(host="localhost", port=8000)

    def to_droid(obs, instruction, seed):      # resize to 224 as the server's config expects
        return {"observation/exterior_image_1_left": obs["images"]["left"],
                "observation/wrist_image_left": obs["images"]["wrist"],
                "observation/joint_position": obs["joint_pos"],
                "observation/gripper_position": obs["gripper"],
                "prompt": instruction}

    policy = ExternalPolicy(lambda req: client.infer(req)["actions"], horizon=10,
                            to_request=to_droid,
                            from_response=lambda a, obs: integrate_joint_velocities(a, obs["joint_pos"], dt=0.1))
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from dreamsteer_jax.models.policy import check_num_samples
from dreamsteer_jax.types import JOINT_DIM, VIEWS, Observation

Request = Mapping[str, Any]
_OBS_FIELDS = ("images", "view_mask", "joint_pos", "ee_pos", "ee_quat", "gripper_width")


def host_observation(obs: Observation | Mapping[str, Any], open_width: float = 0.08) -> dict[str, Any]:
    """An ``Observation`` as numpy on the host: ``images`` as {view name: uint8[h, w, 3]} for
    the views present, the other fields as arrays, plus ``gripper`` = float32[1] closure in
    [0, 1] (``1 - gripper_width / open_width``; 0 = open, the DROID convention)."""
    get = (lambda k: obs[k]) if isinstance(obs, Mapping) else (lambda k: getattr(obs, k))
    images = np.asarray(get("images"))
    mask = np.asarray(get("view_mask")).astype(bool)
    out = {k: np.asarray(get(k)) for k in _OBS_FIELDS}
    out["images"] = {VIEWS[i]: images[i] for i in range(len(VIEWS)) if i < images.shape[0] and mask[i]}
    out["view_mask"] = mask
    width = np.asarray(out["gripper_width"], np.float32).reshape(-1)[:1]
    out["gripper"] = np.clip(1.0 - width / open_width, 0.0, 1.0).astype(np.float32)
    return out


def default_request(obs: Mapping[str, Any], instruction: str, seed: int) -> dict[str, Any]:
    """The observation dict from ``host_observation`` plus ``prompt`` and ``seed``."""
    return {**obs, "prompt": instruction, "seed": int(seed)}


def integrate_joint_velocities(
    velocities: np.ndarray, joint_pos: np.ndarray, dt: float, gripper: np.ndarray | None = None
) -> np.ndarray:
    """[N, 8] joint velocities (rad/s) + gripper -> [N, 8] future joint targets
    ``q_{t+k} = q_t + dt * sum_{j<=k} v_j`` with the gripper column kept (or replaced by ``gripper``)."""
    v = np.asarray(velocities, np.float64)
    if v.ndim != 2 or v.shape[1] != JOINT_DIM:
        raise ValueError(f"velocities: expected shape [N, {JOINT_DIM}], got {v.shape}")
    q = np.asarray(joint_pos, np.float64).reshape(1, 7) + dt * np.cumsum(v[:, :7], axis=0)
    g = v[:, 7:] if gripper is None else np.asarray(gripper, np.float64).reshape(-1, 1)
    return np.concatenate([q, g], axis=1).astype(np.float32)


class ExternalPolicy:
    """``Policy`` over a host callable (see the module docstring).

    Args:
      fn: ``fn(request) -> response`` (``batched=False``) or ``fn(requests: list) -> list`` /
        array [K, ...] (``batched=True``, one call for the K samples).
      horizon: H, the chunk length the steering code uses (rows after row 0).
      to_request: ``(obs: dict, instruction: str, seed: int) -> request`` (default
        ``default_request``; ``obs`` comes from ``host_observation``).
      from_response: ``(response, obs) -> float32[N, 8]`` (default: ``np.asarray(response)``, or
        ``response["actions"]`` for a dict).
      includes_current: the rows start with the current configuration (else: future targets).
      tokenizer: a ``models.text.Tokenizer`` to decode ``instruction_tokens``; without it the
        host-side ``self.instruction`` is sent.
      open_width: the gripper's fully open finger width (m), for ``gripper``.
    """

    def __init__(
        self,
        fn: Callable[[Any], Any],
        horizon: int = 10,
        *,
        to_request: Callable[[Mapping[str, Any], str, int], Any] = default_request,
        from_response: Callable[[Any, Mapping[str, Any]], np.ndarray] | None = None,
        includes_current: bool = False,
        batched: bool = False,
        tokenizer=None,
        instruction: str = "",
        open_width: float = 0.08,
    ):
        if not callable(fn):
            raise TypeError(f"ExternalPolicy.fn: expected a callable, got {type(fn).__name__}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"ExternalPolicy.horizon: expected an int >= 1, got {horizon!r}")
        self.fn, self.horizon = fn, horizon
        self.to_request, self.from_response = to_request, from_response or _default_response
        self.includes_current, self.batched = includes_current, batched
        self.tokenizer, self.instruction, self.open_width = tokenizer, instruction, open_width
        self.calls = 0  # host calls made (for diagnostics)

    # ----- host side ---------------------------------------------------------------------------
    def _instruction(self, tokens: np.ndarray | None) -> str:
        if self.tokenizer is not None and tokens is not None:
            return self.tokenizer.decode(np.asarray(tokens))
        return self.instruction

    def _chunk(self, response: Any, obs: Mapping[str, Any], k: int) -> np.ndarray:
        rows = np.asarray(self.from_response(response, obs), np.float32)
        h = self.horizon
        need = h + 1 if self.includes_current else h
        if rows.ndim != 2 or rows.shape[1] != JOINT_DIM or rows.shape[0] < need:
            raise ValueError(
                f"ExternalPolicy sample {k}: expected a response of shape [N >= {need}, {JOINT_DIM}] "
                f"({'with' if self.includes_current else 'without'} the current row), got {rows.shape}"
            )
        if not np.isfinite(rows).all():
            raise ValueError(f"ExternalPolicy sample {k}: response has non-finite values (NaN/inf)")
        future = rows[1 : h + 1] if self.includes_current else rows[:h]
        row0 = np.concatenate([np.asarray(obs["joint_pos"], np.float32).reshape(7), future[0, 7:]])
        chunk = np.concatenate([row0[None], future], axis=0)
        chunk[:, 7] = np.clip(chunk[:, 7], 0.0, 1.0)
        return chunk

    def sample_host(self, obs: Observation | Mapping[str, Any], instruction: str | None = None,
                    seed: int | np.ndarray = 0, K: int = 1) -> np.ndarray:
        """K chunks float32[K, H+1, 8] computed on the host (no tracing). ``seed``: an int (the K
        seeds are seed, seed+1, ...) or an array of K seeds."""
        check_num_samples(K)
        o = host_observation(obs, self.open_width)
        text = self.instruction if instruction is None else instruction
        seeds = np.asarray(seed).reshape(-1)
        seeds = seeds if seeds.size == K else int(seeds[0]) + np.arange(K)
        requests = [self.to_request(o, text, int(s)) for s in seeds]
        if self.batched:
            self.calls += 1
            responses = list(self.fn(requests))
            if len(responses) != K:
                raise ValueError(f"ExternalPolicy (batched): expected {K} responses, got {len(responses)}")
        else:
            responses = []
            for r in requests:
                self.calls += 1
                responses.append(self.fn(r))
        return np.stack([self._chunk(r, o, k) for k, r in enumerate(responses)]).astype(np.float32)

    # ----- the Policy protocol -----------------------------------------------------------------
    def sample(
        self, params, obs: Observation, instruction_tokens: Int[Array, "L"], rng: PRNGKeyArray, K: int
    ) -> Float[Array, "K H+1 8"]:
        """K joint chunks via ``jax.pure_callback`` (jittable; ``params`` is ignored: the external
        policy owns its weights). Under ``vmap`` the callback runs once per batch element."""
        del params
        check_num_samples(K)
        if not isinstance(obs, Observation):
            raise TypeError(f"obs: expected types.Observation, got {type(obs).__name__}")
        seeds = jax.random.randint(rng, (K,), 0, np.iinfo(np.int32).max, dtype=jnp.int32)
        fields = {k: getattr(obs, k) for k in _OBS_FIELDS}
        tokens = jnp.zeros((0,), jnp.int32) if instruction_tokens is None else instruction_tokens

        def host(fields, tokens, seeds):
            fields = {k: np.asarray(v) for k, v in fields.items()}
            return self.sample_host(fields, self._instruction(np.asarray(tokens)), np.asarray(seeds), K)

        out = jax.ShapeDtypeStruct((K, self.horizon + 1, JOINT_DIM), jnp.float32)
        return jax.pure_callback(host, out, fields, tokens, seeds, vmap_method="sequential")


def _default_response(response: Any, obs: Mapping[str, Any]) -> np.ndarray:
    del obs
    if isinstance(response, Mapping):
        if "actions" not in response:
            raise KeyError(f"ExternalPolicy: response dict has no 'actions' key; got {sorted(response)}")
        response = response["actions"]
    return np.asarray(response)


__all__ = ["ExternalPolicy", "default_request", "host_observation", "integrate_joint_velocities"]
