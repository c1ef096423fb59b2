"""Crash-safe training: SIGKILL mid-run, restart, bit-identical result; corrupt or half-written
checkpoints fall back to the previous step; a checkpoint of another model is refused by name.

Data is a small synthetic dataset written with ``data.shards.ShardWriter`` and read back through
``data.loader.WindowLoader`` (deterministic in (seed, step)); the model is a small MLP predicting the
executed action from proprioception, with per-step rng noise so resumed runs must reproduce the
per-step keys too.
"""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamsteer_jax.data.loader import WindowLoader
from dreamsteer_jax.data.shards import ShardWriter
from dreamsteer_jax.train import checkpoint as ckpt
from dreamsteer_jax.train.trainer import TrainConfig, fit

STEPS, CKPT_EVERY = 24, 4
FIELDS = ("joint_pos", "ee_pos", "gripper_width", "actions", "valid")


def write_dataset(path: str, episodes: int = 6, t: int = 12, seed: int = 0) -> None:
    """A dataset folder in the contract layout with random contents (images tiny and blank)."""
    rs = np.random.default_rng(seed)
    n = episodes
    lengths = rs.integers(6, t + 1, size=n)
    valid = np.arange(t)[None, :] < lengths[:, None]
    arrays = {
        "images": np.zeros((n, t, 3, 4, 4, 3), np.uint8),
        "view_mask": np.ones((n, t, 3), bool),
        "joint_pos": rs.normal(size=(n, t, 7)).astype(np.float32),
        "ee_pos": rs.normal(size=(n, t, 3)).astype(np.float32),
        "ee_quat": np.tile(np.array([1, 0, 0, 0], np.float32), (n, t, 1)),
        "gripper_width": rs.uniform(0, 0.08, size=(n, t, 1)).astype(np.float32),
        "actions": (0.05 * rs.normal(size=(n, t, 7))).astype(np.float32),
        "joint_targets": rs.normal(size=(n, t, 8)).astype(np.float32),
        "progress": rs.uniform(size=(n, t)).astype(np.float32),
        "success": np.zeros((n, t), bool),
        "valid": valid,
        "object_id": np.arange(n, dtype=np.int32),
        "episode_success": np.zeros((n,), bool),
    }
    meta = [dict(instruction="put the cube in the bowl", task="synthetic", kind="expert", object="cube")] * n
    w = ShardWriter(path, config={"synthetic": True})
    w.add({k: v[:3] for k, v in arrays.items()}, meta[:3])
    w.add({k: v[3:] for k, v in arrays.items()}, meta[3:])


class ActionMLP(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(11, 32, rngs=rngs)
        self.l2 = nnx.Linear(32, 7, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.gelu(self.l1(x)))


def action_loss(model, batch, rng):
    x = jnp.concatenate([batch["joint_pos"], batch["ee_pos"], batch["gripper_width"]], -1)
    x = x + 0.01 * jax.random.normal(rng, x.shape)
    err = jnp.square(model(x) - batch["actions"]).mean(-1)
    w = batch["valid"].astype(jnp.float32)
    return (err * w).sum() / jnp.maximum(w.sum(), 1.0), {"valid_frac": w.mean()}


def train(data: str, out: str, steps: int = STEPS, sleep: float = 0.0, seed: int = 0):
    loader = WindowLoader(data, window=4, batch_size=4, seed=seed, fields=FIELDS)

    def get_batch(step):
        if sleep:
            time.sleep(sleep)  # slows the run down so the test can kill it mid-way; data unchanged
        return loader.batch(step)

    cfg = TrainConfig(steps=steps, batch_size=4, lr=3e-3, warmup_steps=2, log_every=1, ckpt_every=CKPT_EVERY,
                      keep_checkpoints=3, seed=seed)
    return fit(ActionMLP(nnx.Rngs(0)), {"mse": action_loss}, lambda s: "mse", get_batch, cfg, out, progress=False)


def flat_params(model) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(nnx.state(model, nnx.Param)))[0]
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def assert_bitwise_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), f"{k} differs (max |diff| {np.abs(a[k] - b[k]).max()})"


def complete_steps(out: str) -> list[int]:
    d = os.path.join(out, "checkpoints")
    return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


CHILD = textwrap.dedent(
    """
    import os, sys, json
    import numpy as np
    sys.path.insert(0, {tests!r})
    import dreamsteer_jax, jax
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    from test_resume import train, flat_params
    data, out, sleep, result = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
    model, hist = train(data, out, sleep=sleep)
    np.savez(result, **flat_params(model))
    print("FIRST_STEP", hist[0]["step"] if hist else None, flush=True)
    """
)


def child(data, out, sleep, result) -> list[str]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "dreamsteer_jax",
                                                             "jax_cache"))
    script = CHILD.format(tests=os.path.dirname(os.path.abspath(__file__)))
    return [sys.executable, "-c", script, data, out, str(sleep), result], env


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("data"))
    write_dataset(path)
    return path


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """One uninterrupted in-process run (the bit-for-bit reference of the in-process tests)."""
    out = str(tmp_path_factory.mktemp("ref"))
    model, hist = train(data, out)
    return dict(out=out, params=flat_params(model), hist=hist)


def test_sigkill_mid_run_then_resume_is_bit_identical(data, reference, tmp_path):
    # The run of ``reference`` (uninterrupted, in this process), slowed down in a child process and
    # killed with SIGKILL once a checkpoint is on disk.
    out = str(tmp_path / "killed")
    cmd, env = child(data, out, 0.15, str(tmp_path / "killed.npz"))
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    try:
        while not complete_steps(out):
            assert p.poll() is None, p.communicate()[1][-3000:]
            assert time.time() - t0 < 90, "no checkpoint appeared"
            time.sleep(0.02)
        os.kill(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL
    assert not os.path.exists(tmp_path / "killed.npz")
    saved = complete_steps(out)
    assert saved and saved[-1] < STEPS, saved  # killed mid-run
    last = saved[-1]
    # What a kill during an asynchronous save leaves behind: a temporary step folder. Never read.
    junk = os.path.join(out, "checkpoints", f"{last + CKPT_EVERY}.orbax-checkpoint-tmp-1234567")
    os.makedirs(os.path.join(junk, "default"), exist_ok=True)
    with open(os.path.join(junk, "default", "_METADATA"), "w") as f:
        f.write('{"tree_metadata": {')  # cut short

    # Restart: resumes from the last complete checkpoint and ends bit-identical.
    cmd, env = child(data, out, 0.0, str(tmp_path / "resumed.npz"))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"FIRST_STEP {last + 1}" in proc.stdout, (proc.stdout, saved)
    assert_bitwise_equal(reference["params"], dict(np.load(tmp_path / "resumed.npz")))
    assert not os.path.exists(junk)  # cleaned up when the manager opened the directory
    with open(os.path.join(out, "metrics.jsonl")) as f:
        assert [json.loads(ln)["step"] for ln in f] == list(range(1, STEPS + 1))


def _corrupt_truncate_data(step_dir):
    files = sorted(glob.glob(os.path.join(step_dir, "default", "d", "*")), key=os.path.getsize)
    assert files, os.listdir(step_dir)
    with open(files[-1], "r+b") as f:
        f.truncate(os.path.getsize(files[-1]) // 2)


def _corrupt_delete_manifest(step_dir):
    os.remove(os.path.join(step_dir, "default", "manifest.ocdbt"))


def _corrupt_delete_metadata(step_dir):
    os.remove(os.path.join(step_dir, "default", "_METADATA"))


def _corrupt_empty_metadata(step_dir):
    open(os.path.join(step_dir, "default", "_METADATA"), "w").close()


@pytest.mark.parametrize("corrupt", [_corrupt_truncate_data, _corrupt_delete_manifest, _corrupt_delete_metadata,
                                     _corrupt_empty_metadata])
def test_corrupt_latest_checkpoint_falls_back_to_previous(data, reference, tmp_path, corrupt):
    import shutil

    out = str(tmp_path / "run")
    shutil.copytree(reference["out"], out)
    assert complete_steps(out) == [STEPS - 2 * CKPT_EVERY, STEPS - CKPT_EVERY, STEPS]
    corrupt(os.path.join(out, "checkpoints", str(STEPS)))
    with pytest.warns(ckpt.CorruptCheckpointWarning, match=rf"checkpoint step {STEPS} .* unreadable"):
        model, hist = train(data, out)
    assert hist[0]["step"] == STEPS - CKPT_EVERY + 1
    assert_bitwise_equal(reference["params"], flat_params(model))
    assert complete_steps(out) == [STEPS - 2 * CKPT_EVERY, STEPS - CKPT_EVERY, STEPS]  # re-saved
    quarantined = os.listdir(os.path.join(out, "checkpoints_corrupt"))
    assert len(quarantined) == 1 and quarantined[0].startswith(f"{STEPS}-")


def test_all_checkpoints_corrupt_starts_over(data, reference, tmp_path):
    import shutil

    out = str(tmp_path / "run")
    shutil.copytree(reference["out"], out)
    for s in complete_steps(out):
        _corrupt_delete_manifest(os.path.join(out, "checkpoints", str(s)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model, hist = train(data, out)
    assert sum(issubclass(w.category, ckpt.CorruptCheckpointWarning) for w in caught) == 3
    assert hist[0]["step"] == 1
    assert_bitwise_equal(reference["params"], flat_params(model))


class WiderMLP(ActionMLP):
    def __init__(self, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(11, 48, rngs=rngs)
        self.l2 = nnx.Linear(48, 7, rngs=rngs)


def test_checkpoint_of_another_model_is_refused_by_name(data, reference, tmp_path):
    import shutil

    out = str(tmp_path / "run")
    shutil.copytree(reference["out"], out)
    cfg = TrainConfig(steps=STEPS + 4, batch_size=4, log_every=1, ckpt_every=CKPT_EVERY)
    loader = WindowLoader(data, window=4, batch_size=4, fields=FIELDS)
    with pytest.raises(ckpt.CheckpointMismatchError, match=r"leaf 'params\.l1\.bias': expected shape \(48,\), got \(32,\)"):
        fit(WiderMLP(nnx.Rngs(0)), {"mse": action_loss}, lambda s: "mse", loader.batch, cfg, out, progress=False)
    assert complete_steps(out) == [STEPS - 2 * CKPT_EVERY, STEPS - CKPT_EVERY, STEPS]  # nothing quarantined
    assert not os.path.exists(os.path.join(out, "checkpoints_corrupt"))
