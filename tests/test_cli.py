"""The dreamsteer command parses its subcommands and rejects bad choices before any work."""

import pytest

from dreamsteer_jax.cli import COMMANDS, main


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("argv", [["eval", "--method", "best"], ["train", "critic"], ["demo", "--preset", "huge"]])
def test_bad_choices_exit_with_an_error(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code != 0


def test_train_commands_leave_a_bundle_that_loads_with_its_overrides(tmp_path):
    """The README's command sequence: generate, train the four components into one folder (the
    policy with a config override), then load it as a bundle: the manifest written by `train`
    records the override and loading re-applies it."""
    from dreamsteer_jax.bundle import compact_bundle, load_bundle

    data, out = str(tmp_path / "data"), str(tmp_path / "bundle")
    main(["generate", "--kind", "noisy_expert", "--episodes", "2", "--batch", "2", "--steps", "8", "--out", data])
    for model in ("tokenizer", "world-model"):
        main(["train", model, "--data", data, "--out", out, "--steps", "2"])
    value_override = ("value.target_loss_weight=0.5",)  # the critic's localisation head, on the data's target_pos
    main(["train", "value", "--data", data, "--out", out, "--steps", "2", "--override", *value_override])
    overrides = ("policy.target_loss_weight=0.5", "train.policy_scenes=4", "train.policy_scene_batch=2")
    main(["train", "policy", "--data", data, "--out", out, "--steps", "2", "--override", *overrides])
    cfg, system, _ = load_bundle(out, "tiny")
    assert cfg.overrides == value_override + overrides and cfg.policy.target_loss_weight == 0.5
    assert cfg.value.target_loss_weight == 0.5  # the head's parameters loaded with it
    metrics = (tmp_path / "bundle" / "runs" / "policy" / "metrics.jsonl").read_text()
    assert "scene_target_mse" in metrics  # the label-only scenes were rendered and trained on
    assert "target_mse" in (tmp_path / "bundle" / "runs" / "value" / "metrics.jsonl").read_text()
    compact_bundle(out, "tiny")  # bfloat16 parameters, as shipped; a component retrained into it is cast too
    # resumes its run at step 2
    main(["train", "value", "--data", data, "--out", out, "--steps", "3", "--override", *value_override])
    assert load_bundle(out, "tiny")[0].policy.target_loss_weight == 0.5
