"""Open-loop probes of the learned components against the true simulator, from the same states
and the same candidate chunks (the basis of wm_quality, value_quality and wm_consistency).

``make_probe(env, system, cfg)`` returns a pure single-state ``probe(params, state, tokens, rng)``:
it samples the steering candidates (K policy samples + 8 primitives), rolls each out both in the
true simulator and in the world model, and returns per candidate and step:

  mse_world_model [C, H]  latent MSE between imagined latents and the encoded true frames
  mse_copy_last   [C, H]  the same for the copy-last-frame baseline (z_hat[t] = z_0)
  score_real      [C]     value trajectory score of the true frames (scored view)
  score_imagined  [C]     value trajectory score of the decoded imagined frames
  score_reconstructed [C] value trajectory score of the true frames passed through the tokenizer
                          (encode -> decode): true dynamics in the decoder's image domain, which
                          separates the world model's errors from the decoder's
  gain            [C]     true privileged progress gain over the chunk
  final_mse_cross [C, C]  latent MSE between candidate i's imagined LAST frame and candidate j's
                          true last frame: an action-blind world model has no smaller diagonal
  final_mse_true_pairs [C, C], final_mse_imagined_pairs [C, C]  the same among true last frames
                          and among imagined ones (how far the chunks' outcomes spread apart)
  real / imagined [C, H, h, w, 3] frames of the scored view (for videos)
  current / current_decoded [h, w, 3] the observed frame of the scored view, and the frame the
                          imagined clips are scored from (through the tokenizer when
                          ``cfg.reconstruct_current``, as steer.pipeline scores it)
  source, actions [C], [C, H, 7] where each candidate came from and its actions

``clip_scores(system, params)`` re-scores a probe batch per step (consecutive, anchored and
cross-candidate pair scores of the imagined and real clips). ``selection(gain, source, pick)``,
``policy_sample_argmax(score, source)``, ``masked_argmax(score, candidate_subset(source, k,
primitives))`` and ``within_state_spearman(a, b, mask)`` (host side, numpy) turn per-state picks
and scores into the offline selection figures the probing experiments report.

``probe_states`` drives a batch of held-out episodes with the noisy expert for a few steps so the
probed states cover reach, grasp and transport, not only the initial scene.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dreamsteer_jax.eval.metrics import standard_error
from dreamsteer_jax.steer.candidates import SOURCE_PRIMITIVE, build_candidates, gripper_command_of
from dreamsteer_jax.steer.pipeline import (SteerConfig, SteerParams, SteerSystem, decode_frame_view, decode_view,
                                          imagine_latents, score_frames, true_rollouts)


def make_probe(env, system: SteerSystem, cfg: SteerConfig):
    def probe(params: SteerParams, state, tokens, rng):
        obs = env.observe(state)
        chunks = system.policy.sample(params.policy, obs, tokens, rng, cfg.max_samples)
        cands = build_candidates(chunks, jnp.int32(cfg.max_samples), jnp.asarray(True), jnp.asarray(True),
                                 cfg.primitive_displacement, gripper_command_of(obs.gripper_width, cfg.open_width))
        images, progress = true_rollouts(env, state, cands.actions)  # [C, H, V, h, w, 3], [C, H]
        encode = lambda im: system.vision.encode(params.vision, im)  # noqa: E731
        z_true = jax.vmap(jax.vmap(encode))(images)
        z0 = encode(obs.images)
        z_hat = imagine_latents(system, params, obs, z0, cands.actions, cfg.world_model_dtype)
        w = obs.view_mask.astype(jnp.float32)[:, None, None]  # [V, 1, 1]
        denom = jnp.sum(w) * z0.shape[-2] * z0.shape[-1]
        # latent MSE over the present views of frames [..., V, P, Dx] -> [...]
        view_mse = lambda d: jnp.sum(d ** 2 * w, axis=(-3, -2, -1)) / denom  # noqa: E731
        mse = lambda a: view_mse(a - z_true)  # noqa: E731
        pair_mse = lambda a, b: view_mse(a[:, None] - b[None])  # noqa: E731  [C, C]
        last_hat, last_true = z_hat[:, -1], z_true[:, -1]  # [C, V, P, Dx]
        v = cfg.score_view
        real = images[:, :, v]
        imagined = decode_view(system, params, z_hat, v)
        current_decoded = (decode_frame_view(system, params, z0, v) if cfg.reconstruct_current
                            else obs.images[v])  # as steer.pipeline scores it
        score = lambda current, frames: jax.vmap(  # noqa: E731
            lambda f: score_frames(system, params, current, f, tokens))(frames)
        return dict(
            mse_world_model=mse(z_hat), mse_copy_last=mse(jnp.broadcast_to(z0, z_true.shape)),
            score_real=score(obs.images[v], real),
            score_imagined=score(current_decoded, imagined),
            score_reconstructed=score(current_decoded, decode_view(system, params, z_true, v)),
            gain=progress[:, -1] - env.privileged(state).progress, real=real, imagined=imagined,
            final_mse_cross=pair_mse(last_hat, last_true), final_mse_true_pairs=pair_mse(last_true, last_true),
            final_mse_imagined_pairs=pair_mse(last_hat, last_hat),
            source=cands.source, actions=cands.actions, current=obs.images[v], current_decoded=current_decoded,
        )

    return probe


def probe_states(env, rngs: jax.Array, advance_steps: np.ndarray):
    """Initial states advanced by ``advance_steps[i]`` noisy-expert control steps (vmapped)."""
    return _advance_fn(env, int(np.max(advance_steps)))(rngs, jnp.asarray(advance_steps))


def pair_scores(progress, current, frames):
    """Per-step consecutive [C, H] and anchored [C, H] progress of clips ``frames`` [C, H, h, w, 3]
    after the ``current`` frame [h, w, 3]; ``progress(a, b)`` is the value model's pair score."""

    def one(fr):
        clip = jnp.concatenate([current[None], fr], 0)
        return jax.vmap(progress)(clip[:-1], clip[1:]), jax.vmap(lambda b: progress(current, b))(fr)

    return jax.vmap(one)(frames)


def cross_scores(progress_matrix, frames):
    """Per-step cross-candidate scores [C, H] of clips ``frames`` [C, H, h, w, 3]: candidate j's
    frame t against every candidate's frame t, ``mean_i progress(frames[i, t], frames[j, t])``
    (``progress_matrix(images [C, ...]) -> [C, C]`` is the value model's). Frames of the same
    step carry the same amount of world-model drift, so this compares like with like."""
    per_step = jax.vmap(progress_matrix, in_axes=1)(frames)  # [H, C, C]
    return per_step.mean(1).T


def clip_scores(system, params):
    """A jitted ``(tokens, out) -> {(frames, rule): [S, C, H]}``: per-step pair scores of a probe
    batch (``out`` from ``eval.probe``), for frames in (imagined, real) and rule in (consecutive,
    anchored, cross; ``cross_scores``). Imagined clips start from the probe's ``current_decoded``
    frame, real ones from its ``current`` frame, as its ``score_imagined`` and ``score_real`` do:
    summed over H, consecutive gives those scores."""

    def one(tokens, current_decoded, current, imagined, real):
        progress = lambda a, b: system.value.progress(params.value, a, b, tokens)  # noqa: E731
        matrix = lambda im: system.value.progress_matrix(params.value, im, tokens)  # noqa: E731
        return ((*pair_scores(progress, current_decoded, imagined), cross_scores(matrix, imagined)),
                (*pair_scores(progress, current, real), cross_scores(matrix, real)))

    batched = jax.jit(jax.vmap(one))

    def score_batch(tokens, out) -> dict:
        per_frames = batched(tokens, out["current_decoded"], out["current"], out["imagined"], out["real"])
        return {(frames, rule): x for frames, scores in zip(("imagined", "real"), per_frames)
                for rule, x in zip(("consecutive", "anchored", "cross"), scores)}

    return score_batch


def selection(gain: np.ndarray, source: np.ndarray, pick: np.ndarray) -> dict:
    """Offline one-step steering: ``pick`` [S] candidate indices into ``gain`` / ``source`` [S, C].
    Returns the mean true gain of the picked candidates (``selection_gain``) with its standard
    error over states (``se``), the share of them that are primitives (``primitive_rate``), and the
    gain over the unsteered pick, the first policy sample (slot 0), paired state by state
    (``over_policy``, ``over_policy_se``): the figure that says whether a selector beats no steering."""
    picked = gain[np.arange(gain.shape[0]), pick]
    lift, lift_se = paired_lift(gain, pick, np.zeros_like(pick))
    return {"selection_gain": float(picked.mean()), "se": standard_error(picked),
            "primitive_rate": float((source[np.arange(gain.shape[0]), pick] >= SOURCE_PRIMITIVE).mean()),
            "over_policy": lift, "over_policy_se": lift_se}


def paired_lift(gain: np.ndarray, pick: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """Mean and standard error over states of the gain [S, C] of ``pick`` [S] minus that of
    ``reference`` [S], state by state (another selector's or another bundle's pick)."""
    idx = np.arange(gain.shape[0])
    diff = gain[idx, pick] - gain[idx, reference]
    return float(diff.mean()), standard_error(diff)


def within_state_spearman(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> dict:
    """How well score ``a`` ranks the candidates of one state as ``b`` does: Spearman's rho over the
    candidates where ``mask`` [S, C] is True, per state, then its mean and standard error over the
    states (``n``) where neither is constant (a constant column has no ranking) and at least two
    candidates are in the mask. Selection only compares candidates of one state, so this is the
    agreement it depends on; pooled over states, a correlation also counts which states are easy."""
    from dreamsteer_jax.eval.metrics import spearman

    rhos = np.array([spearman(a[i][mask[i]], b[i][mask[i]]) for i in range(a.shape[0])
                     if mask[i].sum() >= 2 and np.ptp(a[i][mask[i]]) > 0 and np.ptp(b[i][mask[i]]) > 0])
    return {"mean": float(rhos.mean()) if rhos.size else float("nan"), "se": standard_error(rhos), "n": int(rhos.size)}


def policy_sample_argmax(score: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Per state [S], the index of the highest-``score`` [S, C] candidate among the policy
    samples only (the ``policy+steer`` choice: steering without primitives)."""
    return masked_argmax(score, candidate_subset(source, None, primitives=False))


def candidate_subset(source: np.ndarray, k: int | None, primitives: bool) -> np.ndarray:
    """Boolean mask over ``source`` ids: the first ``k`` policy samples (all when None) and, when
    ``primitives``, the 8 primitives. Policy samples are i.i.d., so the first k of K_max slots are
    a draw of k proposals: one probe at K_max gives the offline selection at every smaller k."""
    is_policy = source < SOURCE_PRIMITIVE
    keep = is_policy if k is None else is_policy & (source < k)
    return keep | (~is_policy & primitives)


def candidate_pools(source: np.ndarray) -> dict[str, np.ndarray]:
    """The two candidate pools every probe reports, as masks [S, C]: ``all`` (policy samples and
    primitives: ``full``) and ``policy_samples`` (``policy+steer``)."""
    return {"all": candidate_subset(source, None, primitives=True),
            "policy_samples": candidate_subset(source, None, primitives=False)}


def masked_argmax(score: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per state [S], the index of the highest ``score`` [S, C] where ``mask`` [S, C] is True."""
    if not np.all(mask.any(-1)):
        raise ValueError("masked_argmax: some state has no candidate in the mask")
    return np.where(mask, score, -np.inf).argmax(-1)


ADVANCE_CYCLE = (0, 15, 30, 45)  # noisy-expert steps before probing: reach, grasp, transport, place
PHASES = ("reach", "grasp", "transport", "place")  # the task phase each ADVANCE_CYCLE entry probes


def probe_advance(n_states: int) -> np.ndarray:
    """Noisy-expert steps [n_states] each probe state of ``probe_batches`` was advanced by: ``ADVANCE_CYCLE``
    in turn, so state i probes phase ``PHASES[i % len(PHASES)]``."""
    return np.resize(np.asarray(ADVANCE_CYCLE), n_states)


def probe_batches(env, system: SteerSystem, cfg: SteerConfig, params: SteerParams, table, n_states: int,
                  batch: int, seed: int, outputs: tuple[str, ...] | None = None):
    """Yields ``(states, tokens, outputs)`` per batch of ``batch`` probe states (the last may be
    shorter): ``n_states`` held-out episodes advanced by ``ADVANCE_CYCLE`` in turn, probed with
    candidates sampled from ``seed``. Every experiment that probes uses these states, so their
    figures are comparable. ``table`` [objects, receptacles, L] holds the instruction tokens.
    ``outputs`` keeps only those probe outputs (default all): the compiled probe then drops the
    work of the others (e.g. the [C, C] last-frame MSEs, which outgrow memory at large K)."""
    if n_states < 1 or batch < 1:
        raise ValueError(f"n_states, batch: expected >= 1, got {n_states}, {batch}")
    full = make_probe(env, system, cfg)

    def one(*args):
        out = full(*args)
        return out if outputs is None else {k: out[k] for k in outputs}

    probe = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
    keys = jax.random.split(jax.random.key(seed), 2 * n_states)
    advance = probe_advance(n_states)
    for start in range(0, n_states, batch):
        sl = slice(start, min(start + batch, n_states))
        states = probe_states(env, keys[:n_states][sl], advance[sl])
        tokens = table[states.target_object, states.receptacle]
        yield states, tokens, probe(params, states, tokens, keys[n_states:][sl])


@functools.lru_cache(maxsize=4)
def _advance_fn(env, max_steps: int):
    """The jitted batch of ``probe_states``, compiled once per (env, max_steps)."""
    from dreamsteer_jax.sim import expert as expert_lib

    noise = expert_lib.policy_noise("noisy_expert")

    def one(rng, n):
        state = env.reset(rng)

        def body(s, t):
            a = expert_lib.expert_action(env, s, jax.random.fold_in(rng, 10_000 + t), noise)
            s_next = env.step(s, a)
            return jax.tree.map(lambda x, y: jnp.where(t < n, x, y), s_next, s), None

        state, _ = jax.lax.scan(body, state, jnp.arange(max_steps))
        return state

    return jax.jit(jax.vmap(one))
