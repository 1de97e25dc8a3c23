"""The command line: bad input is one line naming the culprit (exit code 2); a bug keeps its traceback."""

import dataclasses
import json
import re

import pytest

from dronekt.pipeline.cli import main
from dronekt.pipeline.errors import ConfigError, DatasetError, DronektError, GridError, RunError


def test_every_phase_error_is_bad_input_and_a_value_error():
    for kind in (ConfigError, DatasetError, RunError, GridError):
        assert issubclass(kind, DronektError) and issubclass(kind, ValueError)


def test_a_bad_setting_is_refused_by_the_parser_naming_it(tmp_path, capsys):
    # EnvConfig's own check, run as tyro builds it from the flags: tyro's error box, like a bad flag
    assert main(["train", "--task", "navigation", "--out", str(tmp_path / "run"), "--env.room-size", "-1"]) == 2
    err = " ".join(re.sub("[│╭╮╰╯─]", " ", capsys.readouterr().err).split())
    assert "EnvConfig.room_size must be a positive number, got -1.0" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_a_preset_gives_the_defaults_that_flags_change():
    from dronekt.pipeline.cli import parse
    from dronekt.pipeline.config import FINETUNE_OVERRIDES, env_config, ppo_config, pretrain_config

    tiny = parse(["train", "--task", "navigation", "--config", "tiny", "--env.n-pillars", "2",
                  "--learning-rate", "1e-4"])
    assert tiny.env == dataclasses.replace(env_config("tiny"), n_pillars=2)
    assert tiny.ppo == dataclasses.replace(ppo_config("tiny"), learning_rate=1e-4)
    assert parse(["train", "--task", "navigation"]).ppo == ppo_config("default")  # the preset's, not tiny's
    fine = parse(["finetune", "--pretrained", "p", "--config=tiny", "--target-kl", "None"])
    assert fine.ppo == dataclasses.replace(ppo_config("tiny", **FINETUNE_OVERRIDES), target_kl=None)
    pre = parse(["pretrain", "--dataset", "a", "b", "--sensor", "rgb", "--config", "tiny", "--max-epochs", "5"])
    assert pre.dataset == ("a", "b") and pre.settings == dataclasses.replace(pretrain_config("tiny"), max_epochs=5)
    col = parse(["collect", "--source", "s", "--out", "o", "--episodes", "7", "--round-index", "2"])
    assert (col.settings.episodes, col.settings.round_index, col.settings.seed) == (7, 2, 0)


def test_help_and_unknown_flags_are_exit_codes_not_exceptions(capsys):
    assert main(["pretrain", "--help"]) == 0
    assert "--max-epochs" in capsys.readouterr().out  # Phase 2's settings are flags of their own
    assert main(["train", "--task", "navigation", "--set", "room_size=5"]) == 2  # the flag before tyro


def test_every_flag_of_every_command_has_help_of_its_own():
    # tyro takes each flag's help from its field's docstring or comment; a field without one shows only
    # its default in --help, and a copied comment tells two flags apart by nothing. The argparse parser
    # is read, not the rendered help, which rich wraps to the terminal's width.
    import argparse
    import collections
    import typing
    import warnings

    import tyro.extras

    from dronekt.pipeline.cli import COMMANDS, defaults

    # get_parser is deprecated in tyro 1.0 (still the parser tyro.cli runs) and may go in a later release.
    get_parser = getattr(tyro.extras, "get_parser", None)
    if get_parser is None:
        pytest.skip(f"tyro {tyro.__version__} has no tyro.extras.get_parser to read the flags' help from")
    preset = defaults("default")
    commands = {}
    for name, cls in COMMANDS.items():  # a command of subcommands (viz): each of them
        members = typing.get_args(cls) if typing.get_origin(cls) is typing.Union else ()
        for member in members:
            inner, *marks = typing.get_args(member)
            commands[f"{name} {marks[0].name}"] = inner
        if not members:
            commands[name] = cls
    for name, cls in commands.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            parser = get_parser(cls, default=preset.get(name, tyro.MISSING))
        texts = collections.Counter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            text = re.sub(r"\((default|required|fixed)[^)]*\)", "", action.help or "").strip()
            assert text, f"dronekt {name} {'/'.join(action.option_strings) or action.dest}: no help text"
            texts[text] += 1
        assert not [t for t, n in texts.items() if n > 1], f"dronekt {name}: flags that share a help text"


def test_a_run_folder_of_the_wrong_kind_is_one_line_that_names_it(tmp_path, capsys):
    run = tmp_path / "baseline"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"phase": "train", "task": "search-depth"}))
    assert main(["finetune", "--pretrained", str(run), "--out", str(tmp_path / "fine")]) == 2
    err = capsys.readouterr().err
    assert str(run) in err and "not a pre-training run" in err and "phase 'train'" in err


def test_a_bug_is_not_dressed_as_bad_input(tmp_path):
    # A pre-training summary without a key the phase reads (a renamed key, say) is a bug of ours:
    # it surfaces with its traceback, not as "bad input".
    run = tmp_path / "pretrain"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"phase": "pretrain", "task": "search-depth"}))
    with pytest.raises(KeyError, match="sensor"):
        main(["finetune", "--pretrained", str(run), "--sensor", "depth", "--out", str(tmp_path / "fine")])
