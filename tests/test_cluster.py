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

from pipeline.collect import collect  # noqa: E402
from pipeline.dataset import MANIFEST, Dataset  # noqa: E402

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
        cmd = [sys.executable, "-m", "pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "4",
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
    cmd = [sys.executable, "-m", "pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "40",
           "--workers", "1", "--out", str(out), "--no-progress", "--ray"]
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
