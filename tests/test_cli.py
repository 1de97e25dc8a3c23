"""The command line: bad input is one line naming the culprit (exit code 2); a bug keeps its traceback."""

import json

import pytest

from dronekt.pipeline.cli import main
from dronekt.pipeline.errors import ConfigError, DatasetError, DronektError, GridError, RunError


def test_every_phase_error_is_bad_input_and_a_value_error():
    for kind in (ConfigError, DatasetError, RunError, GridError):
        assert issubclass(kind, DronektError) and issubclass(kind, ValueError)


def test_bad_input_is_one_line_that_names_the_setting(tmp_path, capsys):
    assert main(["train", "--task", "navigation", "--out", str(tmp_path / "run"), "--set", "room_size=-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "room_size" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()  # refused before anything was written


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
