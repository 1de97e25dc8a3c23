"""Phase 1 on Ray (pipeline.cluster): a real local instance, a real head node, a real killed worker."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

ray = pytest.importorskip("ray")

from dronekt.pipeline.data.collect import collect  # noqa: E402
from dronekt.pipeline.data.dataset import Dataset  # noqa: E402
from dronekt.pipeline.data.format import MANIFEST  # noqa: E402
from dronekt.pipeline.errors import GridError  # noqa: E402
from dronekt.pipeline.experiments.benchmark import run_grid  # noqa: E402

RAY_ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}


def _shards(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.mcap"))}


@pytest.fixture(scope="module")
def local_dataset(tiny_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "ds"
    collect(tiny_source, episodes=4, out=out, workers=2, episodes_per_shard=2)
    return out


def _ray_cli():
    return shutil.which("ray", path=os.path.dirname(sys.executable))


def test_a_ray_collection_is_the_local_one_byte_for_byte(tiny_source, local_dataset, tmp_path):
    try:
        manifest = collect(tiny_source, episodes=4, out=tmp_path / "ray", workers=2, episodes_per_shard=2,
                           ray="local")
    finally:
        ray.shutdown()
    assert manifest["complete"] and manifest["ray"] == "local"
    assert len(_shards(local_dataset)) == 2 and _shards(tmp_path / "ray") == _shards(local_dataset)
    Dataset(tmp_path / "ray").validate()


def test_the_same_through_a_head_node(tiny_source, local_dataset, tmp_path):
    with socket.socket() as s:  # a free port for the head node's GCS
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    head = subprocess.run([_ray_cli(), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                           "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"],
                          capture_output=True, text=True, env=RAY_ENV, timeout=300)
    assert head.returncode == 0, head.stderr
    try:
        out = tmp_path / "head"
        cmd = [sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "4",
               "--workers", "2", "--out", str(out), "--no-progress", "--ray", f"127.0.0.1:{port}"]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=RAY_ENV, timeout=600)
        assert proc.returncode == 0, proc.stderr
        one_shard = tmp_path / "one"  # the CLI's 10 episodes a shard: the 4 episodes in one shard, locally
        collect(tiny_source, episodes=4, out=one_shard, workers=1)
        assert _shards(out) == _shards(one_shard) and json.loads((out / MANIFEST).read_text())["complete"]
    finally:
        subprocess.run([_ray_cli(), "stop", "--force"], capture_output=True, env=RAY_ENV, timeout=120)


def test_a_killed_ray_task_leaves_no_half_file_and_is_reported(tiny_source, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "40",
           "--workers", "1", "--out", str(out), "--no-progress", "--ray", "local"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=RAY_ENV)
    victim, deadline = None, time.time() + 600
    while victim is None and time.time() < deadline and proc.poll() is None:
        manifest = json.loads((out / MANIFEST).read_text()) if (out / MANIFEST).is_file() else {"shards": []}
        if manifest["shards"]:  # one shard written through Ray: kill the worker of the next
            victim = next((p for p in psutil.process_iter(["cmdline"])
                           if any("_collect_shard_task" in part for part in p.info["cmdline"] or [])), None)
        time.sleep(0.05)
    assert victim is not None, "no Ray worker running a shard was found"
    victim.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 2 and "Ray task failed" in err and "--resume" in err
    manifest = json.loads((out / MANIFEST).read_text())
    listed = {s["file"] for s in manifest["shards"]}
    assert not manifest["complete"] and 1 <= len(listed) < 4
    assert {p.name for p in out.glob("*.mcap")} == listed  # no half file under a final name
    resumed = collect(tiny_source, episodes=40, out=out, workers=1, resume=True)
    assert resumed["complete"] and resumed["counts"]["episodes"] == 40


GRID_KEYS = ("converged", "timesteps", "iterations", "curve", "dataset_steps", "dataset_success_rate",
             "pretrain_epochs", "pretrain_success_rate", "finetune_timesteps")


def _grid(tmp: Path, source: Path, ray_address: str | None, lines: list) -> dict[str, dict]:
    runs, results = tmp / "runs", tmp / "results"
    shutil.copytree(source, runs / "source" / "navigation-s0")  # the grid's source: tiny, 256 steps
    run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", episodes=4, workers=1,
             ray=ray_address, log=lines.append)
    return {p.name: json.loads(p.read_text()) for p in sorted(results.glob("*.json"))}


def test_a_tiny_grid_through_ray_writes_the_same_result_files(tiny_source, tmp_path):
    local, through_ray = [], []
    expected = _grid(tmp_path / "local", tiny_source, None, local)
    try:
        got = _grid(tmp_path / "ray", tiny_source, "local", through_ray)
    finally:
        ray.shutdown()
    assert set(got) == set(expected) == {"baseline-search-depth-s0.json", "proposed-search-depth-s0.json",
                                         "source-navigation-s0.json"}
    for name, result in expected.items():
        assert {k: got[name].get(k) for k in GRID_KEYS} == {k: result.get(k) for k in GRID_KEYS}, name
    # Phase 1 of the seed ran as a task of its own, before the cell that needs it.
    assert through_ray.index("run  dataset seed 0") < through_ray.index("run  proposed search-depth seed 0")
    assert any(line.startswith("done dataset seed 0") for line in through_ray)


def test_a_failed_grid_run_is_retried_once_then_reported_with_the_runs_that_need_it(
        tiny_source, tiny_dataset, tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_source, runs / "source" / "navigation-s0")
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")
    manifest = json.loads((runs / "datasets" / "s0" / MANIFEST).read_text())
    manifest["source"]["weights_sha256"] = "0" * 64  # collected by another source: both transfer cells refuse it
    (runs / "datasets" / "s0" / MANIFEST).write_text(json.dumps(manifest))
    lines = []
    try:
        with pytest.raises(GridError, match=r"2 run\(s\).*proposed search-depth seed 0: GridError: .*another "
                                            r"source agent.*dagger search-depth seed 0: GridError: .*another "):
            run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", workers=1,
                     methods=("baseline", "proposed", "dagger"), ray="local", log=lines.append)
    finally:
        ray.shutdown()
    assert sum(line.startswith("run  proposed search-depth seed 0") for line in lines) == 2
    assert any(line.startswith("retry proposed") for line in lines)
    assert any(line.startswith("failed proposed search-depth seed 0 after 2 tries") for line in lines)
    # The run that did not need it finished and kept its result; the failed ones left none.
    assert sorted(p.name for p in results.glob("*.json")) == ["baseline-search-depth-s0.json",
                                                               "source-navigation-s0.json"]


def test_a_grid_task_refuses_a_runs_folder_it_does_not_share_with_the_driver(tmp_path):
    from dronekt.pipeline.cluster import GRID_TOKEN, _grid_task
    from dronekt.pipeline.experiments.benchmark import run_job

    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / GRID_TOKEN).write_text("another driver's")
    with pytest.raises(ValueError, match="storage every node mounts"):
        _grid_task(run_job, str(tmp_path), "this driver's", ("baseline", "navigation", 0), {"runs": str(runs)})
    with pytest.raises(ValueError, match="working directory is not on node"):
        _grid_task(run_job, str(tmp_path / "gone"), "x", ("baseline", "navigation", 0), {"runs": "runs"})
