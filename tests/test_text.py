"""Instruction tokenizer and text encoder."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamsteer_jax.models import text

CFG = text.PRESETS["tiny"]
TOK = text.Tokenizer.from_config(CFG)


def test_template_words_are_in_vocabulary():
    ids, mask = TOK.encode(text.format_instruction("pencil case", "bowl"))
    n = len(text.normalize(text.format_instruction("pencil case", "bowl")))
    assert ids.dtype == np.int32 and ids.shape == (CFG.max_len,) and mask.dtype == bool
    assert mask.sum() == n and mask[:n].all()
    np.testing.assert_array_equal(mask, ids != text.PAD_ID)
    assert (ids[:n] != text.UNK_ID).all()
    assert TOK.decode(ids) == "pick up the pencil case and place it into the bowl"


def test_case_and_punctuation_do_not_matter():
    a, _ = TOK.encode("Pick up the MUG, and place it into the bowl!")
    b, _ = TOK.encode("pick up the mug and place it into the bowl")
    c, _ = TOK.encode("  pick-up   the mug...and place it into: the bowl ")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_unseen_word_maps_to_unk():
    ids, mask = TOK.encode("Pick up the zorblax and place it into the bowl.")
    assert ids[3] == text.UNK_ID and mask[3]
    assert (np.delete(ids[mask], 3) != text.UNK_ID).all()


@pytest.mark.parametrize("bad", ["", "   ", ".,!?"])
def test_empty_instruction_raises(bad):
    with pytest.raises(ValueError, match="expected at least 1 word, got 0") as e:
        TOK.encode(bad)
    assert repr(bad) in str(e.value)


def test_overlong_instruction_raises_with_limit_and_length():
    long = " ".join(["mug"] * (CFG.max_len + 3))
    with pytest.raises(ValueError, match=f"max_len={CFG.max_len} words, got {CFG.max_len + 3}"):
        TOK.encode(long)
    TOK.encode(" ".join(["mug"] * CFG.max_len))  # exactly at the limit is fine


def test_non_string_raises_type_error():
    with pytest.raises(TypeError, match="instruction: expected str"):
        TOK.encode(3)


def test_extra_words_are_appended_and_bounded():
    tok = text.Tokenizer.from_config(CFG, extra_words=["Rubber duckling", "mug"])
    assert tok.words[: len(text.VOCAB)] == text.VOCAB
    assert tok.words[len(text.VOCAB) :] == ("rubber", "duckling")
    ids, _ = tok.encode("the duckling")
    assert ids[1] == tok.words.index("duckling")
    small = dataclasses.replace(CFG, vocab_size=len(text.VOCAB))
    with pytest.raises(ValueError, match="vocab_size"):
        text.Tokenizer.from_config(small, extra_words=["duckling"])


def test_config_validation():
    with pytest.raises(ValueError, match="TextConfig.vocab_size"):
        text.TextConfig(vocab_size=10)
    with pytest.raises(ValueError, match="TextConfig.dim"):
        text.TextConfig(dim=30, num_heads=4)
    for name in ("tiny", "sim", "paper"):
        assert text.PRESETS[name].vocab_size >= len(text.VOCAB)


def test_encode_batch():
    ids, mask = TOK.encode_batch(np.asarray(["a mug", "the red cube"], dtype=object))
    assert ids.shape == (2, CFG.max_len) and mask.sum(1).tolist() == [2, 3]


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=80))
def test_any_string_tokenizes_or_raises_value_error(s):
    words = text.normalize(s)
    if not words or len(words) > CFG.max_len:
        with pytest.raises(ValueError):
            TOK.encode(s)
        return
    ids, mask = TOK.encode(s)
    assert ((ids >= 0) & (ids < TOK.vocab_size)).all()
    assert mask.sum() == len(words) and mask[: len(words)].all()


@pytest.fixture(scope="module")
def encoder():
    model = text.TextEncoder(CFG, rngs=nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    fn = jax.jit(jax.vmap(lambda s, t: nnx.merge(graphdef, s)(t), in_axes=(None, 0)))
    return model, state, fn


def test_encoder_shape_batching_and_content(encoder):
    model, state, fn = encoder
    ids, _ = TOK.encode_batch(["pick up the mug and place it into the bowl", "pick up the apple and place it into the box"])
    out = fn(state, jnp.asarray(ids))
    assert out.shape == (2, CFG.out_dim) and out.dtype == jnp.float32
    single = model(jnp.asarray(ids[0]))
    np.testing.assert_allclose(out[0], single, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(out[0] - out[1]).max()) > 1e-3  # the object name changes the embedding


def test_encoder_rejects_bad_tokens(encoder):
    model, _, _ = encoder
    with pytest.raises(ValueError, match=r"instruction_tokens: expected shape \(16,\)"):
        model(jnp.zeros((CFG.max_len + 1,), jnp.int32))
    with pytest.raises(TypeError, match="instruction_tokens: expected an integer dtype"):
        model(jnp.zeros((CFG.max_len,), jnp.float32))


def test_catalogue_names_and_task_instructions_have_no_unknown_words():
    catalogue = pytest.importorskip("dreamsteer_jax.sim.catalogue")
    cat = catalogue.load_catalogue()
    procedural = catalogue.procedural_objects(cat, seed=0)
    for spec in (*cat.objects, *cat.receptacles, *procedural):
        ids, mask = TOK.encode(text.format_instruction(spec.display_name, "bowl"))
        assert (ids[mask] != text.UNK_ID).all(), spec.display_name
