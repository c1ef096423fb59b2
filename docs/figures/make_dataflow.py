"""Draws the DreamSteer data flow (docs/figures/dataflow.png) from the code itself.

    python docs/figures/make_dataflow.py [--preset sim] [--out docs/figures/dataflow.png]

Every shape in the figure is computed from the preset's config (``configs.get_config``), and every
box names the function that does the work, looked up in the package before drawing: renaming or
removing one of them makes this script fail instead of leaving a stale figure.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
os.environ.setdefault("JAX_PLATFORMS", "cpu")


def resolve(path: str):
    """``"steer.pipeline.make_steer"`` or ``"sim.env.Env.step"`` -> the object (raises if gone)."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module("dreamsteer_jax." + ".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)  # AttributeError names the missing piece
        return obj
    raise ModuleNotFoundError(f"dreamsteer_jax.{path}")


def shapes(preset: str) -> dict:
    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES
    from dreamsteer_jax.types import ACTION_DIM, JOINT_DIM, VIEWS

    cfg = get_config(preset)
    r = cfg.env.render
    return dict(preset=preset, V=len(VIEWS), h=r.height, w=r.width, P=cfg.vision.num_patches, Dx=cfg.vision.latent_dim,
                K=cfg.steer.max_samples, H=cfg.steer.horizon, C=cfg.steer.num_candidates, NP=NUM_PRIMITIVES,
                A=ACTION_DIM, J=JOINT_DIM, E=cfg.execute_steps, view=VIEWS[cfg.steer.score_view],
                L=cfg.policy.text.max_len, dt=cfg.env.control_dt)


def draw(preset: str, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    s = shapes(preset)
    # (key, x, y, title, function in the package, output shape) ; x, y = box centre
    boxes = [
        ("env", 1.5, 4.3, "MJX Franka scene", "sim.env.Env.observe", f"images u8[{s['V']},{s['h']},{s['w']},3]"),
        ("enc", 5.1, 4.3, "encode (frozen)", "models.vision.ConvTokenizer.encode", f"z[{s['V']},{s['P']},{s['Dx']}]"),
        ("text", 1.5, 1.0, "instruction (host)", "models.text.Tokenizer.encode", f"tokens i32[{s['L']}]"),
        ("pol", 5.1, 2.6, f"policy: K={s['K']} samples", "models.policy.FlowPolicy.sample",
         f"joint chunks [{s['K']},{s['H'] + 1},{s['J']}]"),
        ("fk", 8.7, 2.6, "forward kinematics", "sim.kinematics.joint_chunk_to_deltas",
         f"deltas [{s['K']},{s['H']},{s['A']}]"),
        ("prim", 8.7, 1.0, f"{s['NP']} primitives", "steer.primitives.primitive_chunks",
         f"[{s['NP']},{s['H']},{s['A']}]"),
        ("cand", 12.3, 2.6, "candidates + mask", "steer.candidates.build_candidates",
         f"a[{s['C']},{s['H']},{s['A']}] valid[{s['C']}]"),
        ("wm", 12.3, 4.3, f"imagine x{s['C']} (vmap)", "models.world_model.rollout_candidates",
         f"z_hat[{s['C']},{s['H']},{s['V']},{s['P']},{s['Dx']}]"),
        ("dec", 15.9, 4.3, f"decode {s['view']} view", "steer.pipeline.decode_view",
         f"o_hat u8[{s['C']},{s['H']},{s['h']},{s['w']},3]"),
        ("val", 15.9, 2.6, "score: pairwise progress", "models.value.ValueCritic.trajectory_score",
         f"sum_j V(o[j-1], o[j], tokens) [{s['C']}]"),
        ("sel", 15.9, 1.0, "select argmax", "steer.selectors.argmax_select", f"a* [{s['H']},{s['A']}]"),
    ]
    for *_, fn, _ in boxes:
        resolve(fn)
    for fn in ("steer.pipeline.make_steer", "eval.closed_loop.make_episode", "sim.env.Env.step"):
        resolve(fn)

    fig, ax = plt.subplots(figsize=(17, 6.4))
    ax.set_xlim(-0.6, 17.7)
    ax.set_ylim(-0.45, 6.0)
    ax.axis("off")
    bw, bh = 3.0, 1.05
    centre = {}
    blue, orange, green, pink = "#dbe9f6", "#fde8c8", "#e3f1dc", "#f3dcef"  # env / proposals / imagination / scoring
    colors = {"env": blue, "text": blue, "pol": orange, "fk": orange, "prim": orange, "cand": orange,
              "enc": green, "wm": green, "dec": green, "val": pink, "sel": pink}
    # one jax.jit: everything but the environment and the host-side tokenizer
    ax.add_patch(FancyBboxPatch((3.45, 0.3), 14.1, 4.75, boxstyle="round,pad=0.05,rounding_size=0.15",
                                fill=False, ls="--", lw=1.3, ec="0.35"))
    ax.text(3.55, 5.2, "one jax.jit: steer.pipeline.make_steer(system, cfg), vmapped over environments inside a "
            "lax.scan over steering steps (eval.closed_loop.make_episode)", fontsize=9, color="0.25", ha="left")
    for key, x, y, title, fn, shape in boxes:
        ax.add_patch(FancyBboxPatch((x - bw / 2, y - bh / 2), bw, bh, boxstyle="round,pad=0.02,rounding_size=0.08",
                                    fc=colors[key], ec="0.3", lw=1))
        ax.text(x, y + 0.28, title, ha="center", va="center", fontsize=9.5, weight="bold")
        ax.text(x, y + 0.0, fn, ha="center", va="center", fontsize=6.6, family="monospace", color="0.25")
        ax.text(x, y - 0.28, shape, ha="center", va="center", fontsize=7.6, family="monospace")
        centre[key] = (x, y)

    def edge(key, side):
        x, y = centre[key]
        return {"l": (x - bw / 2, y), "r": (x + bw / 2, y), "t": (x, y + bh / 2), "b": (x, y - bh / 2)}[side]

    def arrow(a, sa, b, sb, label="", rad=0.0):
        pa, pb = edge(a, sa), edge(b, sb)
        ax.add_patch(FancyArrowPatch(pa, pb, arrowstyle="-|>", mutation_scale=12, lw=1.2, color="0.2",
                                     connectionstyle=f"arc3,rad={rad}"))
        if label:
            ax.text((pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2 + 0.1, label, ha="center", va="bottom", fontsize=7.5,
                    color="0.3")

    arrow("env", "r", "enc", "l", "render")
    arrow("enc", "r", "wm", "l", "context: prefilled once, KV cache")
    arrow("wm", "r", "dec", "l")
    arrow("dec", "b", "val", "t")
    arrow("val", "b", "sel", "t")
    arrow("env", "b", "pol", "l", "obs", rad=0.25)
    arrow("text", "r", "pol", "l", rad=-0.25)
    ax.text(3.25, 1.75, "tokens", ha="left", fontsize=7.5, color="0.3")
    arrow("pol", "r", "fk", "l")
    arrow("fk", "r", "cand", "l")
    arrow("prim", "r", "cand", "b", rad=0.3)
    arrow("cand", "t", "wm", "b")
    # the loop back to the environment
    (xs, ys), (xe, ye) = edge("sel", "b"), edge("env", "l")
    path = [(xs, ys), (xs, -0.25), (-0.35, -0.25), (-0.35, ye)]
    ax.plot(*zip(*path), color="tab:red", lw=1.6)
    ax.add_patch(FancyArrowPatch(path[-1], (xe, ye), arrowstyle="-|>", mutation_scale=14, lw=1.6, color="tab:red"))
    ax.text(8.5, -0.2, f"Env.step: execute the first {s['E']} of the {s['H']} actions of a* ({s['E'] * s['dt']:.1f} s; "
            f"damped least-squares IK inside the env), then steer again", ha="center", va="bottom", fontsize=8.5,
            color="tab:red")
    ax.text(-0.5, 5.75, f"DreamSteer data flow, preset '{s['preset']}': {s['V']} views of {s['h']}x{s['w']}, "
            f"{s['P']} patches x {s['Dx']} latent dims per view; K={s['K']} policy samples + {s['NP']} primitives "
            f"= {s['C']} candidates of H={s['H']} steps", fontsize=10.5, ha="left")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="sim")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "dataflow.png")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    print("wrote", draw(args.preset, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
