"""A DINOv2 ViT encoder in Flax NNX, loadable from the official PyTorch ``state_dict``.

Architecture (facebookresearch/dinov2 ``DinoVisionTransformer``, inference path):
  images -> (x / 255 - ImageNet mean) / std -> patch embedding (a p x p, stride-p conv, done
  here as a linear map of flattened patches) -> [cls] + patches, plus learned position
  embeddings (bicubically interpolated from the checkpoint's grid to ours) -> register tokens
  (optional, inserted after cls, no position embedding) -> ``depth`` pre-norm blocks
  ``x += ls1 * attn(norm1(x)); x += ls2 * ffn(norm2(x))`` (LayerScale, MLP with exact GELU or
  SwiGLU) -> final LayerNorm (eps 1e-6). The encoder's output is the normed patch tokens.

Block parameters are stacked on a leading ``depth`` axis and applied with ``lax.scan``.

Checkpoint key layouts accepted by ``load_dinov2`` / ``canonical_state_dict``:
  * official (``torch.hub`` / ``dinov2_vit*14*_pretrain.pth``): ``patch_embed.proj.weight``
    [D, 3, p, p], ``cls_token`` [1, 1, D], ``pos_embed`` [1, 1 + M*M, D], ``mask_token`` [1, D],
    ``register_tokens`` [1, R, D] (``_reg`` models), ``blocks.{i}.norm1.{weight,bias}``,
    ``blocks.{i}.attn.qkv.{weight,bias}`` [3D, D], ``blocks.{i}.attn.proj.*``,
    ``blocks.{i}.ls1.gamma`` [D], ``blocks.{i}.norm2.*``, ``blocks.{i}.mlp.fc1.*`` /
    ``mlp.fc2.*`` (or SwiGLU ``mlp.w12.*`` / ``mlp.w3.*``), ``blocks.{i}.ls2.gamma``,
    ``norm.{weight,bias}``; training checkpoints' chunked ``blocks.{c}.{i}.`` keys are
    flattened, and ``module.`` / ``backbone.`` prefixes stripped;
  * Hugging Face ``Dinov2Model`` (``embeddings.*``, ``encoder.layer.{i}.*``, ``layernorm.*``,
    optionally under ``dinov2.``): converted to the official layout (q, k, v concatenated).

Position-embedding interpolation follows the official code: none when the grids match;
otherwise torch's bicubic (A = -0.75, align_corners=False, border-clamped) with
``scale_factor = (grid + interpolate_offset) / M`` (the official 0.1 offset for the plain
models; ``0`` gives the ``size=`` variant that Hugging Face's ``Dinov2Model`` uses), or, for the
register models (official hub and Hugging Face ``Dinov2WithRegistersModel``), torch's
antialiased bicubic with ``size=`` (``interpolate_antialias=True, interpolate_offset=0``, the
default when the checkpoint has ``register_tokens``). It runs once, in numpy, at load time.

``DinoV2Encoder`` fills the visual tokenizer's encoder contract (``images[V, h, w, 3]`` uint8 ->
``z[V, P, Dx]`` with P = (image_size / patch)^2, Dx = embed_dim); ``DinoV2Tokenizer`` pairs the
frozen encoder with a separately trained decoder to make a complete ``vision.VisualTokenizer``
(see docs/adapters.md).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, UInt8

from dreamsteer_jax.adapters.safetensors_io import load_safetensors
from dreamsteer_jax.models import ModelParams
from dreamsteer_jax.models.vision import VisionConfig, add_decoder_layers, check_images, decode_with

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# name -> (embed_dim, depth, num_heads, ffn, registers) of the released patch-14 backbones.
ARCHS: dict[str, tuple[int, int, int, str, int]] = {
    "vits14": (384, 12, 6, "mlp", 0),
    "vitb14": (768, 12, 12, "mlp", 0),
    "vitl14": (1024, 24, 16, "mlp", 0),
    "vitg14": (1536, 40, 24, "swiglu", 0),
    "vits14_reg": (384, 12, 6, "mlp", 4),
    "vitb14_reg": (768, 12, 12, "mlp", 4),
    "vitl14_reg": (1024, 24, 16, "mlp", 4),
    "vitg14_reg": (1536, 40, 24, "swiglu", 4),
}


# How the official hub builds the register models' position-embedding interpolation.
_REG_INTERP = dict(interpolate_offset=0.0, interpolate_antialias=True)


class StateDictError(ValueError):
    """A checkpoint that does not fit the architecture: the message names every missing,
    unexpected or mis-shaped key with the expected and actual shapes."""


class Frozen(nnx.Variable):
    """Pretrained weights carried (and checkpointed) but never trained: ``trainer.fit`` only
    differentiates ``nnx.Param`` variables."""


def swiglu_hidden(mlp_hidden: int) -> int:
    """The official SwiGLU width for an MLP width ``mlp_hidden`` (2/3 of it, rounded up to 8)."""
    return (int(mlp_hidden * 2 / 3) + 7) // 8 * 8


@dataclasses.dataclass(frozen=True)
class DinoV2Config:
    """Sizes of a DINOv2 ViT. ``pos_grid`` is the checkpoint's position-embedding grid M (37 for
    the released weights, trained at 518 px); ``image_size`` the resolution images are encoded
    at (must be a multiple of ``patch_size``); ``ffn_hidden`` is the MLP width (for SwiGLU the
    fused ``w12`` output is ``2 * ffn_hidden``)."""

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    patch_size: int = 14
    ffn_hidden: int = 1536
    ffn: Literal["mlp", "swiglu"] = "mlp"
    num_registers: int = 0
    layerscale: bool = True
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    pos_grid: int = 37
    image_size: int = 224
    interpolate_offset: float = 0.1  # official: 0.1 for the plain models, 0.0 for the _reg ones
    interpolate_antialias: bool = False  # official: True for the _reg models
    eps: float = 1e-6
    normalize: bool = True  # ImageNet mean/std on the [0, 1] pixels
    dtype: str = "float32"  # weights and activations (LayerNorm and softmax in float32)

    def __post_init__(self):
        for f in ("embed_dim", "depth", "num_heads", "patch_size", "ffn_hidden", "pos_grid", "image_size"):
            if not isinstance(getattr(self, f), int) or getattr(self, f) < 1:
                raise ValueError(f"DinoV2Config.{f}: expected an int >= 1, got {getattr(self, f)!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"DinoV2Config.num_heads: embed_dim={self.embed_dim} is not divisible by num_heads={self.num_heads}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"DinoV2Config.image_size: expected a multiple of patch_size={self.patch_size}, got {self.image_size}"
            )
        if self.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"DinoV2Config.ffn: expected 'mlp' or 'swiglu', got {self.ffn!r}")
        if self.num_registers < 0:
            raise ValueError(f"DinoV2Config.num_registers: expected >= 0, got {self.num_registers}")
        if self.dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"DinoV2Config.dtype: expected float32/bfloat16/float16, got {self.dtype!r}")

    @classmethod
    def named(cls, arch: str, **overrides) -> DinoV2Config:
        """A released architecture (``ARCHS``: vits14, vitb14, vitl14, vitg14, ``*_reg``)."""
        if arch not in ARCHS:
            raise KeyError(f"DinoV2Config.named: unknown arch {arch!r}; known: {sorted(ARCHS)}")
        d, depth, heads, ffn, reg = ARCHS[arch]
        hidden = swiglu_hidden(4 * d) if ffn == "swiglu" else 4 * d
        base = dict(embed_dim=d, depth=depth, num_heads=heads, ffn=ffn, ffn_hidden=hidden, num_registers=reg,
                    **(_REG_INTERP if reg else {}))
        return cls(**{**base, **overrides})

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid**2

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads


# ------------------------------------------------------------------------------ expected keys


def expected_shapes(cfg: DinoV2Config) -> dict[str, tuple[int, ...]]:
    """Official-layout key -> shape of the checkpoint ``cfg`` describes."""
    d, p, m = cfg.embed_dim, cfg.patch_size, cfg.pos_grid
    out: dict[str, tuple[int, ...]] = {
        "patch_embed.proj.weight": (d, 3, p, p),
        "patch_embed.proj.bias": (d,),
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1 + m * m, d),
        "mask_token": (1, d),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    if cfg.num_registers:
        out["register_tokens"] = (1, cfg.num_registers, d)
    h = cfg.ffn_hidden
    for i in range(cfg.depth):
        b = f"blocks.{i}."
        out[b + "norm1.weight"] = out[b + "norm1.bias"] = (d,)
        out[b + "attn.qkv.weight"] = (3 * d, d)
        if cfg.qkv_bias:
            out[b + "attn.qkv.bias"] = (3 * d,)
        out[b + "attn.proj.weight"] = (d, d)
        if cfg.proj_bias:
            out[b + "attn.proj.bias"] = (d,)
        out[b + "norm2.weight"] = out[b + "norm2.bias"] = (d,)
        if cfg.ffn == "mlp":
            out[b + "mlp.fc1.weight"], out[b + "mlp.fc2.weight"] = (h, d), (d, h)
            if cfg.ffn_bias:
                out[b + "mlp.fc1.bias"], out[b + "mlp.fc2.bias"] = (h,), (d,)
        else:
            out[b + "mlp.w12.weight"], out[b + "mlp.w3.weight"] = (2 * h, d), (d, h)
            if cfg.ffn_bias:
                out[b + "mlp.w12.bias"], out[b + "mlp.w3.bias"] = (2 * h,), (d,)
        if cfg.layerscale:
            out[b + "ls1.gamma"] = out[b + "ls2.gamma"] = (d,)
    return out


def check_state_dict(sd: Mapping[str, np.ndarray], cfg: DinoV2Config, strict: bool = True) -> None:
    """Raises ``StateDictError`` listing every missing key, every unexpected key (``strict``)
    and every shape mismatch (key, expected, actual); warns about unexpected keys otherwise."""
    want = expected_shapes(cfg)
    missing = [k for k in want if k not in sd]
    unexpected = sorted(k for k in sd if k not in want)
    bad = [(k, want[k], tuple(np.shape(sd[k]))) for k in want if k in sd and tuple(np.shape(sd[k])) != want[k]]
    lines = []
    if missing:
        lines.append(f"missing keys ({len(missing)}): " + ", ".join(f"{k} (expected shape {want[k]})" for k in missing[:20])
                     + (" ..." if len(missing) > 20 else ""))
    if unexpected and strict:
        lines.append(f"unexpected keys ({len(unexpected)}): " + ", ".join(
            f"{k} (shape {tuple(np.shape(sd[k]))})" for k in unexpected[:20]) + (" ..." if len(unexpected) > 20 else ""))
    for k, w, g in bad:
        lines.append(f"shape mismatch for {k}: expected {w}, got {g}")
    if lines:
        raise StateDictError("DINOv2 state_dict does not match " + _describe(cfg) + ":\n  " + "\n  ".join(lines))
    if unexpected:
        warnings.warn(f"DINOv2 state_dict: ignoring {len(unexpected)} unexpected keys: {unexpected[:10]}", stacklevel=3)


def _describe(cfg: DinoV2Config) -> str:
    return (f"DinoV2Config(embed_dim={cfg.embed_dim}, depth={cfg.depth}, patch_size={cfg.patch_size}, "
            f"ffn={cfg.ffn}/{cfg.ffn_hidden}, registers={cfg.num_registers}, pos_grid={cfg.pos_grid})")


# ------------------------------------------------------------------------- key-layout handling

_HF_BLOCK = {
    "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias",
    "attention.output.dense.weight": "attn.proj.weight", "attention.output.dense.bias": "attn.proj.bias",
    "layer_scale1.lambda1": "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
    "mlp.weights_in.weight": "mlp.w12.weight", "mlp.weights_in.bias": "mlp.w12.bias",
    "mlp.weights_out.weight": "mlp.w3.weight", "mlp.weights_out.bias": "mlp.w3.bias",
}
_HF_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.register_tokens": "register_tokens",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def _from_hf(sd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Hugging Face ``Dinov2Model`` keys -> official keys (unknown keys pass through unchanged,
    so that the strict check reports them)."""
    out: dict[str, np.ndarray] = {}
    qkv: dict[tuple[int, str], dict[str, np.ndarray]] = {}
    for k, v in sd.items():
        if k in _HF_TOP:
            out[_HF_TOP[k]] = v
            continue
        m = re.fullmatch(r"encoder\.layer\.(\d+)\.(.+)", k)
        if m is None:
            out[k] = v
            continue
        i, rest = int(m.group(1)), m.group(2)
        a = re.fullmatch(r"attention\.attention\.(query|key|value)\.(weight|bias)", rest)
        if a is not None:
            qkv.setdefault((i, a.group(2)), {})[a.group(1)] = v
        elif rest in _HF_BLOCK:
            out[f"blocks.{i}.{_HF_BLOCK[rest]}"] = v
        else:
            out[k] = v
    for (i, kind), parts in qkv.items():
        absent = [p for p in ("query", "key", "value") if p not in parts]
        if absent:
            raise StateDictError(
                f"Hugging Face DINOv2 state_dict: layer {i} attention {kind}: missing "
                + ", ".join(f"encoder.layer.{i}.attention.attention.{p}.{kind}" for p in absent)
            )
        out[f"blocks.{i}.attn.qkv.{kind}"] = np.concatenate([parts["query"], parts["key"], parts["value"]], axis=0)
    return out


def canonical_state_dict(sd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Any accepted layout -> official keys with numpy values (see the module docstring)."""
    sd = {str(k): _to_numpy(v) for k, v in sd.items()}
    for prefix in ("module.", "backbone.", "teacher.backbone.", "model.", "dinov2."):
        if sd and all(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items()}
    if any(k.startswith("dinov2.") for k in sd):  # e.g. Dinov2ForImageClassification: backbone + classifier
        sd = {(k[len("dinov2."):] if k.startswith("dinov2.") else k): v for k, v in sd.items()}
    if any(k.startswith(("embeddings.", "encoder.layer.")) for k in sd):
        sd = _from_hf(sd)
    # chunked training checkpoints: blocks.{chunk}.{index}.rest -> blocks.{index}.rest
    if any(re.match(r"blocks\.\d+\.\d+\.", k) for k in sd):
        sd = {re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k): v for k, v in sd.items()}
    return sd


def _to_numpy(v) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    if hasattr(v, "detach"):  # a torch tensor
        v = v.detach().cpu()
        if str(v.dtype) in ("torch.bfloat16", "torch.float16"):
            v = v.float()
        return v.numpy()
    return np.asarray(v)


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a checkpoint file: ``.safetensors`` (own parser), ``.npz``, or ``.pth``/``.pt``/``.bin``
    (``torch.load``, which needs torch; a checkpoint dict holding ``model``/``state_dict``/
    ``teacher`` is unwrapped)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"DINOv2 checkpoint: no file at {str(path)!r}")
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        return dict(load_safetensors(path))
    if suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    if suffix in (".pth", ".pt", ".bin", ".ckpt"):
        try:
            import torch
        except ImportError as err:
            raise ImportError(
                f"DINOv2 checkpoint {str(path)!r}: reading {suffix} files needs PyTorch, which is not installed. "
                "Install it (pip install torch) or convert the file to .safetensors once elsewhere "
                "(safetensors.torch.save_file(torch.load(path), 'dinov2.safetensors'))."
            ) from err
        obj = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("model", "state_dict", "teacher"):
            if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
        if not isinstance(obj, Mapping):
            raise StateDictError(f"DINOv2 checkpoint {str(path)!r}: expected a state_dict mapping, got {type(obj).__name__}")
        return {k: _to_numpy(v) for k, v in obj.items()}
    raise ValueError(f"DINOv2 checkpoint {str(path)!r}: unknown suffix {suffix!r}; expected .safetensors, .npz, .pth, .pt or .bin")


def infer_config(sd: Mapping[str, np.ndarray], **overrides) -> DinoV2Config:
    """The architecture of an official-layout state_dict. ``num_heads`` cannot be read from the
    weights: it defaults to embed_dim // 64 (true of every released model); pass it otherwise.
    ``overrides`` (image_size, interpolate_offset, dtype, ...) win over inferred values."""
    if "patch_embed.proj.weight" not in sd:
        raise StateDictError(
            "DINOv2 state_dict: missing key patch_embed.proj.weight (expected shape (D, 3, p, p)); "
            f"got keys like {sorted(sd)[:8]}"
        )
    w = np.shape(sd["patch_embed.proj.weight"])
    if len(w) != 4 or w[1] != 3 or w[2] != w[3]:
        raise StateDictError(f"shape mismatch for patch_embed.proj.weight: expected (D, 3, p, p), got {tuple(w)}")
    d, p = int(w[0]), int(w[2])
    depth = len({int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))})
    inferred: dict = dict(embed_dim=d, patch_size=p, depth=max(depth, 1), num_heads=max(d // 64, 1))
    if "pos_embed" in sd:
        n = int(np.shape(sd["pos_embed"])[-2]) - 1
        m = math.isqrt(n)
        if m * m != n:
            raise StateDictError(f"pos_embed: expected 1 + M*M positions (a square grid), got {n + 1}")
        inferred["pos_grid"] = m
    if "register_tokens" in sd:
        inferred["num_registers"] = int(np.shape(sd["register_tokens"])[-2])
        inferred.update(_REG_INTERP)
    if "blocks.0.mlp.w12.weight" in sd:
        inferred["ffn"] = "swiglu"
        inferred["ffn_hidden"] = int(np.shape(sd["blocks.0.mlp.w12.weight"])[0]) // 2
        inferred["ffn_bias"] = "blocks.0.mlp.w12.bias" in sd
    elif "blocks.0.mlp.fc1.weight" in sd:
        inferred["ffn_hidden"] = int(np.shape(sd["blocks.0.mlp.fc1.weight"])[0])
        inferred["ffn_bias"] = "blocks.0.mlp.fc1.bias" in sd
    inferred["layerscale"] = "blocks.0.ls1.gamma" in sd
    inferred["qkv_bias"] = "blocks.0.attn.qkv.bias" in sd
    inferred["proj_bias"] = "blocks.0.attn.proj.bias" in sd
    if "num_heads" not in overrides and d not in {a[0] for a in ARCHS.values()}:
        warnings.warn(f"DINOv2 state_dict: embed_dim={d} is not a released size and num_heads is not stored in "
                      f"the weights; assuming num_heads={inferred['num_heads']} (pass num_heads=...)", stacklevel=3)
    return DinoV2Config(**{**inferred, **overrides})


# ------------------------------------------------------------------ position-embedding resize


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
    """The cubic convolution kernel (Keys) with parameter ``a`` (torch uses -0.75)."""
    x = np.abs(x)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


def bicubic_matrix(n_in: int, n_out: int, coord_scale: float, a: float = -0.75) -> np.ndarray:
    """[n_out, n_in] weights of 1-D bicubic resampling as torch computes it with
    align_corners=False: source coordinate ``(i + 0.5) * coord_scale - 0.5``, four taps,
    out-of-range taps clamped to the border."""
    w = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        src = (i + 0.5) * coord_scale - 0.5
        i0 = math.floor(src)
        t = src - i0
        for k in range(-1, 3):
            w[i, min(max(i0 + k, 0), n_in - 1)] += _cubic(np.asarray(k - t), a)
    return w


def antialias_bicubic_matrix(n_in: int, n_out: int, coord_scale: float, a: float = -0.5) -> np.ndarray:
    """[n_out, n_in] weights of torch's ``antialias=True`` bicubic resampling: the cubic kernel
    (A = -0.5) widened by ``coord_scale`` when downsampling, taps clipped to the input and the
    weights renormalised (PIL-style)."""
    support = 2.0 * coord_scale if coord_scale >= 1.0 else 2.0
    inv = 1.0 / coord_scale if coord_scale >= 1.0 else 1.0
    w = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        center = coord_scale * (i + 0.5)
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), n_in)
        taps = _cubic((np.arange(lo, hi) - center + 0.5) * inv, a)
        total = taps.sum()
        w[i, lo:hi] = taps / total if total != 0 else taps
    return w


def interpolate_pos_embed(pos_embed: np.ndarray, grid: int, offset: float = 0.1, antialias: bool = False) -> np.ndarray:
    """[1, 1 + M*M, D] (or [1 + M*M, D]) -> [1 + grid*grid, D]: the cls entry kept, the M x M
    patch grid resampled bicubically as the official DINOv2 code does with torch
    (``scale_factor = (grid + offset) / M``; ``offset=0``: ``size=(grid, grid)``;
    ``antialias``: torch's antialiased bicubic, which the register models use). Identity when
    grid == M."""
    pos = np.asarray(pos_embed, np.float32)
    pos = pos.reshape(-1, pos.shape[-1])
    n, d = pos.shape[0] - 1, pos.shape[1]
    m = math.isqrt(n)
    if m * m != n:
        raise ValueError(f"pos_embed: expected 1 + M*M positions, got {n + 1}")
    if grid == m:
        return pos
    coord_scale = m / (grid + offset) if offset else m / grid
    wm = (antialias_bicubic_matrix if antialias else bicubic_matrix)(m, grid, coord_scale)
    patches = pos[1:].reshape(m, m, d).astype(np.float64)
    out = np.einsum("ai,ijd,bj->abd", wm, patches, wm).reshape(grid * grid, d)
    return np.concatenate([pos[:1], out.astype(np.float32)], axis=0)


# ------------------------------------------------------------------------------------ model


def _layer_norm(x, scale, bias, eps):
    x32 = x.astype(jnp.float32)
    mu = x32.mean(-1, keepdims=True)
    var = jnp.square(x32 - mu).mean(-1, keepdims=True)
    y = (x32 - mu) * jax.lax.rsqrt(var + eps) * scale.astype(jnp.float32) + bias.astype(jnp.float32)
    return y.astype(x.dtype)


class DinoV2(nnx.Module):
    """The DINOv2 ViT (single image; vmap outside). ``trainable=False`` stores the weights as
    ``Frozen`` variables (never trained by ``trainer.fit``); ``True`` as ``nnx.Param``.

    Parameters (numpy layout after ``load_state_dict``): ``patch_w`` [p*p*3, D] (rows in
    (ky, kx, channel) order), ``pos_embed`` [1 + grid^2, D] at the *encoding* grid, stacked
    block weights ``blocks[name]`` [depth, ...] with input-major matrices (x @ W).
    """

    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs, trainable: bool = False):
        self.cfg = cfg
        var = nnx.Param if trainable else Frozen
        dt = jnp.dtype(cfg.dtype)
        d, p, L = cfg.embed_dim, cfg.patch_size, cfg.depth
        h = cfg.ffn_hidden
        init = lambda shape, std=0.02: var((std * jax.random.normal(rngs.params(), shape)).astype(dt))
        self.patch_w = init((p * p * 3, d))
        self.patch_b = var(jnp.zeros((d,), dt))
        self.cls_token = init((d,), 1e-6)
        # absent without registers (orbax refuses zero-size arrays)
        self.register_tokens = var(jnp.zeros((cfg.num_registers, d), dt)) if cfg.num_registers else None
        self.mask_token = var(jnp.zeros((d,), dt))
        self.pos_embed = init((1 + cfg.num_patches, d))
        ffn_in, ffn_out = (h, h) if cfg.ffn == "mlp" else (2 * h, h)
        shapes = {
            "norm1_scale": (L, d), "norm1_bias": (L, d), "qkv_w": (L, d, 3 * d), "qkv_b": (L, 3 * d),
            "proj_w": (L, d, d), "proj_b": (L, d), "ls1": (L, d), "norm2_scale": (L, d), "norm2_bias": (L, d),
            "fc1_w": (L, d, ffn_in), "fc1_b": (L, ffn_in), "fc2_w": (L, ffn_out, d), "fc2_b": (L, d), "ls2": (L, d),
        }
        blocks = {}
        for name, shape in shapes.items():
            if name.endswith(("_w",)):
                blocks[name] = init(shape)
            elif name.startswith(("norm", "ls")) and not name.endswith("bias"):
                blocks[name] = var(jnp.ones(shape, dt))
            else:
                blocks[name] = var(jnp.zeros(shape, dt))
        self.blocks = nnx.Dict(blocks)
        self.norm_scale = var(jnp.ones((d,), dt))
        self.norm_bias = var(jnp.zeros((d,), dt))

    # ----- loading ---------------------------------------------------------------------------
    def load_state_dict(self, sd: Mapping[str, np.ndarray], strict: bool = True) -> DinoV2:
        """Fills the weights from an official-layout state_dict (see ``canonical_state_dict``);
        raises ``StateDictError`` naming missing/unexpected/mis-shaped keys. Returns self."""
        cfg = self.cfg
        sd = canonical_state_dict(sd)
        check_state_dict(sd, cfg, strict=strict)
        dt = jnp.dtype(cfg.dtype)
        f32 = lambda k: np.asarray(sd[k], np.float32)

        def put(var: nnx.Variable, x: np.ndarray) -> None:
            if tuple(var.shape) != tuple(x.shape):  # guarded by check_state_dict; a bug if reached
                raise AssertionError(f"DinoV2.load_state_dict: internal shape {var.shape} != {x.shape}")
            var.set_value(jnp.asarray(x, dt))

        w = f32("patch_embed.proj.weight")  # [D, 3, p, p] -> [(ky, kx, c), D]
        put(self.patch_w, w.transpose(2, 3, 1, 0).reshape(-1, cfg.embed_dim))
        put(self.patch_b, f32("patch_embed.proj.bias"))
        put(self.cls_token, f32("cls_token").reshape(-1))
        put(self.mask_token, f32("mask_token").reshape(-1))
        if cfg.num_registers:
            put(self.register_tokens, f32("register_tokens").reshape(cfg.num_registers, -1))
        put(self.pos_embed, interpolate_pos_embed(f32("pos_embed"), cfg.grid, cfg.interpolate_offset,
                                                  cfg.interpolate_antialias))
        put(self.norm_scale, f32("norm.weight"))
        put(self.norm_bias, f32("norm.bias"))

        def stack(fmt, transpose=False, default=None):
            arrs = []
            for i in range(cfg.depth):
                k = fmt.format(i)
                if k in sd:
                    a = f32(k)
                    arrs.append(a.T if transpose else a)
                else:
                    arrs.append(default)
            return np.stack(arrs)

        ffn1, ffn2 = ("fc1", "fc2") if cfg.ffn == "mlp" else ("w12", "w3")
        d = cfg.embed_dim
        ones, zeros = np.ones((d,), np.float32), np.zeros((d,), np.float32)
        b = self.blocks
        put(b["norm1_scale"], stack("blocks.{}.norm1.weight"))
        put(b["norm1_bias"], stack("blocks.{}.norm1.bias"))
        put(b["qkv_w"], stack("blocks.{}.attn.qkv.weight", True))
        put(b["qkv_b"], stack("blocks.{}.attn.qkv.bias", default=np.zeros((3 * d,), np.float32)))
        put(b["proj_w"], stack("blocks.{}.attn.proj.weight", True))
        put(b["proj_b"], stack("blocks.{}.attn.proj.bias", default=zeros))
        put(b["ls1"], stack("blocks.{}.ls1.gamma", default=ones))
        put(b["norm2_scale"], stack("blocks.{}.norm2.weight"))
        put(b["norm2_bias"], stack("blocks.{}.norm2.bias"))
        put(b["fc1_w"], stack(f"blocks.{{}}.mlp.{ffn1}.weight", True))
        put(b["fc1_b"], stack(f"blocks.{{}}.mlp.{ffn1}.bias", default=np.zeros(b["fc1_b"].shape[1:], np.float32)))
        put(b["fc2_w"], stack(f"blocks.{{}}.mlp.{ffn2}.weight", True))
        put(b["fc2_b"], stack(f"blocks.{{}}.mlp.{ffn2}.bias", default=zeros))
        put(b["ls2"], stack("blocks.{}.ls2.gamma", default=ones))
        return self

    # ----- forward ---------------------------------------------------------------------------
    def preprocess(self, image: UInt8[Array, "s s 3"]) -> Float[Array, "s s 3"]:
        x = image.astype(jnp.float32) / 255.0
        if self.cfg.normalize:
            x = (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        return x

    def _block(self, x, p):
        cfg = self.cfg
        n, d, nh, dh = x.shape[0], cfg.embed_dim, cfg.num_heads, cfg.head_dim
        h = _layer_norm(x, p["norm1_scale"], p["norm1_bias"], cfg.eps)
        qkv = (h @ p["qkv_w"] + p["qkv_b"]).reshape(n, 3, nh, dh)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        logits = jnp.einsum("qhd,khd->hqk", q, k).astype(jnp.float32) * (dh**-0.5)
        attn = jax.nn.softmax(logits, axis=-1).astype(x.dtype)
        o = jnp.einsum("hqk,khd->qhd", attn, v).reshape(n, d)
        x = x + p["ls1"] * (o @ p["proj_w"] + p["proj_b"])
        h = _layer_norm(x, p["norm2_scale"], p["norm2_bias"], cfg.eps)
        u = h @ p["fc1_w"] + p["fc1_b"]
        if cfg.ffn == "mlp":
            u = jax.nn.gelu(u, approximate=False)
        else:
            u1, u2 = jnp.split(u, 2, axis=-1)
            u = jax.nn.silu(u1) * u2
        return x + p["ls2"] * (u @ p["fc2_w"] + p["fc2_b"])

    def features(self, image: Float[Array, "s s 3"]) -> dict[str, jax.Array]:
        """One preprocessed image [image_size, image_size, 3] -> ``cls`` [D], ``registers`` [R, D],
        ``patches`` [P, D] (all after the final norm) and ``prenorm`` [1 + R + P, D]."""
        cfg = self.cfg
        s, p, g = cfg.image_size, cfg.patch_size, cfg.grid
        if image.shape != (s, s, 3):
            raise ValueError(f"DinoV2.features: expected a ({s}, {s}, 3) image, got {image.shape}")
        dt = jnp.dtype(cfg.dtype)
        patches = image.reshape(g, p, g, p, 3).transpose(0, 2, 1, 3, 4).reshape(g * g, p * p * 3).astype(dt)
        tok = patches @ self.patch_w[...] + self.patch_b[...]
        x = jnp.concatenate([self.cls_token[...][None], tok], axis=0) + self.pos_embed[...]
        if cfg.num_registers:
            x = jnp.concatenate([x[:1], self.register_tokens[...], x[1:]], axis=0)
        params = {k: v[...] for k, v in self.blocks.items()}
        x = jax.lax.scan(lambda h, pl: (self._block(h, pl), None), x, params)[0]
        y = _layer_norm(x, self.norm_scale[...], self.norm_bias[...], cfg.eps)
        r = cfg.num_registers
        return {"cls": y[0], "registers": y[1 : 1 + r], "patches": y[1 + r :], "prenorm": x}

    def __call__(self, image: UInt8[Array, "s s 3"]) -> Float[Array, "P D"]:
        """One uint8 image at ``cfg.image_size`` -> normed patch tokens [P, D] (float32)."""
        return self.features(self.preprocess(image))["patches"].astype(jnp.float32)


def load_dinov2(
    source: str | os.PathLike | Mapping[str, np.ndarray],
    *,
    cfg: DinoV2Config | None = None,
    image_size: int = 224,
    num_heads: int | None = None,
    strict: bool = True,
    trainable: bool = False,
    **overrides,
) -> DinoV2:
    """A ``DinoV2`` filled from a checkpoint file or state_dict.

    ``cfg=None`` infers the architecture from the weights (``infer_config``; ``num_heads`` defaults
    to embed_dim // 64); an explicit ``cfg`` is checked against them instead. ``image_size`` is the
    resolution images are encoded at (the position embeddings are interpolated to it).
    """
    sd = read_state_dict(source) if isinstance(source, (str, os.PathLike)) else source
    sd = canonical_state_dict(sd)
    if cfg is None:
        extra = dict(overrides, image_size=image_size)
        if num_heads is not None:
            extra["num_heads"] = num_heads
        cfg = infer_config(sd, **extra)
    model = nnx.eval_shape(lambda: DinoV2(cfg, rngs=nnx.Rngs(0), trainable=trainable))
    model = _materialize(model)
    return model.load_state_dict(sd, strict=strict)


def _materialize(model: nnx.Module) -> nnx.Module:
    """Replaces abstract (eval_shape) arrays by zeros: avoids random init of large weights (and
    one small compilation per shape: host zeros are transferred, not computed)."""
    graphdef, state = nnx.split(model)
    state = jax.tree.map(lambda x: jnp.asarray(np.zeros(x.shape, x.dtype)), state)
    return nnx.merge(graphdef, state)


# ------------------------------------------------------------------ the tokenizer contract


class DinoV2Encoder(nnx.Module):
    """Fills the visual tokenizer's encoder contract: ``images[V, h, w, 3]`` uint8 -> z[V, P, Dx].

    ``input_size`` (h = w of the images the rest of the system uses, e.g. the env's 64) may
    differ from ``dino.cfg.image_size`` (e.g. 224): images are then bilinearly resized first.
    P = (dino.cfg.image_size / patch)^2, Dx = embed_dim. Outputs carry no gradient.
    """

    def __init__(self, dino: DinoV2, input_size: int, num_views: int = 3):
        self.dino = dino
        self.input_size = input_size
        self.num_views = num_views

    @property
    def num_patches(self) -> int:
        return self.dino.cfg.num_patches

    @property
    def latent_dim(self) -> int:
        return self.dino.cfg.embed_dim

    def vision_config(self, **decoder) -> VisionConfig:
        """The ``VisionConfig`` (image_size, patch, latent_dim) a decoder and a world model need to
        work with these latents; ``decoder`` sets its width/stem_width/blocks."""
        g = self.dino.cfg.grid
        if self.input_size % g:
            raise ValueError(
                f"DinoV2Encoder: input_size={self.input_size} is not a multiple of the DINOv2 grid {g} "
                "(a decoder emits input_size / grid pixels per latent)"
            )
        return VisionConfig(image_size=self.input_size, patch=self.input_size // g, num_views=self.num_views,
                            latent_dim=self.latent_dim, **decoder)

    def __call__(self, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]:
        v, s = self.num_views, self.input_size
        if getattr(images, "shape", None) != (v, s, s, 3):
            raise ValueError(f"images: expected shape ({v}, {s}, {s}, 3), got {getattr(images, 'shape', None)}")
        if images.dtype != jnp.uint8:
            raise TypeError(f"images: expected dtype uint8, got {images.dtype}")
        size = self.dino.cfg.image_size

        def one(img):
            x = self.dino.preprocess(img)
            if s != size:
                x = jax.image.resize(x, (size, size, 3), method="bilinear")
            return self.dino.features(x)["patches"].astype(jnp.float32)

        return jax.lax.stop_gradient(jax.vmap(one)(images))


class ConvDecoder(nnx.Module):
    """Latents z[V, P, Dx] -> RGB [V, h, w, 3] in [0, 1]: the ``ConvTokenizerNet`` decoder design
    (linear Dx -> width, residual 3x3 conv blocks on the patch grid, per-patch depth-to-space,
    two 3x3 convs, sigmoid), for latents that come from another encoder."""

    def __init__(self, cfg: VisionConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        add_decoder_layers(self, cfg, rngs)

    def __call__(self, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
        return decode_with(self, z)


def init_jitted(make, rng: jax.Array) -> nnx.Module:
    """``make(rngs)`` built by one compiled program (eager NNX initialisation compiles one tiny
    program per parameter shape, which dominates CPU start-up)."""
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: make(nnx.Rngs(0))))
    state = jax.jit(lambda key: nnx.split(make(nnx.Rngs(key)))[1])(rng)
    return nnx.merge(graphdef, state)


class DinoV2TokenizerNet(nnx.Module):
    """Frozen DINOv2 encoder + a trainable ``ConvDecoder``. ``__call__`` = decode(encode(x)), so
    ``train.tokenizer_train.recon_loss`` with ``trainer.fit`` trains the decoder alone (the
    encoder's weights are ``Frozen`` variables and its output is under ``stop_gradient``)."""

    def __init__(self, encoder: DinoV2Encoder, width: int = 128, stem_width: int = 32, blocks: int = 2,
                 *, rng: jax.Array | int = 0):
        self.encoder = encoder
        self.cfg = encoder.vision_config(width=width, stem_width=stem_width, blocks=blocks)
        rng = jax.random.key(rng) if isinstance(rng, int) else rng
        self.decoder = init_jitted(lambda r: ConvDecoder(self.cfg, rngs=r), rng)

    def encode(self, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]:
        check_images(images, self.cfg)
        return self.encoder(images)

    def decode(self, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
        return self.decoder(z)

    def __call__(self, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V h w 3"]:
        return self.decode(self.encode(images))


@dataclasses.dataclass(frozen=True)
class DinoV2Tokenizer:
    """``vision.VisualTokenizer`` over a ``DinoV2TokenizerNet``; ``params`` is its ``ModelParams``
    (``ModelParams.of(net)``), exactly as for ``ConvTokenizer``."""

    cfg: VisionConfig

    @staticmethod
    def params_of(net: DinoV2TokenizerNet) -> ModelParams:
        return ModelParams.of(net)

    def encode(self, params: ModelParams, images: UInt8[Array, "V h w 3"]) -> Float[Array, "V P Dx"]:
        return params.merge().encode(images)

    def decode(self, params: ModelParams, z: Float[Array, "V P Dx"]) -> Float[Array, "V h w 3"]:
        return params.merge().decode(z)


__all__ = [
    "ARCHS",
    "ConvDecoder",
    "DinoV2",
    "DinoV2Config",
    "DinoV2Encoder",
    "DinoV2Tokenizer",
    "DinoV2TokenizerNet",
    "Frozen",
    "StateDictError",
    "antialias_bicubic_matrix",
    "bicubic_matrix",
    "canonical_state_dict",
    "check_state_dict",
    "expected_shapes",
    "infer_config",
    "init_jitted",
    "interpolate_pos_embed",
    "load_dinov2",
    "read_state_dict",
]
