"""sim.expert: the scripted expert solves tiny-preset episodes; play / primitives policies; noise."""

import jax
import numpy as np
import pytest

from dreamsteer_jax.sim import expert as X
from dreamsteer_jax.sim.env import make_env
from dreamsteer_jax.steer.primitives import PRIMITIVE_NAMES


# Notebook 01 resets the same scene with the same key type: on one worker (--dist loadgroup) one of
# the two finds the compiled reset in the persistent cache.
pytestmark = pytest.mark.xdist_group("policy_train_scene")


@pytest.fixture(scope="module")
def env():
    return make_env("policy_train", "tiny")


@pytest.fixture(scope="module")
def state(env):
    return jax.jit(env.reset)(jax.random.key(3))  # as notebook 01: one compiled reset


@pytest.fixture(scope="module")
def policies(env):
    """Each policy jitted once over (state, step, rng); noise is static."""
    def make(policy, noise):
        return jax.jit(lambda s, t, rng: policy(env, s.replace(step=t), rng, noise))
    return {
        "expert": make(X.expert_action, X.ExpertNoise()),
        "noisy": make(X.expert_action, X.NOISE_PRESETS["noisy"]),
        "play": make(X.play_action, X.ExpertNoise()),
        "primitives": make(X.primitives_action, X.ExpertNoise()),
    }


def test_expert_solves_policy_train_episodes():
    result = X.evaluate_expert("policy_train", episodes=4, seed=1, preset="tiny")
    assert result["overall"]["trials"] == 4 and result["overall"]["successes"] == 4
    assert sum(r["trials"] for r in result["per_object"].values()) == 4
    assert set(result["per_object"]) <= set(make_env("policy_train", "tiny").object_names)


# Compiles a second scene's episode program (about 2.5 CPU minutes): opt-in (DREAMSTEER_SLOW_TESTS=1).
# results/expert_success.json (`dreamsteer expert`) measures the expert on every held-out object.
@pytest.mark.slow
def test_expert_solves_a_thin_heldout_object():
    env = make_env("heldout_ood/phone", "tiny")
    final, info, _ = X.run_episodes(env, X.expert_action, jax.random.split(jax.random.PRNGKey(2), 2), X.ExpertNoise())
    assert np.all(np.asarray(final.success)) and np.all(np.asarray(final.contact))
    assert info.progress.shape == (2, env.cfg.episode_length)
    assert np.allclose(np.asarray(info.progress)[:, -1], 1.0)


def test_expert_action_valid_and_noise_deterministic(policies, state):
    rng = jax.random.PRNGKey(0)
    clean = np.asarray(policies["expert"](state, 0, rng))
    assert clean.shape == (7,) and np.all(np.isfinite(clean))
    assert np.all(np.abs(clean[:3]) <= X.MAX_STEP + 1e-6) and clean[6] in (0.0, 1.0)
    noisy = np.asarray(policies["noisy"](state, 0, rng))
    np.testing.assert_array_equal(noisy, np.asarray(policies["noisy"](state, 0, rng)))
    assert not np.allclose(noisy, clean)
    other = np.asarray(policies["noisy"](state, 0, jax.random.PRNGKey(1)))
    assert not np.allclose(noisy, other)


def test_primitives_policy_holds_one_primitive_per_chunk(policies, state):
    rng = jax.random.PRNGKey(0)
    chunk0 = np.stack([np.asarray(policies["primitives"](state, t, rng)) for t in range(X.PRIMITIVE_HORIZON)])
    assert np.allclose(chunk0, chunk0[0])
    later = np.stack([np.asarray(policies["primitives"](state, t * X.PRIMITIVE_HORIZON, rng)) for t in range(12)])
    seen = set()
    for a in later:  # each is one of the 8 primitives
        move = np.abs(a[:3]).max()
        assert np.allclose(a[3:6], 0.0)
        if move > 0:
            assert np.isclose(move, X.PRIMITIVE_DISPLACEMENT / X.PRIMITIVE_HORIZON) and np.count_nonzero(a[:3]) == 1
            seen.add(("xyz"[np.argmax(np.abs(a[:3]))], np.sign(a[:3].sum())))
        else:
            seen.add(("grip", a[6]))
    assert len(seen) >= 4 and len(PRIMITIVE_NAMES) == 8


def test_play_policy_is_smooth_within_segments(policies, state):
    rng = jax.random.PRNGKey(0)
    a0, a1 = (np.asarray(policies["play"](state, t, rng)) for t in (0, 1))
    b = np.asarray(policies["play"](state, X.PLAY_SEGMENT, rng))
    np.testing.assert_allclose(a0, a1)  # same segment, same state: same command
    assert not np.allclose(a0, b)
    assert np.all(np.abs(a0[:3]) <= 0.03 + 1e-6) and np.all(np.abs(a0[3:6]) <= 0.1 + 1e-6)
    grips = {float(policies["play"](state, t * X.PLAY_SEGMENT, rng)[6]) for t in range(10)}
    assert grips == {0.0, 1.0}


def test_noise_and_episode_validation():
    with pytest.raises(ValueError, match=r"ExpertNoise.action_std: expected a finite float >= 0, got -0.1"):
        X.ExpertNoise(action_std=-0.1)
    with pytest.raises(ValueError, match=r"ExpertNoise.pause_prob: expected a probability in \[0, 1\], got 2"):
        X.ExpertNoise(pause_prob=2)
    with pytest.raises(ValueError, match=r"episodes: expected an int >= 1, got 0"):
        X.evaluate_expert("policy_train", episodes=0)
    with pytest.raises(KeyError, match=r"unknown data policy 'dance'"):
        X.policy_noise("dance")
    assert X.policy_noise("expert") == X.ExpertNoise()
    assert X.policy_noise("play", 2.0).action_std == 2 * X.NOISE_PRESETS["noisy"].action_std


def test_expert_branches_mixes_expert_and_primitive_chunks(env, state):
    """First chunk: the expert; later chunks: each all expert or one primitive, both seen."""
    noise = X.ExpertNoise()
    step = jax.jit(lambda s, t: (X.expert_branches_action(env, s.replace(step=t), jax.random.PRNGKey(0), noise),
                                 X.expert_action(env, s.replace(step=t), jax.random.PRNGKey(0), noise),
                                 X.primitives_action(env, s.replace(step=t), jax.random.PRNGKey(0), noise)))
    kinds = []
    for chunk in range(16):
        b, e, p = (np.asarray(a) for a in step(state, chunk * X.PRIMITIVE_HORIZON))
        assert np.allclose(b, e) or np.allclose(b, p)
        kinds.append("expert" if np.allclose(b, e) else "primitive")
        if chunk == 0:
            assert np.allclose(b, e)
    assert {"expert", "primitive"} <= set(kinds[1:])
    assert X.policy_noise("expert_branches") == X.NOISE_PRESETS["noisy"]
