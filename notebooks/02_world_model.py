# %% [markdown]
# # 02 - The latent world model: imagination beside reality
# From one held-out scene, a few candidate action chunks (policy samples and primitives) are
# rolled out twice: in the learned latent world model (encode -> imagine -> decode) and in the
# true simulator. The decoded imagined frames are shown beside the simulator's real frames, with
# the latent error per rollout step against a copy-last-frame baseline.
#
# Runs on CPU. By default it loads the bundled `sim` checkpoints
# (`dreamsteer_jax/checkpoints/sim`); `DREAMSTEER_CHECKPOINTS=DIR` points at another bundle, and
# `DREAMSTEER_PRESET=tiny` uses tiny random weights instead (what the tests execute: the frames are
# then noise, only the plumbing is checked). `DREAMSTEER_NOTEBOOK_ADVANCE` sets how many
# scripted-expert control steps move the arm into the scene before imagining (default 15).

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dreamsteer_jax.bundle import load_bundle_or_random  # noqa: E402
from dreamsteer_jax.models import text as text_lib  # noqa: E402
from dreamsteer_jax.sim import expert as expert_lib  # noqa: E402
from dreamsteer_jax.sim.env import make_env  # noqa: E402
from dreamsteer_jax.steer.candidates import build_candidates, gripper_command_of  # noqa: E402
from dreamsteer_jax.steer.pipeline import decode_view, imagine_latents, true_rollouts  # noqa: E402
from dreamsteer_jax.steer.primitives import PRIMITIVE_NAMES  # noqa: E402
from dreamsteer_jax.types import VIEWS  # noqa: E402

PRESET = os.environ.get("DREAMSTEER_PRESET", "sim")
CHECKPOINTS = os.environ.get("DREAMSTEER_CHECKPOINTS") or None
ADVANCE = int(os.environ.get("DREAMSTEER_NOTEBOOK_ADVANCE", 15))
OUT = os.environ.get("DREAMSTEER_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## The four frozen models
# `load_bundle` rebuilds the tokenizer, world model, policy and critic from the preset's config and
# refuses a bundle trained with a different one. Without a bundle, random weights of the preset.

# %%
cfg, system, params = load_bundle_or_random(CHECKPOINTS, PRESET)
steer_cfg = cfg.steer
for part in ("vision", "world_model", "policy", "value"):
    print(f"{part:12s} {sum(x.size for x in jax.tree.leaves(getattr(params, part))) / 1e6:.2f}M parameters")

# %% [markdown]
# ## One state, a few candidate chunks
# A held-out scene, advanced by the scripted expert so the arm is on its way to the object. The
# candidate set is the one a steering step scores: K policy samples turned into Cartesian deltas
# by forward kinematics, then the 8 primitives. We look at some of each.

# %%
env = make_env("heldout_ood", cfg.env)
tok = text_lib.Tokenizer.from_config(cfg.policy.text)
noise = expert_lib.policy_noise("noisy_expert")


@jax.jit
def start_state(rng):
    state = env.reset(rng)

    def body(s, t):
        return env.step(s, expert_lib.expert_action(env, s, jax.random.fold_in(rng, t), noise)), None

    return jax.lax.scan(body, state, jnp.arange(ADVANCE))[0] if ADVANCE > 0 else state


state = start_state(jax.random.key(7))
instruction = env.instruction(state)
tokens = jnp.asarray(tok.encode(instruction)[0])
print("instruction:", instruction)

SHOW = [0, 1, 2] + [steer_cfg.max_samples + PRIMITIVE_NAMES.index(n) for n in ("forward", "left", "down")]


def candidate_name(i: int) -> str:
    k = steer_cfg.max_samples
    return f"policy sample {i}" if i < k else f"primitive {PRIMITIVE_NAMES[i - k]}"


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


# %% [markdown]
# ## Imagine and compare, in one compiled function
# `imagine_latents` prefills the world model's context with the encoded observation once and rolls
# every candidate out (vmapped, KV cache); `decode_view` turns the scored (left) view's latents
# back into pixels; `true_rollouts` steps copies of the simulator state through the same chunks.
# The latent error compares imagined latents with the encodings of the true frames, over the
# rendered views, against the copy-last-frame baseline (predict z_t for every future step).


# %%
@jax.jit
def imagine_and_compare(params, state, tokens, rng):
    obs = env.observe(state)
    chunks = system.policy.sample(params.policy, obs, tokens, rng, steer_cfg.max_samples)
    gripper_now = gripper_command_of(obs.gripper_width, steer_cfg.open_width)
    cands = build_candidates(chunks, jnp.int32(steer_cfg.max_samples), jnp.asarray(True), jnp.asarray(True),
                             steer_cfg.primitive_displacement, gripper_now)
    actions = cands.actions[jnp.asarray(SHOW)]  # [C, H, 7]
    z0 = system.vision.encode(params.vision, obs.images)  # [V, P, Dx]
    z_hat = imagine_latents(system, params, obs, z0, actions)  # [C, H, V, P, Dx]
    imagined = decode_view(system, params, z_hat, steer_cfg.score_view)  # [C, H, h, w, 3]
    real_images, progress = true_rollouts(env, state, actions)  # [C, H, V, h, w, 3], [C, H]
    z_true = jax.vmap(jax.vmap(lambda im: system.vision.encode(params.vision, im)))(real_images)
    w = obs.view_mask.astype(jnp.float32)[None, None, :, None, None]  # rendered views only
    denom = jnp.sum(w) * z0.shape[1] * z0.shape[2]
    mse = lambda z: jnp.sum((z - z_true) ** 2 * w, axis=(2, 3, 4)) / denom  # noqa: E731
    return dict(
        actions=actions, current=obs.images[steer_cfg.score_view], real=real_images[:, :, steer_cfg.score_view],
        imagined=imagined, mse_world_model=mse(z_hat), mse_copy_last=mse(jnp.broadcast_to(z0, z_true.shape)),
        gain=progress[:, -1] - env.privileged(state).progress,
    )


out = jax.device_get(imagine_and_compare(params, state, tokens, jax.random.key(1)))
for i, c in enumerate(SHOW):
    d = out["actions"][i, :, :3].sum(0)
    print(f"{candidate_name(c):26s} net displacement {np.round(d, 3)} m   true progress gain {out['gain'][i]:+.3f}")

# %% [markdown]
# ## Imagined (decoded) vs real frames, scored view
# Each pair of rows is one candidate: the simulator's frames on top, the world model's decoded
# imagination below; column 0 is the current frame, then rollout steps 1..H.

# %%
H = steer_cfg.horizon
cols = [0] + list(range(1, H + 1, max(1, H // 5)))
if cols[-1] != H:
    cols.append(H)
rows, labels = [], []
for i, c in enumerate(SHOW):
    for kind in ("real", "imagined"):
        rows.append([out["current"] if t == 0 else out[kind][i, t - 1] for t in cols])
        labels.append(f"{candidate_name(c).replace('primitive ', '')}: {kind}")
img, yc, xc = mosaic(rows, framed=range(1, len(rows), 2), frame_color=(120, 160, 255))
fig, ax = plt.subplots(figsize=(1.25 * len(cols) + 1.6, 1.25 * len(rows)))
ax.imshow(img)
ax.set_yticks(yc, labels, fontsize=7)
ax.set_xticks(xc, ["now" if t == 0 else f"t+{t}" for t in cols], fontsize=8)
ax.tick_params(length=0)
ax.xaxis.tick_top()
ax.set_title(f"{VIEWS[steer_cfg.score_view]} view: real (simulator) vs imagined (world model, framed blue)", fontsize=9)
fig.tight_layout()
fig.savefig(f"{OUT}/imagined_vs_real.png", dpi=110, bbox_inches="tight")

# %% [markdown]
# ## Latent error per rollout step
# Mean (and spread) over the shown candidates. A world model that has learned what the actions do
# stays below the copy-last-frame baseline, its error growing gradually over the horizon (the
# paper's observation on unseen clips). Six chunks from one state are a glimpse, not a measurement:
# `experiments/imagination_quality.py` measures the same over hundreds of held-out states
# (`results/wm_quality.json`).

# %%
steps = np.arange(1, H + 1)
fig, ax = plt.subplots(figsize=(5, 3))
for key, name in (("mse_world_model", "world model"), ("mse_copy_last", "copy last frame")):
    m, s = out[key].mean(0), out[key].std(0)
    ax.plot(steps, m, marker="o", ms=3, label=name)
    ax.fill_between(steps, m - s, m + s, alpha=0.2)
ax.set_xlabel("rollout step")
ax.set_ylabel("latent MSE")
ax.legend()
fig.tight_layout()
fig.savefig(f"{OUT}/latent_mse.png", dpi=110)
print("latent MSE at steps 1, H:  world model", out["mse_world_model"].mean(0)[[0, -1]],
      " copy-last", out["mse_copy_last"].mean(0)[[0, -1]])
