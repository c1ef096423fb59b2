"""Can the policy's action representation express the expert at all? Replays the scripted expert
through the same chunked, open-loop path a perfect behaviour-cloned policy would take.

    python experiments/chunk_replay.py --episodes 32 --task policy_train

Every ``execute_steps`` control steps, the expert plans H steps ahead in a copy of the true state
(its actions and the joint targets the env's IK makes of them), and the env executes the first
``execute_steps`` of that plan. Modes (rows), all from the same initial scenes:

  expert          the expert closed loop, re-planned every control step (the reference)
  cartesian_chunk the planned Cartesian deltas, open loop for ``execute_steps`` steps
  joint_chunk     the planned joint chunk [q_now, targets...] turned into Cartesian deltas by FK
                  (``sim.kinematics.joint_chunk_to_deltas``), exactly as steering executes a policy
                  sample: this is the ceiling of a policy trained on ``policy_examples`` chunks

If ``joint_chunk`` is far below ``expert``, the base policy cannot succeed however well it is
trained: the representation or its execution loses the expert's behaviour.
Writes results/chunk_replay.json (+ .md).
"""

from __future__ import annotations

import dataclasses
import time

import tyro

MODES = ("expert", "cartesian_chunk", "joint_chunk")


@dataclasses.dataclass(frozen=True)
class Args:
    task: str = "policy_train"
    episodes: int = 32  # per mode
    preset: str = "sim"
    noise: str = "expert"  # data-policy noise preset of the replayed expert (expert, noisy_expert)
    seed: int = 0
    results: str = "results"


def make_replay_episode(env, horizon: int, execute_steps: int, noise):
    """Pure single-episode ``episode(rng, mode) -> (success, contact, final progress)``."""
    import jax
    import jax.numpy as jnp

    from dreamsteer_jax.sim import expert as expert_lib
    from dreamsteer_jax.sim import kinematics as kin

    def plan(state, rng):
        """The expert's next ``horizon`` actions [H, 7] and joint chunk [H+1, 8] from ``state``."""
        def body(s, t):
            a = expert_lib.expert_action(env, s, jax.random.fold_in(rng, t), noise)
            s = env.step(s, a)
            return s, (a, s.joint_target)

        _, (actions, targets) = jax.lax.scan(body, state, jnp.arange(horizon))
        q_now = state.data.qpos[env.info.arm_qpos]
        chunk = jnp.concatenate([jnp.concatenate([q_now, targets[0, 7:]])[None], targets], axis=0)
        return actions, chunk

    def episode(rng, mode):
        state = env.reset(jax.random.fold_in(rng, 0))

        def steer_step(s, i):
            rng_i = jax.random.fold_in(rng, i + 1)
            actions, chunk = plan(s, rng_i)
            deltas = kin.joint_chunk_to_deltas(chunk)

            def control(s, t):
                a_expert = expert_lib.expert_action(env, s, jax.random.fold_in(rng_i, t), noise)
                a = jnp.select([mode == 0, mode == 1], [a_expert, actions[t]], deltas[t])
                return env.step(s, a), None

            s, _ = jax.lax.scan(control, s, jnp.arange(execute_steps))
            return s, None

        state, _ = jax.lax.scan(steer_step, state, jnp.arange(env.cfg.episode_length // execute_steps))
        return state.success, state.contact, env.privileged(state).progress

    return episode


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.configs import get_config
    from dreamsteer_jax.eval.metrics import rate_row
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.sim import expert as expert_lib
    from dreamsteer_jax.sim.env import make_env

    t0 = time.time()
    cfg = get_config(args.preset)
    env = make_env(args.task, cfg.env)
    episode = make_replay_episode(env, cfg.steer.horizon, cfg.execute_steps, expert_lib.policy_noise(args.noise))
    rngs = jax.random.split(jax.random.key(args.seed), args.episodes)
    modes = jnp.repeat(jnp.arange(len(MODES), dtype=jnp.int32), args.episodes)
    success, contact, progress = jax.device_get(
        jax.jit(jax.vmap(episode))(jnp.tile(rngs, len(MODES)), modes))
    rows = []
    for m, name in enumerate(MODES):
        sl = slice(m * args.episodes, (m + 1) * args.episodes)
        rows.append({"method": name, "task": args.task, **rate_row(int(np.sum(success[sl])), args.episodes),
                     "contact_rate": float(np.mean(contact[sl])), "mean_final_progress": float(np.mean(progress[sl]))})
        print(rows[-1], flush=True)
    write_results("chunk_replay", rows, {r["method"]: r["rate"] for r in rows},
                  run_meta("chunk_replay", args.preset, args.seed, time.time() - t0, config=dataclasses.asdict(args)),
                  args.results,
                  columns=["method", "task", "trials", "successes", "rate", "ci95", "contact_rate",
                           "mean_final_progress"])


if __name__ == "__main__":
    main(tyro.cli(Args))
