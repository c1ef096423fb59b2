"""sim.catalogue and sim.tasks: bundled objects, validation messages, procedural objects, registry."""

import json

import numpy as np
import pytest
import yaml

from dreamsteer_jax.sim import tasks as T
from dreamsteer_jax.sim.catalogue import (MAX_GRASP_WIDTH, NAMED_VARIANT_SPLITS, VARIANT_SCALE, check_graspable,
                                          load_catalogue, named_variants, procedural_objects)


@pytest.fixture(scope="module")
def cat():
    return load_catalogue()


def test_bundled_splits(cat):
    cubes = cat.split("policy_train")
    assert len(cubes) == 8 and {o.shape for o in cubes} == {"box"}
    assert len({o.rgba for o in cubes}) == 4 and len({o.size for o in cubes}) == 2
    assert {o.name for o in cat.split("heldout_ood")} == {"phone", "mustard", "whiteboard_eraser", "blue_tape"}
    assert {o.name for o in cat.split("instruction_following")} == {
        "sponge", "banana", "police_car", "pencil_case", "brush", "can", "apple"}
    assert {r.name for r in cat.receptacles} == {"brown_box", "black_bowl"}
    for o in cat.objects:  # everything fits between the fingers (max opening 0.08 m)
        assert 2 * min(o.grasp_half_widths) <= MAX_GRASP_WIDTH


def test_procedural_deterministic_and_excludes_other_splits(cat):
    a, b, c = procedural_objects(cat, 0), procedural_objects(cat, 0), procedural_objects(cat, 1)
    assert a == b and a != c
    assert len(a) == cat.procedural.num_slots
    held = {(o.shape, o.size) for o in cat.objects}
    for seed in range(20):
        for o in procedural_objects(cat, seed):
            assert (o.shape, o.size) not in held
            assert o.splits == ("world_train",)
    shapes = {o.shape for seed in range(20) for o in procedural_objects(cat, seed)}
    assert shapes == set(cat.procedural.shapes)


def test_named_variants_are_other_instances_of_the_named_categories(cat):
    a, b, c = named_variants(cat, 0), named_variants(cat, 0), named_variants(cat, 1)
    assert a == b and a != c
    originals = [o for o in cat.objects if set(o.splits) & set(NAMED_VARIANT_SPLITS)]
    assert [v.display_name for v in a] == [o.display_name for o in originals]
    for seed in range(10):
        for v, o in zip(named_variants(cat, seed), originals):
            # one uniform scale, at least VARIANT_SCALE[0] away from the evaluated instance
            ratio = np.asarray(v.size) / np.asarray(o.size)
            np.testing.assert_allclose(ratio, ratio[0], rtol=0.02)
            assert VARIANT_SCALE[0] - 0.005 <= abs(ratio[0] - 1) <= VARIANT_SCALE[1] + 0.005
            assert (v.shape, v.rgba, len(v.parts)) == (o.shape, o.rgba, len(o.parts))
            assert v.splits == ("world_train",) and v.name != o.name
            check_graspable(v, v.name)
    with pytest.raises(ValueError, match=r"field 'splits' expected names from .*got \['kitchen'\]"):
        named_variants(cat, 0, ("kitchen",))


def _obj(**over):
    base = {"name": "mug", "shape": "cylinder", "size": [0.03, 0.05], "rgba": [1, 1, 1, 1], "mass": 0.1,
            "splits": ["heldout_ood"]}
    base.update(over)
    return {k: v for k, v in base.items() if v is not None}


def test_user_file_extends_catalogue(tmp_path, cat):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"objects": [_obj()]}))
    mine = load_catalogue(path)
    assert mine.object("mug").shape == "cylinder"
    assert len(mine.objects) == len(cat.objects) + 1
    assert "mug" in [o.name for o in mine.split("heldout_ood")]
    ypath = tmp_path / "mine.yaml"
    ypath.write_text(yaml.safe_dump({"objects": [_obj(name="cup", display_name="red cup")]}))
    assert load_catalogue(ypath).object("cup").display_name == "red cup"


@pytest.mark.parametrize("entry, message", [
    (_obj(mass=None), r"objects\[\d+\] 'mug': missing required field 'mass'"),
    (_obj(mass="heavy"), r"'mug': field 'mass' expected a finite number, got 'heavy' \(str\)"),
    (_obj(size=[0.03]), r"'mug': field 'size' expected a list of 2 numbers > 0, got \[0.03\]"),
    (_obj(shape="torus"), r"field 'shape' expected one of \['box', 'sphere'.*got 'torus'"),
    (_obj(rgba=[1, 1, 2, 1]), r"field 'rgba' expected a list of 4 numbers in \[0.0, 1.0\]"),
    (_obj(splits=["training"]), r"field 'splits' expected a list of split names"),
    (_obj(size=[0.05, 0.05]), r"'mug': field 'size' gives a narrowest graspable width of 0.1000 m"),
])
def test_bad_object_file_messages(tmp_path, entry, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"objects": [entry]}))
    with pytest.raises(ValueError, match=message):
        load_catalogue(path)


def test_missing_file_and_unknown_names(tmp_path, cat):
    with pytest.raises(FileNotFoundError, match="objects file not found"):
        load_catalogue(tmp_path / "nope.json")
    with pytest.raises(KeyError, match=r"unknown object 'teapot'; valid objects: \[.*'apple'"):
        cat.object("teapot")
    with pytest.raises(KeyError, match=r"unknown split 'test'"):
        cat.split("test")


def test_task_registry_builds_every_task(cat):
    names = T.task_names(cat)
    assert "world_named" in names
    for name in names + ["world_train/7", "world_named/3"]:
        task = T.get_task(name, cat)
        task.validate()
        slots, slot_of = task.slots
        assert len(slot_of) == len(task.objects) and max(slot_of) == len(slots) - 1
    # Cubes that differ only in colour share a model slot (colour comes from the state).
    assert len(T.get_task("policy_train", cat).slots[0]) == 2


@pytest.mark.parametrize("name, message", [
    ("pick_banana", r"unknown task 'pick_banana'; valid tasks: policy_train, world_train, world_named, heldout_ood"),
    ("world_named/x", r"world_named/<seed> needs an integer seed"),
    ("heldout_ood/teapot", r"held-out objects are \['phone', 'mustard', 'whiteboard_eraser', 'blue_tape'\]"),
    ("instruction_following/can", r"instruction-following targets are \['sponge', 'banana', 'pencil_case'"),
    ("world_train/x", r"world_train/<seed> needs an integer seed"),
    ("object/teapot", r"unknown object 'teapot'"),
])
def test_unknown_task_names(cat, name, message):
    with pytest.raises(KeyError, match=message):
        T.get_task(name, cat)


def test_instruction_following_scenes_match_the_paper(cat):
    expected = {
        "sponge": ({"banana", "police_car", "pencil_case"}, "black_bowl"),
        "banana": ({"sponge", "police_car", "pencil_case"}, "black_bowl"),
        "pencil_case": ({"brush", "can", "apple"}, "brown_box"),
        "apple": ({"brush", "can", "pencil_case"}, "brown_box"),
    }
    task = T.get_task("instruction_following", cat)
    got = {sc.targets[0]: (set(sc.distractors), sc.receptacles[0]) for sc in task.scenes}
    assert got == expected
    assert all(sc.num_distractors == (3, 3) for sc in task.scenes)
    i = task.object_names.index("police_car")
    assert task.instruction(i, task.receptacle_names.index("black_bowl")) == \
        "Pick up the police car toy and place it into the black bowl."
    sponge = T.get_task("instruction_following/sponge", cat)
    assert sponge.instruction(0, 1) == "Pick up the sponge and place it into the black bowl."


def test_progress_is_ordered_by_phase():
    import jax.numpy as jnp

    def p(**kw):
        base = dict(ee_dist=0.3, closure=0.0, grasped=False, lift=0.0, xy_dist=0.4, inside=False, lower=0.0,
                    is_success=False)
        base.update(kw)
        return float(T.progress(**{k: jnp.asarray(v) for k, v in base.items()}))

    far, near, closing = p(ee_dist=0.4), p(ee_dist=0.0), p(ee_dist=0.0, closure=0.5)
    grasp, lifted, carried = p(grasped=True), p(grasped=True, lift=1.0), p(grasped=True, lift=1.0, xy_dist=0.0)
    placing, placed = p(grasped=True, inside=True, lower=0.5), p(inside=True)
    seq = [far, near, closing, grasp, lifted, carried, placing, placed, p(is_success=True)]
    assert seq == sorted(seq) and len(set(seq)) == len(seq)
    assert seq[0] == 0.0 and seq[-1] == 1.0 and np.allclose([near, grasp], [0.2, 0.4])
