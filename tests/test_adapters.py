"""Real-weights adapters: the safetensors reader/writer, the DINOv2 encoder and its loader
(checked against an independent numpy forward pass and, when torch + transformers are
installed, against Hugging Face's Dinov2Model), and the external-policy wrapper."""

from __future__ import annotations

import importlib.util
import json
import math
import struct

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from dreamsteer_jax.adapters import dinov2 as dino
from dreamsteer_jax.adapters.external_policy import ExternalPolicy, integrate_joint_velocities
from dreamsteer_jax.adapters.safetensors_io import SafetensorsError, load_safetensors, save_safetensors
from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.policy import Policy
from dreamsteer_jax.types import Observation

HAVE_TORCH = importlib.util.find_spec("torch") is not None
HAVE_HF = HAVE_TORCH and importlib.util.find_spec("transformers") is not None

SMALL = dict(embed_dim=32, depth=2, num_heads=4, patch_size=4, ffn_hidden=64, pos_grid=4)


# ------------------------------------------------------------------------------ safetensors


def test_safetensors_roundtrip_and_layout(tmp_path):
    tensors = {
        "a.weight": np.arange(12, dtype=np.float32).reshape(3, 4),
        "b": np.array([1, -2, 3], np.int64),
        "c": np.linspace(-1, 1, 5).astype(ml_dtypes.bfloat16),
        "d": np.zeros((0, 2), np.float16),
        "e": np.array([True, False]),
    }
    path = tmp_path / "t.safetensors"
    save_safetensors(path, tensors, {"format": "pt"})
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    assert n % 8 == 0 and header["__metadata__"] == {"format": "pt"}
    assert header["a.weight"] == {"dtype": "F32", "shape": [3, 4], "data_offsets": header["a.weight"]["data_offsets"]}
    assert header["c"]["dtype"] == "BF16"
    got, meta = load_safetensors(path, with_metadata=True)
    assert meta == {"format": "pt"} and set(got) == set(tensors)
    for k, v in tensors.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        np.testing.assert_array_equal(np.asarray(got[k]), v)
    if importlib.util.find_spec("safetensors") is not None:  # the reference implementation, when present
        from safetensors.numpy import load_file, save_file

        ref = load_file(str(path))
        np.testing.assert_array_equal(ref["a.weight"], tensors["a.weight"])
        save_file({"x": np.ones((2, 3), np.float32)}, str(tmp_path / "ref.safetensors"))
        np.testing.assert_array_equal(load_safetensors(tmp_path / "ref.safetensors")["x"], np.ones((2, 3)))


def test_safetensors_corrupt_files(tmp_path):
    p = tmp_path / "bad.safetensors"
    p.write_bytes(b"\x01\x02")
    with pytest.raises(SafetensorsError, match="too short"):
        load_safetensors(p)
    p.write_bytes(struct.pack("<Q", 10**9) + b"{}")
    with pytest.raises(SafetensorsError, match="header length"):
        load_safetensors(p)
    p.write_bytes(struct.pack("<Q", 4) + b"{not")
    with pytest.raises(SafetensorsError, match="not valid UTF-8 JSON"):
        load_safetensors(p)
    hdr = json.dumps({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}).encode()
    p.write_bytes(struct.pack("<Q", len(hdr)) + hdr + b"\0" * 8)
    with pytest.raises(SafetensorsError, match=r"tensor 'w': data_offsets \[0, 16\] outside"):
        load_safetensors(p)
    hdr = json.dumps({"w": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}}).encode()
    p.write_bytes(struct.pack("<Q", len(hdr)) + hdr + b"\0" * 8)
    with pytest.raises(SafetensorsError, match="tensor 'w': expected 12 bytes"):
        load_safetensors(p)
    hdr = json.dumps({"w": {"dtype": "C64", "shape": [1], "data_offsets": [0, 8]}}).encode()
    p.write_bytes(struct.pack("<Q", len(hdr)) + hdr + b"\0" * 8)
    with pytest.raises(SafetensorsError, match="unsupported dtype 'C64'"):
        load_safetensors(p)


# ------------------------------------------------------------------ DINOv2: weights and reference


def random_state_dict(cfg: dino.DinoV2Config, seed: int = 0) -> dict[str, np.ndarray]:
    """An official-layout state_dict with every entry random (norm scales and LayerScale too,
    so that each parameter matters to the output)."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, shape in dino.expected_shapes(cfg).items():
        if k.endswith((".gamma",)) or (("norm" in k) and k.endswith(".weight")):
            out[k] = (1.0 + 0.3 * rng.standard_normal(shape)).astype(np.float32)
        elif k.endswith(".weight") and len(shape) >= 2:
            fan_in = int(np.prod(shape[1:]))
            out[k] = (rng.standard_normal(shape) / math.sqrt(fan_in)).astype(np.float32)
        else:
            out[k] = (0.5 * rng.standard_normal(shape)).astype(np.float32)
    return out


def _torch_cubic_weights(t: float, a: float = -0.75) -> list[float]:
    """torch's get_cubic_upsample_coefficients, written out."""
    c1 = lambda x: ((a + 2) * x - (a + 3)) * x * x + 1
    c2 = lambda x: ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return [c2(t + 1), c1(t), c1(1 - t), c2(2 - t)]


def _aa_taps(center: float, scale: float, n_in: int) -> tuple[int, list[float]]:
    """torch's antialiased bicubic taps for one output coordinate (A = -0.5, normalised)."""
    support, inv = (2.0 * scale, 1.0 / scale) if scale >= 1 else (2.0, 1.0)
    lo, hi = max(int(center - support + 0.5), 0), min(int(center + support + 0.5), n_in)

    def k(x, a=-0.5):
        x = abs(x)
        return ((a + 2) * x - (a + 3)) * x * x + 1 if x < 1 else ((((x - 5) * x + 8) * x - 4) * a if x < 2 else 0.0)

    w = [k((j - center + 0.5) * inv) for j in range(lo, hi)]
    return lo, [v / sum(w) for v in w]


def ref_interpolate(pos: np.ndarray, grid: int, offset: float, antialias: bool = False) -> np.ndarray:
    """Direct 2-D bicubic resampling of the patch part of [1 + M*M, D], pixel by pixel."""
    m = math.isqrt(pos.shape[0] - 1)
    if m == grid:
        return pos
    src = pos[1:].reshape(m, m, -1).astype(np.float64)
    scale = m / (grid + offset) if offset else m / grid
    out = np.zeros((grid, grid, src.shape[-1]))
    for oy in range(grid):
        for ox in range(grid):
            if antialias:
                (y0, wy), (x0, wx) = _aa_taps(scale * (oy + 0.5), scale, m), _aa_taps(scale * (ox + 0.5), scale, m)
                for a, wa in enumerate(wy):
                    for b, wb in enumerate(wx):
                        out[oy, ox] += wa * wb * src[y0 + a, x0 + b]
                continue
            sy, sx = (oy + 0.5) * scale - 0.5, (ox + 0.5) * scale - 0.5
            iy, ix = math.floor(sy), math.floor(sx)
            wy, wx = _torch_cubic_weights(sy - iy), _torch_cubic_weights(sx - ix)
            for a in range(4):
                for b in range(4):
                    yy = min(max(iy - 1 + a, 0), m - 1)
                    xx = min(max(ix - 1 + b, 0), m - 1)
                    out[oy, ox] += wy[a] * wx[b] * src[yy, xx]
    return np.concatenate([pos[:1], out.reshape(grid * grid, -1)])


def ref_forward(sd: dict, image: np.ndarray, num_heads: int, eps: float = 1e-6, pixels: np.ndarray | None = None) -> dict:
    """The official inference path in float64 numpy, from the torch-layout weights (position
    embeddings resized as the official hub does: offset 0.1, or antialiased for _reg models).
    ``pixels``: an already normalised float image instead of ``image``."""
    sd = {k: np.asarray(v, np.float64) for k, v in sd.items()}
    if pixels is None:
        x = image.astype(np.float64) / 255.0
        x = (x - np.array(dino.IMAGENET_MEAN)) / np.array(dino.IMAGENET_STD)
    else:
        x = np.asarray(pixels, np.float64)
        image = x
    chw = x.transpose(2, 0, 1)
    w, b = sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"]
    d, p = w.shape[0], w.shape[2]
    g = image.shape[0] // p
    tokens = np.stack([
        np.tensordot(w, chw[:, gy * p : (gy + 1) * p, gx * p : (gx + 1) * p], axes=([1, 2, 3], [0, 1, 2])) + b
        for gy in range(g) for gx in range(g)
    ])
    reg = "register_tokens" in sd
    pos = ref_interpolate(sd["pos_embed"][0], g, 0.0 if reg else 0.1, antialias=reg)
    h = np.concatenate([sd["cls_token"][0], tokens]) + pos
    regs = sd["register_tokens"][0] if "register_tokens" in sd else np.zeros((0, d))
    h = np.concatenate([h[:1], regs, h[1:]])

    def ln(v, pre):
        mu, var = v.mean(-1, keepdims=True), v.var(-1, keepdims=True)
        return (v - mu) / np.sqrt(var + eps) * sd[pre + ".weight"] + sd[pre + ".bias"]

    def erf_gelu(v):
        return 0.5 * v * (1 + np.vectorize(math.erf)(v / math.sqrt(2)))

    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    dh = d // num_heads
    for i in range(depth):
        pre = f"blocks.{i}."
        y = ln(h, pre + "norm1")
        qkv = y @ sd[pre + "attn.qkv.weight"].T + sd.get(pre + "attn.qkv.bias", 0)
        qkv = qkv.reshape(len(h), 3, num_heads, dh)
        heads = []
        for hh in range(num_heads):
            q, k, v = qkv[:, 0, hh], qkv[:, 1, hh], qkv[:, 2, hh]
            s = q @ k.T / math.sqrt(dh)
            s = np.exp(s - s.max(-1, keepdims=True))
            heads.append((s / s.sum(-1, keepdims=True)) @ v)
        o = np.concatenate(heads, axis=-1) @ sd[pre + "attn.proj.weight"].T + sd[pre + "attn.proj.bias"]
        h = h + sd.get(pre + "ls1.gamma", 1.0) * o
        y = ln(h, pre + "norm2")
        if pre + "mlp.fc1.weight" in sd:
            f = erf_gelu(y @ sd[pre + "mlp.fc1.weight"].T + sd[pre + "mlp.fc1.bias"])
            f = f @ sd[pre + "mlp.fc2.weight"].T + sd[pre + "mlp.fc2.bias"]
        else:
            u = y @ sd[pre + "mlp.w12.weight"].T + sd[pre + "mlp.w12.bias"]
            u1, u2 = np.split(u, 2, axis=-1)
            f = (u1 / (1 + np.exp(-u1)) * u2) @ sd[pre + "mlp.w3.weight"].T + sd[pre + "mlp.w3.bias"]
        h = h + sd.get(pre + "ls2.gamma", 1.0) * f
    y = ln(h, "norm")
    r = len(regs)
    return {"cls": y[0], "registers": y[1 : 1 + r], "patches": y[1 + r :]}


@pytest.fixture(scope="module")
def forward_fn():
    """One jitted (params, image) -> features function per architecture (compiled once)."""
    cache = {}

    def get(model: dino.DinoV2):
        params = ModelParams.of(model)
        key = (params.graphdef,)
        if key not in cache:
            cache[key] = jax.jit(lambda p, img: (lambda m: m.features(m.preprocess(img)))(p.merge()))
        return cache[key](params, jnp.asarray(img_for(model)))

    return get


def img_for(model: dino.DinoV2) -> np.ndarray:
    s = model.cfg.image_size
    return np.random.default_rng(s).integers(0, 256, (s, s, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    "variant, image_size",
    [
        (dict(), 16),  # the checkpoint's own grid: no interpolation
        (dict(num_registers=2), 24),  # registers + position embeddings interpolated 4 -> 6 (antialiased)
        (dict(ffn="swiglu", ffn_hidden=48, layerscale=False, num_registers=1), 12),  # SwiGLU, no LayerScale, 4 -> 3
    ],
    ids=["plain", "registers-up", "swiglu-noLS-down"],
)
def test_dinov2_matches_numpy_reference(tmp_path, forward_fn, variant, image_size):
    cfg = dino.DinoV2Config(**{**SMALL, **variant}, image_size=16)
    sd = random_state_dict(cfg)
    path = tmp_path / "dinov2.safetensors"
    save_safetensors(path, sd)
    model = dino.load_dinov2(path, image_size=image_size, num_heads=4)
    for f in ("embed_dim", "depth", "patch_size", "ffn", "ffn_hidden", "num_registers", "layerscale", "pos_grid"):
        assert getattr(model.cfg, f) == getattr(cfg, f), f
    assert model.cfg.image_size == image_size and model.cfg.num_patches == (image_size // 4) ** 2
    got = forward_fn(model)
    ref = ref_forward(sd, img_for(model), num_heads=4)
    for k in ("cls", "registers", "patches"):
        np.testing.assert_allclose(np.asarray(got[k]), ref[k], atol=2e-4, rtol=2e-4, err_msg=k)
    # the weights are Frozen, not trainable Params
    assert not jax.tree.leaves(nnx.state(model, nnx.Param))
    assert len(jax.tree.leaves(nnx.state(model, dino.Frozen))) > 0


def test_interpolation_matrix_vs_direct():
    rng = np.random.default_rng(1)
    pos = rng.standard_normal((1 + 7 * 7, 3)).astype(np.float32)
    for grid, offset, aa in ((5, 0.1, False), (11, 0.1, False), (16, 0.0, False), (3, 0.0, False),
                             (3, 0.0, True), (5, 0.0, True), (12, 0.0, True), (4, 0.1, True)):
        np.testing.assert_allclose(dino.interpolate_pos_embed(pos, grid, offset, aa), ref_interpolate(pos, grid, offset, aa),
                                   atol=1e-5, err_msg=f"{grid} {offset} {aa}")
    np.testing.assert_array_equal(dino.interpolate_pos_embed(pos[None], 7), pos)
    const = np.ones((1 + 16, 2), np.float32)  # partition of unity: constants stay constant
    np.testing.assert_allclose(dino.interpolate_pos_embed(const, 9), 1.0, atol=1e-6)
    np.testing.assert_allclose(dino.interpolate_pos_embed(const, 2, 0.0, True), 1.0, atol=1e-6)


def test_dinov2_state_dict_errors(tmp_path):
    cfg = dino.DinoV2Config(**SMALL, image_size=16)
    sd = random_state_dict(cfg)
    bad = dict(sd)
    del bad["blocks.1.attn.proj.weight"]
    with pytest.raises(dino.StateDictError, match=r"missing keys \(1\): blocks\.1\.attn\.proj\.weight \(expected shape \(32, 32\)\)"):
        dino.load_dinov2(bad, image_size=16, num_heads=4)
    bad = dict(sd, **{"head.weight": np.zeros((10, 32), np.float32)})
    with pytest.raises(dino.StateDictError, match=r"unexpected keys \(1\): head\.weight \(shape \(10, 32\)\)"):
        dino.load_dinov2(bad, image_size=16, num_heads=4)
    with pytest.warns(UserWarning, match="ignoring 1 unexpected keys"):
        dino.load_dinov2(bad, image_size=16, num_heads=4, strict=False)
    bad = dict(sd, **{"blocks.0.mlp.fc2.weight": np.zeros((32, 65), np.float32)})
    with pytest.raises(dino.StateDictError, match=r"shape mismatch for blocks\.0\.mlp\.fc2\.weight: expected \(32, 64\), got \(32, 65\)"):
        dino.load_dinov2(bad, image_size=16, num_heads=4)
    # an explicit architecture checks the checkpoint against it
    with pytest.raises(dino.StateDictError, match=r"shape mismatch for patch_embed\.proj\.weight: expected \(64, 3, 4, 4\)"):
        dino.load_dinov2(sd, cfg=dino.DinoV2Config(**{**SMALL, "embed_dim": 64}, image_size=16))
    with pytest.raises(dino.StateDictError, match="missing key patch_embed.proj.weight"):
        dino.load_dinov2({"foo": np.zeros(3)})
    with pytest.warns(UserWarning, match="assuming num_heads=1"):
        assert dino.infer_config(sd).num_heads == 1
    np.savez(tmp_path / "w.npz", **sd)
    assert dino.infer_config(dino.read_state_dict(tmp_path / "w.npz"), num_heads=4) == dino.infer_config(sd, num_heads=4)
    with pytest.raises(ValueError, match="multiple of patch_size=4"):
        dino.load_dinov2(sd, image_size=18, num_heads=4)
    with pytest.raises(FileNotFoundError, match="no file at"):
        dino.read_state_dict(tmp_path / "nope.safetensors")
    (tmp_path / "w.onnx").write_bytes(b"")
    with pytest.raises(ValueError, match="unknown suffix '.onnx'"):
        dino.read_state_dict(tmp_path / "w.onnx")
    if not HAVE_TORCH:
        (tmp_path / "w.pth").write_bytes(b"")
        with pytest.raises(ImportError, match="needs PyTorch"):
            dino.read_state_dict(tmp_path / "w.pth")


def test_key_layouts_are_canonicalised():
    cfg = dino.DinoV2Config(**SMALL, image_size=16)
    sd = random_state_dict(cfg)
    chunked = {k.replace("blocks.1.", "blocks.0.1.").replace("blocks.0.", "blocks.0.0.", 1)
               if k.startswith("blocks.0.") else k.replace("blocks.1.", "blocks.0.1."): v for k, v in sd.items()}
    prefixed = {"module." + k: v for k, v in chunked.items()}
    canon = dino.canonical_state_dict(prefixed)
    assert set(canon) == set(sd)
    # Hugging Face layout -> official (q, k, v concatenated in that order)
    hf = {"embeddings.cls_token": sd["cls_token"], "embeddings.mask_token": sd["mask_token"],
          "embeddings.position_embeddings": sd["pos_embed"],
          "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
          "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
          "layernorm.weight": sd["norm.weight"], "layernorm.bias": sd["norm.bias"]}
    for i in range(cfg.depth):
        b, h = f"blocks.{i}.", f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            q, k, v = np.split(sd[b + f"attn.qkv.{kind}"], 3, axis=0)
            hf.update({h + f"attention.attention.query.{kind}": q, h + f"attention.attention.key.{kind}": k,
                       h + f"attention.attention.value.{kind}": v,
                       h + f"attention.output.dense.{kind}": sd[b + f"attn.proj.{kind}"],
                       h + f"norm1.{kind}": sd[b + f"norm1.{kind}"], h + f"norm2.{kind}": sd[b + f"norm2.{kind}"],
                       h + f"mlp.fc1.{kind}": sd[b + f"mlp.fc1.{kind}"], h + f"mlp.fc2.{kind}": sd[b + f"mlp.fc2.{kind}"]})
        hf[h + "layer_scale1.lambda1"], hf[h + "layer_scale2.lambda1"] = sd[b + "ls1.gamma"], sd[b + "ls2.gamma"]
    conv = dino.canonical_state_dict({"dinov2." + k: v for k, v in hf.items()})
    assert set(conv) == set(sd)
    for k in sd:
        np.testing.assert_array_equal(conv[k], sd[k], err_msg=k)
    del hf["encoder.layer.1.attention.attention.key.bias"]
    with pytest.raises(dino.StateDictError, match=r"missing encoder\.layer\.1\.attention\.attention\.key\.bias"):
        dino.canonical_state_dict(hf)


def test_encoder_contract_and_frozen_decoder():
    """DinoV2Encoder fills images[V, h, w, 3] -> z[V, P, Dx]; in the tokenizer net only the
    decoder is made of trainable ``nnx.Param`` (what ``trainer.fit`` differentiates)."""
    from dreamsteer_jax.models.vision import check_latents

    cfg = dino.DinoV2Config(**SMALL, image_size=16)
    sd = random_state_dict(cfg)
    model = dino.load_dinov2(sd, image_size=16, num_heads=4)
    enc = dino.DinoV2Encoder(model, input_size=32, num_views=3)  # 32 px images resized to 16
    # an rbg key: its init program compiles ~3x faster on CPU than threefry's (the default)
    net = dino.DinoV2TokenizerNet(enc, width=16, stem_width=8, blocks=1, rng=jax.random.key(0, impl="rbg"))
    vcfg = net.cfg
    assert (vcfg.image_size, vcfg.patch, vcfg.latent_dim, vcfg.num_patches) == (32, 8, 32, 16)
    trainable = jax.tree_util.tree_leaves_with_path(nnx.state(net, nnx.Param))
    assert trainable and all("decoder" in jax.tree_util.keystr(p) for p, _ in trainable)
    assert len(jax.tree.leaves(nnx.state(net.encoder, dino.Frozen))) == len(jax.tree.leaves(nnx.state(net.encoder)))
    tok = dino.DinoV2Tokenizer(vcfg)
    params = ModelParams.of(net)
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8))
    z, recon = jax.jit(lambda p, im: (lambda zz: (zz, tok.decode(p, zz)))(tok.encode(p, im)))(params, images)
    check_latents(z, vcfg)
    assert recon.shape == (3, 32, 32, 3) and recon.dtype == jnp.float32
    assert np.isfinite(np.asarray(z)).all() and np.isfinite(np.asarray(recon)).all()
    # the encoder output equals DINOv2 on the resized image, and carries no gradient
    x = jax.image.resize(model.preprocess(images[1]), (16, 16, 3), method="bilinear")
    np.testing.assert_allclose(np.asarray(z[1]), ref_forward(sd, None, 4, pixels=np.asarray(x))["patches"], atol=2e-4)
    with pytest.raises(ValueError, match=r"images: expected shape \(3, 32, 32, 3\)"):
        tok.encode(params, images[:, :16, :16])


@pytest.mark.skipif(not HAVE_HF, reason="needs torch + transformers (optional [adapters] extra)")
@pytest.mark.parametrize("registers, size", [(0, 16), (0, 24), (2, 24), (2, 12)])
def test_dinov2_matches_transformers(registers, size):
    """Random-weight Hugging Face Dinov2Model / Dinov2WithRegistersModel: their key layout and
    their position-embedding interpolation (grid 4 -> size / 4)."""
    import torch
    import transformers

    torch.manual_seed(0)
    kw = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=2, patch_size=4, image_size=16,
              layerscale_value=1.0, hidden_act="gelu")
    if registers:
        hcfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw)
        ref = transformers.Dinov2WithRegistersModel(hcfg)
    else:
        ref = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    ref = ref.eval()
    with torch.no_grad():  # random everything (the default init leaves LayerScale and norms at 1)
        for p in ref.parameters():
            p.copy_(0.2 * torch.randn_like(p) + (1.0 if p.ndim == 1 and p.shape[0] == 32 else 0.0))
    sd = {k: v.numpy() for k, v in ref.state_dict().items()}
    # HF's plain Dinov2Model resizes with size= (offset 0); its register model as the official hub does
    model = dino.load_dinov2(sd, image_size=size, num_heads=4, **({} if registers else {"interpolate_offset": 0.0}))
    assert model.cfg.num_registers == registers and model.cfg.ffn_hidden == 64
    img = np.random.default_rng(3).integers(0, 256, (size, size, 3), dtype=np.uint8)
    pix = ((img / 255.0 - np.array(dino.IMAGENET_MEAN)) / np.array(dino.IMAGENET_STD)).astype(np.float32)
    with torch.no_grad():
        out = ref(pixel_values=torch.from_numpy(pix.transpose(2, 0, 1)[None])).last_hidden_state[0].numpy()
    got = model.features(model.preprocess(jnp.asarray(img)))
    np.testing.assert_allclose(np.asarray(got["cls"]), out[0], atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(got["registers"]), out[1 : 1 + registers], atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(got["patches"]), out[1 + registers :], atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not HAVE_TORCH, reason="needs torch")
def test_interpolation_matches_torch():
    import torch
    import torch.nn.functional as F

    pos = np.random.default_rng(2).standard_normal((1 + 37 * 37, 8)).astype(np.float32)
    grid_in = torch.from_numpy(pos[1:].reshape(1, 37, 37, 8)).permute(0, 3, 1, 2)
    for grid in (16, 20, 64):
        official = F.interpolate(grid_in, scale_factor=((grid + 0.1) / 37, (grid + 0.1) / 37), mode="bicubic")
        sized = F.interpolate(grid_in, size=(grid, grid), mode="bicubic", align_corners=False)
        aa = F.interpolate(grid_in, size=(grid, grid), mode="bicubic", align_corners=False, antialias=True)
        for offset, antialias, want in ((0.1, False, official), (0.0, False, sized), (0.0, True, aa)):
            want = want.permute(0, 2, 3, 1).reshape(-1, 8).numpy()
            got = dino.interpolate_pos_embed(pos, grid, offset, antialias)[1:]
            np.testing.assert_allclose(got, want, atol=5e-5, err_msg=f"{grid} {offset} {antialias}")  # torch: float32


@pytest.mark.skipif(not HAVE_TORCH, reason="needs torch")
def test_read_pth(tmp_path):
    import torch

    sd = random_state_dict(dino.DinoV2Config(**SMALL, image_size=16))
    torch.save({"model": {k: torch.from_numpy(v) for k, v in sd.items()}}, tmp_path / "w.pth")
    got = dino.read_state_dict(tmp_path / "w.pth")
    assert set(got) == set(sd)
    np.testing.assert_array_equal(got["pos_embed"], sd["pos_embed"])


# ------------------------------------------------------------------------- external policy


def _obs(seed: int = 0) -> Observation:
    r = np.random.default_rng(seed)
    return Observation(
        images=jnp.asarray(r.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)),
        view_mask=jnp.asarray([True, False, True]),
        joint_pos=jnp.asarray(r.standard_normal(7), jnp.float32),
        ee_pos=jnp.zeros(3), ee_quat=jnp.asarray([1.0, 0, 0, 0]), gripper_width=jnp.asarray([0.06]),
    )


class FakeServer:
    """A stand-in for a policy server: returns 15 future rows of joint targets (openpi style)
    that depend on the seed and the observation; records what it was sent."""

    def __init__(self):
        self.requests = []

    def __call__(self, req):
        self.requests.append(req)
        r = np.random.default_rng(req["seed"])
        q = req["joint_pos"] + np.cumsum(0.01 * r.standard_normal((15, 7)), axis=0)
        return {"actions": np.concatenate([q, np.full((15, 1), 1.5)], axis=1)}


def test_external_policy_fills_protocol_under_jit():
    server = FakeServer()
    policy = ExternalPolicy(server, horizon=10, instruction="put the cube in the bowl")
    assert isinstance(policy, Policy)
    obs = _obs()
    sample = jax.jit(policy.sample, static_argnames="K")
    chunks = np.asarray(sample(None, obs, jnp.zeros((4,), jnp.int32), jax.random.key(0), K=4))
    assert chunks.shape == (4, 11, 8) and chunks.dtype == np.float32
    np.testing.assert_array_equal(chunks[:, 0, :7], np.broadcast_to(np.asarray(obs.joint_pos), (4, 7)))
    assert (chunks[:, :, 7] == 1.0).all()  # gripper clipped to [0, 1]
    assert len({c.tobytes() for c in chunks}) == 4  # K distinct draws
    req = server.requests[0]
    assert req["prompt"] == "put the cube in the bowl" and set(req["images"]) == {"left", "wrist"}
    np.testing.assert_allclose(req["gripper"], [0.25], atol=1e-6)
    # reproducible for one rng; the host instruction is read at call time (no retrace needed)
    policy.instruction = "open the drawer"
    again = np.asarray(sample(None, obs, jnp.zeros((4,), jnp.int32), jax.random.key(0), K=4))
    np.testing.assert_array_equal(again, chunks)
    assert server.requests[-1]["prompt"] == "open the drawer"
    # under vmap (a batch of environments): one host round per element
    obs2 = jax.tree.map(lambda a, b: jnp.stack([a, b]), obs, _obs(1))
    batched = jax.jit(jax.vmap(lambda o, k: policy.sample(None, o, jnp.zeros((4,), jnp.int32), k, 2)))
    out = np.asarray(batched(obs2, jax.random.split(jax.random.key(1), 2)))
    assert out.shape == (2, 2, 11, 8)
    np.testing.assert_array_equal(out[1, :, 0, :7], np.broadcast_to(np.asarray(_obs(1).joint_pos), (2, 7)))


def test_external_policy_batched_current_row_and_errors():
    obs = _obs()
    seen = []

    def batched_fn(requests):
        seen.append(len(requests))
        return [np.tile(np.r_[np.asarray(req["joint_pos"]), 0.0], (11, 1)) + req["seed"] % 7 for req in requests]

    policy = ExternalPolicy(batched_fn, horizon=10, batched=True, includes_current=True)
    out = policy.sample_host(obs, "x", seed=np.array([3, 4, 5]), K=3)
    assert out.shape == (3, 11, 8) and seen == [3]
    np.testing.assert_allclose(out[:, 1, :7] - np.asarray(obs.joint_pos), [[3] * 7, [4] * 7, [5] * 7], atol=1e-5)

    short = ExternalPolicy(lambda req: np.zeros((4, 8)), horizon=10)
    with pytest.raises(ValueError, match=r"sample 0: expected a response of shape \[N >= 10, 8\].*got \(4, 8\)"):
        short.sample_host(obs, K=2)
    nan = ExternalPolicy(lambda req: np.full((10, 8), np.nan), horizon=10)
    with pytest.raises(ValueError, match="non-finite"):
        nan.sample_host(obs)
    with pytest.raises(Exception, match="non-finite"):  # raised on the host, surfaced by the jitted call
        jax.block_until_ready(jax.jit(nan.sample, static_argnames="K")(None, obs, None, jax.random.key(0), K=1))
    with pytest.raises(TypeError, match="K: expected a Python int"):
        short.sample(None, obs, None, jax.random.key(0), K=2.0)
    with pytest.raises(TypeError, match="expected a callable"):
        ExternalPolicy(42)


def test_integrate_joint_velocities():
    v = np.zeros((3, 8))
    v[:, 0] = 1.0
    v[:, 7] = [0, 1, 1]
    out = integrate_joint_velocities(v, np.zeros(7), dt=0.1)
    np.testing.assert_allclose(out[:, 0], [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_array_equal(out[:, 7], [0, 1, 1])
    with pytest.raises(ValueError, match=r"expected shape \[N, 8\]"):
        integrate_joint_velocities(np.zeros((3, 7)), np.zeros(7), 0.1)
