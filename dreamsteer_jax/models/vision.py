"""The frozen visual tokenizer: images[V, h, w, 3] uint8 -> latents z[V, P, Dx] -> RGB in [0, 1].

Interface (``VisualTokenizer`` protocol): ``encode(params, images) -> z`` and
``decode(params, z) -> images``, single instance (one frame of V views; vmap outside). Any
encoder honouring the shapes contract (e.g. a frozen DINOv2 with a separately trained decoder,
P = (h / patch)^2 tokens of width Dx per view) can replace ``ConvTokenizer``. Once trained it is
frozen: the world model trains in its latent space and no gradient flows into it.

``ConvTokenizer`` is a patch/conv hybrid sized for simple rendered scenes:
  encoder  3x3 conv stem at full resolution -> patchify conv (kernel = stride = patch) ->
           residual 3x3 conv blocks on the patch grid -> linear to Dx -> parameter-free
           LayerNorm (unit-scale latents, as DINOv2's final norm gives)
  decoder  linear Dx -> width -> residual conv blocks on the grid -> per-patch linear to
           patch*patch*stem channels (depth-to-space) -> two 3x3 convs -> sigmoid
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import chex
import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, UInt8

from dreamsteer_jax.models import ModelParams


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    image_size: int = 32
    patch: int = 8
    num_views: int = 2
    latent_dim: int = 32  # Dx
    width: int = 64  # channels on the patch grid
    stem_width: int = 16  # channels at full resolution
    blocks: int = 1  # residual blocks on the grid (encoder and decoder each)

    def __post_init__(self):
        if self.image_size % self.patch:
            raise ValueError(f"VisionConfig.image_size: {self.image_size} not divisible by patch={self.patch}")
        for f in ("image_size", "patch", "num_views", "latent_dim", "width", "stem_width"):
            if getattr(self, f) < 1:
                raise ValueError(f"VisionConfig.{f}: expected >= 1, got {getattr(self, f)}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch

    @property
    def num_patches(self) -> int:
        return self.grid**2


PRESETS: dict[str, VisionConfig] = {
    "tiny": VisionConfig(image_size=32, patch=8, num_views=3, latent_dim=32, width=64, stem_width=16, blocks=1),
    "sim": VisionConfig(image_size=64, patch=8, num_views=3, latent_dim=64, width=128, stem_width=32, blocks=2),
    "paper": VisionConfig(image_size=224, patch=14, num_views=3, latent_dim=1024, width=512, stem_width=32, blocks=2),
}


def check_images(images, cfg: VisionConfig, name: str = "images") -> None:
    """Static check: uint8 [V, h, w, 3] matching ``cfg``."""
    want = (cfg.num_views, cfg.image_size, cfg.image_size, 3)
    if getattr(images, "shape", None) != want:
        raise ValueError(f"{name}: expected shape {want}, got {getattr(images, 'shape', None)}")
    if images.dtype != jnp.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {images.dtype}")


def check_latents(z, cfg: VisionConfig, name: str = "z", any_frames: bool = False) -> None:
    """Static check: latents [V, P, Dx] matching ``cfg``; with ``any_frames`` any leading count
    N >= 1 is accepted (the decoder works frame by frame)."""
    shape = getattr(z, "shape", None)
    want = (cfg.num_views, cfg.num_patches, cfg.latent_dim)
    if any_frames and shape is not None and len(shape) == 3 and shape[0] >= 1 and shape[1:] == want[1:]:
        return
    if shape != want:
        raise ValueError(f"{name}: expected shape {want} (V, P, Dx), got {shape}")


class ResBlock(nnx.Module):
    """x + conv(gelu(conv(norm(x)))) on an [V, g, g, C] grid; the second conv starts at zero."""

    def __init__(self, ch: int, *, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(ch, rngs=rngs)
        self.c1 = nnx.Conv(ch, ch, (3, 3), rngs=rngs)
        self.c2 = nnx.Conv(ch, ch, (3, 3), kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, x):
        return x + self.c2(jax.nn.gelu(self.c1(self.norm(x))))


def add_decoder_layers(module: nnx.Module, cfg: VisionConfig, rngs: nnx.Rngs) -> None:
    """Gives ``module`` the decoder's layers (linear Dx -> width, residual 3x3 conv blocks on the
    patch grid, per-patch depth-to-space, two 3x3 convs) under the names ``decode_with`` reads;
    shared by ``ConvTokenizerNet`` and decoders trained for other encoders."""
    p, c, s = cfg.patch, cfg.width, cfg.stem_width
    module.from_latent = nnx.Linear(cfg.latent_dim, c, rngs=rngs)
    module.dec_blocks = nnx.List([ResBlock(c, rngs=rngs) for _ in range(cfg.blocks)])
    module.dec_norm = nnx.LayerNorm(c, rngs=rngs)
    module.unpatchify = nnx.Linear(c, p * p * s, rngs=rngs)
    module.refine = nnx.Conv(s, s, (3, 3), rngs=rngs)
    module.to_rgb = nnx.Conv(s, 3, (3, 3), rngs=rngs)


def decode_with(module: nnx.Module, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
    """Latents [N, P, Dx] -> RGB [N, h, w, 3] in [0, 1] through the layers ``add_decoder_layers``
    gave ``module``. Frames decode independently, so N may be any count (usually the V views; the
    steering pipeline decodes only the scored view)."""
    cfg = module.cfg
    check_latents(z, cfg, any_frames=True)
    v, g, p, s = z.shape[0], cfg.grid, cfg.patch, cfg.stem_width
    x = module.from_latent(z.reshape(v, g, g, cfg.latent_dim))
    for blk in module.dec_blocks:
        x = blk(x)
    x = module.unpatchify(module.dec_norm(x)).reshape(v, g, g, p, p, s)
    x = x.transpose(0, 1, 3, 2, 4, 5).reshape(v, g * p, g * p, s)  # depth-to-space
    x = module.to_rgb(jax.nn.gelu(module.refine(jax.nn.gelu(x))))
    return jax.nn.sigmoid(x.astype(jnp.float32))


class ConvTokenizerNet(nnx.Module):
    """The NNX module behind ``ConvTokenizer`` (encode / decode / reconstruct)."""

    def __init__(self, cfg: VisionConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        p, c, s = cfg.patch, cfg.width, cfg.stem_width
        self.stem = nnx.Conv(3, s, (3, 3), rngs=rngs)
        self.patchify = nnx.Conv(s, c, (p, p), strides=(p, p), padding="VALID", rngs=rngs)
        self.enc_blocks = nnx.List([ResBlock(c, rngs=rngs) for _ in range(cfg.blocks)])
        self.enc_norm = nnx.LayerNorm(c, rngs=rngs)
        self.to_latent = nnx.Linear(c, cfg.latent_dim, rngs=rngs)
        self.latent_norm = nnx.LayerNorm(cfg.latent_dim, use_bias=False, use_scale=False, rngs=rngs)
        add_decoder_layers(self, cfg, rngs)

    def encode(self, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]:
        cfg = self.cfg
        check_images(images, cfg)
        x = (images.astype(jnp.float32) / 255.0).astype(self.stem.kernel.dtype)  # compute in the params' dtype
        x = self.patchify(jax.nn.gelu(self.stem(x)))  # [V, g, g, C]
        for blk in self.enc_blocks:
            x = blk(x)
        z = self.latent_norm(self.to_latent(self.enc_norm(x)))
        z = z.reshape(cfg.num_views, cfg.num_patches, cfg.latent_dim)
        chex.assert_shape(z, (cfg.num_views, cfg.num_patches, cfg.latent_dim))
        return z

    def decode(self, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
        return decode_with(self, z)

    def __call__(self, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V h w 3"]:
        return self.decode(self.encode(images))


class VisualTokenizer(Protocol):
    """What the world model and the steering pipeline need from a visual tokenizer."""

    cfg: VisionConfig

    def encode(self, params, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]: ...

    def decode(self, params, z: Float[Array, "N P Dx"]) -> Float[Array, "N h w 3"]:
        """Frame by frame: any number N of frames (views) decodes, each independently."""
        ...


@dataclasses.dataclass(frozen=True)
class ConvTokenizer:
    """``VisualTokenizer`` backed by ``ConvTokenizerNet``; ``params`` is its ``ModelParams``."""

    cfg: VisionConfig

    def init(self, rng: jax.Array) -> ModelParams:
        return ModelParams.of(ConvTokenizerNet(self.cfg, rngs=nnx.Rngs(rng)))

    def encode(self, params: ModelParams, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]:
        return params.merge().encode(images)

    def decode(self, params: ModelParams, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
        return params.merge().decode(z)


def psnr(
    pred: Float[Array, "... h w 3"], target: Float[Array, "... h w 3"], mask: Bool[Array, "..."] | None = None
) -> Float[Array, ""]:
    """Peak signal-to-noise ratio (dB) for images in [0, 1] (uint8 targets are rescaled);
    ``mask`` over the leading axes selects the images that count."""
    if target.dtype == jnp.uint8:
        target = target.astype(jnp.float32) / 255.0
    chex.assert_equal_shape([pred, target])
    err = jnp.mean((pred.astype(jnp.float32) - target) ** 2, axis=(-3, -2, -1))
    if mask is None:
        mask = jnp.ones(err.shape, bool)
    mse = jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1)
    return -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))
