"""``dreamsteer generate``: batched MJX episodes of a data policy, written as a sharded dataset.

Data kinds (sim.expert.POLICIES): ``expert`` (deterministic scripted expert), ``noisy_expert``
(successes and near-misses), ``play`` (smooth random motions with gripper toggles near the
objects), ``primitives`` (chunks of the 8 steering primitives) and ``expert_branches`` (the noisy
expert with random chunks replaced by primitives: primitives from the states steering scores them
in). ``play``, ``primitives`` and ``expert_branches`` give the broad, partly failing interaction
data a world model needs.

Each control step t records the observation at t, the Cartesian delta action executed from t to
t+1 (clipped to the env's bounds, as the env executes it), the joint targets the env reached for,
privileged progress and the success predicate. An episode is kept ``tail_steps`` steps past its
first success and masked (``valid=False``) after that, so datasets do not fill up with idling.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from dreamsteer_jax.data.shards import OPTIONAL_STEP_FIELDS, STEP_FIELDS, ShardWriter, read_manifest
from dreamsteer_jax.sim import expert as expert_lib
from dreamsteer_jax.sim.env import Env, make_env

TAIL_STEPS = 10


def make_recorder(env: Env, kinds: Sequence[str], noise_scale: float = 1.0, steps: int | None = None):
    """A pure single-episode recorder ``record(rng, kind_index) -> dict of per-step arrays [T, ...]``.

    ``kind_index`` (traced) picks the data policy among ``kinds`` with ``lax.switch``, so one
    compiled recorder serves a batch that mixes data kinds.
    """
    unknown = [k for k in kinds if k not in expert_lib.POLICIES]
    if unknown or not kinds:
        raise KeyError(f"data kinds {list(kinds)}: unknown {unknown}; valid: {sorted(expert_lib.POLICIES)}")
    branches = [functools.partial(_act, env, expert_lib.POLICIES[k], expert_lib.policy_noise(k, noise_scale))
                for k in kinds]
    steps = int(steps or env.cfg.episode_length)

    def record(rng, kind_index):
        state = env.reset(rng)

        def body(s, t):
            obs = env.observe(s)
            priv = env.privileged(s)
            a = env.executed_action(jax.lax.switch(kind_index, branches, s, jax.random.fold_in(rng, t)))
            s_next = env.step(s, a)
            rec = dict(images=obs.images, view_mask=obs.view_mask, joint_pos=obs.joint_pos, ee_pos=obs.ee_pos,
                       ee_quat=obs.ee_quat, gripper_width=obs.gripper_width, actions=a,
                       joint_targets=s_next.joint_target, progress=priv.progress, success=priv.success,
                       target_pos=priv.grasp_point)
            return s_next, rec

        final, rec = jax.lax.scan(body, state, jnp.arange(steps))
        t = jnp.arange(steps)
        first = jnp.where(rec["success"].any(), jnp.argmax(rec["success"]), steps)
        rec["valid"] = t <= first + TAIL_STEPS
        last = jnp.sum(rec["valid"]) - 1  # no next frame after the last valid step: zero its action
        rec["actions"] = rec["actions"].at[last].set(0.0)
        rec["episode_success"] = final.success | rec["success"].any()
        rec["target_object"] = state.target_object
        rec["receptacle"] = state.receptacle
        rec["slot_object"] = state.slot_object
        rec["object_id"] = env.catalogue_id(state).astype(jnp.int32)
        return rec

    return record


def distractor_instructions(task, target: int, receptacle: int, slot_object: np.ndarray) -> list[str]:
    """The instruction naming each other object on the table (``slot_object`` int[S], -1 parked),
    with the episode's receptacle; objects whose name is the target's are left out (their
    instruction is the target's own). The critic's mismatched pairs take these as hard negatives:
    the same clip under the name of an object that is there but is not the one moving."""
    own = task.objects[target].display_name
    out: list[str] = []
    for o in np.asarray(slot_object).tolist():
        if o >= 0 and o != target and task.objects[o].display_name != own:
            text = task.instruction(o, receptacle)
            if text not in out:
                out.append(text)
    return out


def _act(env, policy, noise, state, rng):
    return policy(env, state, rng, noise)


def generate_dataset(kind: str | Sequence[str], task: str, episodes: int, out: str, preset: str = "tiny",
                     seed: int = 0, batch: int = 64, objects: str | None = None, noise_scale: float = 1.0,
                     progress: bool = True, steps: int | None = None) -> dict[str, Any]:
    """Runs ``episodes`` episodes in batches of ``batch`` environments and writes one shard per batch.

    ``kind``: one data kind or several; episode i uses ``kinds[i % len(kinds)]`` (one compile).
    ``steps``: control steps recorded per episode (default: the preset's episode length). Expert
    pick-and-place succeeds in about 45 steps, so demonstrations need far fewer than the 120 steps
    an evaluation episode allows; fewer steps cost proportionally less simulation."""
    kinds = [kind] if isinstance(kind, str) else list(kind)
    from dreamsteer_jax.sim.catalogue import load_catalogue

    if episodes < 1 or batch < 1:
        raise ValueError(f"generate: episodes and batch must be >= 1, got {episodes} and {batch}")
    if steps is not None and steps < 2:
        raise ValueError(f"generate: steps must be >= 2 (or None for the episode length), got {steps}")
    env = make_env(task, preset, load_catalogue(objects) if objects else None)
    record = jax.jit(jax.vmap(make_recorder(env, kinds, noise_scale, steps)))
    kind_of = np.arange(episodes) % len(kinds)
    batch = min(batch, episodes)
    writer = ShardWriter(out, config={"kinds": kinds, "task": task, "preset": preset, "seed": seed,
                                      "noise_scale": noise_scale, "control_dt": env.cfg.control_dt,
                                      "steps": int(steps or env.cfg.episode_length),
                                      "views": list(env.cfg.render.views), "object_names": list(env.object_names)})
    keys = jax.random.split(jax.random.key(seed), episodes)
    t0 = time.time()
    for start in tqdm(range(0, episodes, batch), desc=f"generate {'+'.join(kinds)}/{task}", disable=not progress):
        idx = np.arange(start, start + batch) % episodes  # one compiled shape: the last batch wraps
        n = min(batch, episodes - start)
        rec = jax.device_get(record(keys[idx], jnp.asarray(kind_of[idx], jnp.int32)))
        rec = {k: np.asarray(v)[:n] for k, v in rec.items()}
        arrays = {k: rec[k] for k in (*STEP_FIELDS, *OPTIONAL_STEP_FIELDS)}
        arrays = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in arrays.items()}
        arrays["object_id"] = rec["object_id"]
        arrays["episode_success"] = rec["episode_success"].astype(bool)
        meta = [{"instruction": env.task.instruction(int(o), int(r)), "task": task, "kind": kinds[k],
                 "object": env.object_names[int(o)],
                 "distractor_instructions": distractor_instructions(env.task, int(o), int(r), slots)}
                for o, r, k, slots in zip(rec["target_object"], rec["receptacle"], kind_of[idx[:n]], rec["slot_object"])]
        writer.add(arrays, meta)
    manifest = read_manifest(out)
    manifest["wall_s"] = time.time() - t0
    return manifest
