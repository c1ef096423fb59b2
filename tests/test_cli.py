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
