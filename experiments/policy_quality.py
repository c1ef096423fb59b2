"""The base policy (pi0 stand-in) on its own: closed-loop success per task and object, and the
spread of its samples (how much room it leaves for steering).

    python experiments/policy_quality.py --checkpoints runs/sim_bundle --trials 200

Rows (results.md shape), one per task and target object plus an ``all`` row per task:
``{"task", "object", "trials", "successes", "rate", "ci95", "contacts", "contact_rate"}``.
Tasks: ``policy_train`` (the narrow training objects: in distribution), ``heldout_ood`` (the four
held-out objects) and ``instruction_following`` (target among three distractors; success and the
paper's contact metric). The policy runs unsteered (method ``policy``: its first sample).

Sample spread, from states along noisy-expert episodes of each task: the mean pairwise distance
between the end-effector endpoints (FK of the last joint target) of the K samples, and the same
for the gripper command; reported in ``summary.spread``. ``summary.room_to_steer``: whether the
policy meets the issue's condition (in distribution well above held-out, held-out clearly above
zero), judged on the Wilson intervals by the rule written next to it.
"""

from __future__ import annotations

import dataclasses
import time

import tyro

TASKS = ("policy_train", "heldout_ood", "instruction_following")


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    trials: int = 200  # episodes per task (random target objects)
    tasks: tuple[str, ...] = TASKS
    spread_states: int = 64  # states per task for the sample spread
    num_samples: int = 5
    batch: int = 256
    seed: int = 0
    results: str = "results"


ROOM_TO_STEER_RULE = ("policy_train's Wilson 95% CI lies above heldout_ood's (in distribution well above "
                      "held-out) and heldout_ood's lower bound is >= 0.02 (held-out clearly above zero)")


def room_to_steer(overall: dict) -> bool:
    """The issue's condition on the base policy, judged on the CIs rather than the point rates."""
    train, held = overall.get("policy_train"), overall.get("heldout_ood")
    if train is None or held is None:
        return False
    return bool(train["ci95"][0] > held["ci95"][1] and held["ci95"][0] >= 0.02)


def sample_spread(env, system, params, tokens_table, rngs, advance, num_samples: int) -> dict[str, float]:
    """Mean pairwise end-effector endpoint distance (m) and gripper-command spread of K samples."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.eval.probe import probe_states
    from dreamsteer_jax.sim import kinematics

    states = probe_states(env, rngs, advance)

    @jax.jit
    def spread(states, keys):
        def one(state, key):
            obs = env.observe(state)
            tokens = tokens_table[state.target_object, state.receptacle]
            chunks = system.policy.sample(params.policy, obs, tokens, key, num_samples)  # [K, H+1, 8]
            end = jax.vmap(lambda q: kinematics.fk(q)[0])(chunks[:, -1, :7])  # [K, 3]
            pair = jnp.linalg.norm(end[:, None] - end[None], axis=-1)
            grip = jnp.abs(chunks[:, None, -1, 7] - chunks[None, :, -1, 7])
            travel = jnp.linalg.norm(end - kinematics.fk(obs.joint_pos)[0], axis=-1).mean()
            n = num_samples * (num_samples - 1)
            return pair.sum() / n, grip.sum() / n, travel

        return jax.vmap(one)(states, keys)

    keys = jax.random.split(jax.random.fold_in(rngs[0], 7), rngs.shape[0])
    ee, grip, travel = (np.asarray(x) for x in spread(states, keys))
    return {"ee_endpoint_pairwise_m": float(ee.mean()), "ee_endpoint_pairwise_m_std": float(ee.std()),
            "gripper_pairwise": float(grip.mean()), "ee_travel_m": float(travel.mean()), "states": int(ee.size)}


def main(args: Args) -> None:
    import jax
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.eval.closed_loop import instruction_table, run_episodes, summarize
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env
    from dreamsteer_jax.steer.pipeline import method_config

    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    steer_cfg, meth = method_config("policy", cfg.steer, max_samples=args.num_samples)
    rows, spread = [], {}
    for i, task in enumerate(args.tasks):
        env = make_env(task, cfg.env)
        res = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, meth, args.trials,
                           seed=args.seed + 10 * i, batch=args.batch)
        succ, cont = summarize(env, res, "success"), summarize(env, res, "contact")
        for obj, r in [("all", succ["overall"]), *succ["per_object"].items()]:
            c = cont["overall"] if obj == "all" else cont["per_object"][obj]
            rows.append({"task": task, "object": obj, **r, "contacts": c["successes"], "contact_rate": c["rate"],
                         "mean_final_progress": succ["mean_final_progress"] if obj == "all" else None})
        print(rows[-len(succ["per_object"]) - 1], flush=True)
        keys = jax.random.split(jax.random.key(args.seed + 10 * i + 1), args.spread_states)
        advance = np.random.default_rng(args.seed + i).integers(0, env.cfg.episode_length // 2, args.spread_states)
        spread[task] = sample_spread(env, system, params, jax.numpy.asarray(instruction_table(env, tok)), keys,
                                     advance, args.num_samples)
        print(task, spread[task], flush=True)
    overall = {r["task"]: {"rate": r["rate"], "ci95": r["ci95"], "contact_rate": r["contact_rate"]}
               for r in rows if r["object"] == "all"}
    summary = {"success": overall, "spread": spread, "room_to_steer": room_to_steer(overall),
               "room_to_steer_rule": ROOM_TO_STEER_RULE}
    meta = run_meta("policy_quality", args.preset, args.seed, time.time() - t0,
                    config=dataclasses.asdict(args), bundle=bundle_id)
    write_results("policy_quality", rows, summary, meta, args.results,
                  columns=["task", "object", "trials", "successes", "rate", "ci95", "contacts", "contact_rate"])
    print(summary, flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
