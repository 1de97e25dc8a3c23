"""What a careless or hostile user can do to a dataset or a run folder: each is refused in one line
naming the culprit, or done correctly, and nothing written before is lost (real files, real processes)."""

import json
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest

from dronekt.pipeline.cli import main
from dronekt.pipeline.config import env_config, ppo_config
from dronekt.pipeline.data.collect import collect
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.data.format import LOCK, MANIFEST
from dronekt.pipeline.errors import DatasetError
from dronekt.pipeline.phases.ppo import train
from dronekt.pipeline.phases.pretrain import pretrain


def _copy(src, tmp_path, name="ds"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _edit(ds, **changes):
    m = json.loads((ds / MANIFEST).read_text())
    m.update(changes)
    (ds / MANIFEST).write_text(json.dumps(m))
    return m


def _error(argv, capsys, match, parsing=False):
    """The CLI exits 2 with one line that matches; a setting refused while the command line is parsed
    (`parsing`) is tyro's error box, like any bad flag, whose text (unwrapped) matches."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    if parsing:
        err = " ".join(re.sub("[│╭╮╰╯─]", " ", err).split())
    else:
        assert len(err.splitlines()) == 1
    assert match in err, err


# ---- 1. two writers into one dataset folder --------------------------------------------------
def test_a_second_collection_into_a_folder_being_written_is_refused(tiny_source, tmp_path):
    out = tmp_path / "shared"
    cmd = [sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "100",
           "--workers", "1", "--out", str(out), "--no-progress"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list(out.glob("*.tmp")):
            time.sleep(0.05)
        tmp_before = {p.name for p in out.glob("*.tmp")}
        assert tmp_before, "the first collection never started a shard"
        with pytest.raises(DatasetError, match=r"another collection is writing this dataset"):
            collect(tiny_source, episodes=100, out=out, workers=1, seed=1)
        with pytest.raises(DatasetError, match=r"another collection is writing"):
            collect(tiny_source, episodes=100, out=out, workers=1, resume=True)
        for name in tmp_before:  # the first writer's half shard is untouched (or it has finished it since)
            assert (out / name).exists() or (out / name.removesuffix(".tmp")).exists()
        assert first.poll() is None  # still writing, undisturbed
    finally:
        first.send_signal(signal.SIGKILL)  # a killed writer lets go of its lock
        first.wait()
    manifest = collect(tiny_source, episodes=100, out=out, workers=1, resume=True)
    assert manifest["complete"] and manifest["counts"]["episodes"] == 100
    Dataset(out).validate()
    assert (out / LOCK).exists()


# ---- 2-4. --resume continues only the collection that started -------------------------------
@pytest.fixture
def partial(tiny_source, tmp_path):
    """A finished 6-episode collection (2 shards) whose manifest says it was interrupted."""
    out = tmp_path / "partial"
    collect(tiny_source, episodes=6, out=out, workers=1, episodes_per_shard=3)
    _edit(out, complete=False)
    return out


def test_resume_with_other_episodes_or_seed_is_refused(partial, tiny_source):
    before = (partial / MANIFEST).read_bytes()
    with pytest.raises(DatasetError, match=r"--resume would mix two collections; episodes: 6 there, 12 now"):
        collect(tiny_source, episodes=12, out=partial, workers=1, episodes_per_shard=3, resume=True)
    with pytest.raises(DatasetError, match=r"seed_base: 1000000 there, 1100000 now"):
        collect(tiny_source, episodes=6, out=partial, workers=1, episodes_per_shard=3, resume=True, seed=1)
    assert (partial / MANIFEST).read_bytes() == before


def test_resume_with_another_source_is_refused(partial, tmp_path):
    other = train("navigation", 7, tmp_path / "other", env_config("tiny"), ppo_config("tiny", max_steps=128)).run_dir
    before = (partial / MANIFEST).read_bytes()
    with pytest.raises(DatasetError, match=r"source weights_sha256: '[0-9a-f]+' there, '[0-9a-f]+' now"):
        collect(other, episodes=6, out=partial, workers=1, episodes_per_shard=3, resume=True)
    assert (partial / MANIFEST).read_bytes() == before


def test_resume_redoes_a_damaged_kept_shard(partial, tiny_source):
    good = {name: (partial / name).read_bytes() for name in ("shard-00000.mcap", "shard-00001.mcap")}
    stamp = (partial / "shard-00000.mcap").stat().st_mtime_ns
    shard = partial / "shard-00001.mcap"
    shard.write_bytes(good["shard-00001.mcap"][: len(good["shard-00001.mcap"]) // 2])
    manifest = collect(tiny_source, episodes=6, out=partial, workers=1, episodes_per_shard=3, resume=True)
    assert manifest["complete"] and manifest["counts"]["episodes"] == 6
    assert shard.read_bytes() == good["shard-00001.mcap"]  # collected again, to the same bytes
    assert (partial / "shard-00000.mcap").stat().st_mtime_ns == stamp  # the whole one was kept
    Dataset(partial).validate()


def test_collect_into_a_file_is_refused(tiny_source, tmp_path, capsys):
    target = tmp_path / "a-file"
    target.write_text("mine")
    _error(["collect", "--source", str(tiny_source), "--episodes", "1", "--out", str(target)], capsys,
           "a file, not a dataset folder")
    assert target.read_text() == "mine"


# ---- 5. run folders are not overwritten silently --------------------------------------------
def test_a_run_folder_holding_another_run_is_refused_unless_overwrite(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    pretrain(tiny_dataset, "depth", run, max_epochs=1, eval_episodes=0)
    model = (run / "model.zip").read_bytes()
    with pytest.raises(ValueError, match=r"holds another run; give --overwrite"):
        train("navigation", 0, run, env_config("tiny"), ppo_config("tiny", max_steps=128))
    _error(["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--out", str(run), "--max-epochs", "1",
            "--eval-episodes", "0", "--no-progress"], capsys, "holds another run")
    assert (run / "model.zip").read_bytes() == model and (run / "checkpoints").is_dir()
    train("navigation", 0, run, env_config("tiny"), ppo_config("tiny", max_steps=128), overwrite=True)
    assert not (run / "checkpoints").exists()  # cleared: nothing of the pre-training is left beside it
    assert json.loads((run / "summary.json").read_text())["task"] == "navigation"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match="not empty and not a run folder"):
        train("navigation", 0, mine, env_config("tiny"), ppo_config("tiny", max_steps=128), overwrite=True)
    assert (mine / "notes.txt").read_text() == "keep"


def test_an_out_that_cannot_be_written_is_one_line(tiny_source, capsys):
    _error(["train", "--task", "navigation", "--config", "tiny", "--max-steps", "128", "--out", "/sys/dronekt-run"],
           capsys, "/sys/dronekt-run")


# ---- 6. validate fails on what training would refuse -----------------------------------------
def test_validate_fails_on_an_incomplete_dataset(tiny_dataset, tmp_path, capsys):
    ds = _copy(tiny_dataset, tmp_path)
    _edit(ds, complete=False, target_episodes=10)
    _error(["dataset", "validate", str(ds)], capsys, "INCOMPLETE: its collection did not finish (6 of 10 episodes)")
    with pytest.raises(DatasetError, match="INCOMPLETE"):
        pretrain(ds, "rgb", tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_validate_and_export_name_the_step_with_non_finite_labels(tmp_path, capsys):
    from test_pretrain import _synthetic

    ds = _synthetic(tmp_path, 3, logit=float("inf"))
    _error(["dataset", "validate", str(ds)], capsys, "shard-00000.mcap: episode 0, step 0: NaN or infinite labels")
    _error(["dataset", "export", str(ds), str(tmp_path / "x.npz")], capsys, "NaN or infinite")
    assert not list(tmp_path.glob("x*"))


# ---- 7. damaged manifests and bad arguments: one line, no traceback -------------------------
def test_damaged_manifests_are_named(tiny_dataset, tmp_path, capsys):
    ds = _copy(tiny_dataset, tmp_path)
    (ds / MANIFEST).write_text("[1, 2]")
    _error(["dataset", "info", str(ds)], capsys, "a JSON list, not the manifest's object")
    ds2 = _copy(tiny_dataset, tmp_path, "ds2")
    m = json.loads((ds2 / MANIFEST).read_text())
    del m["episodes"][2]["seed"]
    (ds2 / MANIFEST).write_text(json.dumps(m))
    _error(["dataset", "validate", str(ds2)], capsys, "episodes entry 2 has no 'seed'")


def test_export_into_a_folder_is_refused_and_leaves_nothing(tiny_dataset, tmp_path, capsys):
    folder = tmp_path / "out"
    folder.mkdir()
    _error(["dataset", "export", str(tiny_dataset), str(folder)], capsys, "a folder; export writes one .npz")
    assert not list(tmp_path.glob("*.tmp.npz")) and not any(folder.iterdir())


@pytest.mark.parametrize("argv, match", [
    (["train", "--task", "navigation", "--n-envs", "0"], "PPOConfig.n_envs must be a positive integer, got 0"),
    (["train", "--task", "navigation", "--max-steps", "0"], "PPOConfig.max_steps must be a positive integer, got 0"),
    (["train", "--task", "navigation", "--gamma", "1.5"], "PPOConfig.gamma must be at most 1, got 1.5"),
])
def test_nonsense_ppo_settings_are_refused_before_anything_runs(argv, match, tmp_path, capsys):
    _error([*argv, "--out", str(tmp_path / "r")], capsys, match, parsing=True)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("flags, match", [
    (["--batch-size", "0"], "batch_size must be a positive integer, got 0"),
    (["--max-epochs", "0"], "max_epochs must be a positive integer, got 0"),
])
def test_nonsense_phase2_settings_are_refused(tiny_dataset, tmp_path, capsys, flags, match):
    _error(["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--out", str(tmp_path / "r"), *flags],
           capsys, match, parsing=True)
    assert not (tmp_path / "r").exists()


# ---- 8. nonsense that used to be accepted ----------------------------------------------------
def test_evaluate_refuses_a_negative_episode_count(tiny_source, capsys):
    _error(["evaluate", str(tiny_source), "--episodes", "-2", "--json"], capsys, "episodes must be at least 1, got -2")


def test_one_dataset_given_twice_is_refused(tiny_dataset, tmp_path, capsys):
    _error(["pretrain", "--dataset", str(tiny_dataset), str(tiny_dataset) + "/", "--sensor", "rgb",
            "--out", str(tmp_path / "r")], capsys, "given twice")


def test_info_says_when_a_shard_is_not_the_manifests_size(tiny_dataset, tmp_path, capsys):
    ds = _copy(tiny_dataset, tmp_path)
    assert main(["dataset", "info", str(ds)]) == 0
    assert "shard sizes match" in capsys.readouterr().out
    shard = ds / "shard-00001.mcap"
    size = shard.stat().st_size
    shard.write_bytes(shard.read_bytes()[: size // 2])
    assert main(["dataset", "info", str(ds)]) == 0
    out = capsys.readouterr().out
    assert f"DAMAGED: shard-00001.mcap: {size // 2} bytes, the manifest says {size}" in out
