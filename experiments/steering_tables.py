"""The paper's steering tables in simulation, from closed-loop episodes on the GPU.

    python experiments/steering_tables.py --checkpoints runs/sim_bundle --trials 100

Writes (results.md shape; method names are the CLI's):
  results/ood_objects.json            Table 2: policy, policy+steer, random (pi0 + primitives +
                                      random), primitives+steer, full, oracle_world, oracle_all;
                                      per held-out object (phone, mustard, eraser, tape), --trials each
  results/instruction_following.json  Table 3: policy, full and the two oracles on the four
                                      distractor scenes; metric: contact with / grasp attempt on the
                                      named object (the paper's), success reported beside it
  results/proposal_count.json         success vs K in --ks on one held-out object, per method in
                                      --k-methods (policy+steer: the policy samples alone;
                                      full: with the primitives, the paper's)
Every method of a table runs from the same initial scenes (paired rngs). Methods that differ only
in traced flags share one compiled program; the oracles (true-simulator rollouts) need another, and
"policy" / "random" (which ignore the scores) a third without the world model (OOD_RUN_ORDER).

A run cut short (e.g. by a GPU call's time limit) keeps the methods it finished; ``--resume``
continues it: the methods (or K) whose rows the table file in ``--results`` already holds are not
rerun, provided that file was measured with the same weights (``bundle.fingerprint``) and trial
counts; ``meta.parts`` then records where and when each earlier part ran. A larger
``--oracle-trials`` than the file's extends its oracle rows: only the missing episodes (the next
ones of the same scenes) run, and their outcomes are appended (``merge_rows``). With ``--reuse-from OLD``
it also continues a file measured with the bundle in folder OLD, keeping only the rows of methods
that read none of the components the two bundles differ in (``METHOD_READS``,
``bundle.differing_components``): their episodes are the same on both.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import tyro

LEARNED = ("policy", "policy+steer", "random", "primitives+steer", "full")
ORACLES = ("oracle_world", "oracle_all")
# Each group of methods runs as one compiled program with one scorer. "policy" and "random" ignore
# the scores, so they run without the world model, decoder and value (scorer "none"; by the stage
# times in results/latency.md, policy sampling is about a quarter of a scored step). The steering
# rng does not depend on the scorer, so their episodes are the same.
# Table 2's order when a GPU call may be cut: the headline pair (base vs full) first, then the
# oracles that attribute its failures, then the ablations. Rows are written in the paper's order.
OOD_RUN_ORDER = ((("policy",), "none"), (("full",), "world_model"), (ORACLES, "oracle"),
                 (("policy+steer", "primitives+steer"), "world_model"), (("random",), "none"))
INSTRUCTION_RUN_ORDER = ((("policy",), "none"), (("full",), "world_model"), (ORACLES, "oracle"))
# Args fields a resumed table must share with the part it continues. batch and tables may differ:
# episodes are keyed by their index, not by the batch they ran in. oracle_trials may grow (the
# oracles run the first oracle_trials of the same scenes; earlier_part refuses fewer).
RESUME_FIELDS = {"ood_objects": ("preset", "trials", "seed"),
                 "instruction_following": ("preset", "trials", "seed"),
                 "proposal_count": ("preset", "k_object", "k_trials", "k_slots", "seed")}
# The scored methods whose proposals K counts, in the order they run: the policy samples alone
# first, the curve experiments/proposal_probe.py finds most room in (offline, imagination-scored
# full picks primitives and stays flat at K <= 32), then the paper's full set.
K_METHODS = ("policy+steer", "full")
TABLE_K = 5  # policy samples per step in Tables 2 and 3 (method.md)
PROPOSAL_KEY = ("method", "k")  # what tells one measured row of proposal_count from another
# The bundle components (bundle.COMPONENTS) each method's closed-loop episodes read; a row measured on
# an earlier bundle holds for this one when its method reads none of the components that changed.
_EVERY = frozenset({"tokenizer", "world_model", "policy", "value"})
METHOD_READS: dict[str, frozenset[str]] = {
    # scorer "none", first policy sample; the policy encodes images with its own encoder, not the tokenizer
    "policy": frozenset({"policy"}),
    # scorer "none": a uniform pick among the policy samples and the primitives
    "random": frozenset({"policy"}),
    "policy+steer": _EVERY,
    # its policy slots are masked out of the argmax, but the samples still ride in the batched
    # rollout and scoring: counted, conservatively
    "primitives+steer": _EVERY,
    "full": _EVERY,
    # true-simulator frames (the current one too: no encode/decode) scored by the learned value
    "oracle_world": frozenset({"policy", "value"}),
    # true rollout; the value's scores are computed but replaced by the privileged progress gain
    "oracle_all": frozenset({"policy"}),
}
# Config fields besides the four models' that shape every episode: two bundles that differ in one
# share no rows (the env and the steering settings are read from the bundle's config)
EPISODE_CONFIG = ("env", "steer", "execute_steps")


@dataclasses.dataclass(frozen=True)
class Args:
    checkpoints: str | None = None
    preset: str = "sim"
    trials: int = 100  # per object (or scene) per method
    oracle_trials: int | None = None  # default: trials; 0 skips the oracle rows
    tables: tuple[str, ...] = ("ood_objects", "instruction_following", "proposal_count")
    ks: tuple[int, ...] = (1, 3, 5, 7, 16, 32)
    k_methods: tuple[str, ...] = K_METHODS  # in the order they run
    k_object: str = "mustard"
    k_trials: int = 100
    # Compiled policy-slot counts of the K sweep: each K runs with the smallest count >= K (a K above
    # them all with K). Masked slots still run through the world model, so one compile at max(--ks)
    # would make K = 1 cost as much as K = 32; these buckets halve the sweep for two extra compiles.
    k_slots: tuple[int, ...] = (7, 16, 32)
    batch: int = 512  # environments per compiled batch, at most max_lanes // candidate slots
    # Candidate rollouts (environments x candidate slots) one compiled batch may hold. On the H100 the
    # K sweep's 128 environments x 40 slots asked for 76.5 GiB and ran out of memory; 50 x 40 ran,
    # as did 200 x 13 on the H200 (batch, not results: episodes are keyed by index).
    max_lanes: int = 2600
    seed: int = 0
    results: str = "results"
    resume: bool = False  # continue the cut tables in --results instead of starting them again
    # only these methods of ood_objects / instruction_following (None: all); e.g. after retraining
    # only the world model, the methods that use it ("full", "policy+steer", "primitives+steer")
    methods: tuple[str, ...] | None = None
    # with --resume: the folder of the bundle an earlier table file was measured with; its rows of
    # methods that read no component in which that bundle differs from --checkpoints are kept
    reuse_from: str | None = None


def env_batch(batch: int, max_samples: int, max_lanes: int) -> int:
    """Environments per compiled batch: ``batch``, lowered so that batch x (max_samples policy slots +
    the primitives) candidate rollouts stay within ``max_lanes`` (at least one environment)."""
    from dreamsteer_jax.steer.primitives import NUM_PRIMITIVES

    return max(1, min(batch, max_lanes // (max_samples + NUM_PRIMITIVES)))


def slots_for(k: int, k_slots: tuple[int, ...]) -> int:
    """The compiled policy-slot count a sweep over K runs K with: the smallest of ``k_slots`` >= k."""
    return min((n for n in k_slots if n >= k), default=k)


def pick_episodes(env, seed: int, per_object: int, objects: list[str]):
    """Episode-key indices whose reset picks each wanted target object ``per_object`` times."""
    import jax
    import numpy as np

    n = max(64, 8 * per_object * len(env.object_names))
    keys = jax.random.split(jax.random.key(seed), n)
    rng_reset = jax.vmap(lambda k: jax.random.split(k)[0])(keys)  # as closed_loop.make_episode
    targets = np.asarray(jax.jit(jax.vmap(lambda k: env.reset(k).target_object))(rng_reset))
    out = {}
    for name in objects:
        idx = np.flatnonzero(targets == env.object_names.index(name))[:per_object]
        if idx.size < per_object:
            raise RuntimeError(f"only {idx.size} of {n} resets chose {name!r}; raise the pool size")
        out[name] = idx
    return out


def run_table(env, system, params, cfg, tokenizer, methods, episodes_per_object, scorer, batch, seed,
              max_samples=TABLE_K, num_samples=TABLE_K, on_rows=None, on_wall=None):
    """Rows (method, object, trials, successes, contacts...) for ``methods`` sharing one compile.

    Methods run one after another from the same initial scenes; after each, ``on_wall(seconds)``
    and then ``on_rows(rows_so_far)`` are called, so a run cut short keeps the methods it finished
    and their wall time. Returns the rows.
    """
    import numpy as np

    from dreamsteer_jax.eval.closed_loop import run_episodes
    from dreamsteer_jax.eval.metrics import outcome_bits, rate_row
    from dreamsteer_jax.steer.candidates import source_histogram
    from dreamsteer_jax.steer.pipeline import method

    steer_cfg = dataclasses.replace(cfg.steer, scorer=scorer, max_samples=max_samples)
    objects = list(episodes_per_object)
    rng_index = np.concatenate([episodes_per_object[o] for o in objects])
    object_of = np.concatenate([[o] * len(episodes_per_object[o]) for o in objects])
    rows = []
    for m in methods:
        t0 = time.time()
        res = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tokenizer, method(m)[1], len(rng_index),
                           seed=seed, num_samples=num_samples, batch=batch, rng_index=rng_index)
        if on_wall is not None:
            on_wall(time.time() - t0)
        for o in objects:
            sel = object_of == o
            s, c = res.success[sel], res.contact[sel]
            hist = source_histogram(res.chosen_source[sel])  # steering steps per chosen source
            rows.append({"method": m, "object": o, **rate_row(int(s.sum()), int(sel.sum())),
                         "contacts": int(c.sum()), "contact_rate": float(c.mean()),
                         "mean_final_progress": float(res.final_progress[sel].mean()),
                         "policy_choice_rate": hist["policy"] / sum(hist.values()),
                         "chosen_source": hist,  # the policy samples, then each primitive
                         # per-episode outcomes in episode order, for paired comparisons (paired_vs)
                         "success_bits": outcome_bits(s), "contact_bits": outcome_bits(c)})
        print(f"{m}: {len(rng_index)} episodes in {time.time() - t0:.1f} s (first includes compile), "
              f"success {res.success.mean():.3f}, contact {res.contact.mean():.3f}", flush=True)
        if on_rows is not None:
            on_rows(rows)
    return rows


def run_groups(env, system, params, cfg, tokenizer, groups, episodes_per_object, oracle_trials, batch, seed, walls,
               write, prior_rows=(), only=None):
    """``run_table`` for each (methods, scorer) of ``groups`` in turn, from the same scenes (the
    oracle group on the first ``oracle_trials`` per object; skipped at 0), leaving out the methods
    that ``prior_rows`` (an earlier part, ``--resume``) already holds and, given ``only``, those not in
    it; ``write(rows_so_far)`` after every method; ``walls["learned"|"oracles"]`` accumulate wall
    seconds. A prior method with fewer episodes per object than its group now runs (a larger
    ``oracle_trials``) runs only the missing ones, merged into its rows (``merge_rows``). Returns the rows."""
    rows = list(prior_rows)
    for methods, scorer in groups:
        oracle = scorer == "oracle"
        if oracle and not oracle_trials:
            continue
        eps = {o: i[:oracle_trials] for o, i in episodes_per_object.items()} if oracle else episodes_per_object
        key = "oracles" if oracle else "learned"

        def add_wall(seconds, key=key):
            walls[key] = walls.get(key, 0.0) + seconds

        have = {(r["method"], r["object"]): r["trials"] for r in rows}
        wanted = [m for m in methods if only is None or m in only]
        # methods with the same earlier episode counts (none: 0) share one run of the missing episodes
        todo: dict[tuple[int, ...], list[str]] = {}
        for m in wanted:
            counts = tuple(have.get((m, o), 0) for o in eps)
            if any(n < len(eps[o]) for n, o in zip(counts, eps)):
                todo.setdefault(counts, []).append(m)
        for counts, ms in todo.items():
            missing = {o: eps[o][n:] for n, o in zip(counts, eps) if n < len(eps[o])}
            earlier = [r for r in rows if r["method"] in ms]  # none for methods not run before
            done = [r for r in rows if r["method"] not in ms]
            new = run_table(env, system, params, cfg, tokenizer, tuple(ms), missing, scorer, batch, seed,
                            on_rows=lambda r, done=done, earlier=earlier: write(done + merge_rows(earlier, r)),
                            on_wall=add_wall)
            rows = done + merge_rows(earlier, new)
    return rows


def merge_rows(earlier: list[dict], later: list[dict]) -> list[dict]:
    """Rows of one table part extended by the next episodes of the same (method, object): counts
    add up, rates and intervals are recomputed, the per-episode bits are appended in episode order
    (``paired_vs`` pairs them by position). The chosen-source histograms add up where both parts
    have one; otherwise ``policy_choice_rate`` becomes None (files before chosen_source lack the
    step counts to weight it). ``merged_trials`` lists each part's episode count. Rows of ``earlier``
    with no continuation in ``later`` are kept as they are, in ``earlier``'s order, then the rest
    (with ``earlier`` empty: ``later`` as it is)."""
    from dreamsteer_jax.eval.metrics import rate_row

    by_key = {(r["method"], r["object"]): r for r in later}
    out = []
    for a in earlier:
        b = by_key.pop((a["method"], a["object"]), None)
        if b is None:
            out.append(a)
            continue
        for bits in ("success_bits", "contact_bits"):
            if bits not in a:
                raise ValueError(f"merge_rows: the earlier row of {a['method']} / {a['object']} has no {bits!r} "
                                 "(a file from before per-episode outcomes); rerun that method instead")
        n = a["trials"] + b["trials"]
        row = {**a, **rate_row(a["successes"] + b["successes"], n),
               "contacts": a["contacts"] + b["contacts"], "contact_rate": (a["contacts"] + b["contacts"]) / n,
               "mean_final_progress": (a["mean_final_progress"] * a["trials"] + b["mean_final_progress"] * b["trials"]) / n,
               "success_bits": a["success_bits"] + b["success_bits"], "contact_bits": a["contact_bits"] + b["contact_bits"],
               "merged_trials": a.get("merged_trials", [a["trials"]]) + [b["trials"]]}
        if "chosen_source" in a and "chosen_source" in b:
            hist = {k: a["chosen_source"].get(k, 0) + b["chosen_source"].get(k, 0)
                    for k in dict.fromkeys([*a["chosen_source"], *b["chosen_source"]])}
            row.update(chosen_source=hist, policy_choice_rate=hist["policy"] / sum(hist.values()))
        else:
            row.pop("chosen_source", None)
            row["policy_choice_rate"] = None
        out.append(row)
    return out + list(by_key.values())


def write_table(name: str, rows: list[dict], summary: dict, meta: dict, results: str, **kwargs) -> None:
    """``report.write_results`` (JSON + Markdown), then the table's plot beside them (``<name>.png``,
    ``eval.table_plots``; skipped with a message where matplotlib is missing)."""
    from dreamsteer_jax.eval.report import write_results
    from dreamsteer_jax.eval.table_plots import plot_table

    write_results(name, rows, summary, meta, results, **kwargs)
    try:
        plot_table(name, rows, summary, Path(results) / f"{name}.png")
    except ImportError as e:
        print(f"skipped {name}.png: {e}", flush=True)


@dataclasses.dataclass(frozen=True)
class EarlierBundle:
    """The bundle ``--reuse-from`` names: its ``bundle.fingerprint`` and the ``bundle.COMPONENTS``
    in which it differs from this run's (``bundle.differing_components``)."""

    fingerprint: str
    changed: frozenset[str]


def earlier_bundle(args: Args) -> EarlierBundle | None:
    """The ``--reuse-from`` bundle (None without it), read before anything compiles. ValueError for
    ``--reuse-from`` without ``--resume``, a folder that holds no bundle, or a bundle whose episode
    settings (``EPISODE_CONFIG``: env, steering, execute_steps) differ from this one's, naming the
    first differing field (then no method's episodes are the same)."""
    if args.reuse_from is None:
        return None
    from dreamsteer_jax.bundle import (bundle_config, bundled_path, config_difference, differing_components, fingerprint,
                                       has_bundle)

    if not args.resume:
        raise ValueError("Args.reuse_from: only with --resume (it names the bundle of the table files to continue)")
    if not has_bundle(args.reuse_from, args.preset):
        raise ValueError(f"Args.reuse_from: {args.reuse_from!r} holds no checkpoint bundle "
                         "(bundle.json and a folder per component)")
    this = args.checkpoints if args.checkpoints is not None else bundled_path(args.preset)
    old_cfg, new_cfg = (bundle_config(p, args.preset) for p in (args.reuse_from, this))
    for field in EPISODE_CONFIG:
        diff = config_difference(json.loads(json.dumps(dataclasses.asdict(old_cfg)[field])), getattr(new_cfg, field),
                                 f"config.{field}", sides=(f"{args.reuse_from} (--reuse-from)", f"{this} (--checkpoints)"))
        if diff:
            raise ValueError(f"Args.reuse_from: the bundles' episode settings differ, so no method's episodes carry "
                             f"over: {diff}")
    return EarlierBundle(fingerprint(args.reuse_from, args.preset),
                         frozenset(differing_components(args.reuse_from, this, args.preset)))


def earlier_part(args: Args, name: str, bundle_id: str, key: str = "method", reuse: EarlierBundle | None = None):
    """What ``--resume`` continues from: (rows, parts, summary) of table ``name`` in ``--results``,
    i.e. its measured rows (not the pooled "average" ones), the provenance of each earlier part
    (commit, device, date, wall, and the ``key`` values it measured) and its summary; ``([], [], {})``
    without ``--resume`` or a file. Refuses a file measured with other weights or another
    ``RESUME_FIELDS`` value, naming the field and both values. ``key`` names the row field (or
    fields, joined with "@") that tells one measured part from another.

    Given ``reuse`` (``earlier_bundle``), a file measured with that bundle is accepted too: only the
    rows whose method reads none of ``reuse.changed`` (``METHOD_READS``) are returned (one printed
    line says which were kept and which dropped), every part names the bundle it measured with
    (``"bundle"``) and lists only kept keys, and the summary is ``{}`` (its wall times count the
    dropped methods too; each part keeps its own wall)."""
    path = Path(args.results) / f"{name}.json"
    if not (args.resume and path.exists()):
        return [], [], {}
    payload = json.loads(path.read_text())
    meta = payload["meta"]
    reused = reuse is not None and meta.get("bundle") == reuse.fingerprint != bundle_id
    then = {"bundle": meta.get("bundle"), **meta.get("config", {})}
    measured_with = reuse.fingerprint if reused else bundle_id
    now = json.loads(json.dumps({"bundle": measured_with, **dataclasses.asdict(args)}))  # tuples as JSON lists
    for field in ("bundle",) + RESUME_FIELDS[name]:
        if then.get(field) != now[field]:
            raise ValueError(f"--resume: {path} was measured with {field}={then.get(field)!r}, this run has "
                             f"{field}={now[field]!r}; run without --resume or into another --results")
    if name in ("ood_objects", "instruction_following"):  # the oracle rows may be extended, never cut
        o_then, o_now = (c["trials"] if c.get("oracle_trials") is None else c["oracle_trials"] for c in (then, now))
        if o_now < o_then:
            raise ValueError(f"--resume: {path} was measured with oracle_trials={o_then}, this run has "
                             f"oracle_trials={o_now}; resume with --oracle-trials >= {o_then} (its oracle rows are "
                             f"extended, never cut)")
    rows = [r for r in payload["rows"] if r.get("object") != "average"]
    parts = list(meta.get("parts", []))
    own = {k: meta.get(k) for k in ("commit", "dirty", "device", "date", "wall_s")}
    if reused:
        methods = dict.fromkeys(r["method"] for r in rows)
        stale = {m: sorted(METHOD_READS[m] & reuse.changed) for m in methods}
        stale = {m: c for m, c in stale.items() if c}
        print(f"{name}: reusing the rows of {[m for m in methods if m not in stale]} from bundle {reuse.fingerprint} "
              f"(differs from this one in {sorted(reuse.changed)}); dropped: "
              + (", ".join(f"{m} (reads {'+'.join(c)})" for m, c in stale.items()) or "none"), flush=True)
        rows = [r for r in rows if r["method"] not in stale]
        kept = {_part_key(r, key) for r in rows}
        parts = [{"bundle": reuse.fingerprint, **p, "measured": [v for v in p["measured"] if v in kept]} for p in parts]
        own["bundle"] = reuse.fingerprint
    earlier = {v for p in parts for v in p["measured"]}
    parts.append({**own, "measured": sorted({_part_key(r, key) for r in rows} - earlier)})
    # a part none of whose rows were kept (all dropped by --reuse-from) no longer describes the file
    return rows, [p for p in parts if p["measured"]], {} if reused else payload["summary"]


def _part_key(row: dict, key: str | tuple[str, ...]):
    return row[key] if isinstance(key, str) else "@".join(str(row[f]) for f in key)


def paper_order(rows):
    """``rows`` sorted by method in the tables' order (LEARNED, then ORACLES), stable within one."""
    order = {m: i for i, m in enumerate(LEARNED + ORACLES)}
    return sorted(rows, key=lambda r: order.get(r["method"], len(order)))


def paired_vs(rows, base: str = "policy", bits: str = "success_bits") -> dict:
    """Each method's paired difference from ``base`` (``metrics.paired_difference``) over the episodes
    both ran: per object the method's n episodes against the first n of ``base``'s (the oracles run
    the first ``oracle_trials`` of the same scenes). Rows without ``bits`` (older files) are left out."""
    from dreamsteer_jax.eval.metrics import paired_difference, pool_paired_bits

    by = {(r["method"], r["object"]): r[bits] for r in rows if bits in r}
    out = {}
    for m in dict.fromkeys(k[0] for k in by):
        pairs = [(s, by[base, o]) for (mm, o), s in by.items() if mm == m and (base, o) in by]
        if m != base and pairs:
            out[m] = paired_difference(*pool_paired_bits(pairs))
    return out


def average_rows(rows, counts=()):
    """Per-method pooled row over objects (the tables' "average" column): trials, successes, rate and
    ci95 of the pooled episodes, plus the pooled sum of each field in ``counts`` (e.g. "contacts") and,
    where every row of the method has one, of the ``chosen_source`` histograms (files written before
    session 41 have none)."""
    from dreamsteer_jax.eval.metrics import rate_row

    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        hists = [r["chosen_source"] for r in rs if "chosen_source" in r]
        pooled_hist = ({"chosen_source": {k: sum(h[k] for h in hists) for k in hists[0]}}
                       if len(hists) == len(rs) else {})
        out.append({"method": m, "object": "average", **rate_row(sum(r["successes"] for r in rs),
                                                                 sum(r["trials"] for r in rs)),
                    **{c: sum(r[c] for r in rs) for c in counts}, **pooled_hist})
    return out


def main(args: Args) -> None:
    from dreamsteer_jax.bundle import fingerprint, load_bundle
    from dreamsteer_jax.eval.metrics import outcome_bits, rate_row
    from dreamsteer_jax.eval.report import run_meta
    from dreamsteer_jax.models import text as text_lib
    from dreamsteer_jax.sim.env import make_env

    bad = [m for m in args.k_methods if m not in K_METHODS]
    if "proposal_count" in args.tables and (bad or not args.k_methods):
        raise ValueError(f"Args.k_methods: expected a non-empty subset of {K_METHODS}, got {args.k_methods}")
    unknown = sorted(set(args.methods or ()) - set(LEARNED + ORACLES))
    if unknown:
        raise ValueError(f"Args.methods: expected names among {LEARNED + ORACLES}, got unknown {unknown}")
    if "proposal_count" in args.tables and not all(n >= 1 for n in args.k_slots + args.ks):
        raise ValueError(f"Args.ks and Args.k_slots: expected K >= 1, got ks={args.ks}, k_slots={args.k_slots}")
    reuse = earlier_bundle(args)
    cfg, system, params = load_bundle(args.checkpoints, args.preset)
    bundle_id = fingerprint(args.checkpoints, args.preset)
    tok = text_lib.Tokenizer.from_config(cfg.policy.text)
    o_trials = args.trials if args.oracle_trials is None else args.oracle_trials
    table_batch = env_batch(args.batch, TABLE_K, args.max_lanes)
    cols = ["method", "object", "trials", "successes", "rate", "ci95", "contact_rate", "mean_final_progress",
            "policy_choice_rate"]

    def meta(name, t0, parts):
        return run_meta(name, args.preset, args.seed, time.time() - t0, config=dataclasses.asdict(args),
                        bundle=bundle_id, **({"parts": parts} if parts else {}))

    if "ood_objects" in args.tables:
        t0 = time.time()
        env = make_env("heldout_ood", cfg.env)
        objs = [o for o in ("phone", "mustard", "whiteboard_eraser", "blue_tape") if o in env.object_names]
        eps = pick_episodes(env, args.seed, args.trials, objs)
        prior, parts, prior_summary = earlier_part(args, "ood_objects", bundle_id, reuse=reuse)
        walls = {"learned": prior_summary.get("wall_learned_s", 0.0),
                 "oracles": prior_summary.get("wall_oracles_s", 0.0)}

        def write_ood(rows):
            rows = paper_order(rows)
            avg = average_rows(rows)
            summary = {r["method"]: {"rate": r["rate"], "ci95": r["ci95"]} for r in avg}
            summary.update(paired_vs_policy=paired_vs(rows),
                           wall_learned_s=walls.get("learned", 0.0), wall_oracles_s=walls.get("oracles", 0.0),
                           paper={"policy": 0.2375, "policy+steer": 0.425, "random": 0.0, "primitives+steer": 0.0,
                                  "full": 0.6625})
            write_table("ood_objects", rows + avg, summary, meta("ood_objects", t0, parts), args.results,
                        columns=cols)
            return summary

        rows = run_groups(env, system, params, cfg, tok, OOD_RUN_ORDER, eps, o_trials, table_batch, args.seed,
                          walls, write_ood, prior, only=args.methods)
        print(write_ood(rows), flush=True)

    if "instruction_following" in args.tables:
        t0 = time.time()
        env = make_env("instruction_following", cfg.env)
        targets = [o for o in ("sponge", "banana", "pencil_case", "apple") if o in env.object_names]
        eps = pick_episodes(env, args.seed + 1, args.trials, targets)
        prior, parts, prior_summary = earlier_part(args, "instruction_following", bundle_id, reuse=reuse)
        walls = {"learned": prior_summary.get("wall_s", 0.0)}

        def write_instr(rows):
            rows = [dict(r) for r in rows]
            avg = average_rows(rows, counts=("contacts",))
            for r in rows + avg:  # the paper's metric is contact / grasp attempt on the named object
                r.update({"contact_" + k: v for k, v in rate_row(r["contacts"], r["trials"]).items()
                          if k in ("rate", "ci95")})
            summary = {r["method"]: {"contact_rate": r["contact_rate"], "ci95": r["contact_ci95"]} for r in avg}
            summary.update(paired_vs_policy=paired_vs(rows, bits="contact_bits"), wall_s=sum(walls.values()),
                           paper={"policy": 0.3875, "full": 0.5625})
            write_table("instruction_following", rows + avg, summary, meta("instruction_following", t0, parts),
                        args.results,
                        columns=["method", "object", "trials", "contacts", "contact_rate", "contact_ci95",
                                 "successes", "rate", "ci95", "mean_final_progress"],
                        notes="`average` rows pool the four scenes' episodes; contact is the paper's metric.")
            return summary

        rows = run_groups(env, system, params, cfg, tok, INSTRUCTION_RUN_ORDER, eps, o_trials, table_batch,
                          args.seed + 1, walls, write_instr, prior, only=args.methods)
        print(write_instr(rows), flush=True)

    if "proposal_count" in args.tables:
        t0 = time.time()
        env = make_env("heldout_ood", cfg.env)
        eps = pick_episodes(env, args.seed + 2, args.k_trials, [args.k_object])
        from dreamsteer_jax.eval.closed_loop import run_episodes
        from dreamsteer_jax.steer.pipeline import method

        rows, parts, _ = earlier_part(args, "proposal_count", bundle_id, key=PROPOSAL_KEY, reuse=reuse)
        idx = eps[args.k_object]
        done = {(r["method"], r["k"]) for r in rows}
        todo = [(m, k) for m in args.k_methods for k in args.ks if (m, k) not in done]
        for name, k in todo:  # one compile per slot count (kept across methods); the live K and the method are traced
            slots = slots_for(k, args.k_slots)
            steer_cfg = dataclasses.replace(cfg.steer, max_samples=slots)
            res = run_episodes(env, system, params, steer_cfg, cfg.execute_steps, tok, method(name)[1], len(idx),
                               seed=args.seed + 2, num_samples=k, batch=env_batch(args.batch, slots, args.max_lanes),
                               rng_index=idx)
            rows.append({"method": name, "object": args.k_object, "k": k, "slots": slots,
                         **rate_row(int(res.success.sum()), len(idx)), "success_bits": outcome_bits(res.success)})
            print(rows[-1], flush=True)
            rows.sort(key=lambda r: (args.k_methods.index(r["method"]) if r["method"] in args.k_methods
                                     else len(args.k_methods), r["k"]))
            write_table("proposal_count", rows, {_part_key(r, PROPOSAL_KEY): r["rate"] for r in rows},
                        meta("proposal_count", t0, parts), args.results,
                        columns=["method", "object", "k", "slots", "trials", "successes", "rate", "ci95"])


if __name__ == "__main__":
    main(tyro.cli(Args))
