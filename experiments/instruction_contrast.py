"""Does the value model read WHICH object the instruction names? Scores true clips of the scripted
expert under the episode's own instruction and under instructions naming other objects: in the
paper's four instruction-following scenes (``--task instruction_following``, the default) the
scene's three distractors; in ``--task world_train`` (the objects the critic is trained on) the
task's other objects.

    python experiments/instruction_contrast.py --episodes 32            # generates the episodes
    python experiments/instruction_contrast.py --data DIR --checkpoints runs/sim_bundle
    python experiments/instruction_contrast.py --data DIR --ensemble-with runs/b1 runs/b2  # + the shipped critic

Table 3 asks exactly this of the critic: with true rollouts (``oracle_world``) the shipped one
reaches the named object less often than the unsteered policy. Metrics over the clips in which
the expert makes progress on its target (gain > ``min_gain``): ``instruction_accuracy``, the share
whose own instruction scores above every other one (chance: one over their number), and
``instruction_gap``, own score minus the mean other score. Writes
``results/instruction_contrast.{json,md}`` (one row per target object, one ``all`` row); each scene row
keeps its clips' outcomes (``correct_bits``), so two critics probed on the same clips can be compared
paired: ``--paired-with EARLIER.json`` adds this run's accuracy minus that file's to the summary.
``--ensemble-with`` probes a score-averaged ensemble: every clip and instruction is scored by the critic of
``--checkpoints`` and by those of the named bundles, and the probe reads the mean of their scores.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None  # bundle folder; default: the one shipped for the preset
    preset: str = "sim"
    task: str = "instruction_following"  # or world_train
    data: str | None = None  # expert episodes of --task; default: generate --episodes of them
    episodes: int = 32
    horizon: int = 10  # frames after the first of each clip (the steering horizon H)
    stride: int = 5  # control steps between the starts of an episode's clips
    min_gain: float = 0.05  # clips with at least this true progress gain are scored
    batch: int = 64  # clips scored per compiled call
    seed: int = 0
    results: str = "results"
    # an earlier instruction_contrast.json probed on the same clips (same data, horizon, stride, min_gain):
    # the summary gets ``paired_vs`` = this run's accuracy minus that one's, paired over the clips
    paired_with: str | None = None
    # more bundle folders whose critics score the same clips: the probe reads the mean of all the critics' scores
    ensemble_with: tuple[str, ...] = ()


def other_instructions(instruction: str, task) -> list[str]:
    """Instructions with the receptacle of ``instruction`` naming other objects: for the target of
    an instruction-following scene its three distractors (``sim.tasks.IF_SCENES`` order), else
    every other object of ``task``."""
    from dreamsteer_jax.models.text import format_instruction, parse_instruction
    from dreamsteer_jax.sim.tasks import IF_SCENES

    named, rec = parse_instruction(instruction)
    by_display = {o.display_name: o.name for o in task.objects}
    display = {o.name: o.display_name for o in task.objects}
    target = by_display[named]
    others = IF_SCENES[target][0] if target in IF_SCENES else [n for n in display if n != target]
    return [format_instruction(display[d], rec) for d in others]


def clip_starts(valid, horizon: int, stride: int) -> list[tuple[int, int]]:
    """(episode, t) of every clip t..t+horizon of valid steps, t a multiple of ``stride``."""
    import numpy as np

    out = []
    for e in range(valid.shape[0]):
        n = int(np.asarray(valid[e]).sum())
        out += [(e, t) for t in range(0, n - horizon, stride)]
    return out


def scene_bits(rows: list[dict], which: str) -> dict[str, str]:
    """``{scene: correct_bits}`` of a file's scene rows; ValueError naming ``which`` file lacks them."""
    out = {r["scene"]: r.get("correct_bits") for r in rows if r["scene"] != "all"}
    if not out or None in out.values():
        raise ValueError(f"paired_accuracy: the {which} rows carry no correct_bits per scene (files written "
                         "before session 41); probe that critic again")
    return out


def paired_accuracy(rows: list[dict], earlier: list[dict], clips_sha1: str | None = None,
                    earlier_sha1: str | None = None) -> dict:
    """``metrics.paired_difference`` of clip correctness, ``rows`` minus ``earlier`` (each a file's scene
    rows with ``correct_bits``), over all scenes and per scene. Refuses rows of other clips: a scene
    missing from either, other clip counts, other clip pixels (``clips_sha1`` of both summaries, when
    both are given: episodes generated on another device can differ), or no ``correct_bits`` (files
    written before session 41)."""
    from dreamsteer_jax.eval.metrics import paired_difference, pool_paired_bits

    now, then = scene_bits(rows, "new"), scene_bits(earlier, "earlier")
    counts = lambda d: {k: len(v) for k, v in d.items()}  # noqa: E731
    if counts(now) != counts(then):
        raise ValueError(f"paired_accuracy: the two files probed other clips: clips per scene {counts(now)} "
                         f"here, {counts(then)} in the earlier file")
    if clips_sha1 is not None and earlier_sha1 is not None and clips_sha1 != earlier_sha1:
        raise ValueError(f"paired_accuracy: the two files probed other clips: clips_sha1 {clips_sha1} here, "
                         f"{earlier_sha1} in the earlier file (regenerate the clips once and probe both critics)")
    out = {"all": paired_difference(*pool_paired_bits((now[k], then[k]) for k in now))}
    out.update({k: paired_difference(*pool_paired_bits([(now[k], then[k])])) for k in now if len(now[k]) > 1})
    return out


def main(args: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.data.generate import generate_dataset
    from dreamsteer_jax.data.shards import load_shard, read_manifest
    from dreamsteer_jax.eval.metrics import outcome_bits
    from dreamsteer_jax.eval.report import run_meta, write_results
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.tasks import get_task
    from dreamsteer_jax.steer.pipeline import score_frames

    earlier = None
    if args.paired_with is not None:  # checked before anything is probed
        earlier = json.loads(Path(args.paired_with).read_text())
        scene_bits(earlier["rows"], f"--paired-with {args.paired_with}")
    t0 = time.time()
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    critics = [(system, params)]
    for path in args.ensemble_with:  # members score the clips cut for --checkpoints' critic: the same view and size
        member_cfg, member_system, member_params = load_bundle(path, args.preset)
        for field, want, got in (("steer.score_view", cfg.steer.score_view, member_cfg.steer.score_view),
                                 ("value.image_size", cfg.value.image_size, member_cfg.value.image_size)):
            if got != want:
                raise ValueError(f"--ensemble-with {path}: {field} expected {want} (as --checkpoints), got {got}")
        critics.append((member_system, member_params))
    task = get_task(args.task)
    data, generated = args.data, None
    if data is None:  # generated episodes are removed once scored
        generated = tempfile.TemporaryDirectory(prefix="instruction_contrast_")
        data = generated.name
        generate_dataset("expert", args.task, args.episodes, data, preset=args.preset, seed=args.seed,
                         batch=min(args.episodes, 64))
    view, h = cfg.steer.score_view, args.horizon
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    def scorer(critic_system, critic_params):  # one per critic: their configs may differ (e.g. the localisation head)
        return jax.jit(jax.vmap(lambda clip, t: score_frames(critic_system, critic_params, clip[0], clip[1:], t)))

    scorers = [scorer(*critic) for critic in critics]

    def score(clips, tokens):  # the critics' mean trajectory score per clip
        return np.mean([np.asarray(f(clips, tokens)) for f in scorers], axis=0)

    own, alt, gains, scenes = [], [], [], []
    clips_sha1 = hashlib.sha1()  # of the scored clips' pixels, in order: tells whether two runs scored the same clips
    for shard in read_manifest(data)["shards"]:
        arrays, meta = load_shard(data, shard["name"])
        starts = [(e, t) for e, t in clip_starts(arrays["valid"], h, args.stride)
                  if arrays["progress"][e, t + h] - arrays["progress"][e, t] >= args.min_gain]
        for i in range(0, len(starts), args.batch):
            part = starts[i:i + args.batch]
            padded = part + part[-1:] * (args.batch - len(part))  # one batch shape: one compile
            host_clips = np.stack([arrays["images"][e, t:t + h + 1, view] for e, t in padded])
            clips_sha1.update(np.ascontiguousarray(host_clips[:len(part)]).tobytes())
            clips = jnp.asarray(host_clips)
            texts = [[meta[e]["instruction"], *other_instructions(meta[e]["instruction"], task)] for e, _ in padded]
            scores = np.stack([score(clips, jnp.asarray(tok.encode_batch([tx[k] for tx in texts])[0]))
                               for k in range(len(texts[0]))], axis=1)[:len(part)]  # [N, 1 + others]: own first
            own.append(scores[:, 0])
            alt.append(scores[:, 1:])
            gains += [float(arrays["progress"][e, t + h] - arrays["progress"][e, t]) for e, t in part]
            scenes += [text_lib.parse_instruction(meta[e]["instruction"])[0] for e, _ in part]
    if generated is not None:
        generated.cleanup()
    if not own:
        raise ValueError(f"no clip of {h + 1} valid steps gains >= {args.min_gain} progress in {data}")
    own, alt, scenes = np.concatenate(own), np.concatenate(alt), np.asarray(scenes)
    correct = own > alt.max(axis=1)  # [clips]: the own instruction scores above every other one

    def row(name: str, m) -> dict:
        return {"scene": str(name), "clips": int(m.sum()), "own_score": float(own[m].mean()),
                "distractor_score": float(alt[m].mean()),
                "instruction_gap": float((own[m] - alt[m].mean(axis=1)).mean()),
                "instruction_accuracy": float(correct[m].mean()),
                "chance_accuracy": 1.0 / (1 + alt.shape[1])}

    rows = [{**row(s, scenes == s), "correct_bits": outcome_bits(correct[scenes == s])}
            for s in dict.fromkeys(scenes)] + [row("all", np.ones(len(own), bool))]
    for r in rows:
        print(r, flush=True)
    summary = {k: rows[-1][k] for k in ("instruction_accuracy", "chance_accuracy", "instruction_gap", "clips")}
    summary.update(task=args.task, mean_true_gain=float(np.mean(gains)), clips_sha1=clips_sha1.hexdigest())
    bundle_id = fingerprint(args.checkpoints, args.preset)
    if args.ensemble_with:  # the critics whose scores were averaged, --checkpoints' first
        summary["ensemble"] = [bundle_id] + [fingerprint(p, args.preset) for p in args.ensemble_with]
    if earlier is not None:
        summary["paired_vs"] = {"file": args.paired_with, "bundle": earlier["meta"].get("bundle"),
                                **paired_accuracy(rows, earlier["rows"], summary["clips_sha1"],
                                                  earlier["summary"].get("clips_sha1"))}
        print("paired vs", args.paired_with, summary["paired_vs"]["all"], flush=True)
    meta_out = run_meta("instruction_contrast", args.preset, args.seed, time.time() - t0,
                        config=dataclasses.asdict(args), bundle=bundle_id)
    write_results("instruction_contrast", rows, summary, meta_out, args.results,
                  columns=[k for k in rows[-1]])  # the Markdown table leaves the bit strings out


if __name__ == "__main__":
    main(tyro.cli(Args))
