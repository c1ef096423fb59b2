"""A PyTorch port of ``dreamsteer_jax.models.world_model`` for the speed comparison (benchmarks only;
PyTorch is not a dependency of the package).

Same architecture, same parameters (``weights_from_params`` converts our NNX state), same rollout
algorithm as ``WorldModel.rollout_candidates``: the control stream of every candidate over all frames
in one pass (per layer: cross-attention keys/values), then H visual-only steps batched over the
candidates, each layer's temporal keys/values in a preallocated token-major ring
[C, N, S, heads, Dh] written in place (``index_copy_``); Q/K/V of each self-attention as one
matmul (as in JAX). Spatial, temporal and cross attention use
``F.scaled_dot_product_attention``; ``compile=True`` wraps the control stream and the step in
``torch.compile``.

Numerics mirror the JAX model: activations in the parameters' dtype (bf16 matmul inputs; cuBLAS
accumulates in fp32), LayerNorm/RMSNorm in fp32 (eps 1e-6, Flax's default), tanh-approximate GELU
(``jax.nn.gelu``'s default), RoPE in fp32 (first half / second half of each head rotated together;
2-D over (row, col) for spatial, 1-D over absolute time for temporal attention), softmax in fp32
inside SDPA. The control tokenizer runs in fp32 (its inputs are fp32), as in JAX.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F


def weights_from_params(params) -> dict[str, np.ndarray]:
    """Flat {"blocks.spatial.heads.q.kernel": float32 array, ...} of a world model's ``ModelParams``
    (stacked layers keep their leading layer axis)."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    flat: dict[str, np.ndarray] = {}

    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                flat[f"{prefix}{k}"] = np.asarray(jax.device_get(jnp.asarray(v, jnp.float32)))

    walk(nnx.to_pure_dict(params.state), "")
    return flat


def _layer_norm(x, p, eps=1e-6):
    return F.layer_norm(x.float(), (x.shape[-1],), p["scale"].float(), p["bias"].float(), eps).to(x.dtype)


def _rms_norm(x, scale, eps=1e-6):
    xf = x.float()
    return (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps) * scale.float()).to(x.dtype)


def _gelu(x):
    return F.gelu(x, approximate="tanh")


def _rope_angles(pos: torch.Tensor, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin [L, head_dim / 2] for positions pos [L, n] (n position axes)."""
    n = pos.shape[-1]
    d_axis = head_dim // n
    inv = base ** (-torch.arange(0, d_axis, 2, dtype=torch.float32, device=pos.device) / d_axis)
    ang = (pos.float()[:, :, None] * inv).reshape(pos.shape[0], head_dim // 2)
    return torch.cos(ang), torch.sin(ang)


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [..., Dh] with cos/sin broadcastable to [..., Dh / 2]."""
    x1, x2 = x.float().chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).to(x.dtype)


def _sdpa(q, k, v, mask=None):
    """q [B, T, H, Dh], k/v [B, S, H, Dh], mask bool broadcastable to [B, H, T, S] -> [B, T, H, Dh]."""
    o = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=mask)
    return o.transpose(1, 2)


class TorchWorldModel(torch.nn.Module):
    """Inference-only port. ``cfg``: the JAX ``WorldModelConfig``; ``weights``: ``weights_from_params``."""

    def __init__(self, cfg, weights: dict[str, np.ndarray], device: str = "cpu", dtype=torch.bfloat16,
                 compile: bool = False, compile_mode: str | None = None):
        super().__init__()
        from dreamsteer_jax.models.tokenizers import get_embodiment

        self.cfg = cfg
        self.emb = get_embodiment(cfg.embodiment)
        self.dtype, self.device = dtype, torch.device(device)
        self.h, self.dh, self.d = cfg.heads, cfg.head_dim, cfg.d_model
        self.n = cfg.num_tokens
        self.a = self.emb.num_tokens

        def t(a, dt=dtype):
            return torch.as_tensor(np.array(a, copy=True), device=self.device).to(dt)

        def lin(prefix, layer=None, dt=dtype):
            k = weights[f"{prefix}.kernel"] if layer is None else weights[f"{prefix}.kernel"][layer]
            p = {"w": t(np.asarray(k).T, dt)}  # torch layout [out, in]
            if f"{prefix}.bias" in weights:
                b = weights[f"{prefix}.bias"]
                p["b"] = t(b if layer is None else b[layer], dt)
            return p

        def norm(prefix, layer):
            return {"scale": t(weights[f"{prefix}.scale"][layer]), "bias": t(weights[f"{prefix}.bias"][layer])}

        def heads(prefix, layer):
            out = {x: lin(f"{prefix}.{x}", layer) for x in ("q", "k", "v", "o")}
            out["q_norm"] = t(weights[f"{prefix}.q_norm.scale"][layer])
            out["k_norm"] = t(weights[f"{prefix}.k_norm.scale"][layer])
            # one [3D, D] Q/K/V projection for self-attention, as the JAX fast path does
            out["qkv"] = {"w": torch.cat([out["q"]["w"], out["k"]["w"], out["v"]["w"]], dim=0).contiguous()}
            return out

        self.layers: list[dict[str, Any]] = []
        for i in range(cfg.layers):
            b = "blocks"
            self.layers.append({
                "n_spatial": norm(f"{b}.n_spatial", i), "spatial": heads(f"{b}.spatial.heads", i),
                "n_temporal": norm(f"{b}.n_temporal", i), "temporal": heads(f"{b}.temporal.heads", i),
                "n_ctl": norm(f"{b}.n_ctl", i), "ctl_temporal": heads(f"{b}.ctl_temporal.heads", i),
                "n_ctl_mlp": norm(f"{b}.n_ctl_mlp", i),
                "ctl_mlp": {"fc1": lin(f"{b}.ctl_mlp.fc1", i), "fc2": lin(f"{b}.ctl_mlp.fc2", i)},
                "n_cross_q": norm(f"{b}.n_cross_q", i), "n_cross_kv": norm(f"{b}.n_cross_kv", i),
                "cross": heads(f"{b}.cross.heads", i),
                "n_mlp": norm(f"{b}.n_mlp", i), "mlp": {"fc1": lin(f"{b}.mlp.fc1", i), "fc2": lin(f"{b}.mlp.fc2", i)},
            })
        f32 = torch.float32
        self.tok = {c.name: {"fc1": lin(f"tokenizer.mlps.{c.name}.fc1", dt=f32), "fc2": lin(f"tokenizer.mlps.{c.name}.fc2", dt=f32)}
                    for c in self.emb.components}
        self.vis_in, self.ctl_in, self.out_proj = lin("vis_in"), lin("ctl_in"), lin("out_proj")
        self.out_norm = {"scale": t(weights["out_norm.scale"]), "bias": t(weights["out_norm.bias"])}
        self.view_embed, self.ctl_embed = t(weights["view_embed"]), t(weights["ctl_embed"])
        self.patch_embed = t(weights["patch_embed"]) if cfg.patch_embed else None
        r, c = np.meshgrid(np.arange(cfg.grid), np.arange(cfg.grid), indexing="ij")
        pos2d = np.tile(np.stack([r.ravel(), c.ravel()], -1), (cfg.num_views, 1)).astype(np.float32)
        self.cos2d, self.sin2d = _rope_angles(torch.as_tensor(pos2d, device=self.device), self.dh, cfg.rope_base)
        self._control_fn, self._step_fn = self._control_stream, self._step
        if compile:
            self._control_fn = torch.compile(self._control_stream, mode=compile_mode, dynamic=False)
            self._step_fn = torch.compile(self._step, mode=compile_mode, dynamic=False)

    # ------------------------------------------------------------------ pieces

    @staticmethod
    def _linear(x, p):
        return F.linear(x, p["w"], p.get("b"))

    def _split(self, x):
        return x.reshape(*x.shape[:-1], self.h, self.dh)

    def _qkv(self, x, p):
        q, k, v = (self._split(a) for a in self._linear(x, p["qkv"]).chunk(3, dim=-1))
        return _rms_norm(q, p["q_norm"]), _rms_norm(k, p["k_norm"]), v

    def _out(self, o, p):
        return self._linear(o.reshape(*o.shape[:-2], self.d), p["o"])

    def _mlp(self, x, p):
        return self._linear(_gelu(self._linear(x, p["fc1"])), p["fc2"])

    def _embed_controls(self, ctl: dict[str, torch.Tensor]) -> torch.Tensor:
        """fields [C, T, w] (float32) -> control tokens [C, T, A, D]."""
        toks = []
        for comp in self.emb.components:
            x = torch.cat([ctl[f][..., a:b] for f, a, b in comp.sources], dim=-1).float()
            x = (x - torch.tensor(comp.mean, device=x.device)) / torch.tensor(comp.std, device=x.device)
            p = self.tok[comp.name]
            y = self._linear(_gelu(self._linear(x, p["fc1"])), p["fc2"])
            toks.append(y.reshape(*x.shape[:-1], comp.num_tokens, self.cfg.control_dim))
        c = torch.cat(toks, dim=-2).to(self.dtype)
        return self._linear(c, self.ctl_in) + self.ctl_embed

    def _control_stream(self, ctl: dict[str, torch.Tensor]):
        """Cross-attention keys/values of every layer: lists of [C, T, A, heads, Dh]."""
        c = self._embed_controls(ctl)
        n_c, n_t, a = c.shape[:3]
        t_pos = torch.arange(n_t, device=c.device)
        band = (t_pos[None, :] <= t_pos[:, None]) & (t_pos[None, :] > t_pos[:, None] - self.cfg.context)
        mask = band.repeat_interleave(a, 0).repeat_interleave(a, 1)  # (time, token) pairs
        cos, sin = _rope_angles(t_pos[:, None], self.dh, self.cfg.rope_base)
        cos, sin = cos[:, None, None, :], sin[:, None, None, :]  # [T, 1, 1, Dh/2]
        ks, vs = [], []
        for p in self.layers:
            q, k, v = self._qkv(_layer_norm(c, p["n_ctl"]), p["ctl_temporal"])
            q, k = _rotate(q, cos, sin), _rotate(k, cos, sin)
            flat = lambda x: x.reshape(n_c, n_t * a, self.h, self.dh)  # noqa: E731
            o = _sdpa(flat(q), flat(k), flat(v), mask).reshape(q.shape)
            c = c + self._out(o, p["ctl_temporal"])
            c = c + self._mlp(_layer_norm(c, p["n_ctl_mlp"]), p["ctl_mlp"])
            hc = _layer_norm(c, p["n_cross_kv"])
            ks.append(_rms_norm(self._split(self._linear(hc, p["cross"]["k"])), p["cross"]["k_norm"]))
            vs.append(self._split(self._linear(hc, p["cross"]["v"])))
        return ks, vs

    def _step(self, z, t, slot, ring_pos, rings_k, rings_v, cross_k, cross_v, key_mask, vmask):
        """One imagined frame for all candidates. z [C, V, P, Dx]; t, slot: int64 tensors [1];
        ring_pos [S] already holding t at slot; rings_*: lists of [C, N, S, heads, Dh] (written in
        place); cross_*: lists of [C, A, heads, Dh] at time t; key_mask: bool [N] or None (all
        views present). Returns the next z."""
        n_c = z.shape[0]
        x = self._linear(z * vmask, self.vis_in) + self.view_embed[None, :, None, :]
        if self.patch_embed is not None:
            x = x + self.patch_embed[None]
        x = x.reshape(n_c, self.n, self.d)
        spatial_mask = None if key_mask is None else key_mask[None, None, None, :]
        band = (ring_pos <= t) & (ring_pos > t - self.cfg.context) & (ring_pos >= 0)
        temporal_mask = band[None, None, None, :]
        cos_t, sin_t = _rope_angles(t[:, None], self.dh, self.cfg.rope_base)  # [1, Dh/2]
        cos2, sin2 = self.cos2d[:, None, :], self.sin2d[:, None, :]  # [N, 1, Dh/2]
        for i, p in enumerate(self.layers):
            q, k, v = self._qkv(_layer_norm(x, p["n_spatial"]), p["spatial"])
            q, k = _rotate(q, cos2, sin2), _rotate(k, cos2, sin2)
            x = x + self._out(_sdpa(q, k, v, spatial_mask), p["spatial"])
            q, k, v = self._qkv(_layer_norm(x, p["n_temporal"]), p["temporal"])
            q, k = _rotate(q, cos_t, sin_t), _rotate(k, cos_t, sin_t)
            rings_k[i].index_copy_(2, slot, k[:, :, None])
            rings_v[i].index_copy_(2, slot, v[:, :, None])
            s = rings_k[i].shape[2]
            rk = rings_k[i].reshape(n_c * self.n, s, self.h, self.dh)
            rv = rings_v[i].reshape(n_c * self.n, s, self.h, self.dh)
            o = _sdpa(q.reshape(n_c * self.n, 1, self.h, self.dh), rk, rv, temporal_mask)
            x = x + self._out(o.reshape(n_c, self.n, self.h, self.dh), p["temporal"])
            hq = _layer_norm(x, p["n_cross_q"])
            q = _rms_norm(self._split(self._linear(hq, p["cross"]["q"])), p["cross"]["q_norm"])
            x = x + self._out(_sdpa(q, cross_k[i], cross_v[i]), p["cross"])
            x = x + self._mlp(_layer_norm(x, p["n_mlp"]), p["mlp"])
        delta = self._linear(_layer_norm(x, self.out_norm), self.out_proj).reshape(z.shape)
        return (z + delta) * vmask

    # ------------------------------------------------------------------ rollout

    @torch.inference_mode()
    def rollout_candidates(self, z_ctx: torch.Tensor, ctl: dict[str, torch.Tensor], view_mask: torch.Tensor) -> torch.Tensor:
        """z_ctx [1, V, P, Dx] (one context frame); ctl: every candidate's full controls, fields
        [C, H, w] (states already imagined, as ``world_model.imagined_controls`` gives them);
        view_mask bool [V]. Returns z_hat [C, H, V, P, Dx]."""
        if z_ctx.shape[0] != 1:
            raise ValueError(f"z_ctx: the port rolls out from one context frame, got {z_ctx.shape[0]}")
        cfg = self.cfg
        n_c, h = ctl[self.emb.action_field].shape[:2]
        s = min(cfg.context, h)
        cross_k, cross_v = self._control_fn(ctl)
        ring_shape = (n_c, self.n, s, self.h, self.dh)
        rings_k = [torch.zeros(ring_shape, dtype=self.dtype, device=self.device) for _ in range(cfg.layers)]
        rings_v = [torch.zeros(ring_shape, dtype=self.dtype, device=self.device) for _ in range(cfg.layers)]
        ring_pos = torch.full((s,), -1, dtype=torch.int64, device=self.device)
        # all views present (known on the host): no mask, so SDPA may pick its flash kernel (a mask
        # forces the memory-efficient or math kernel); the JAX side gets the same effect from
        # cuDNN's sequence lengths
        key_mask = None if bool(view_mask.all()) else view_mask.to(self.device).repeat_interleave(cfg.num_patches)
        vmask = view_mask.to(self.device, self.dtype)[None, :, None, None]
        z = z_ctx.to(self.device, self.dtype).expand(n_c, *z_ctx.shape[1:]).contiguous()
        outs = []
        for j in range(h):
            t = torch.tensor([j], device=self.device)
            slot = t % s
            ring_pos.index_fill_(0, slot, j)
            z = self._step_fn(z, t, slot, ring_pos, rings_k, rings_v, [k[:, j] for k in cross_k],
                              [v[:, j] for v in cross_v], key_mask, vmask)
            outs.append(z)
        return torch.stack(outs, dim=1)


def to_torch_controls(ctl: dict, device: str) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v, np.float32), device=device) for k, v in ctl.items()}


def max_abs_diff(a: torch.Tensor, b) -> tuple[float, float]:
    """(max |a - b|, max |b|) with b a numpy/JAX array."""
    ref = np.asarray(b, np.float32)
    got = a.float().cpu().numpy()
    return float(np.max(np.abs(got - ref))), float(np.max(np.abs(ref)))


__all__ = ["TorchWorldModel", "max_abs_diff", "to_torch_controls", "weights_from_params"]
