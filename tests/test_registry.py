"""One preset registry: a name means one config across all commands."""

import pytest

from icwm import registry


def test_a_name_given_twice_for_one_command_is_an_error_naming_it():
    with pytest.raises(registry.DuplicatePresetError, match="'twice-a'"):
        registry.register("test-cmd-a", [("twice-a", 1), ("twice-a", 2)])


def test_a_name_of_two_commands_is_an_error_naming_both():
    registry.register("test-cmd-b", {"shared-b": 1})
    with pytest.raises(
        registry.DuplicatePresetError, match="'shared-b'.*'test-cmd-c'.*'test-cmd-b'"
    ):
        registry.register("test-cmd-c", {"shared-b": 2})
    assert registry.owners()["shared-b"] == "test-cmd-b"


def test_the_project_presets_are_unique_and_paper_is_the_train_recipe():
    import icwm.eval.commands
    import icwm.quickstart
    import icwm.train.commands

    owners = registry.owners()
    assert owners["paper"] == "train" and owners["paper-protocol"] == "eval"
    assert owners["tiny"] == "run" and owners["expert-smoke"] == "eval"
    assert "paper" not in icwm.eval.commands.PRESETS
    assert set(icwm.quickstart.PRESETS) <= {n for n, c in owners.items() if c == "run"}


def test_a_renamed_preset_still_works_and_says_so(capsys):
    from icwm.eval.commands import PRESETS

    assert registry.resolve("eval", "paper", PRESETS) == "paper-protocol"
    err = capsys.readouterr().err
    assert "'paper' is deprecated" in err and "--preset paper-protocol" in err
    assert registry.resolve("eval", "expert-smoke", PRESETS) == "expert-smoke"
    assert capsys.readouterr().err == ""


def test_renamed_flags_are_rewritten_with_a_message(capsys):
    renamed = {"--data.train-probes": "--data.probe.n-probes"}
    args = ["--data.train_probes", "7", "--data.train-probes=8", "--out", "x"]
    assert registry.rename_flags(args, renamed, "icwm run") == [
        "--data.probe.n-probes", "7", "--data.probe.n-probes=8", "--out", "x",
    ]  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("deprecated") == 2 and "use --data.probe.n-probes" in err
