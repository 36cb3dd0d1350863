import pytest

from icwm import cli


def test_usage_lists_commands(capsys):
    cli.main([])
    out = capsys.readouterr().out
    assert "quickstart" in out and "data collect" in out


def test_unknown_command_names_valid_ones():
    with pytest.raises(SystemExit, match="Valid commands"):
        cli.main(["nope"])
