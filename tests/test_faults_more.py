"""The second round of hostile inputs: manifests mutated field by field, worlds that a file does not
record, resumes that would mix shard splits, killed parallel collections, and settings that used to
run into NaN weights or huge allocations. Each is refused in one line naming the value, or works, and
nothing written before is lost (real datasets, real processes)."""

import copy
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from test_faults import _error  # the CLI's one line, as the first round of faults checks it

from dronekt.pipeline.cli import main
from dronekt.pipeline.data.collect import collect
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.data.format import MANIFEST
from dronekt.pipeline.errors import ConfigError, DatasetError

BAD_VALUES = [None, "x", -1, 1e30, [], {}, True, 1.5]


def _mutations(manifest: dict):
    """(where, mutated manifest) for every field the code reads, each given every value of BAD_VALUES
    that is not of its type or range (a value that happens to be valid there is left out)."""
    paths = [(k,) for k in manifest if k not in ("code_revision", "collect_config", "action_names")]
    paths += [("episodes", 0, k) for k in manifest["episodes"][0]] + [("shards", 0, k) for k in manifest["shards"][0]]
    paths += [("counts", k) for k in manifest["counts"]] + [("env_config", k) for k in manifest["env_config"]]
    for path in paths:
        for value in BAD_VALUES:
            m = copy.deepcopy(manifest)
            node = m
            for part in path[:-1]:
                node = node[part]
            if node[path[-1]] == value and type(node[path[-1]]) is type(value):
                continue
            node[path[-1]] = value
            yield path, value, m


def test_every_field_of_a_manifest_mutated_is_refused_in_one_line(tiny_dataset, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    original = json.loads((ds / MANIFEST).read_text())
    # Values that are valid there: a collection may take 1.5 s, and manifests written before its seconds
    # were recorded have none.
    valid = {("collect_seconds",): [1.5, None], ("collect_cpu_seconds",): [1.5, None]}
    tried = 0
    for path, value, m in _mutations(original):
        if value in valid.get(path, []):
            continue
        (ds / MANIFEST).write_text(json.dumps(m))
        code = main(["dataset", "validate", str(ds)])
        err = capsys.readouterr().err.strip()
        assert code == 2 and "Traceback" not in err, (path, value, err)
        assert len(err.splitlines()) == 1 and str(ds) in err, (path, value, err)
        tried += 1
    assert tried > 300
    (ds / MANIFEST).write_text(json.dumps(original))
    assert Dataset(ds).validate()


def test_a_manifest_without_its_world_is_refused_not_read_as_the_default(tiny_dataset, tmp_path, capsys):
    for name, world in (("null", None), ("partial", {"image_size": 84}), ("list", [1])):
        ds = tmp_path / name
        shutil.copytree(tiny_dataset, ds)
        m = json.loads((ds / MANIFEST).read_text())
        m["env_config"] = world
        (ds / MANIFEST).write_text(json.dumps(m))
        for argv in (["dataset", "info", str(ds)], ["pretrain", "--dataset", str(ds), "--sensor", "rgb",
                                                    "--out", str(tmp_path / f"p-{name}")]):
            _error(argv, capsys, "env_config")
        assert not (tmp_path / f"p-{name}").exists()


def test_a_manifest_naming_another_world_than_its_shards_is_refused(tiny_dataset, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    m = json.loads((ds / MANIFEST).read_text())
    m["env_config"]["room_size"] = 6.0  # the default world's; the shards were flown in the tiny 4 m room
    (ds / MANIFEST).write_text(json.dumps(m))
    _error(["dataset", "validate", str(ds)], capsys, "room_size: 4.0 in the shard, 6.0 in the manifest")
    _error(["pretrain", "--dataset", str(ds), "--sensor", "rgb", "--out", str(tmp_path / "p")], capsys,
           "flown in another world than the manifest says")


def test_a_model_card_without_its_world_is_refused(tiny_source, tmp_path, capsys):
    src = tmp_path / "src"
    shutil.copytree(tiny_source, src)
    card = json.loads((src / "model.card.json").read_text())
    for world in (None, [1]):
        card["env_config"] = world
        (src / "model.card.json").write_text(json.dumps(card))
        _error(["collect", "--source", str(src), "--episodes", "1", "--workers", "1", "--out", str(tmp_path / "d")],
               capsys, "env_config")
    assert not (tmp_path / "d").exists()


def test_a_resume_with_another_shard_split_is_refused_and_keeps_the_dataset(tiny_source, tmp_path):
    out = tmp_path / "k"
    collect(tiny_source, episodes=6, out=out, workers=1, episodes_per_shard=2)
    m = json.loads((out / MANIFEST).read_text())
    m["complete"] = False  # as a kill leaves it
    (out / MANIFEST).write_text(json.dumps(m))
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    for split in (1, 4):
        with pytest.raises(DatasetError, match=f"episodes_per_shard: 2 there, {split} now"):
            collect(tiny_source, episodes=6, out=out, workers=1, episodes_per_shard=split, resume=True)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    done = collect(tiny_source, episodes=6, out=out, workers=1, episodes_per_shard=2, resume=True)
    assert done["complete"] and sorted(e["index"] for e in done["episodes"]) == list(range(6))


def test_a_folder_killed_before_its_first_manifest_is_named_and_resumable(tiny_source, tmp_path, capsys):
    out = tmp_path / "early"
    out.mkdir()
    (out / "shard-00000.mcap.tmp").write_bytes(b"half a shard")
    _error(["collect", "--source", str(tiny_source), "--episodes", "2", "--workers", "1", "--out", str(out)],
           capsys, "holds shards but no manifest")
    done = collect(tiny_source, episodes=2, out=out, workers=1, resume=True)
    assert done["complete"] and not list(out.glob("*.tmp"))
    assert Dataset(out).validate()


def test_a_killed_parallel_collection_leaves_no_worker_writing(tiny_source, tmp_path):
    out = tmp_path / "par"
    cmd = [sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "30",
           "--episodes-per-shard", "2", "--workers", "2", "--out", str(out), "--no-progress"]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (out / MANIFEST).exists():
            time.sleep(0.05)
        assert (out / MANIFEST).exists(), "the collection never entered a shard"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    time.sleep(3)  # an orphaned worker would finish or start a shard in this time
    files = sorted((p.name, p.stat().st_size) for p in out.iterdir())
    time.sleep(3)
    assert sorted((p.name, p.stat().st_size) for p in out.iterdir()) == files, "a worker kept writing"
    done = collect(tiny_source, episodes=30, out=out, workers=2, episodes_per_shard=2, resume=True)
    assert done["complete"] and len(done["episodes"]) == 30
    assert done["collect_seconds"] > 0


def test_a_collection_into_a_run_folder_is_refused(tiny_source, tmp_path, capsys):
    before = sorted(p.name for p in tiny_source.iterdir())
    _error(["collect", "--source", str(tiny_source), "--episodes", "1", "--workers", "1", "--out", str(tiny_source)],
           capsys, "holds a run")
    _error(["evaluate", str(tiny_source), "--episodes", "1", "--log", str(tiny_source)], capsys, "holds a run")
    assert sorted(p.name for p in tiny_source.iterdir()) == before


@pytest.mark.parametrize("flags, match", [
    (["--learning-rate", "inf"], "learning_rate must be a number above 0 and at most 1, got inf"),
    (["--learning-rate", "nan"], "got nan"),
    (["--learning-rate", "-1"], "got -1"),
    (["--min-delta", "nan"], "pretrain min_delta must be a non-negative number, got nan"),
    (["--min-delta", "-1"], "got -1"),
    (["--aids.temperature", "1e-300"], "aids.temperature must be a number from 1e-06 to 100"),
])
def test_phase2_settings_that_would_train_nan_weights_are_refused(tiny_dataset, tmp_path, capsys, flags, match):
    _error(["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--out", str(tmp_path / "r"), *flags],
           capsys, match, parsing=True)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("argv, match", [
    (["train", "--task", "navigation", "--seed", "-1"], "train seed must be an integer from 0 to"),
    (["train", "--task", "navigation", "--seed", str(2**40)], "train seed must be an integer from 0 to"),
    (["pretrain", "--sensor", "rgb", "--seed", "-1"], "pretrain seed must be an integer"),
    (["pretrain", "--sensor", "rgb", "--frame-stack", "10000"], "pretrain frame_stack must be at most 16"),
    (["evaluate", "SOURCE", "--seed-base", "-1"], "evaluate seed_base must be an integer"),
    (["evaluate", "SOURCE", "--temperature", "1e-300"], "temperature must be a number from 1e-06 to 100"),
    (["viz", "episode", "DATASET", "--episode", "99", "--out", "OUT/x.rrd"], "no episode 99"),
    (["viz", "episode", "DATASET", "--episode", "-1", "--out", "OUT/x.rrd"], "no episode -1"),
])
def test_values_that_used_to_give_a_traceback_get_one_line(tiny_source, tiny_dataset, tmp_path, capsys, argv, match):
    names = {"SOURCE": str(tiny_source), "DATASET": str(tiny_dataset)}
    argv = [names.get(a, a.replace("OUT", str(tmp_path))) for a in argv]
    if argv[0] == "pretrain":
        argv += ["--dataset", str(tiny_dataset), "--out", str(tmp_path / "r")]
    elif argv[0] == "train":
        argv += ["--out", str(tmp_path / "r")]
    _error(argv, capsys, match)


@pytest.mark.parametrize("argv, match", [
    (["train", "--task", "navigation", "--learning-rate", "1e300"], "PPOConfig.learning_rate must be a number above 0"),
    (["train", "--task", "navigation", "--env.room-size", "1e308"], "EnvConfig.room_size must be at most 100"),
])
def test_settings_beyond_any_world_are_refused_while_parsing(argv, match, tmp_path, capsys):
    _error([*argv, "--out", str(tmp_path / "r")], capsys, match, parsing=True)


def test_a_gpu_asked_for_where_there_is_none_is_one_line(tiny_dataset, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    _error(["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--accelerator", "gpu",
            "--out", str(tmp_path / "r")], capsys, "no CUDA GPU")
    with pytest.raises(ConfigError, match="round_index 3"):
        collect(tmp_path / "none", episodes=1, out=tmp_path / "d", round_index=3)


def test_workers_are_tied_to_their_parent_on_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    code = ("import ctypes; from dronekt.pipeline.data.collect import _die_with_parent; _die_with_parent(); "
            "sig = ctypes.c_int(); ctypes.CDLL(None).prctl(2, ctypes.byref(sig)); print(sig.value)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ}, check=True)
    assert out.stdout.strip() == str(int(signal.SIGKILL))


def _interrupted(argv, cwd, until):
    """Run a command, interrupt it (Ctrl-C) once `until` exists, and give its exit code and last line."""
    def ctrl_c_reaches_it():  # a shell's background job would ignore SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    p = subprocess.Popen([sys.executable, "-m", "dronekt.pipeline.cli", *argv], cwd=cwd, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, preexec_fn=ctrl_c_reaches_it)
    deadline = time.time() + 180
    while time.time() < deadline and not until.exists() and p.poll() is None:
        time.sleep(0.1)
    assert until.exists(), f"{until} never appeared"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    return p.returncode, err.strip().splitlines()[-1]


def test_an_interrupted_fit_says_what_it_kept_and_a_damaged_checkpoint_is_refused(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "p"
    argv = ["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--max-epochs", "500", "--eval-episodes",
            "0", "--out", str(out), "--no-progress"]
    code, line = _interrupted(argv, tmp_path, out / "checkpoint" / "state.json")
    assert code == 130 and "interrupted; kept: the run's last checkpoint" in line and "--resume" in line
    last, state = out / "checkpoints" / "last.ckpt", out / "checkpoint" / "state.json"
    good_ckpt, good_state = last.read_bytes(), state.read_text()
    last.write_bytes(good_ckpt[: len(good_ckpt) // 2])
    _error([*argv, "--resume"], capsys, "last.ckpt: unreadable")
    last.write_bytes(good_ckpt)
    for damaged in ("[1]", "{}"):
        state.write_text(damaged)
        _error([*argv, "--resume"], capsys, "not a checkpoint's state")
    state.write_text(good_state)
    assert last.read_bytes() == good_ckpt  # nothing the refusals touched


def test_a_ppo_resume_refuses_a_state_naming_another_zip_or_a_damaged_one(tiny_source, tmp_path, capsys):
    out = tmp_path / "t"
    argv = ["train", "--task", "navigation", "--config", "tiny", "--max-steps", "1000000", "--out", str(out),
            "--no-progress"]
    state = out / "checkpoint" / "state.json"
    code, line = _interrupted(argv, tmp_path, state)
    assert code == 130 and "interrupted" in line
    recorded = json.loads(state.read_text())
    for model in (f"model-{recorded['iteration'] + 8}.zip", str(tiny_source / "model.zip")):
        state.write_text(json.dumps({**recorded, "model": model}))
        _error([*argv, "--resume"], capsys, f"names the model {model!r}")
    state.write_text(json.dumps(recorded))
    zip_path = out / "checkpoint" / recorded["model"]
    zip_path.write_bytes(zip_path.read_bytes()[:200])
    _error([*argv, "--resume"], capsys, "unreadable")
    state.write_text("[]")
    _error([*argv, "--resume"], capsys, "not a checkpoint's state (a JSON list)")


def test_a_step_with_the_wrong_number_of_logits_fails_validate_not_pretrain(tmp_path, capsys):
    from test_pretrain import _synthetic

    ds = _synthetic(tmp_path, 2, n_logits=4)
    _error(["dataset", "validate", str(ds)], capsys, "episode 0, step 0: 4 logits where the dataset has 5 actions")
    _error(["pretrain", "--dataset", str(ds), "--sensor", "rgb", "--out", str(tmp_path / "p")], capsys, "4 logits")


def test_a_file_size_limit_is_one_line_and_leaves_no_half_shard(tiny_source, tmp_path):
    import resource

    out = tmp_path / "limited"

    def limit():  # 60 KiB per file: the first shard outgrows it
        resource.setrlimit(resource.RLIMIT_FSIZE, (60 * 1024, 60 * 1024))

    p = subprocess.run([sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source),
                        "--episodes", "20", "--workers", "1", "--out", str(out), "--no-progress"],
                       preexec_fn=limit, capture_output=True, text=True, timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and "Traceback" not in p.stderr and "File too large" in lines[-1], p.stderr[-2000:]
    assert not list(out.glob("*.tmp")) and not list(out.glob("*.mcap"))


def test_a_collection_interrupted_says_what_it_kept_and_resumes_with_its_seconds(tiny_source, tmp_path):
    out = tmp_path / "c"
    argv = ["collect", "--source", str(tiny_source), "--episodes", "200", "--episodes-per-shard", "2", "--workers",
            "1", "--out", str(out), "--no-progress"]
    code, line = _interrupted(argv, tmp_path, out / MANIFEST)
    assert code == 130 and "kept: the shards it finished" in line
    kept = json.loads((out / MANIFEST).read_text())
    assert kept["collect_seconds"] > 0  # the part done before the interrupt is counted once, on resume
    done = collect(tiny_source, episodes=200, out=out, workers=1, episodes_per_shard=2, resume=True)
    assert done["complete"] and done["collect_seconds"] >= kept["collect_seconds"]
