"""Trainer, checkpointing and sharding tests on a tiny regression problem (CPU)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamsteer_jax.train import checkpoint, sharding
from dreamsteer_jax.train.trainer import TrainConfig, fit, lr_at, make_optimizer


class Tiny(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(3, 16, rngs=rngs)
        self.l2 = nnx.Linear(16, 1, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.gelu(self.l1(x)))[..., 0]


W_TRUE = np.array([1.0, -2.0, 0.5], np.float32)


def get_batch(step: int, batch_size: int = 8) -> dict:
    rs = np.random.default_rng(step)
    x = rs.normal(size=(batch_size, 3)).astype(np.float32)
    return {"x": x, "y": x @ W_TRUE, "instruction": np.array(["pick"] * batch_size, dtype=object)}


def mse(model, batch, rng):
    err = model(batch["x"]) - batch["y"]
    return jnp.mean(err.astype(jnp.float32) ** 2), {"abs_err": jnp.mean(jnp.abs(err))}


def noisy_mse(model, batch, rng):  # uses the rng: resumed runs must see the same per-step keys
    x = batch["x"] + 0.01 * jax.random.normal(rng, batch["x"].shape)
    return jnp.mean((model(x) - batch["y"]) ** 2), {}


CFG = TrainConfig(steps=30, batch_size=8, lr=5e-2, warmup_steps=3, log_every=5, ckpt_every=10)


def params_of(model):
    return jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model, nnx.Param)))


def test_lr_schedule_warmup_and_cosine():
    def sched(step):
        return lr_at(CFG, step, CFG.steps)

    assert float(sched(0)) == 0.0
    assert float(sched(3)) == pytest.approx(CFG.lr)
    assert float(sched(CFG.steps)) == pytest.approx(0.05 * CFG.lr)
    vals = [float(sched(s)) for s in range(3, CFG.steps + 1)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


@pytest.mark.parametrize("warmup, total", [(3, 30), (0, 10), (50, 20), (1, 1)])
def test_lr_at_is_optaxs_warmup_cosine_and_takes_a_traced_end(warmup, total):
    """lr_at matches optax.warmup_cosine_decay_schedule, also when the end is traced (one compile
    serves every schedule length)."""
    import optax

    from dreamsteer_jax.train.trainer import END_LR_FRACTION, lr_at

    cfg = TrainConfig(steps=total, lr=0.3, warmup_steps=warmup)
    w = min(warmup, total - 1)
    ref = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, w, max(total, w + 1), cfg.lr * END_LR_FRACTION)
    traced = jax.jit(lambda step, end: lr_at(cfg, step, end))
    for step in range(0, total + 3):
        assert float(traced(step, total)) == pytest.approx(float(ref(step)), rel=1e-5, abs=1e-7)
    assert traced._cache_size() == 1


def test_a_shortened_schedule_is_the_whole_one_compressed():
    """Cut to a fraction of cfg.steps (a time limit), the warmup shrinks in proportion, so the run
    still reaches the peak early and anneals to the end value."""
    from dreamsteer_jax.train.trainer import END_LR_FRACTION, lr_at

    cfg = TrainConfig(steps=2500, lr=3e-4, warmup_steps=200)
    assert float(lr_at(cfg, 200, 2500)) == pytest.approx(cfg.lr)
    assert float(lr_at(cfg, 5, 52)) == pytest.approx(cfg.lr, rel=2e-3)  # warmup 200 * 52 / 2500 = 4.16
    assert float(lr_at(cfg, 3, 52)) < cfg.lr
    assert float(lr_at(cfg, 52, 52)) == pytest.approx(cfg.lr * END_LR_FRACTION, rel=1e-4)
    assert float(lr_at(cfg, 40, 52)) < 0.3 * cfg.lr


def test_optimizer_clips_global_norm():
    cfg = TrainConfig(steps=10, lr=1.0, warmup_steps=0, weight_decay=0.0, grad_clip=0.5)
    tx = make_optimizer(cfg)
    p = {"w": jnp.zeros((4, 4))}
    state = tx.init(p)
    # Clipping at 0.5 scales a norm-100 gradient to 0.5 before Adam: its first moment is bounded.
    _, state = tx.update({"w": jnp.full((4, 4), 25.0)}, state, p)
    mu = state[1][0].mu["w"]
    assert float(jnp.linalg.norm(mu)) == pytest.approx(0.1 * 0.5, rel=1e-4)


@pytest.mark.parametrize(
    "kwargs,field", [({"steps": 0}, "steps"), ({"lr": 0.0}, "lr"), ({"weight_decay": -1.0}, "weight_decay")]
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**kwargs)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("fit"))
    calls = {"mse": 0, "noisy": 0}

    def counted(name, fn):
        def wrapped(model, batch, rng):
            calls[name] += 1  # Python side effect: runs once per trace
            return fn(model, batch, rng)

        return wrapped

    model = Tiny(nnx.Rngs(0))
    before = params_of(model)
    trained_model, hist = fit(
        model,
        {"mse": counted("mse", mse), "noisy": counted("noisy", noisy_mse)},
        lambda s: "mse" if s % 3 else "noisy",
        get_batch,
        CFG,
        out,
        progress=False,
    )
    return dict(out=out, model=trained_model, hist=hist, calls=calls, before=before, original=model)


def test_fit_loss_falls_and_logs(trained):
    hist = trained["hist"]
    assert [r["step"] for r in hist] == [5, 10, 15, 20, 25, 30]
    assert hist[-1]["loss"] < 0.2 * hist[0]["loss"]
    for key in ("loss", "grad_norm", "lr", "steps_per_s", "objective"):
        assert key in hist[-1]
    with open(os.path.join(trained["out"], "metrics.jsonl")) as f:
        rows = [json.loads(ln) for ln in f]
    assert [r["step"] for r in rows] == [r["step"] for r in hist]
    assert sorted(os.listdir(os.path.join(trained["out"], "checkpoints"))) == ["10", "20", "30"]


def test_each_objective_traced_once(trained):
    assert trained["calls"] == {"mse": 1, "noisy": 1}


def test_input_module_untouched(trained):
    chex_equal = jax.tree.map(np.array_equal, trained["before"], params_of(trained["original"]))
    assert all(jax.tree.leaves(chex_equal))


def test_rerun_when_finished_is_a_noop_restore(trained):
    model, hist = fit(Tiny(nnx.Rngs(1)), {"mse": mse}, lambda s: "mse", get_batch, CFG, trained["out"], progress=False)
    assert hist == []
    jax.tree.map(np.testing.assert_array_equal, params_of(model), params_of(trained["model"]))


class Crash(Exception):
    pass


def test_resume_continues_identically(tmp_path, trained):
    def crashing(step):
        if step == 20:
            raise Crash
        return get_batch(step)

    losses = {"mse": mse, "noisy": noisy_mse}
    sched = lambda s: "mse" if s % 3 else "noisy"  # noqa: E731
    with pytest.raises(Crash):
        fit(Tiny(nnx.Rngs(0)), losses, sched, crashing, CFG, str(tmp_path), progress=False)
    # A different init proves the parameters really come from the checkpoint.
    model, hist = fit(Tiny(nnx.Rngs(7)), losses, sched, get_batch, CFG, str(tmp_path), progress=False)
    assert hist[0]["step"] == 25
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7), params_of(model), params_of(trained["model"])
    )
    with open(tmp_path / "metrics.jsonl") as f:
        assert [json.loads(ln)["step"] for ln in f] == [5, 10, 15, 20, 25, 30]


def test_save_load_model_roundtrip(tmp_path, trained):
    path = str(tmp_path / "bundle")
    checkpoint.save_model(trained["model"], path)
    loaded = checkpoint.load_model(Tiny(nnx.Rngs(3)), path)
    x = get_batch(99)["x"]
    np.testing.assert_array_equal(np.asarray(loaded(x)), np.asarray(trained["model"](x)))
    with pytest.raises(ValueError, match="does not match|shapes"):
        checkpoint.load_model(nnx.Linear(3, 2, rngs=nnx.Rngs(0)), path)
    with pytest.raises(FileNotFoundError):
        checkpoint.load_model(Tiny(nnx.Rngs(3)), str(tmp_path / "missing"))


def test_bad_schedule_and_batch_errors():
    cfg = TrainConfig(steps=2, warmup_steps=0)
    with pytest.raises(KeyError, match="'nope'"):
        fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "nope", get_batch, cfg, None, progress=False)
    with pytest.raises(ValueError, match="losses"):
        fit(Tiny(nnx.Rngs(0)), {}, lambda s: "mse", get_batch, cfg, None, progress=False)
    mesh = sharding.make_mesh(1)
    with pytest.raises(ValueError, match="n_devices"):
        sharding.make_mesh(len(jax.devices()) + 1)
    assert set(sharding.shard_batch(get_batch(0), mesh)) == {"x", "y"}  # str leaves dropped


def test_bf16_compute_keeps_f32_params():
    cfg = TrainConfig(steps=20, lr=1e-2, warmup_steps=2, bf16=True, log_every=10)
    model, hist = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", get_batch, cfg, None, progress=False)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params_of(model)))
    assert hist[-1]["loss"] < hist[0]["loss"]


MULTI_DEVICE_SCRIPT = textwrap.dedent(
    """
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
    os.environ["JAX_PLATFORMS"] = "cpu"
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    from flax import nnx
    from test_trainer import Tiny, get_batch, mse, CFG, params_of
    from dreamsteer_jax.train.sharding import make_mesh
    from dreamsteer_jax.train.trainer import fit
    assert len(jax.devices()) == 8, jax.devices()
    out = {{}}
    for n in (1, 8):
        model, hist = fit(Tiny(nnx.Rngs(0)), {{"mse": mse}}, lambda s: "mse", get_batch, CFG,
                          None, mesh=make_mesh(n), progress=False)
        leaves = jax.tree.leaves(params_of(model))
        out[n] = dict(loss=hist[-1]["loss"], flat=np.concatenate([np.ravel(x) for x in leaves]).tolist())
    print("RESULT" + json.dumps(out))
    """
)


def test_data_parallel_8_devices_matches_1():
    script = MULTI_DEVICE_SCRIPT.format(tests=os.path.dirname(__file__))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT"))
    res = json.loads(line[len("RESULT") :])
    np.testing.assert_allclose(res["8"]["flat"], res["1"]["flat"], rtol=1e-4, atol=1e-5)
    assert res["8"]["loss"] < 0.5


def test_time_limit_stops_early_saves_and_resumes(tmp_path):
    import time as time_lib

    def slow_batch(step):
        time_lib.sleep(0.05)
        return get_batch(step)

    cfg = dataclasses.replace(CFG, time_limit_s=0.2)
    _, hist = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", slow_batch, cfg, str(tmp_path), progress=False)
    stopped = hist[-1]["step"]
    assert 1 <= stopped < CFG.steps
    _, hist2 = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", get_batch, CFG, str(tmp_path), progress=False)
    assert hist2[0]["step"] > stopped and hist2[-1]["step"] == CFG.steps
    with pytest.raises(ValueError, match="time_limit_s"):
        dataclasses.replace(CFG, time_limit_s=0.0)


def test_restored_state_is_uncommitted_like_a_fresh_one(tmp_path):
    """Orbax hands back device-committed arrays. Restored leaves must match an uncommitted template,
    or every jitted function fed them compiles again (a new argument mapping)."""
    state = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.zeros((), jnp.int32), "key": jax.random.key(0)}
    manager = checkpoint.make_manager(str(tmp_path / "ckpt"), 2)
    checkpoint.save_state(manager, 3, state)
    manager.wait_until_finished()
    step, restored = checkpoint.restore_latest(manager, state)
    assert step == 3
    for fresh, back in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        assert not fresh.committed and not back.committed
    np.testing.assert_array_equal(restored["w"], state["w"])
    f = jax.jit(lambda s: s["w"].sum() + s["step"])
    f(state)
    f(restored)
    assert f._cache_size() == 1


def test_each_objective_lowers_once_per_run_and_per_resume(tmp_path):
    """An update first called with uncommitted arrays lowers and compiles a second time at step two,
    when its own committed outputs come back (a whole extra compile, which a time-limited run also
    timed as training steps). Counted on lowering, which a persistent compilation cache does not skip."""
    from jax._src import dispatch

    lowered = []

    def listen(event, duration, **kw):
        if event == dispatch.JAXPR_TO_MLIR_MODULE_EVENT and "update" in str(kw.get("fun_name", "")):
            lowered.append(kw["fun_name"])

    losses = {"mse": mse, "noisy": noisy_mse}
    sched = lambda s: "mse" if s % 3 else "noisy"  # noqa: E731
    cfg = dataclasses.replace(CFG, steps=12, ckpt_every=6)
    # batches already on the device (as a loader that puts them there hands them over) make the
    # update's outputs committed
    def committed_batch(step):
        b = get_batch(step)
        return {**b, "x": jax.device_put(b["x"], jax.devices()[0]), "y": jax.device_put(b["y"], jax.devices()[0])}

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        fit(Tiny(nnx.Rngs(0)), losses, sched, committed_batch, dataclasses.replace(cfg, steps=6), str(tmp_path),
            progress=False)
        assert len(lowered) == 2, lowered  # one per objective
        lowered.clear()
        _, hist = fit(Tiny(nnx.Rngs(0)), losses, sched, committed_batch, cfg, str(tmp_path), progress=False)
        assert hist[0]["step"] > 6  # resumed from the checkpoint at step 6
        assert len(lowered) == 2, lowered
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_ema_tracks_params_and_resumes(tmp_path):
    """With ema_decay the returned parameters are the EMA of the raw trajectory (checked against
    a host-side EMA of every step's raw parameters), and a crashed run resumes it exactly."""
    from dreamsteer_jax.train.trainer import ema_decay_at

    cfg = dataclasses.replace(CFG, steps=12, ckpt_every=4, ema_decay=0.9)
    raw_final, _ = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", get_batch,
                       dataclasses.replace(cfg, ema_decay=0.0), None, progress=False)
    seen = []  # the parameters each update starts from, recorded from inside the loss

    def recording(model, batch, rng):
        jax.debug.callback(lambda p: seen.append(jax.tree.map(np.asarray, p)),
                           nnx.to_pure_dict(nnx.state(model, nnx.Param)))
        return mse(model, batch, rng)

    ema_model, _ = fit(Tiny(nnx.Rngs(0)), {"mse": recording}, lambda s: "mse", get_batch, cfg, None, progress=False)
    jax.effects_barrier()
    assert len(seen) == cfg.steps
    ema = seen[0]
    for i, p in enumerate(seen[1:] + [params_of(raw_final)]):  # raw parameters after update i
        d = float(ema_decay_at(i, cfg.ema_decay))
        ema = jax.tree.map(lambda e, x: d * e + (1 - d) * x, ema, p)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731
    jax.tree.map(close, params_of(ema_model), ema)
    assert not all(jax.tree.leaves(jax.tree.map(np.allclose, params_of(ema_model), params_of(raw_final))))

    def crashing(step):
        if step == 6:
            raise Crash
        return get_batch(step)

    with pytest.raises(Crash):
        fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", crashing, cfg, str(tmp_path), progress=False)
    resumed, hist = fit(Tiny(nnx.Rngs(5)), {"mse": mse}, lambda s: "mse", get_batch, cfg, str(tmp_path), progress=False)
    assert hist[0]["step"] > 4
    jax.tree.map(close, params_of(resumed), ema)
    with pytest.raises(ValueError, match="ema_decay"):
        dataclasses.replace(CFG, ema_decay=1.0)


def test_steps_that_fit():
    from dreamsteer_jax.train.trainer import steps_that_fit

    assert steps_that_fit(done=10, steps=100, rate=10.0, seconds_left=100.0) == 100  # reaches the end
    assert steps_that_fit(done=10, steps=100, rate=10.0, seconds_left=5.0) == 10 + 45  # 0.9 of 50 steps
    assert steps_that_fit(done=10, steps=100, rate=10.0, seconds_left=-1.0) == 11  # out of time: one more


def test_time_limit_fits_the_schedule():
    """A run whose rate cannot reach cfg.steps in its time limit ends its cosine decay early (low lr
    at the end), where the same run without fitting stops near the peak lr. The schedule's end is a
    traced input of the update, so ending it early compiles nothing new (one trace)."""
    import time as time_lib

    traces = {"n": 0}

    def counted(model, batch, rng):
        traces["n"] += 1  # runs while tracing only
        return mse(model, batch, rng)

    def slow_batch(step):
        time_lib.sleep(0.04)
        return get_batch(step)

    # 300 steps: the rate is timed over steps 2-16 (under a second), so fitting happens even on a
    # slow machine whose first compile takes a few seconds
    cfg = TrainConfig(steps=300, batch_size=8, lr=1e-2, warmup_steps=5, log_every=1, ckpt_every=1000,
                      time_limit_s=4.0)
    _, fitted = fit(Tiny(nnx.Rngs(0)), {"mse": counted}, lambda s: "mse", slow_batch, cfg, None, progress=False)
    assert traces["n"] == 1
    _, plain = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", slow_batch,
                   dataclasses.replace(cfg, fit_schedule_to_time_limit=False), None, progress=False)
    assert fitted[-1]["step"] < cfg.steps and plain[-1]["step"] < cfg.steps
    assert fitted[-1]["lr"] < 0.4 * cfg.lr
    assert plain[-1]["lr"] > 0.6 * cfg.lr


def test_time_limit_fit_is_checked_again_after_a_slow_start():
    """One slow step in the first rate window (a cold data cache, a compile the trainer cannot see)
    makes the first fit far too short; the check halfway to that end, at the rate since, restores
    the whole schedule, which then fits the time limit easily."""
    import time as time_lib

    def slow_once(step):
        if step == 3:
            time_lib.sleep(2.0)
        return get_batch(step)

    cfg = TrainConfig(steps=300, batch_size=8, lr=1e-2, warmup_steps=5, log_every=50, ckpt_every=1000,
                      time_limit_s=10.0)
    _, history = fit(Tiny(nnx.Rngs(0)), {"mse": mse}, lambda s: "mse", slow_once, cfg, None, progress=False)
    assert history[-1]["step"] == cfg.steps
    assert history[-1]["lr"] < 0.1 * cfg.lr  # the schedule ran to its end: annealed


def test_time_limit_rate_leaves_out_a_new_objectives_compile():
    """A curriculum that switches objective inside the rate window (a warm start past the
    teacher-forcing phase) compiles the new objective there; that compile must not be read as
    slow steps, or the fitted schedule shrinks to a fraction of what the time limit allows."""
    import time as time_lib

    def slow_to_trace(model, batch, rng):
        time_lib.sleep(1.5)  # runs while tracing only: a stand-in for a long compile
        return mse(model, batch, rng)

    cfg = TrainConfig(steps=300, batch_size=8, lr=1e-2, warmup_steps=5, log_every=50, ckpt_every=1000,
                      time_limit_s=8.0)
    _, history = fit(Tiny(nnx.Rngs(0)), {"mse": mse, "slow": slow_to_trace}, lambda s: "mse" if s < 4 else "slow",
                     get_batch, cfg, None, progress=False)
    assert history[-1]["step"] == cfg.steps

