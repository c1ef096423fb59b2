"""Closed-loop steering on the tiny preset: the oracle's true rollout equals stepping the
simulator, and one steered episode runs end to end (random weights; shapes and invariants)."""

import dataclasses

import jax
import numpy as np
import pytest

from dreamsteer_jax.bundle import load_bundle, save_random_bundle
from dreamsteer_jax.eval.closed_loop import run_episodes, summarize
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.sim.env import make_env
from dreamsteer_jax.steer.pipeline import method, method_config, true_rollouts


# test_determinism runs `dreamsteer eval` on the same bundle kind, env, steering config and batch:
# in one xdist group (run with --dist loadgroup) it finds this module's episode program in the
# persistent compilation cache instead of compiling it twice more.
pytestmark = pytest.mark.xdist_group("closed_loop")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny_bundle")
    save_random_bundle(path, "tiny", seed=0)
    cfg, system, params = load_bundle(str(path), "tiny")  # as `dreamsteer eval` loads it
    env = make_env("policy_train", dataclasses.replace(cfg.env, episode_length=10))
    return cfg, system, params, env


def test_oracle_rollout_equals_stepping_the_simulator(setup):
    _, _, _, env = setup
    state = jax.jit(env.reset)(jax.random.key(0))
    chunks = 0.02 * jax.random.normal(jax.random.key(1), (2, 3, 7))
    frames, progress = jax.jit(lambda s, a: true_rollouts(env, s, a))(state, chunks)
    step, observe, privileged = jax.jit(env.step), jax.jit(env.observe), jax.jit(env.privileged)
    for c in range(2):
        s = state
        for t in range(3):
            s = step(s, chunks[c, t])
            # one fused program vs separate calls: float rounding may flip a pixel's last bit
            diff = np.abs(frames[c, t].astype(int) - np.asarray(observe(s).images, int))
            assert diff.max() <= 2 and (diff > 0).mean() < 1e-3, (diff.max(), (diff > 0).mean())
            np.testing.assert_allclose(progress[c, t], privileged(s).progress, atol=1e-5)


def test_one_steered_episode_end_to_end(setup):
    cfg, system, params, env = setup
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    steer_cfg, full = method_config("full", max_samples=2)  # as `dreamsteer eval --num-samples 2`
    res = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, [full, method("policy")[1], full], 3,
                       seed=0, rng_index=np.array([0, 0, 1]))
    n_steer = env.cfg.episode_length // cfg.execute_steps
    assert res.chosen_source.shape == (3, n_steer)
    assert res.scores.shape == (3, n_steer, steer_cfg.num_candidates)
    assert (res.chosen_source[1] == 0).all()  # "policy" always executes the first policy sample
    best = np.argmax(res.scores[0], -1)  # "full" executes the best-scored candidate each step
    k = steer_cfg.max_samples
    np.testing.assert_array_equal(res.chosen_source[0], np.where(best < k, best, 100 + best - k))
    assert res.target_object[0] == res.target_object[1]  # paired: the same initial scene
    summary = summarize(env, res)
    assert summary["overall"]["trials"] == 3
    hist = summary["chosen_source"]  # every executed choice counted once: policy, then each primitive
    assert list(hist)[0] == "policy" and len(hist) == 9 and sum(hist.values()) == res.chosen_source.size
    assert hist["policy"] == int((res.chosen_source < 100).sum())
    # the same episodes one environment at a time inside the program (lax.map over the batch)
    chunked = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, [full, method("policy")[1], full],
                           3, seed=0, rng_index=np.array([0, 0, 1]), env_chunk=1)
    np.testing.assert_array_equal(chunked.chosen_source, res.chosen_source)
    np.testing.assert_array_equal(chunked.success, res.success)
    np.testing.assert_allclose(chunked.scores, res.scores, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="num_samples: expected in \\[1, 2\\], got 3"):
        run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, full, 1, num_samples=3)


# The oracle program is another compile of minutes on 2 CPU cores (true rollouts of every candidate)
@pytest.mark.parametrize("scorer", ["none", pytest.param("oracle", marks=pytest.mark.slow)])
def test_each_table_method_reads_only_the_components_steering_tables_says(setup, tmp_path, scorer):
    """steering_tables.METHOD_READS decides which rows of an earlier bundle's table hold for a new one
    (``--reuse-from``): swapping in other weights for the components a method does not read must
    leave its episodes exactly as they were. The tables' methods of one scorer run in one batch of 3
    episodes (per-episode flags, cycled); every component is swapped in with each group of methods
    that reads none of it (scorer "world_model": its methods read every component, nothing to check)."""
    from test_benchmarks import load_script

    st = load_script("experiments/steering_tables.py")
    cfg, system, params, env = setup
    save_random_bundle(tmp_path, "tiny", seed=1)
    other = load_bundle(str(tmp_path), "tiny")[2]
    field = {"tokenizer": "vision", "world_model": "world_model", "value": "value"}
    for f in field.values():  # the swap changes the weights
        assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(getattr(params, f)),
                                                             jax.tree.leaves(getattr(other, f)))), f
    names = [n for group, s in st.OOD_RUN_ORDER if s == scorer for n in group]
    cycled = [names[i % len(names)] for i in range(3)]
    steer_cfg = method_config(names[0], max_samples=2)[0]
    assert steer_cfg.scorer == scorer
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)

    def episodes(p):
        return run_episodes(env, system, p, steer_cfg, cfg.execute_steps, tok, [method(n)[1] for n in cycled], 3, seed=0)

    # the components each cycled episode's method does not read, swapped together per distinct set
    unread = [frozenset(field) - st.METHOD_READS[n] for n in cycled]
    base = episodes(params)
    for swap in set(unread):
        swapped = episodes(params.replace(**{field[c]: getattr(other, field[c]) for c in swap}))
        rows = [i for i, u in enumerate(unread) if swap <= u]
        for out in ("success", "contact", "final_progress", "chosen_source"):
            np.testing.assert_array_equal(getattr(swapped, out)[rows], getattr(base, out)[rows],
                                          err_msg=f"{[cycled[i] for i in rows]} with other {sorted(swap)}")
    assert set(names) <= set(cycled) and all(unread)
