import pytest

from icwm import cli


def test_usage_lists_commands(capsys):
    cli.main([])
    out = capsys.readouterr().out
    assert "quickstart" in out and "data collect" in out


def test_unknown_command_names_valid_ones():
    with pytest.raises(SystemExit, match="Valid commands"):
        cli.main(["nope"])


def test_presets_and_overrides(monkeypatch):
    import dataclasses
    import types

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        steps: int = 1
        lr: float = 0.1

    seen = []

    def cmd(cfg: Cfg) -> None:
        seen.append(cfg)

    mod = types.ModuleType("icwm_fake_cmd")
    mod.cmd = cmd
    mod.PRESETS = {"big": Cfg(steps=100, lr=0.5)}
    monkeypatch.setitem(__import__("sys").modules, "icwm_fake_cmd", mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", ("icwm_fake_cmd:cmd", "test"))
    cli.main(["fake", "--preset", "big", "--lr", "0.25"])
    assert seen[-1] == Cfg(steps=100, lr=0.25)
    cli.main(["fake"])
    assert seen[-1] == Cfg()
    with pytest.raises(SystemExit, match="Valid presets: big"):
        cli.main(["fake", "--preset", "nope"])
