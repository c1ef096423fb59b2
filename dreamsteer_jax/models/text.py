"""Instruction text: a fixed word-level tokenizer (host side) and an NNX text encoder (device side).

Tokenizing happens OUTSIDE jit, on strings, with numpy:

    tok = Tokenizer.from_config(text_cfg)
    ids, mask = tok.encode("Pick up the mug and place it into the bowl.")
    # ids: int32[L], mask: bool[L] (mask == ids != PAD_ID, by construction)

Normalisation: lower-case; every run of characters outside ``[a-z0-9]`` is a word separator
(so punctuation disappears and "pencil-case" == "pencil case"). Words outside the vocabulary map
to ``UNK_ID`` (never an error). An instruction with no words, or with more than ``max_len``
words, raises ``ValueError`` naming the instruction, the limit and its length.

The vocabulary is FIXED (``VOCAB``: specials, common words including the instruction template,
object, receptacle and attribute words; it covers every name in ``sim/assets/objects.json``) so
that token ids, and hence trained embeddings, stay valid across runs. Once checkpoints exist,
extend it only through ``extra_words``, which are appended after ``VOCAB`` (existing ids keep
their meaning; the new words need a retrained model to mean anything).

Device side, ``TextEncoder``: ids int32[L] -> float32[Dt]: token + position embeddings, a few
pre-LN transformer layers with a key-padding mask (0 layers = bag of positioned words), masked
mean pooling, LayerNorm and a linear projection. Single instance; vmap outside for batches.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from dreamsteer_jax.models.encoders import LayerStack, TransformerBlock

PAD_ID = 0
UNK_ID = 1
SPECIALS = ("<pad>", "<unk>")

TEMPLATE = "Pick up the {object} and place it into the {receptacle}."

# Names the simulator's catalogue may use, plus the paper's real-world objects. Multi-word names
# ("pencil case") are covered word by word.
OBJECT_WORDS = (
    "cube", "block", "ball", "sphere", "cylinder", "can", "bottle", "mug", "cup", "phone",
    "mustard", "tape", "eraser", "sponge", "banana", "apple", "pencil", "case", "orange", "lemon",
    "pear", "peach", "plum", "carrot", "marker", "pen", "toy", "duck", "brick", "cracker", "sugar",
    "soup", "spam", "soda", "jar", "lid", "spoon", "fork", "knife", "book", "remote", "mouse",
    "stapler", "scissors", "battery", "dice", "die", "ring", "puck", "cuboid", "capsule", "stick",
    "bar", "box", "boxes", "object", "item", "thing", "brush", "police", "car", "truck", "whiteboard",
    "board", "disk", "disc", "roll", "cap", "sponges",
)
RECEPTACLE_WORDS = (
    "bowl", "bin", "basket", "tray", "plate", "dish", "drawer", "container", "pot", "pan",
    "crate", "bucket", "shelf", "sink", "receptacle", "target", "goal", "zone", "area", "region",
)
ATTRIBUTE_WORDS = (
    "red", "green", "blue", "yellow", "orange", "purple", "pink", "white", "black", "gray", "grey",
    "brown", "cyan", "magenta", "small", "large", "big", "little", "tall", "short", "long", "round",
    "square", "wooden", "metal", "plastic", "empty", "full", "left", "right", "front", "back",
    "middle", "center", "centre", "near", "far", "first", "second", "third", "other",
)
COMMON_WORDS = (
    # the template
    "pick", "up", "the", "and", "place", "it", "into",
    # paraphrases and glue
    "a", "an", "this", "that", "these", "those", "put", "move", "grasp", "grab", "take", "lift",
    "drop", "set", "bring", "push", "pull", "open", "close", "release", "hold", "carry", "stack",
    "in", "on", "onto", "inside", "to", "toward", "towards", "from", "of", "with", "at", "by",
    "over", "under", "above", "below", "next", "beside", "behind", "between", "out", "off",
    "down", "then", "please", "robot", "gripper", "hand", "table", "them", "its", "is", "one",
    "two", "three", "all", "each", "only", "not", "no", "do", "don", "t", "s",
)


def _dedup(words: Sequence[str]) -> tuple[str, ...]:
    seen: dict[str, None] = {}
    for w in words:
        seen.setdefault(w, None)
    return tuple(seen)


VOCAB: tuple[str, ...] = _dedup(
    SPECIALS + COMMON_WORDS + OBJECT_WORDS + RECEPTACLE_WORDS + ATTRIBUTE_WORDS
)

_SPLIT = re.compile(r"[^a-z0-9]+")


def normalize(text: str) -> list[str]:
    """Lower-cases ``text`` and splits it into words on anything outside ``[a-z0-9]``."""
    return [w for w in _SPLIT.split(text.lower()) if w]


def format_instruction(obj: str, receptacle: str) -> str:
    """The benchmark's instruction for moving ``obj`` into ``receptacle``."""
    return TEMPLATE.format(object=obj, receptacle=receptacle)


_TEMPLATE_RE = re.compile(re.escape(TEMPLATE).replace(r"\{object\}", "(?P<object>.+?)")
                          .replace(r"\{receptacle\}", "(?P<receptacle>.+?)") + "$")


def parse_instruction(instruction: str) -> tuple[str, str]:
    """(object, receptacle) of a ``format_instruction`` text; ValueError for any other text."""
    m = _TEMPLATE_RE.match(instruction)
    if m is None:
        raise ValueError(f"instruction {instruction!r}: expected the template {TEMPLATE!r}")
    return m.group("object"), m.group("receptacle")


@dataclasses.dataclass(frozen=True)
class TextConfig:
    """Tokenizer and text-encoder sizes. ``vocab_size`` bounds the tokenizer's vocabulary."""

    max_len: int = 16
    vocab_size: int = 320
    dim: int = 64  # token width inside the encoder
    out_dim: int = 64  # Dt, the pooled instruction embedding
    num_layers: int = 1
    num_heads: int = 4
    mlp_ratio: int = 2

    def __post_init__(self):
        for name in ("max_len", "vocab_size", "dim", "out_dim", "num_heads", "mlp_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"TextConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_layers < 0:
            raise ValueError(f"TextConfig.num_layers: expected >= 0, got {self.num_layers}")
        if self.dim % self.num_heads:
            raise ValueError(
                f"TextConfig.dim: expected a multiple of num_heads={self.num_heads}, got {self.dim}"
            )
        if self.vocab_size < len(VOCAB):
            raise ValueError(
                f"TextConfig.vocab_size: expected >= len(VOCAB)={len(VOCAB)}, got {self.vocab_size}"
            )


PRESETS: dict[str, TextConfig] = {
    "tiny": TextConfig(max_len=16, dim=32, out_dim=32, num_layers=1, num_heads=2),
    "sim": TextConfig(max_len=16, dim=128, out_dim=128, num_layers=2, num_heads=4),
    "paper": TextConfig(max_len=32, vocab_size=512, dim=512, out_dim=512, num_layers=4, num_heads=8),
}


@dataclasses.dataclass(frozen=True)
class Tokenizer:
    """Word-level tokenizer over a fixed vocabulary (host side, numpy, never inside jit)."""

    words: tuple[str, ...]
    max_len: int

    def __post_init__(self):
        if self.words[: len(SPECIALS)] != SPECIALS:
            raise ValueError(f"Tokenizer.words: expected to start with {SPECIALS}, got {self.words[:2]}")
        if len(set(self.words)) != len(self.words):
            raise ValueError("Tokenizer.words: expected unique words, got duplicates")
        object.__setattr__(self, "_index", {w: i for i, w in enumerate(self.words)})

    @classmethod
    def from_config(cls, cfg: TextConfig, extra_words: Sequence[str] = ()) -> Tokenizer:
        """The fixed vocabulary (plus normalised ``extra_words``, appended) at ``cfg.max_len``."""
        extra = [w for text in extra_words for w in normalize(text)]
        words = _dedup(VOCAB + tuple(extra))
        if len(words) > cfg.vocab_size:
            raise ValueError(
                f"extra_words: vocabulary would hold {len(words)} words, over "
                f"TextConfig.vocab_size={cfg.vocab_size}"
            )
        return cls(words=words, max_len=cfg.max_len)

    @property
    def vocab_size(self) -> int:
        return len(self.words)

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """``text`` -> (ids int32[L], mask bool[L]); unknown words -> ``UNK_ID``; PAD-padded."""
        if not isinstance(text, str):
            raise TypeError(f"instruction: expected str, got {type(text).__name__} ({text!r})")
        words = normalize(text)
        if not words:
            raise ValueError(f"instruction {text!r}: expected at least 1 word, got 0")
        if len(words) > self.max_len:
            raise ValueError(
                f"instruction {text!r}: expected at most max_len={self.max_len} words, "
                f"got {len(words)}"
            )
        ids = np.full((self.max_len,), PAD_ID, np.int32)
        ids[: len(words)] = [self._index.get(w, UNK_ID) for w in words]
        return ids, ids != PAD_ID

    def encode_batch(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """A batch of instructions -> (ids int32[B, L], mask bool[B, L])."""
        pairs = [self.encode(t) for t in texts]
        if not pairs:
            return np.zeros((0, self.max_len), np.int32), np.zeros((0, self.max_len), bool)
        ids, masks = zip(*pairs)
        return np.stack(ids), np.stack(masks)

    def decode(self, ids: np.ndarray) -> str:
        """ids -> the normalised words (PAD dropped); for debugging."""
        return " ".join(self.words[int(i)] for i in np.asarray(ids) if int(i) != PAD_ID)


def check_tokens(tokens, cfg: TextConfig, name: str = "instruction_tokens") -> None:
    """Raises if ``tokens`` is not an integer array of shape [cfg.max_len] (trace-time check)."""
    shape = getattr(tokens, "shape", None)
    if shape != (cfg.max_len,):
        raise ValueError(f"{name}: expected shape ({cfg.max_len},), got {shape}")
    if not jnp.issubdtype(tokens.dtype, jnp.integer):
        raise TypeError(f"{name}: expected an integer dtype, got {tokens.dtype}")
    if not isinstance(tokens, jax.core.Tracer):  # ids are clipped inside jit; reject them loudly outside
        ids = np.asarray(tokens)
        bad = (ids < 0) | (ids >= cfg.vocab_size)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{name}: expected ids in [0, {cfg.vocab_size}), got {int(ids[i])} at index {i}")


class TextEncoder(nnx.Module):
    """ids int32[L] -> instruction embedding float32[Dt] (PAD positions ignored)."""

    def __init__(self, cfg: TextConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.embed = nnx.Embed(cfg.vocab_size, cfg.dim, rngs=rngs)
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (cfg.max_len, cfg.dim)))
        self.blocks = LayerStack(
            lambda r: TransformerBlock(cfg.dim, cfg.num_heads, cfg.mlp_ratio, rngs=r), cfg.num_layers, rngs=rngs
        )
        self.norm = nnx.LayerNorm(cfg.dim, rngs=rngs)
        self.proj = nnx.Linear(cfg.dim, cfg.out_dim, rngs=rngs)

    def __call__(self, tokens: Int[Array, "L"]) -> Float[Array, "Dt"]:
        check_tokens(tokens, self.cfg)
        mask: Bool[Array, "L"] = tokens != PAD_ID
        x = self.embed(jnp.clip(tokens, 0, self.cfg.vocab_size - 1)) + self.pos[...]
        x = self.blocks.apply(lambda block, h, _: block(h, mask), x)
        w = mask.astype(x.dtype)
        pooled = (x * w[:, None]).sum(0) / jnp.maximum(w.sum(), 1.0)
        out = self.proj(self.norm(pooled))
        chex.assert_shape(out, (self.cfg.out_dim,))
        return out
