"""Batched closed-loop episodes: steer every ``execute_steps`` control steps, ``lax.scan`` over time.

``make_episode(env, system, steer_cfg, execute_steps)`` returns a pure single-episode function
``episode(params, rng, tokens_table, num_samples, method) -> EpisodeResult``; ``run_episodes``
vmaps it over environments (each with its own rng and, optionally, its own traced ``Method``, so
several methods share one compile and one batch) and jits it once. The episode has ``env.cfg.episode_length // execute_steps``
steering steps; success and target contact latch in the env state, so a finished episode simply
keeps running (its result is fixed) instead of branching per environment.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8

from dreamsteer_jax.checks import check_int
from dreamsteer_jax.eval.metrics import rate_row
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.steer.candidates import source_histogram
from dreamsteer_jax.steer.pipeline import Method, SteerConfig, SteerParams, SteerSystem, make_steer, stack_methods


@chex.dataclass(frozen=True)
class EpisodeResult:
    """Per-episode outcome (leading batch axis when vmapped). N = steering steps."""

    success: Bool[Array, ""]
    contact: Bool[Array, ""]
    steps_to_success: Int[Array, ""]  # control steps until success latched (episode length if never)
    final_progress: Float[Array, ""]
    target_object: Int[Array, ""]
    chosen_source: Int[Array, "N"]  # candidate source of each steering step's choice
    scores: Float[Array, "N C"]
    frames: UInt8[Array, "N h w 3"] | None = None  # scored view at each steering step (record=True)
    imagined: UInt8[Array, "N C H h w 3"] | None = None


def instruction_table(env, tokenizer: text_lib.Tokenizer) -> np.ndarray:
    """Token ids of every (target object, receptacle) instruction of the env's task:
    int32 [num_objects, num_receptacles, L], indexed inside jit by the env state."""
    task = env.task
    n_obj, n_rec = len(task.object_names), len(task.receptacle_names)
    table = np.zeros((n_obj, n_rec, tokenizer.max_len), np.int32)
    for o in range(n_obj):
        for r in range(n_rec):
            table[o, r] = tokenizer.encode(task.instruction(o, r))[0]
    return table


def make_episode(env, system: SteerSystem, steer_cfg: SteerConfig, execute_steps: int, record: bool = False):
    """The single-environment closed-loop episode (pure; vmap over rngs)."""
    if not 1 <= execute_steps <= steer_cfg.horizon:
        raise ValueError(f"execute_steps: expected in [1, {steer_cfg.horizon}], got {execute_steps}")
    # The env rides along in the system: the oracle scorers roll candidates out in it.
    steer = make_steer(dataclasses.replace(system, env=env), steer_cfg)
    num_steer_steps = env.cfg.episode_length // execute_steps

    def episode(params: SteerParams, rng: jax.Array, tokens_table: Int[Array, "O R L"],
                num_samples: Int[Array, ""], meth: Method) -> EpisodeResult:
        rng_reset, rng_steer = jax.random.split(rng)
        state = env.reset(rng_reset)
        tokens = tokens_table[state.target_object, state.receptacle]

        def steer_step(state, i):
            obs = env.observe(state)
            out = steer(params, obs, tokens, jax.random.fold_in(rng_steer, i), num_samples, meth, state)

            def control(s, a):
                return env.step(s, a), s.success

            state, _ = jax.lax.scan(control, state, out.chosen_actions[:execute_steps])
            rec = dict(source=out.candidates.source[out.chosen], scores=out.scores, success=state.success)
            if record:
                rec.update(frame=obs.images[steer_cfg.score_view], imagined=out.imagined)
            return state, rec

        state, rec = jax.lax.scan(steer_step, state, jnp.arange(num_steer_steps))
        first = jnp.argmax(rec["success"])
        steps = jnp.where(rec["success"].any(), (first + 1) * execute_steps, num_steer_steps * execute_steps)
        return EpisodeResult(
            success=state.success, contact=state.contact, steps_to_success=steps.astype(jnp.int32),
            final_progress=env.privileged(state).progress, target_object=state.target_object,
            chosen_source=rec["source"], scores=rec["scores"],
            frames=rec.get("frame"), imagined=rec.get("imagined"),
        )

    return episode


@functools.lru_cache(maxsize=8)
def compiled_episodes(env, system: SteerSystem, steer_cfg: SteerConfig, execute_steps: int, record: bool,
                      env_chunk: int | None = None):
    """The jitted episode batch ``run(params, rngs[B], tokens_table, num_samples, methods[B])``,
    cached so repeated runs (other K, other methods, other seeds) reuse one compile.

    ``env_chunk``: None runs all B environments as one vmapped batch; an int runs them
    ``env_chunk`` at a time inside the same program (``lax.map`` with that batch size), which
    bounds the working memory (the sim preset's steering step needs ~300 MiB more per environment,
    nearly all of it the world-model rollout of 13 candidates, benchmarks/step_memory.py: 1024
    environments at once do not fit an H200)."""
    episode = make_episode(env, system, steer_cfg, execute_steps, record)
    if env_chunk is None:
        return jax.jit(jax.vmap(episode, in_axes=(None, 0, None, None, 0)))

    def run(params, rngs, tokens_table, num_samples, meths):
        return jax.lax.map(lambda x: episode(params, x[0], tokens_table, num_samples, x[1]), (rngs, meths),
                           batch_size=env_chunk)

    return jax.jit(run)


def run_episodes(env, system: SteerSystem, params: SteerParams, steer_cfg: SteerConfig, execute_steps: int,
                 tokenizer: text_lib.Tokenizer, methods: Method | list[Method], num_episodes: int, seed: int = 0,
                 num_samples: int | None = None, batch: int = 256, record: bool = False,
                 rng_index: np.ndarray | None = None, env_chunk: int | None = None) -> EpisodeResult:
    """Runs ``num_episodes`` episodes, ``batch`` environments per call (one compile); numpy results.
    ``env_chunk``: run each call's environments that many at a time inside the program (see
    ``compiled_episodes``); None: all at once.

    ``methods``: one ``Method`` for every episode, or a list with one per episode (then
    ``num_episodes`` must equal its length): episode i runs ``methods[i]``.
    ``rng_index``: episode i uses episode key ``rng_index[i]`` (default i). Giving two methods the
    same indices runs them from identical initial scenes (paired comparison).
    """
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, (int, np.integer)) or num_episodes < 1:
        raise ValueError(f"num_episodes: expected an int >= 1, got {num_episodes!r}")
    num_samples = steer_cfg.max_samples if num_samples is None else num_samples
    if not 1 <= num_samples <= steer_cfg.max_samples:
        raise ValueError(f"num_samples: expected in [1, {steer_cfg.max_samples}], got {num_samples}")
    if env_chunk is not None:
        env_chunk = check_int(env_chunk, "env_chunk", low=1)
    if isinstance(methods, list):
        if len(methods) != num_episodes:
            raise ValueError(f"methods: expected one per episode ({num_episodes}), got {len(methods)}")
        per_episode = stack_methods(methods)
    else:
        per_episode = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_episodes,)), methods)
    table = jnp.asarray(instruction_table(env, tokenizer))
    batch = min(batch, num_episodes)
    # a chunk as large as the batch is the plain vmapped batch: one cached program for both
    run = compiled_episodes(env, system, steer_cfg, execute_steps, record,
                            None if env_chunk is None or env_chunk >= batch else env_chunk)
    rng_index = np.arange(num_episodes) if rng_index is None else np.asarray(rng_index)
    if rng_index.shape != (num_episodes,):
        raise ValueError(f"rng_index: expected shape ({num_episodes},), got {rng_index.shape}")
    rngs = jax.random.split(jax.random.key(seed), int(rng_index.max()) + 1)[rng_index]
    outs = []
    for start in range(0, num_episodes, batch):
        idx = np.arange(start, start + batch) % num_episodes  # the last batch wraps: one compiled shape
        n = min(batch, num_episodes - start)
        res = jax.device_get(run(params, rngs[idx], table, jnp.int32(num_samples),
                                 jax.tree.map(lambda x: x[idx], per_episode)))
        outs.append(jax.tree.map(lambda x: x[:n], res))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)


def summarize(env, result: EpisodeResult, metric: str = "success") -> dict[str, Any]:
    """Overall and per-object rates (Wilson CIs) plus the chosen-source histogram."""
    hits = np.asarray(getattr(result, metric))
    objs = np.asarray(result.target_object)
    names = env.task.object_names
    per_object = {names[o]: rate_row(int(hits[objs == o].sum()), int((objs == o).sum())) for o in np.unique(objs)}
    hist = source_histogram(np.asarray(result.chosen_source))
    return {
        "metric": metric,
        "overall": rate_row(int(hits.sum()), hits.size),
        "per_object": per_object,
        "mean_steps_to_success": float(np.asarray(result.steps_to_success)[hits].mean()) if hits.any() else None,
        "mean_final_progress": float(np.asarray(result.final_progress).mean()),
        "chosen_source": hist,
    }


def evaluate_method(method: str, task: str, trials: int, preset: str, checkpoints: str | None = None, seed: int = 0,
                    num_samples: int = 5, out: str | None = None, batch: int = 256,
                    overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """``dreamsteer eval``: loads the bundle, runs ``trials`` episodes of ``method`` on ``task``.
    ``overrides``: "path=value" edits applied on top of the bundle's config (``bundle.load_bundle``;
    e.g. "steer.primitive_displacement=0.05", "execute_steps=3"; model fields are refused)."""
    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.pipeline import method_config

    cfg, system, params = load_bundle(checkpoints, preset, overrides)
    steer_cfg, meth = method_config(method, cfg.steer, max_samples=max(num_samples, 1))
    env = make_env(task, cfg.env)
    tokenizer = text_lib.Tokenizer.from_config(cfg.policy.text)
    t0 = time.time()
    result = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tokenizer, meth, trials, seed,
                          num_samples, batch=batch)
    metric = "contact" if task.startswith("instruction_following") else "success"
    summary = summarize(env, result, metric)
    summary.update(method=method, task=task, wall_s=time.time() - t0)
    return summary
