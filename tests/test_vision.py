"""Visual tokenizer: shapes, validation, PSNR, presets by shape, and training on a tiny set."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamsteer_jax.models import vision
from dreamsteer_jax.models import world_model as wm
from dreamsteer_jax.train import tokenizer_train as tt
from dreamsteer_jax.train.trainer import TrainConfig
from dreamsteer_jax.train.wm_train import fake_batch

CFG = vision.PRESETS["tiny"]
TOK = vision.ConvTokenizer(CFG)


def images(n: int, seed: int = 0) -> np.ndarray:
    """[n, V, 32, 32, 3] uint8 frames of the toy world."""
    b = fake_batch(wm.PRESETS["tiny"], CFG, seed, batch_size=n, window=1)
    return b["images"][:, 0]


@pytest.fixture(scope="module")
def params():
    return TOK.init(jax.random.key(0))


@pytest.fixture(scope="module")
def codec():
    return jax.jit(TOK.encode), jax.jit(TOK.decode)


def test_shapes_and_unit_scale_latents(params, codec):
    enc, dec = codec
    z = enc(params, jnp.asarray(images(1)[0]))
    chex.assert_shape(z, (CFG.num_views, 16, CFG.latent_dim))
    np.testing.assert_allclose(jnp.mean(z, -1), 0.0, atol=1e-4)
    np.testing.assert_allclose(jnp.var(z, -1), 1.0, rtol=1e-2)
    x = dec(params, z)
    chex.assert_shape(x, (CFG.num_views, 32, 32, 3))
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0


def test_bad_inputs(params):
    with pytest.raises(TypeError, match="uint8"):
        TOK.encode(params, jnp.zeros((3, 32, 32, 3), jnp.float32))
    with pytest.raises(ValueError, match=r"images: expected shape \(3, 32, 32, 3\)"):
        TOK.encode(params, jnp.zeros((2, 32, 32, 3), jnp.uint8))
    with pytest.raises(ValueError, match="V, P, Dx"):
        TOK.decode(params, jnp.zeros((2, 16, 8)))
    with pytest.raises(ValueError, match="not divisible"):
        vision.VisionConfig(image_size=30, patch=8)


def test_psnr_values():
    a = jnp.zeros((2, 4, 4, 3))
    assert float(vision.psnr(a + 0.1, a)) == pytest.approx(20.0, abs=1e-4)
    # the masked-out image's large error does not count
    b = a.at[1].set(1.0)
    assert float(vision.psnr(a + 0.1 * jnp.array([1, 0])[:, None, None, None], b, jnp.array([True, False]))) == pytest.approx(20.0, abs=1e-4)
    assert float(vision.psnr(jnp.full((4, 4, 3), 1.0), jnp.full((4, 4, 3), 255, jnp.uint8))) > 90


@pytest.mark.parametrize("name,patches", [("sim", 64), ("paper", 256)])
def test_large_presets_by_shape(name, patches):
    cfg = vision.PRESETS[name]
    tok = vision.ConvTokenizer(cfg)
    p = jax.eval_shape(tok.init, jax.random.key(0))
    img = jax.ShapeDtypeStruct((cfg.num_views, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    z = jax.eval_shape(tok.encode, p, img)
    assert z.shape == (cfg.num_views, patches, cfg.latent_dim)
    assert jax.eval_shape(tok.decode, p, z).shape == img.shape


def test_recon_loss_ignores_masked_views_and_invalid_steps(params):
    model = params.merge()
    ims = images(2)[:, None]  # [B=2, T=1, V, h, w, 3]
    batch = {"images": ims, "view_mask": np.array([[[True, False, True]]] * 2), "valid": np.ones((2, 1), bool)}
    loss = tt.recon_loss(model, batch, None)[0]
    changed = dict(batch, images=ims.copy())
    changed["images"][:, :, 1] = 255
    np.testing.assert_allclose(tt.recon_loss(model, changed, None)[0], loss, rtol=1e-6)
    invalid = dict(changed, view_mask=np.ones((2, 1, 3), bool), valid=np.array([[True], [False]]))
    changed["images"][1] = 0
    np.testing.assert_allclose(tt.recon_loss(model, invalid, None)[0], tt.recon_loss(model, dict(invalid, images=changed["images"]), None)[0], rtol=1e-6)


def test_training_raises_psnr_and_bundle_roundtrips(tmp_path):
    frames = images(6, seed=3)  # a fixed tiny set: 6 frames x 2 views
    get_batch = lambda step: {"images": frames}  # noqa: E731
    before = tt.evaluate_psnr(vision.ConvTokenizer(CFG).init(jax.random.key(0)), frames)
    cfg = TrainConfig(steps=60, batch_size=6, lr=3e-3, warmup_steps=5, log_every=20, seed=0)
    params, hist = tt.train_tokenizer(CFG, get_batch, cfg, str(tmp_path), progress=False)
    after = tt.evaluate_psnr(params, frames)
    assert after > before + 6.0, (before, after)
    assert hist[-1]["psnr"] > hist[0]["psnr"]
    loaded = tt.load_tokenizer(CFG, str(tmp_path / "tokenizer"))
    np.testing.assert_array_equal(TOK.encode(loaded, jnp.asarray(frames[0])), TOK.encode(params, jnp.asarray(frames[0])))
