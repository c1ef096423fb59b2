"""Training the visual tokenizer (``ConvTokenizerNet``) by pixel MSE reconstruction, with
``trainer.fit``, on frames of data-contract batches (docs/contracts.md).

Batches: ``images`` [B, T, V, h, w, 3] (windows) or [B, V, h, w, 3] (frames) uint8, with an
optional ``view_mask`` ([B, T, V] / [B, V]) and ``valid`` ([B, T] / [B]); absent views and
padded steps are left out of the loss.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.vision import ConvTokenizer, ConvTokenizerNet, VisionConfig, psnr
from dreamsteer_jax.train import checkpoint
from dreamsteer_jax.train.trainer import TrainConfig, fit

RECON = "recon"


def frames_of(batch: dict) -> tuple[jax.Array, jax.Array]:
    """(images [F, V, h, w, 3], mask [F, V]) with F = B*T (or B) frames."""
    if "images" not in batch:
        raise KeyError("tokenizer batch: missing field 'images'")
    images = batch["images"]
    if images.ndim not in (5, 6):
        raise ValueError(f"batch['images']: expected [B, T, V, h, w, 3] or [B, V, h, w, 3], got {images.shape}")
    lead = images.shape[:-4]
    mask = batch.get("view_mask")
    mask = jnp.ones(images.shape[:-3], bool) if mask is None else mask.astype(bool)
    if "valid" in batch:
        mask = mask & batch["valid"].astype(bool).reshape(*lead, 1)
    return images.reshape(-1, *images.shape[-4:]), mask.reshape(-1, images.shape[-4])


def recon_loss(model: ConvTokenizerNet, batch: dict, rng: jax.Array):
    """Masked pixel MSE of decode(encode(images)); metrics include PSNR."""
    del rng
    images, mask = frames_of(batch)
    pred = jax.vmap(model)(images)
    target = images.astype(jnp.float32) / 255.0
    err = jnp.mean((pred.astype(jnp.float32) - target) ** 2, axis=(-3, -2, -1))  # [F, V]
    loss = jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1)
    return loss, {"psnr": -10.0 * jnp.log10(jnp.maximum(loss, 1e-10))}


def train_tokenizer(
    cfg: VisionConfig,
    get_batch: Callable[[int], dict],
    train_cfg: TrainConfig,
    out_dir: str | None,
    *,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
    init: ConvTokenizerNet | None = None,
) -> tuple[ModelParams, list[dict]]:
    """Trains a fresh tokenizer (or continues ``init``, a trained one); returns its ``ModelParams``
    (use with ``ConvTokenizer(cfg)``) and the logged metrics. With ``out_dir`` the final
    parameters go to ``out_dir/tokenizer``."""
    model = init if init is not None else ConvTokenizerNet(cfg, rngs=nnx.Rngs(train_cfg.seed))
    trained, history = fit(model, {RECON: recon_loss}, lambda s: RECON, get_batch, train_cfg, out_dir, mesh=mesh, progress=progress)
    params = ModelParams.of(trained)
    if out_dir is not None:
        checkpoint.save_model(trained, os.path.join(out_dir, "tokenizer"))
    return params, history


def load_tokenizer(cfg: VisionConfig, path: str) -> ModelParams:
    """Tokenizer parameters saved by ``train_tokenizer`` (or ``checkpoint.save_model``)."""
    template = nnx.eval_shape(lambda: ConvTokenizerNet(cfg, rngs=nnx.Rngs(0)))
    return ModelParams.of(checkpoint.load_model(template, path))


def evaluate_psnr(params: ModelParams, images: np.ndarray, view_mask: np.ndarray | None = None) -> float:
    """PSNR (dB) of reconstructing ``images`` [F, V, h, w, 3] uint8 (masked by [F, V])."""
    tok = ConvTokenizer(params.merge().cfg)
    recon = jax.jit(lambda p, x: jax.vmap(lambda im: tok.decode(p, tok.encode(p, im)))(x))
    pred = recon(params, jnp.asarray(images))
    mask = None if view_mask is None else jnp.asarray(view_mask)
    return float(psnr(pred, jnp.asarray(images), mask))
