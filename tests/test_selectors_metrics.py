"""Selectors, primitives and statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dreamsteer_jax.eval.metrics import paired_difference, pearson, spearman, wilson_interval
from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES, PRIMITIVE_NAMES, primitive_chunks
from dreamsteer_jax.steer.selectors import get_selector

_argmax = jax.jit(get_selector("argmax"))
_random = jax.jit(jax.vmap(get_selector("random"), in_axes=(None, None, 0)))


@settings(max_examples=25, deadline=None)
# float32 scores, no subnormals: XLA on CPU flushes them to zero, so 1e-45 and 0.0 tie inside jit (hypothesis found it)
@given(st.lists(st.floats(-10, 10, width=32, allow_subnormal=False), min_size=2, max_size=13), st.data())
def test_argmax_picks_highest_valid(scores, data):
    valid = np.array(data.draw(st.lists(st.booleans(), min_size=len(scores), max_size=len(scores))))
    valid[data.draw(st.integers(0, len(scores) - 1))] = True
    s = np.asarray(scores, np.float32)
    i = int(_argmax(jnp.asarray(s), jnp.asarray(valid), jax.random.key(0)))
    assert valid[i]
    assert s[i] == s[valid].max()


def test_random_is_uniform_over_valid_only():
    valid = jnp.array([True, False, True, True, False])
    picks = np.asarray(_random(jnp.zeros(5), valid, jax.random.split(jax.random.key(0), 6000)))
    counts = np.bincount(picks, minlength=5)
    assert counts[1] == 0 and counts[4] == 0
    np.testing.assert_allclose(counts[[0, 2, 3]] / 6000, 1 / 3, atol=0.03)


def test_policy_selector_is_first_sample_and_unknown_name():
    assert int(get_selector("policy")(jnp.arange(3.0), jnp.ones(3, bool), None)) == 0
    with pytest.raises(KeyError, match="selector 'best' unknown"):
        get_selector("best")


def test_primitives():
    p = np.asarray(primitive_chunks(10, 0.1, jnp.float32(1.0)))
    assert p.shape == (NUM_PRIMITIVES, 10, 7)
    up = p[PRIMITIVE_NAMES.index("up")]
    np.testing.assert_allclose(up[:, :3].sum(0), [0, 0, 0.1], atol=1e-6)
    np.testing.assert_allclose(up[:, 6], 1.0)  # translations keep the gripper
    assert (p[PRIMITIVE_NAMES.index("gripper_open"), :, 6] == 0).all()
    assert (p[PRIMITIVE_NAMES.index("gripper_close"), :, :6] == 0).all()
    assert np.abs(p[:, :, 3:6]).max() == 0


def test_wilson_and_correlations():
    lo, hi = wilson_interval(19, 80)  # the paper's pi0 baseline: 23.75% of 80
    assert lo == pytest.approx(0.158, abs=2e-3) and hi == pytest.approx(0.343, abs=2e-3)
    assert wilson_interval(0, 20)[0] == 0.0
    with pytest.raises(ValueError, match="successes must be in"):
        wilson_interval(5, 3)
    x = np.arange(20.0)
    r, (lo, hi) = pearson(x, 2 * x + 1)
    assert r == pytest.approx(1.0) and lo > 0.99
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)


def test_paired_difference_counts_discordant_episodes_and_narrows_when_outcomes_agree():
    a, b = [1, 1, 0, 0, 1, 0, 1, 0], [1, 0, 0, 0, 1, 0, 1, 1]
    d = paired_difference(a, b)
    assert d["diff"] == pytest.approx(0.0) and (d["only_first"], d["only_second"], d["pairs"]) == (1, 1, 8)
    assert d["ci95"][0] < 0 < d["ci95"][1]
    same = paired_difference([1, 0] * 20, [1, 0] * 20)
    assert same["ci95"] == [0.0, 0.0]  # identical outcomes: no spread, no doubt
    with pytest.raises(ValueError, match=r"equal-length 1-D arrays of >= 2 outcomes, got \(3,\) and \(2,\)"):
        paired_difference([1, 0, 1], [1, 0])
