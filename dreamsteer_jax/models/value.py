"""Pairwise progress critic (VLAC stand-in): V(o_prev, o_next, instruction) in [-1, 1].

Scores ONE view (``ValueConfig.view_index``, 0 = the left external camera) and is
antisymmetric BY CONSTRUCTION, exactly in floating point:

    e      = TextEncoder(tokens)                        instruction embedding [Dt]
    f(o)   = ConvEncoder(o, FiLM by e)                  per-frame features [Df]
    s      = f(a) + f(b)                                symmetric   (a + b == b + a exactly)
    u      = f(b) - f(a)                                antisymmetric ((a - b) == -(b - a) exactly)
    c1, c2 = split(MLP([s, e]))                         symmetric gates
    h1     = softsign(W1 u) * c1;  h2 = softsign(W2 h1) * c2;  d = w3 . h2
    progress(a, b) = sign(d) * tanh(|d|)

W1, W2, w3 carry no bias and softsign(x) = x / (1 + |x|) is odd, so d(b, a) = -d(a, b)
bit for bit, progress(a, b) == -progress(b, a) and progress(a, a) == 0 (u == 0). The
instruction enters twice: FiLM on the visual features (which object and receptacle to look
at) and the gates (how a feature change counts as progress for this task).

Training only, with ``target_loss_weight > 0``: a head MLP(f(o)) regresses the named object's grasp
point (``progress_and_target_mse``), so the instruction-conditioned features must find the object
the instruction names; deployment never reads it.

``trajectory_score(frames[H+1], tokens) = sum_{j=1..H} progress(frames[j-1], frames[j])``
encodes every frame once (vmap) and the instruction once; ``frames[0]`` is the real current
observation, the rest imagined (decoded) frames. Scores only need to rank the candidates of one
steering step.

``progress_matrix(images[N], tokens)[i, j] = progress(images[i], images[j])`` compares N frames
with each other, each encoded once (e.g. the candidates' imagined frames of one step).

``ValueCritic`` wraps the module for the steering loop: ``critic.progress(params, a, b,
tokens)``, ``critic.trajectory_score(params, frames, tokens)`` and ``critic.progress_matrix(params,
images, tokens)`` take the module state as ``params`` and are pure and jittable.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float, Int, PRNGKeyArray, UInt8

from dreamsteer_jax.models import FunctionalModel
from dreamsteer_jax.models import text as text_lib
from dreamsteer_jax.models.encoders import MLP, ConvEncoder, check_image
from dreamsteer_jax.models.policy import target_label


@dataclasses.dataclass(frozen=True)
class ValueConfig:
    """Critic sizes and its training-pair recipe.

    ``label_scale``: label = clip(label_scale * (progress_j - progress_i), -1, 1). Progress runs
    0 -> 1 over a whole episode; the scripted expert's episodes took 39-50 steps (a 4-episode
    generated set), about 0.2 progress per chunk (H = 10 steps) on average, up to ~0.5 in the
    fastest phases; a scale of 3 maps a typical chunk to ~0.6 and saturates only beyond ~0.33.
    Re-tune it if the generated episodes get much longer or shorter.
    """

    image_size: int = 32
    view_index: int = 0  # types.VIEWS[0] == "left"
    feature_dim: int = 64  # Df
    enc_channels: tuple[int, ...] = (16, 32, 32)
    enc_strides: tuple[int, ...] = (2, 2, 1)
    hidden: int = 64
    text: text_lib.TextConfig = text_lib.PRESETS["tiny"]
    # training pairs
    label_scale: float = 3.0
    max_gap: int = 10  # usual gaps 1..max_gap (= H)
    long_gap_prob: float = 0.2  # else a gap up to the window length
    recon_fraction: float = 0.5  # share of pairs passed through ``reconstruct`` when given
    # share of pairs (with ``reconstruct``) that are one frame against its own reconstruction,
    # label 0: decoding is not progress (the shipped critic scores a frame's reconstruction +0.14
    # above the frame, results/cpu/candidate_actions, so the smoothing of imagined clips reads as progress)
    decoding_pair_fraction: float = 0.0
    # share of pairs whose instruction is swapped for another window's that names a different object,
    # label 0: reaching for or lifting one object is no progress on an instruction naming another (the
    # critic trained without them steers toward distractors: results/instruction_following.md,
    # oracle_world contact 11 % vs the unsteered policy's 18 %)
    mismatch_pair_fraction: float = 0.0
    # share of those mismatched pairs that take, where the window's episode has one, the instruction
    # naming ANOTHER OBJECT ON THE SAME TABLE (``distractor_instructions`` of the data): a batch's other
    # windows mostly name objects absent from the clip, so their pairs teach "is the named object in
    # view" but not "is the named object the one moving", which Table 3's four-object scenes ask
    mismatch_in_scene_prob: float = 0.0
    # share of the windows (with an ``imagine`` function: train.value_train.world_model_imagine)
    # whose pair is taken from the world model's decoded imagination of the window's own actions,
    # labelled by the window's TRUE progress: the critic then scores imagined clips as the true
    # clips they stand for (imagined chunks that do nothing score +0.2-0.35 against a true ~0 with
    # a critic trained on real frames only: results/wm_consistency.md, mean_score_by_source)
    imagined_pair_fraction: float = 0.0
    # pairs each imagined clip gives (to rows of the batch taken over with its window's instruction and
    # progress): the world model's rollouts are most of a critic step's time
    # (results/cpu/value_train_cost), so m pairs per clip imagine 1/m as many windows
    imagined_pairs_per_clip: int = 1
    # auxiliary localisation (training only; 0 = no head): a head on the instruction-conditioned features
    # of a pair's first frame regresses the NAMED object's grasp point (the data's ``target_pos``), so the
    # features must find the object the instruction names; the critic's progress alone barely reads
    # the name (results/cpu/instruction_contrast: accuracy at chance among Table 3's four objects)
    target_loss_weight: float = 0.0

    def __post_init__(self):
        for name in ("image_size", "feature_dim", "hidden", "max_gap", "imagined_pairs_per_clip"):
            if getattr(self, name) < 1:
                raise ValueError(f"ValueConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.view_index < 0:
            raise ValueError(f"ValueConfig.view_index: expected >= 0, got {self.view_index}")
        if not (math.isfinite(self.target_loss_weight) and self.target_loss_weight >= 0):
            raise ValueError(f"ValueConfig.target_loss_weight: expected a finite value >= 0, got {self.target_loss_weight}")
        if not self.label_scale > 0:
            raise ValueError(f"ValueConfig.label_scale: expected > 0, got {self.label_scale}")
        for name in ("long_gap_prob", "recon_fraction", "decoding_pair_fraction", "mismatch_pair_fraction",
                     "mismatch_in_scene_prob", "imagined_pair_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ValueConfig.{name}: expected in [0, 1], got {getattr(self, name)}")
        if len(self.enc_channels) != len(self.enc_strides):
            raise ValueError(
                "ValueConfig.enc_channels/enc_strides: expected equal lengths, got "
                f"{len(self.enc_channels)} and {len(self.enc_strides)}"
            )


PRESETS: dict[str, ValueConfig] = {
    "tiny": ValueConfig(),
    "sim": ValueConfig(
        image_size=64,
        feature_dim=256,
        enc_channels=(32, 64, 128, 128),
        enc_strides=(2, 2, 2, 1),
        hidden=256,
        text=text_lib.PRESETS["sim"],
    ),
    "paper": ValueConfig(
        image_size=224,
        feature_dim=1024,
        enc_channels=(64, 128, 256, 512, 512),
        enc_strides=(2, 2, 2, 2, 1),
        hidden=1024,
        text=text_lib.PRESETS["paper"],
    ),
}


def _softsign(x: Array) -> Array:
    return x / (1.0 + jnp.abs(x))  # exactly odd, unlike library tanh approximations


def _odd_tanh(d: Float[Array, "..."]) -> Float[Array, "..."]:
    t = jnp.tanh(jnp.abs(d))
    return jnp.where(d < 0, -t, t)


class ValueModel(nnx.Module):
    """The critic module (single instance; see the module docstring)."""

    def __init__(self, cfg: ValueConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        f, h, t = cfg.feature_dim, cfg.hidden, cfg.text.out_dim
        self.text = text_lib.TextEncoder(cfg.text, rngs=rngs)
        self.vision = ConvEncoder(cfg.image_size, cfg.enc_channels, cfg.enc_strides, f, cond_dim=t, rngs=rngs)
        self.gates = MLP(f + t, h, 2 * h, rngs=rngs)
        self.w1 = nnx.Linear(f, h, use_bias=False, rngs=rngs)
        self.w2 = nnx.Linear(h, h, use_bias=False, rngs=rngs)
        self.w3 = nnx.Linear(h, 1, use_bias=False, rngs=rngs)
        self.target_head = MLP(f, h, 3, rngs=rngs) if cfg.target_loss_weight > 0 else None

    def embed_text(self, tokens: Int[Array, "L"]) -> Float[Array, "Dt"]:
        text_lib.check_tokens(tokens, self.cfg.text)
        return self.text(tokens)

    def features(self, image: UInt8[Array, "h w 3"], e: Float[Array, "Dt"]) -> Float[Array, "Df"]:
        return self.vision(image, e)

    def pair_logit(self, fa: Float[Array, "Df"], fb: Float[Array, "Df"], e: Float[Array, "Dt"]) -> Float[Array, ""]:
        """d(a, b); exactly -d(b, a)."""
        c1, c2 = jnp.split(self.gates(jnp.concatenate([fa + fb, e])), 2)
        h1 = _softsign(self.w1(fb - fa)) * c1
        h2 = _softsign(self.w2(h1)) * c2
        return self.w3(h2)[0]

    def progress(
        self, image_prev: UInt8[Array, "h w 3"], image_next: UInt8[Array, "h w 3"], tokens: Int[Array, "L"]
    ) -> Float[Array, ""]:
        """Progress from ``image_prev`` to ``image_next`` under the instruction, in [-1, 1]."""
        return self._pair(image_prev, image_next, tokens)[0]

    def progress_and_target_mse(
        self, image_prev: UInt8[Array, "h w 3"], image_next: UInt8[Array, "h w 3"], tokens: Int[Array, "L"],
        target_pos: Float[Array, "3"],
    ) -> tuple[Float[Array, ""], Float[Array, ""]]:
        """``progress`` and the auxiliary head's MSE of the named object's grasp point ``target_pos``
        (m, world; normalised by ``models.policy.target_label`` as the policy's head) regressed from
        ``image_prev``'s features, from one encoding; needs ``cfg.target_loss_weight > 0``."""
        if self.target_head is None:
            raise ValueError("progress_and_target_mse: the critic has no target head; set value.target_loss_weight > 0")
        chex.assert_shape(target_pos, (3,))
        progress, fa = self._pair(image_prev, image_next, tokens)
        return progress, jnp.mean(jnp.square(self.target_head(fa) - target_label(target_pos)))

    def _pair(self, image_prev, image_next, tokens) -> tuple[Float[Array, ""], Float[Array, "Df"]]:
        """(progress, the first frame's features)."""
        s = self.cfg.image_size
        check_image(image_prev, s, "image_prev")
        check_image(image_next, s, "image_next")
        e = self.embed_text(tokens)
        fa = self.features(image_prev, e)
        return _odd_tanh(self.pair_logit(fa, self.features(image_next, e), e)), fa

    def trajectory_score(self, frames: UInt8[Array, "H+1 h w 3"], tokens: Int[Array, "L"]) -> Float[Array, ""]:
        """Sum of consecutive-pair progress over ``frames`` (frames[0] = the real observation)."""
        feats, e = self._encode_frames(frames, tokens, "frames", "H+1 >= 2", min_frames=2)
        logits = jax.vmap(lambda fa, fb: self.pair_logit(fa, fb, e))(feats[:-1], feats[1:])
        chex.assert_shape(logits, (frames.shape[0] - 1,))
        return _odd_tanh(logits).sum()

    def progress_matrix(self, images: UInt8[Array, "N h w 3"], tokens: Int[Array, "L"]) -> Float[Array, "N N"]:
        """``M[i, j] = progress(images[i], images[j])`` for every pair, each image encoded once;
        antisymmetric with a zero diagonal, as ``progress``."""
        feats, e = self._encode_frames(images, tokens, "images", "N", min_frames=1)
        logits = jax.vmap(lambda fa: jax.vmap(lambda fb: self.pair_logit(fa, fb, e))(feats))(feats)
        return _odd_tanh(logits)

    def frame_features(self, images: UInt8[Array, "N h w 3"], tokens: Int[Array, "L"]) -> Float[Array, "N Df"]:
        """The instruction-conditioned per-frame features the pair logit compares (probes read
        them, e.g. experiments/critic_readout.py)."""
        return self._encode_frames(images, tokens, "images", "N", min_frames=1)[0]

    def _encode_frames(self, frames, tokens, name: str, leading: str, min_frames: int):
        """Per-frame features [N, Df] of uint8 ``frames`` [N >= min_frames, h, w, 3] and the
        instruction embedding [Dt], each computed once; bad shapes or dtypes raise naming ``name``."""
        s = self.cfg.image_size
        shape = getattr(frames, "shape", None)
        if shape is None or len(shape) != 4 or shape[0] < min_frames or shape[1:] != (s, s, 3):
            raise ValueError(f"{name}: expected shape ({leading}, {s}, {s}, 3), got {shape}")
        if frames.dtype != jnp.uint8:
            raise TypeError(f"{name}: expected dtype uint8, got {frames.dtype}")
        e = self.embed_text(tokens)
        return jax.vmap(lambda img: self.features(img, e))(frames), e


class ValueCritic(FunctionalModel):
    """Functional wrapper: ``critic = ValueCritic(cfg); params = critic.init(rng)`` or
    ``critic, params = ValueCritic.from_model(model)``; methods take ``params`` first."""

    module_cls = ValueModel

    def progress(self, params, image_prev, image_next, instruction_tokens) -> Float[Array, ""]:
        return self.model(params).progress(image_prev, image_next, instruction_tokens)

    def trajectory_score(self, params, frames, instruction_tokens) -> Float[Array, ""]:
        return self.model(params).trajectory_score(frames, instruction_tokens)

    def progress_matrix(self, params, images, instruction_tokens) -> Float[Array, "N N"]:
        return self.model(params).progress_matrix(images, instruction_tokens)

    def frame_features(self, params, images, instruction_tokens) -> Float[Array, "N Df"]:
        return self.model(params).frame_features(images, instruction_tokens)


__all__ = ["PRESETS", "ValueConfig", "ValueCritic", "ValueModel"]
