"""``dreamsteer demo``: the main job, on CPU in a few minutes.

With a checkpoint bundle for the preset (shipped under ``dreamsteer_jax/checkpoints/<preset>`` or
given with ``--checkpoints``): steered (``full``) and unsteered (``policy``) episodes on held-out
objects from the same initial scenes, a table, and ``steering.gif``: at each steering step the
real left view beside the decoded imagined futures of all candidates, their scores, the chosen
one framed. Without a bundle: scripted-expert episodes in the scene and ``expert.gif``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dreamsteer_jax.eval.report import markdown_table
from dreamsteer_jax.eval.video import grid, label, tile_views, upscale, write_video


def run_demo(preset: str = "sim", episodes: int = 3, out: str = "demo_out", seed: int = 0,
             checkpoints: str | None = None, task: str = "heldout_ood", max_steps: int | None = 60) -> dict:
    """``max_steps`` caps the control steps per episode (CPU time); ``None`` keeps the preset's."""
    from dreamsteer_jax.bundle import has_bundle

    Path(out).mkdir(parents=True, exist_ok=True)
    if has_bundle(checkpoints, preset):
        return steering_demo(preset, episodes, out, seed, checkpoints, task, max_steps)
    print(f"no checkpoint bundle for preset {preset!r} ({checkpoints or 'bundled'}): running the scripted expert")
    return expert_demo(preset, episodes, out, seed, task)


def expert_demo(preset: str, episodes: int, out: str, seed: int, task: str) -> dict:
    from dreamsteer_jax.eval.metrics import rate_row
    from dreamsteer_jax.sim import expert as expert_lib
    from dreamsteer_jax.sim.env import make_env

    env = make_env(task, preset)
    noise = expert_lib.policy_noise("expert")

    def episode(rng):
        state = env.reset(rng)

        def body(s, t):
            img = env.observe(s).images
            s = env.step(s, expert_lib.expert_action(env, s, jax.random.fold_in(rng, t), noise))
            return s, img

        final, frames = jax.lax.scan(body, state, jnp.arange(env.cfg.episode_length))
        return final.success, final.target_object, frames

    t0 = time.time()
    success, target, frames = jax.device_get(
        jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(seed), episodes)))
    rows = [{"episode": i, "object": env.object_names[int(target[i])], "success": bool(success[i])}
            for i in range(episodes)]
    rows.append({"episode": "all", "object": "", **rate_row(int(success.sum()), episodes)})
    print(f"\nscripted expert on {task} (preset {preset}, {time.time() - t0:.0f} s)\n")
    print(markdown_table(rows))
    mask = np.asarray(env.observe(env.reset(jax.random.key(0))).view_mask)
    path = write_video(Path(out) / "expert.gif", upscale(tile_views(frames[0][:, mask]), 3), fps=10)
    print(f"video: {path}")
    return {"rows": rows, "video": str(path)}


def steering_demo(preset: str, episodes: int, out: str, seed: int, checkpoints: str | None, task: str,
                  max_steps: int | None = None) -> dict:
    from dreamsteer_jax.bundle import load_bundle
    from dreamsteer_jax.eval.closed_loop import run_episodes
    from dreamsteer_jax.eval.metrics import rate_row
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.pipeline import method_config

    cfg, system, params = load_bundle(checkpoints, preset)
    env_cfg = cfg.env if max_steps is None else dataclasses.replace(cfg.env, episode_length=max_steps)
    env = make_env(task, env_cfg)
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    t0 = time.time()
    results, rows = {}, []
    # Each method runs from the same episode keys (paired scenes) with the scorer it needs: the
    # unsteered policy ignores the scores, so it compiles without the world model, decoder and value
    # (as steering_tables does) instead of imagining every candidate for nothing.
    for name in ("policy", "full"):
        steer_cfg, flags = method_config(name, cfg.steer, return_imagined=name == "full")
        res = results[name] = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, flags, episodes,
                                           seed=seed, batch=episodes, record=name == "full")
        rows.append({"method": name, **rate_row(int(res.success.sum()), episodes),
                     "mean_final_progress": float(res.final_progress.mean())})
    print(f"\nsteered vs unsteered on {task} (preset {preset}, {episodes} paired episodes, {time.time() - t0:.0f} s)\n")
    print(markdown_table(rows))
    path = write_video(Path(out) / "steering.gif", steering_frames(results["full"], 0), fps=2)
    print(f"video (real view | imagined candidates, chosen framed): {path}")
    return {"rows": rows, "video": str(path)}


def steering_frames(res, episode: int) -> np.ndarray:
    """One frame per steering step of episode ``episode``: the real view, then a grid of every
    candidate's last imagined frame labelled with its score, the chosen candidate framed."""
    frames = []
    for t in range(res.frames.shape[1]):
        real = label(upscale(res.frames[episode, t], 2), f"real t={t}")
        scores = res.scores[episode, t]
        cands = [label(c[-1], f"{s:+.2f}" if np.isfinite(s) else "off")
                 for c, s in zip(res.imagined[episode, t], scores)]
        chosen = int(np.argmax(np.where(np.isfinite(scores), scores, -np.inf)))
        g = grid(np.stack(cands), ncols=7, highlight=chosen)
        h = max(real.shape[0], g.shape[0])
        pad = lambda x: np.pad(x, ((0, h - x.shape[0]), (0, 4), (0, 0)))  # noqa: E731
        frames.append(np.concatenate([pad(real), pad(g)], axis=1))
    return np.stack(frames)
