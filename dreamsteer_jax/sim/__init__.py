"""The MJX Franka Panda pick-and-place benchmark.

Modules: ``catalogue`` (objects, receptacles, procedural objects), ``scene`` (MjModel of a task),
``kinematics`` (FK / Jacobian / IK / joint chunk -> deltas in JAX), ``tasks`` (registry, instruction
text, predicates), ``env`` (pure reset / step / observe / privileged), ``expert`` (scripted data
policies, ``evaluate_expert``), ``render`` (the JAX ray caster).

The common entry points are importable from here lazily (importing MJX is slow), e.g.
``from dreamsteer_jax.sim import make_env``.
"""

import importlib

_LAZY = {
    "make_env": "env", "Env": "env", "EnvConfig": "env", "EnvState": "env", "Privileged": "env",
    "PRESETS": "env", "check_action": "env", "rollout": "env",
    "get_task": "tasks", "task_names": "tasks",
    "load_catalogue": "catalogue",
    "expert_action": "expert", "play_action": "expert", "primitives_action": "expert",
    "expert_branches_action": "expert",
    "ExpertNoise": "expert", "evaluate_expert": "expert", "run_episodes": "expert",
    "fk": "kinematics", "ik": "kinematics", "jacobian": "kinematics", "joint_chunk_to_deltas": "kinematics",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
