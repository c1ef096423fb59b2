"""experiments/steering_tables.py --resume: a cut table continues where it stopped, only from a
file measured with the same weights and trial counts; bundle.fingerprint names those weights."""

import dataclasses
import json
import shutil

import pytest

from dreamsteer_jax import bundle
from dreamsteer_jax.eval import report
from test_benchmarks import load_script

st = load_script("experiments/steering_tables.py")


def _row(method, obj="phone", successes=1):
    return {"method": method, "object": obj, "trials": 4, "successes": successes, "rate": successes / 4,
            "ci95": [0.0, 1.0], "contacts": 2}


def _write_part(args, tmp_path, bundle_id, methods, parts=None):
    rows = [_row(m) for m in methods] + [{"method": m, "object": "average", "trials": 4} for m in methods]
    meta = report.run_meta("ood_objects", args.preset, args.seed, 12.0, config=dataclasses.asdict(args),
                           bundle=bundle_id, **({"parts": parts} if parts else {}))
    report.write_results("ood_objects", rows, {"wall_learned_s": 12.0}, meta, tmp_path)


def test_earlier_part_returns_the_measured_rows_and_where_they_ran(tmp_path):
    args = st.Args(results=str(tmp_path), trials=4, resume=True)
    _write_part(args, tmp_path, "b0", ["policy", "full"])
    rows, parts, summary = st.earlier_part(args, "ood_objects", "b0")
    assert [r["method"] for r in rows] == ["policy", "full"]  # the pooled "average" rows are recomputed
    assert parts[-1]["measured"] == ["full", "policy"] and parts[-1]["commit"] == report.source_version()[0]
    assert summary["wall_learned_s"] == 12.0
    # a part resumed again records only what each part measured
    _write_part(args, tmp_path, "b0", ["policy", "full", "random"], parts=parts)
    _, parts2, _ = st.earlier_part(args, "ood_objects", "b0")
    assert [p["measured"] for p in parts2] == [["full", "policy"], ["random"]]
    # without --resume nothing carries over
    assert st.earlier_part(dataclasses.replace(args, resume=False), "ood_objects", "b0") == ([], [], {})


@pytest.mark.parametrize("change, field", [({"trials": 5}, "trials"), ({"seed": 1}, "seed"), ({}, "bundle")])
def test_resume_refuses_a_file_from_other_weights_or_trial_counts(tmp_path, change, field):
    args = st.Args(results=str(tmp_path), trials=4, resume=True)
    _write_part(args, tmp_path, "b0", ["policy"])
    with pytest.raises(ValueError, match=f"measured with {field}="):
        st.earlier_part(dataclasses.replace(args, **change), "ood_objects", "b1" if field == "bundle" else "b0")


def test_run_groups_skips_the_methods_an_earlier_part_measured(monkeypatch):
    ran = []

    def fake_run_table(env, system, params, cfg, tok, methods, eps, scorer, batch, seed, on_rows=None, on_wall=None):
        ran.append((methods, scorer, len(eps["phone"])))
        rows = []
        for m in methods:
            on_wall(1.0)
            rows.append(_row(m))
            on_rows(rows)
        return rows

    monkeypatch.setattr(st, "run_table", fake_run_table)
    written, walls = [], {}
    walls_when_written = []
    write = lambda rows: (written.append(rows), walls_when_written.append(dict(walls)))  # noqa: E731
    rows = st.run_groups(None, None, None, None, None, st.OOD_RUN_ORDER, {"phone": list(range(4))}, 2, 4, 0, walls,
                         write, prior_rows=[_row("policy"), _row("policy+steer")])
    assert ran == [(("full",), "world_model", 4), (st.ORACLES, "oracle", 2), (("primitives+steer",), "world_model", 4),
                   (("random",), "none", 4)]
    assert [r["method"] for r in rows] == ["policy", "policy+steer", "full", *st.ORACLES, "primitives+steer",
                                           "random"]
    assert walls == {"learned": 3.0, "oracles": 2.0}
    # every file write already counts the method it adds (a run cut after it keeps its wall time)
    assert [sum(w.values()) for w in walls_when_written] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert [len(r) for r in written] == [3, 4, 5, 6, 7]

    ran.clear()
    rows = st.run_groups(None, None, None, None, None, st.OOD_RUN_ORDER, {"phone": list(range(4))}, 2, 4, 0, {},
                         lambda rows: None, prior_rows=[_row("full")], only=("full", "policy+steer", "oracle_all"))
    assert ran == [((("oracle_all",)), "oracle", 2), (("policy+steer",), "world_model", 4)]
    assert [r["method"] for r in rows] == ["full", "oracle_all", "policy+steer"]


def test_fingerprint_follows_the_files_not_the_folder(tmp_path):
    src = tmp_path / "a"
    (src / "policy").mkdir(parents=True)
    (src / "bundle.json").write_text("{}")
    (src / "policy" / "w.bin").write_bytes(b"\x00\x01")
    shutil.copytree(src, tmp_path / "b")
    assert bundle.fingerprint(src, "tiny") == bundle.fingerprint(tmp_path / "b", "tiny")
    (tmp_path / "b" / "policy" / "w.bin").write_bytes(b"\x00\x02")
    assert bundle.fingerprint(src, "tiny") != bundle.fingerprint(tmp_path / "b", "tiny")


@pytest.fixture(scope="module")
def random_bundles(tmp_path_factory):
    """Two tiny random bundle folders (seeds 0 and 1: every component differs), saved once (~15 s)."""
    root = tmp_path_factory.mktemp("bundles")
    for seed in (0, 1):
        bundle.save_random_bundle(root / str(seed), "tiny", seed=seed)
    return root / "0", root / "1"


def _differing_only_in(own, base, other, out):
    """A copy of bundle ``other`` that keeps its own ``own`` component only, the others copied from
    ``base``: as if ``base`` were rebuilt retraining ``own`` alone (its files all differ from base's)."""
    shutil.copytree(other, out)
    for c in bundle.COMPONENTS:
        if c != own:
            shutil.rmtree(out / c)
            shutil.copytree(base / c, out / c)
    return out


def test_differing_components_names_only_the_component_whose_weights_changed(tmp_path, random_bundles):
    a, fresh = random_bundles
    assert bundle.differing_components(a, fresh, "tiny") == list(bundle.COMPONENTS)
    b = _differing_only_in("world_model", a, fresh, tmp_path / "b")
    assert bundle.differing_components(a, b, "tiny") == ["world_model"]
    assert bundle.differing_components(a, a, "tiny") == []
    assert bundle.fingerprint(a, "tiny") != bundle.fingerprint(b, "tiny")


def test_method_reads_names_bundle_components_for_every_method():
    assert set(st.METHOD_READS) == set(st.LEARNED + st.ORACLES)
    assert all(reads <= set(bundle.COMPONENTS) for reads in st.METHOD_READS.values())


def test_reuse_from_keeps_the_rows_of_methods_that_read_no_changed_component(tmp_path, random_bundles, capsys):
    old, fresh = random_bundles
    new = _differing_only_in("value", old, fresh, tmp_path / "new")  # only the value critic retrained
    old_id, new_id = bundle.fingerprint(old, "tiny"), bundle.fingerprint(new, "tiny")
    args = st.Args(checkpoints=str(new), preset="tiny", results=str(tmp_path), trials=4, resume=True,
                   reuse_from=str(old))
    reuse = st.earlier_bundle(args)
    assert reuse == st.EarlierBundle(old_id, frozenset({"value"}))
    methods = list(st.LEARNED + st.ORACLES)
    _write_part(args, tmp_path, old_id, methods, parts=[{"commit": "c0", "measured": ["full", "policy"]}])
    rows, parts, summary = st.earlier_part(args, "ood_objects", new_id, reuse=reuse)
    assert [r["method"] for r in rows] == ["policy", "random", "oracle_all"]
    assert parts == [{"bundle": old_id, "commit": "c0", "measured": ["policy"]},
                     {**parts[1], "bundle": old_id, "measured": ["oracle_all", "random"]}]
    assert summary == {}  # its wall times count the dropped methods too
    assert ("ood_objects: reusing the rows of ['policy', 'random', 'oracle_all'] from bundle " + old_id
            + " (differs from this one in ['value']); dropped: policy+steer (reads value), primitives+steer "
            "(reads value), full (reads value), oracle_world (reads value)") in capsys.readouterr().out
    # (b) without --reuse-from the old bundle's file is refused as before
    with pytest.raises(ValueError, match=f"measured with bundle='{old_id}'"):
        st.earlier_part(dataclasses.replace(args, reuse_from=None), "ood_objects", new_id)
    # (c) a file of any other bundle is refused even with it
    _write_part(args, tmp_path, "b9", methods)
    with pytest.raises(ValueError, match="measured with bundle='b9'"):
        st.earlier_part(args, "ood_objects", new_id, reuse=reuse)
    # a file of this run's bundle is continued as without --reuse-from
    _write_part(args, tmp_path, new_id, ["policy", "full"])
    assert st.earlier_part(args, "ood_objects", new_id, reuse=reuse) == st.earlier_part(args, "ood_objects", new_id)
    # proposal_count's methods read every component: nothing of it carries over
    meta = report.run_meta("proposal_count", "tiny", 0, 5.0, config=dataclasses.asdict(args), bundle=old_id)
    report.write_results("proposal_count", [{**_row("full", obj="mustard"), "k": 1}], {}, meta, tmp_path)
    rows, parts, _ = st.earlier_part(args, "proposal_count", new_id, key=st.PROPOSAL_KEY, reuse=reuse)
    assert rows == [] and parts == []  # no part of that file describes a kept row
    # a part all of whose methods were dropped is dropped too (session 41's file kept one with "measured": [])
    _write_part(args, tmp_path, old_id, ["policy", "full"], parts=[{"commit": "c0", "measured": ["full"]}])
    _, parts, _ = st.earlier_part(args, "ood_objects", new_id, reuse=reuse)
    assert [(p["commit"] == "c0", p["measured"]) for p in parts] == [(False, ["policy"])]


def test_reuse_from_refuses_bad_input_before_anything_runs(tmp_path, random_bundles):
    old, _ = random_bundles
    args = st.Args(checkpoints=str(old), preset="tiny", results=str(tmp_path), resume=True, reuse_from=str(old))
    with pytest.raises(ValueError, match="Args.reuse_from: only with --resume"):
        st.main(dataclasses.replace(args, resume=False))
    with pytest.raises(ValueError, match="holds no checkpoint bundle"):
        st.earlier_bundle(dataclasses.replace(args, reuse_from=str(tmp_path / "nothing")))
    other = tmp_path / "other"  # the same weights, episodes of another execute_steps
    shutil.copytree(old, other)
    manifest = json.loads((other / "bundle.json").read_text())
    manifest["config"]["overrides"] = ["execute_steps=3"]
    (other / "bundle.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"no method's episodes carry over: config.execute_steps: .*other \(--reuse-from\) has 3, .* \(--checkpoints\) has 5$"):
        st.earlier_bundle(dataclasses.replace(args, reuse_from=str(other)))
    manifest["config"]["overrides"] = ["env.render.ambient=0.5"]  # a difference two levels down is named exactly
    (other / "bundle.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"carry over: config.env.render.ambient: .*other \(--reuse-from\) has 0.5, "):
        st.earlier_bundle(dataclasses.replace(args, reuse_from=str(other)))


def test_proposal_count_parts_are_told_apart_by_method_and_k(tmp_path):
    args = st.Args(results=str(tmp_path), k_trials=4, resume=True)
    rows = [{**_row(m, obj="mustard"), "k": k} for m in ("full", "policy+steer") for k in (1, 3)]
    meta = report.run_meta("proposal_count", args.preset, args.seed, 5.0, config=dataclasses.asdict(args), bundle="b0")
    report.write_results("proposal_count", rows[:3], {}, meta, tmp_path)
    got, parts, _ = st.earlier_part(args, "proposal_count", "b0", key=("method", "k"))
    assert [(r["method"], r["k"]) for r in got] == [("full", 1), ("full", 3), ("policy+steer", 1)]
    assert parts[-1]["measured"] == ["full@1", "full@3", "policy+steer@1"]
    with pytest.raises(ValueError, match=r"k_methods: expected a non-empty subset of \('policy\+steer', 'full'\), "
                                         r"got \('random',\)"):
        st.main(dataclasses.replace(args, tables=("proposal_count",), k_methods=("random",)))
    with pytest.raises(ValueError, match=r"Args.methods: expected names among .*, got unknown \['fulll'\]"):
        st.main(dataclasses.replace(args, methods=("full", "fulll")))
    with pytest.raises(ValueError, match=r"ks=\(1, 3\), k_slots=\(0,\)"):
        st.main(dataclasses.replace(args, tables=("proposal_count",), ks=(1, 3), k_slots=(0,)))


@pytest.mark.slow  # ~3 min of CPU compilation per run
def test_proposal_count_sweeps_each_method_and_resumes_only_the_missing_k(tmp_path):
    bundle.save_random_bundle(tmp_path / "bundle", "tiny")
    args = st.Args(checkpoints=str(tmp_path / "bundle"), preset="tiny", tables=("proposal_count",), ks=(1,),
                   k_trials=2, batch=2, k_slots=(2,), results=str(tmp_path))
    st.main(args)
    st.main(dataclasses.replace(args, ks=(1, 2), resume=True))
    data = json.loads((tmp_path / "proposal_count.json").read_text())
    assert [(r["method"], r["k"]) for r in data["rows"]] == [("policy+steer", 1), ("policy+steer", 2),
                                                             ("full", 1), ("full", 2)]
    assert [p["measured"] for p in data["meta"]["parts"]] == [["full@1", "policy+steer@1"]]
    assert all(r["trials"] == 2 and r["slots"] == 2 for r in data["rows"])


def test_each_k_runs_with_the_smallest_slot_count_that_holds_it():
    assert [st.slots_for(k, (7, 16, 32)) for k in (1, 7, 8, 16, 32, 40)] == [7, 7, 16, 16, 32, 40]


def test_a_batch_holds_at_most_max_lanes_candidate_rollouts():
    assert st.env_batch(512, 5, 2600) == 200  # 13 candidate slots
    assert st.env_batch(128, 32, 2600) == 65  # 40 slots: 128 x 40 ran out of memory on the H100
    assert st.env_batch(50, 32, 2600) == 50
    assert st.env_batch(8, 32, 10) == 1


def test_paired_vs_policy_pairs_each_method_with_the_same_scenes_of_the_policy():
    rows = [{**_row("policy", o), "success_bits": bits} for o, bits in (("phone", "0101"), ("mustard", "1100"))]
    rows += [{**_row("full", o), "success_bits": bits} for o, bits in (("phone", "1101"), ("mustard", "1100"))]
    rows += [{**_row("oracle_all", "phone"), "success_bits": "11"}, _row("random")]  # oracles: the first scenes
    got = st.paired_vs(rows)
    assert set(got) == {"full", "oracle_all"}  # random has no per-episode outcomes (an older file)
    assert got["full"]["diff"] == 1 / 8 and (got["full"]["only_first"], got["full"]["only_second"]) == (1, 0)
    assert got["oracle_all"]["diff"] == 1 / 2 and got["oracle_all"]["pairs"] == 2


def test_average_rows_pool_successes_and_the_named_counts_under_their_own_names():
    rows = [_row("full", "phone", 1), _row("full", "mustard", 3), _row("policy", "phone", 0)]
    full, policy = st.average_rows(rows, counts=("contacts",))
    assert (full["object"], full["trials"], full["successes"], full["rate"], full["contacts"]) == ("average", 8, 4, 0.5, 4)
    assert (policy["trials"], policy["successes"], policy["contacts"]) == (4, 0, 2)
    assert "contacts" not in st.average_rows(rows)[0]
    assert all("chosen_source" not in r for r in st.average_rows(rows))  # rows without histograms (older files)


def test_average_rows_pool_the_chosen_source_histograms_of_every_object():
    hist = lambda p, up: {"policy": p, "up": up}  # noqa: E731
    rows = [{**_row("full", "phone", 1), "chosen_source": hist(3, 5)},
            {**_row("full", "mustard", 3), "chosen_source": hist(4, 0)},
            {**_row("policy", "phone", 0), "chosen_source": hist(8, 0)}, _row("policy", "mustard", 1)]
    full, policy = st.average_rows(rows)
    assert full["chosen_source"] == {"policy": 7, "up": 5}
    assert "chosen_source" not in policy  # one of its rows has none: no partial pool


def test_paired_tables_pairs_one_method_of_two_bundles_over_the_same_scenes():
    pt = load_script("experiments/paired_tables.py")
    meta = {"name": "instruction_following", "seed": 0}
    old = {"meta": meta, "rows": [
        {"method": "full", "object": "apple", "contact_bits": "1100", "success_bits": "0000"},
        {"method": "full", "object": "sponge", "contact_bits": "00", "success_bits": "00"},
        {"method": "policy", "object": "apple", "contact_bits": "1111"}]}
    new = {"meta": meta, "rows": [
        {"method": "full", "object": "apple", "contact_bits": "0111", "success_bits": "0001"},
        {"method": "full", "object": "sponge", "contact_bits": "01"},
        {"method": "oracle_all", "object": "apple", "contact_bits": "1111"}]}
    (row,) = pt.paired_rows(old, new)  # instruction_following reads contact; only "full" is in both
    assert (row["method"], row["bits"], row["pairs"], row["objects"]) == ("full", "contact_bits", 6, 2)
    assert (row["only_old"], row["only_new"]) == (1, 3)
    assert row["old_rate"] == pytest.approx(2 / 6) and row["new_rate"] == pytest.approx(4 / 6)
    assert row["diff"] == pytest.approx(2 / 6) and row["ci95"][0] < row["diff"] < row["ci95"][1]
    (succ,) = pt.paired_rows(old, new, bits="success_bits")  # sponge has no success bits in NEW: apple only
    assert (succ["pairs"], succ["only_new"]) == (4, 1)
    with pytest.raises(ValueError, match="meta.seed differs"):
        pt.paired_rows(old, {**new, "meta": {**meta, "seed": 1}})
    with pytest.raises(ValueError, match="no methods \\['policy'\\]"):
        pt.paired_rows(old, new, methods=("policy",))


def _bits_row(method, obj, bits, contacts=None, progress=0.5, hist=None):
    row = {"method": method, "object": obj, "trials": len(bits), "successes": bits.count("1"),
           "rate": bits.count("1") / len(bits), "ci95": [0.0, 1.0], "contacts": bits.count("1") if contacts is None
           else contacts, "contact_rate": 0.0, "mean_final_progress": progress, "policy_choice_rate": 0.5,
           "success_bits": bits, "contact_bits": bits}
    return {**row, **({"chosen_source": hist} if hist is not None else {})}


def test_merge_rows_appends_the_next_episodes_of_each_method_and_object():
    earlier = [_bits_row("oracle_all", "phone", "10", progress=0.2, hist={"policy": 3, "up": 1}),
               _bits_row("oracle_all", "mustard", "00", progress=0.0),
               _bits_row("oracle_world", "phone", "01")]
    later = [_bits_row("oracle_all", "phone", "111", progress=0.7, hist={"policy": 1, "down": 3}),
             _bits_row("oracle_all", "mustard", "010", progress=0.5, hist={"policy": 2})]
    phone, mustard, world = st.merge_rows(earlier, later)
    assert (phone["trials"], phone["successes"], phone["success_bits"], phone["merged_trials"]) == (5, 4, "10111", [2, 3])
    assert phone["rate"] == 0.8 and phone["ci95"][0] < 0.8 < phone["ci95"][1]
    assert phone["mean_final_progress"] == pytest.approx((0.2 * 2 + 0.7 * 3) / 5)
    assert phone["chosen_source"] == {"policy": 4, "up": 1, "down": 3} and phone["policy_choice_rate"] == 0.5
    # the earlier part has no histogram: the policy choice rate cannot be weighted, so it is not given
    assert mustard["policy_choice_rate"] is None and "chosen_source" not in mustard
    assert (mustard["contacts"], mustard["contact_rate"], mustard["contact_bits"]) == (1, 0.2, "00010")
    assert world == earlier[2]  # no continuation: kept as it was
    assert st.merge_rows([], later) == later  # nothing earlier: the new rows as they are
    with pytest.raises(ValueError, match="oracle_all / phone has no 'success_bits'"):
        st.merge_rows([{k: v for k, v in earlier[0].items() if k != "success_bits"}], later)


def test_run_groups_extends_oracle_rows_by_the_missing_episodes_only(monkeypatch):
    ran = []

    def fake_run_table(env, system, params, cfg, tok, methods, eps, scorer, batch, seed, on_rows=None, on_wall=None):
        ran.append((methods, scorer, {o: list(i) for o, i in eps.items()}))
        rows = []
        for m in methods:
            on_wall(1.0)
            rows += [_bits_row(m, o, "1" * len(i)) for o, i in eps.items()]
            on_rows(rows)
        return rows

    monkeypatch.setattr(st, "run_table", fake_run_table)
    eps = {"phone": list(range(10, 16)), "mustard": list(range(20, 26))}
    prior = ([_bits_row(m, o, "0" * 6) for m in ("policy", "full") for o in eps]
             + [_bits_row(m, o, "00") for m in st.ORACLES for o in eps])
    written = []
    rows = st.run_groups(None, None, None, None, None, st.INSTRUCTION_RUN_ORDER, eps, 4, 4, 0, {}, written.append,
                         prior_rows=prior)
    # the two oracles share one run of episodes 3 and 4 of each object's scenes; nothing else runs
    assert ran == [(st.ORACLES, "oracle", {"phone": [12, 13], "mustard": [22, 23]})]
    oracle_rows = [r for r in rows if r["method"] in st.ORACLES]
    assert {(r["trials"], r["success_bits"], tuple(r["merged_trials"])) for r in oracle_rows} == {(4, "0011", (2, 2))}
    assert len(rows) == len(prior) and all(len(w) == len(prior) for w in written)  # every write holds every row


def test_resume_extends_the_oracle_trials_but_never_cuts_them(tmp_path):
    args = st.Args(results=str(tmp_path), trials=4, oracle_trials=2, resume=True)
    _write_part(args, tmp_path, "b0", ["policy"])
    rows, _, _ = st.earlier_part(dataclasses.replace(args, oracle_trials=4), "ood_objects", "b0")
    assert [r["method"] for r in rows] == ["policy"]
    with pytest.raises(ValueError, match="oracle_trials=2, this run has oracle_trials=1; resume with --oracle-trials >= 2"):
        st.earlier_part(dataclasses.replace(args, oracle_trials=1), "ood_objects", "b0")
    # oracle_trials None means "as trials": 4 >= 2
    rows, _, _ = st.earlier_part(dataclasses.replace(args, oracle_trials=None), "ood_objects", "b0")
    assert [r["method"] for r in rows] == ["policy"]
