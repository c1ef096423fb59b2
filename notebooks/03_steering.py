# %% [markdown]
# # 03 - Steering, opened up
# One DreamSteer step taken apart: the candidate chunks (K policy samples + 8 primitives), the
# world model's decoded imagination of each, the critic's scores, and the choice. Then short
# closed-loop episodes, steered (`full`) and unsteered (`policy`) from the same initial scene, with
# a video of the real view beside the imagined candidates at every steering step.
#
# Runs on CPU. By default it loads the bundled `sim` checkpoints; `DREAMSTEER_CHECKPOINTS=DIR`
# points at another bundle and `DREAMSTEER_PRESET=tiny` uses tiny random weights (what the tests
# execute). `DREAMSTEER_NOTEBOOK_STEPS` caps the control steps per episode (default 60; one
# steering step every 5).

# %%
import dataclasses
import os

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dreamsteer_jax.bundle import load_bundle_or_random  # noqa: E402
from dreamsteer_jax.eval.closed_loop import run_episodes, summarize  # noqa: E402
from dreamsteer_jax.eval.demo import steering_frames  # noqa: E402
from dreamsteer_jax.eval.report import markdown_table  # noqa: E402
from dreamsteer_jax.eval.video import upscale, write_video  # noqa: E402
from dreamsteer_jax.models import text as text_lib  # noqa: E402
from dreamsteer_jax.sim.env import make_env  # noqa: E402
from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE  # noqa: E402
from dreamsteer_jax.steer.pipeline import make_steer, method  # noqa: E402
from dreamsteer_jax.steer.primitives import PRIMITIVE_NAMES  # noqa: E402

PRESET = os.environ.get("DREAMSTEER_PRESET", "sim")
CHECKPOINTS = os.environ.get("DREAMSTEER_CHECKPOINTS") or None
STEPS = int(os.environ.get("DREAMSTEER_NOTEBOOK_STEPS", 60))
OUT = os.environ.get("DREAMSTEER_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

cfg, system, params = load_bundle_or_random(CHECKPOINTS, PRESET)
env = make_env("heldout_ood", dataclasses.replace(cfg.env, episode_length=STEPS))
tok = text_lib.Tokenizer.from_config(cfg.policy.text)

# %% [markdown]
# ## One steering step
# `make_steer` builds the whole step (propose -> encode -> imagine -> decode -> score -> select) as
# one pure function; `return_imagined=True` makes it hand back the decoded frames it scored. The
# method's choices (which proposals, which selector) are traced flags, so `full`, `policy+steer`,
# `random`, ... share this one compiled step.

# %%
steer_cfg = dataclasses.replace(cfg.steer, return_imagined=True)
steer = jax.jit(make_steer(system, steer_cfg))


@jax.jit
def start(rng):
    state = env.reset(rng)
    return state, env.observe(state)


# The keys eval.closed_loop derives for episode 0 of seed 0, so that this step is the first steering
# step of the `full` episode below (same scene, same policy samples).
rng_reset, rng_steer = jax.random.split(jax.random.split(jax.random.key(0), 1)[0])
state, obs = start(rng_reset)
instruction = env.instruction(state)
tokens = jnp.asarray(tok.encode(instruction)[0])
out = jax.device_get(steer(params, obs, tokens, jax.random.fold_in(rng_steer, 0), jnp.int32(steer_cfg.max_samples),
                           method("full")[1]))
print("instruction:", instruction)

K = steer_cfg.max_samples


def source_name(src: int) -> str:
    return f"policy {src}" if src < SOURCE_PRIMITIVE else PRIMITIVE_NAMES[src - SOURCE_PRIMITIVE]


def mosaic(rows, pad=2, framed=(), frame_color=(40, 220, 60)):
    """Rows of equally sized uint8 frames -> one image (a ``pad``-pixel border round every frame,
    coloured for the rows in ``framed``) and the pixel centres of its rows and columns, so one
    ``imshow`` with tick labels replaces a grid of axes (much faster to draw)."""
    rows = np.asarray(rows)  # [R, C, h, w, 3]
    r, c, h, w, _ = rows.shape
    cell = np.zeros((r, c, h + 2 * pad, w + 2 * pad, 3), np.uint8)
    cell[:] = 255
    for i in framed:
        cell[i] = frame_color
    cell[:, :, pad:pad + h, pad:pad + w] = rows
    img = cell.transpose(0, 2, 1, 3, 4).reshape(r * (h + 2 * pad), c * (w + 2 * pad), 3)
    return img, (np.arange(r) + 0.5) * (h + 2 * pad), (np.arange(c) + 0.5) * (w + 2 * pad)


names = [source_name(int(s)) for s in out.candidates.source]
chosen = int(out.chosen)
for i, (n, a, s) in enumerate(zip(names, out.candidates.actions, out.scores)):
    mark = "  <- chosen" if i == chosen else ""
    print(f"{i:2d} {n:14s} net dxyz {np.round(a[:, :3].sum(0), 3)} m  gripper {a[-1, 6]:.0f}  score {s:+.3f}{mark}")

# %% [markdown]
# ## What the world model imagined for each candidate
# One row per candidate: the current frame, then decoded imagined frames of the scored (left)
# view along the horizon. The score is the critic's pairwise progress summed over consecutive
# imagined frames; the chosen row is framed in green.

# %%
H = steer_cfg.horizon
cols = [0, 2, 4, 6, 8, H] if H >= 8 else list(range(H + 1))
current = np.asarray(obs.images[steer_cfg.score_view])
rows = [[current if t == 0 else out.imagined[i, t - 1] for t in cols] for i in range(len(names))]
img, yc, xc = mosaic(rows, framed=[chosen])
fig, ax = plt.subplots(figsize=(1.2 * len(cols) + 1.6, 1.15 * len(names)))
ax.imshow(img)
ax.set_yticks(yc, [f"{n}  {s:+.2f}" + ("  (chosen)" if i == chosen else "") for i, (n, s) in
                   enumerate(zip(names, out.scores))], fontsize=7)
ax.set_xticks(xc, ["now" if t == 0 else f"t+{t}" for t in cols], fontsize=8)
ax.tick_params(length=0)
ax.xaxis.tick_top()
ax.set_title("imagined futures of every candidate (score; chosen framed green)", fontsize=9)
fig.tight_layout()
fig.savefig(f"{OUT}/steering_step.png", dpi=110, bbox_inches="tight")

# %%
fig, ax = plt.subplots(figsize=(6, 2.6))
colors = ["tab:blue" if i < K else "tab:orange" for i in range(len(names))]
finite = np.where(np.isfinite(out.scores), out.scores, np.nan)
edges = ["limegreen" if i == chosen else "none" for i in range(len(names))]
ax.bar(range(len(names)), finite, color=colors, edgecolor=edges, linewidth=3)
ax.set_xticks(range(len(names)), names, rotation=60, fontsize=7, ha="right")
ax.set_ylabel("score")
ax.set_title("summed pairwise progress of each imagined future:\n"
             "policy samples (blue), primitives (orange), chosen framed", fontsize=7)
fig.tight_layout()
fig.savefig(f"{OUT}/steering_scores.png", dpi=110)

# %% [markdown]
# ## Full episodes, steered vs unsteered
# `eval.closed_loop.run_episodes` vmaps the episode (a `lax.scan` over steering steps, each
# executing the first `execute_steps` actions of the chosen chunk) over environments; here two
# environments from the same initial scene (the one above), one per method. `record=True` keeps
# the real frames and the imagined candidates, from which `eval.demo.steering_frames` draws the
# video. With the bundled `sim` checkpoints and the default 60 control steps this takes several
# minutes on 2 CPU cores (most of it compiling the episode once).

# %%
names_m = ["policy", "full"]
res = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, [method(n)[1] for n in names_m], 2,
                   seed=0, batch=2, record=True, rng_index=np.array([0, 0]))


def runs(sources) -> str:
    """Chosen candidates per steering step, run-length encoded: 'policy 0 x3, up, gripper_open x2'."""
    out, names_ = [], [source_name(int(s)) for s in sources]
    for n in names_:
        if out and out[-1][0] == n:
            out[-1][1] += 1
        else:
            out.append([n, 1])
    return ", ".join(n if c == 1 else f"{n} x{c}" for n, c in out)


rows = [{"method": n, "success": bool(res.success[i]), "final_progress": round(float(res.final_progress[i]), 3),
         "chosen per steering step": runs(res.chosen_source[i])} for i, n in enumerate(names_m)]
print(markdown_table(rows))
print("first steering step of the full episode chose", source_name(int(res.chosen_source[1, 0])),
      "- the step opened up above chose", names[chosen])
print("full:", summarize(env, jax.tree.map(lambda x: x[1:], res))["chosen_source"])
video = write_video(f"{OUT}/steering_episode.gif", steering_frames(res, 1), fps=2)
print("video (real view | imagined candidates, chosen framed):", video)

# %%
fig, axes = plt.subplots(2, res.frames.shape[1], figsize=(1.3 * res.frames.shape[1], 3), squeeze=False)
for r, n in enumerate(names_m):
    for t in range(res.frames.shape[1]):
        axes[r, t].imshow(upscale(res.frames[r, t], 2))
        axes[r, t].axis("off")
        if r == 0:
            axes[r, t].set_title(f"step {t * cfg.execute_steps}", fontsize=7)
    axes[r, 0].text(-0.1, 0.5, n, transform=axes[r, 0].transAxes, ha="right", va="center", fontsize=8)
fig.tight_layout()
fig.savefig(f"{OUT}/episodes.png", dpi=110)
