# %% [markdown]
# # 01 - The simulated scene
# The MJX Franka Panda pick-and-place benchmark: cameras, the object splits, and a scripted
# expert episode as a video. Runs on CPU; set `DREAMSTEER_PRESET=sim` for 64x64 images with all
# three views (the tests execute this notebook with the `tiny` preset).

# %%
import os

import jax
import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dreamsteer_jax.eval.video import tile_views, upscale, write_video  # noqa: E402
from dreamsteer_jax.sim import expert as expert_lib  # noqa: E402
from dreamsteer_jax.sim.catalogue import load_catalogue  # noqa: E402
from dreamsteer_jax.sim.env import make_env  # noqa: E402
from dreamsteer_jax.types import VIEWS  # noqa: E402

PRESET = os.environ.get("DREAMSTEER_PRESET", "tiny")
OUT = os.environ.get("DREAMSTEER_NOTEBOOK_OUT", "notebook_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## The object catalogue and its splits
# `policy_train` is deliberately narrow (cubes); `world_train` is procedural and never contains the
# held-out objects; `heldout_ood` models the paper's four objects; `instruction_following` holds the
# targets and distractors of the paper's four scenes.

# %%
cat = load_catalogue()
for split in ("policy_train", "heldout_ood", "instruction_following"):
    print(f"{split:22s}", ", ".join(o.name for o in cat.split(split)))

# %% [markdown]
# ## One scene per task, every camera
# Views the preset does not render are zeros with `view_mask=False`.

# %%
tasks = os.environ.get("DREAMSTEER_NOTEBOOK_TASKS", "policy_train,heldout_ood,instruction_following").split(",")
fig, axes = plt.subplots(len(tasks), 1, figsize=(9, 3 * len(tasks)), squeeze=False)
for ax, task in zip(axes[:, 0], tasks):
    env = make_env(task, PRESET)
    state = jax.jit(env.reset)(jax.random.key(3))
    obs = jax.jit(env.observe)(state)
    ax.imshow(tile_views(np.asarray(obs.images)))
    ax.set_title(f"{task}: {env.instruction(state)}  (views {', '.join(VIEWS)})", fontsize=8)
    ax.axis("off")
fig.tight_layout()
fig.savefig(f"{OUT}/scenes.png", dpi=100)

# %% [markdown]
# ## A scripted expert episode
# The expert reads privileged object and receptacle poses; `dreamsteer expert` measures its success.

# %%
env = make_env("policy_train", PRESET)
noise = expert_lib.policy_noise("expert")
steps = int(os.environ.get("DREAMSTEER_NOTEBOOK_STEPS", env.cfg.episode_length))


@jax.jit
def episode(rng):
    state = env.reset(rng)

    def body(s, t):
        img = env.observe(s).images
        s = env.step(s, expert_lib.expert_action(env, s, jax.random.fold_in(rng, t), noise))
        return s, (img, env.privileged(s).progress)

    final, (frames, progress) = jax.lax.scan(body, state, np.arange(steps))
    return final.success, frames, progress


success, frames, progress = jax.device_get(episode(jax.random.key(0)))
print("success:", bool(success), " final progress:", float(progress[-1]))
mask = np.asarray(obs.view_mask)  # which views the preset renders: the same for every state
print("video:", write_video(f"{OUT}/expert_episode.gif", upscale(tile_views(frames[:, mask]), 3), fps=10))

# %%
plt.figure(figsize=(5, 2.5))
plt.plot(progress)
plt.xlabel("control step (0.1 s)")
plt.ylabel("privileged progress")
plt.tight_layout()
plt.savefig(f"{OUT}/expert_progress.png", dpi=100)
