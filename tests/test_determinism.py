"""``dreamsteer eval`` with a seed is deterministic on CPU: two runs in separate processes give
bit-identical per-episode results (success, contact, steps, final progress, target object, the
chosen candidate source and every candidate score at every steering step) and identical JSON.

The runs use a random-weight tiny bundle written to disk (``bundle.save_random_bundle``) and go
through the real CLI (``cli.main(["eval", ...])``). To keep CPU time reasonable the tiny env preset's
episode is shortened to 10 control steps (2 steering steps) inside the child process, and the
per-episode arrays are captured by wrapping ``eval.closed_loop.run_episodes`` (the function the CLI
calls). GPU tolerances are documented in docs/determinism.md.

The bundle kind, task, episode length, K and batch match test_closed_loop's steered episode, and both
modules share an xdist group: with ``--dist loadgroup`` the children load that compiled episode
program from the persistent compilation cache rather than compiling it again.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from dreamsteer_jax.bundle import save_random_bundle

CHILD = textwrap.dedent(
    """
    import dataclasses, json, os, sys
    import numpy as np
    import dreamsteer_jax
    from dreamsteer_jax.sim import env as env_lib
    env_lib.PRESETS["tiny"] = dataclasses.replace(env_lib.PRESETS["tiny"], episode_length=10)
    from dreamsteer_jax.eval import closed_loop
    captured = {}
    _run = closed_loop.run_episodes
    def spy(*args, **kwargs):
        captured["result"] = res = _run(*args, **kwargs)
        return res
    closed_loop.run_episodes = spy
    from dreamsteer_jax.cli import main
    bundle, method, seed, out = sys.argv[1:5]
    main(["eval", "--preset", "tiny", "--checkpoints", bundle, "--method", method, "--task", "policy_train",
          "--trials", "3", "--seed", seed, "--num-samples", "2", "--json"])
    res = captured["result"]
    np.savez(out, **{f.name: np.asarray(getattr(res, f.name)) for f in dataclasses.fields(res)
                     if getattr(res, f.name) is not None})
    """
)


def run_eval(bundle: str, method: str, seed: int, out: str) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "dreamsteer_jax",
                                                             "jax_cache"))
    proc = subprocess.run([sys.executable, "-c", CHILD, bundle, method, str(seed), out], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    summary.pop("wall_s")
    return summary


pytestmark = pytest.mark.xdist_group("closed_loop")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny_bundle")
    save_random_bundle(path, "tiny", seed=0)
    return str(path)


def test_eval_with_a_seed_is_identical_across_runs(bundle, tmp_path):
    a = run_eval(bundle, "full", 7, str(tmp_path / "a.npz"))
    b = run_eval(bundle, "full", 7, str(tmp_path / "b.npz"))
    assert a == b
    ra, rb = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert sorted(ra.files) == sorted(rb.files)
    for k in ra.files:
        assert ra[k].dtype == rb[k].dtype and ra[k].shape == rb[k].shape, k
        assert ra[k].tobytes() == rb[k].tobytes(), f"per-episode {k!r} differs between runs"
    assert ra["scores"].shape == (3, 2, 2 + 8)  # episodes, steering steps, candidates (K=2 + 8 primitives)
    assert np.isfinite(ra["scores"]).all()  # all candidates live: K = num_samples = max_samples
