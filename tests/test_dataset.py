"""Phase 1 and the dataset format: real env, real MCAP files, real faults."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from dronekt.pipeline.agents.checkpoints import load_agent
from dronekt.pipeline.agents.policies import logits_and_value
from dronekt.pipeline.cli import main
from dronekt.pipeline.data.collect import collect
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.data.format import MANIFEST
from dronekt.pipeline.errors import DatasetError
from dronekt.pipeline.sim.env import DroneEnv


def test_views_rebuilt_from_the_dataset_equal_the_env_bit_for_bit(tiny_dataset):
    ds = Dataset(tiny_dataset)
    frames = ds.load()
    assert frames.rgb.dtype == np.uint8 and frames.depth_mm.dtype == np.uint16
    for ep in ds.episodes[:2]:
        rows = np.flatnonzero(frames.episode == ep.index)
        env = DroneEnv(task="navigation", config=ds.env_config, extra_views=("rgb", "depth", "rgbd"))
        obs, info = env.reset(seed=ep.seed)
        for row in rows:
            assert np.array_equal(obs, frames.source_obs[row])
            for view in ["rgb", "depth", "rgbd"]:
                assert np.array_equal(info["views"][view], frames.view(view)[row]), (ep.index, row, view)
            obs, _, terminated, truncated, info = env.step(int(frames.action[row]))
        assert terminated or truncated
        env.close()


def test_labels_are_the_source_policy_outputs(tiny_dataset, tiny_source):
    frames = Dataset(tiny_dataset).load()
    model, _ = load_agent(tiny_source)
    with torch.no_grad():
        logits, value = logits_and_value(model.policy, torch.as_tensor(frames.source_obs))
    np.testing.assert_allclose(frames.logits, logits.numpy(), atol=1e-5)
    np.testing.assert_allclose(frames.value, value.numpy(), atol=1e-5)
    assert frames.logits.shape[1] == 5


def test_manifest_episodes_and_time_ranges(tiny_dataset):
    ds = Dataset(tiny_dataset)
    m = ds.manifest
    assert m["complete"] and m["counts"]["episodes"] == 6 and m["counts"]["shards"] == 2
    assert m["counts"]["steps"] == len(ds) == sum(e.length for e in ds.episodes)
    assert m["source"]["sha256"] and len(m["source"]["weights_sha256"]) == 64 and m["format_version"] == 1
    for shard in ["shard-00000.mcap", "shard-00001.mcap"]:
        eps = [e for e in ds.episodes if e.shard == shard]
        for a, b in zip(eps, eps[1:]):
            assert a.end_ns < b.start_ns  # monotonic through a shard: an episode is a time range
    steps = list(ds.steps(ds.episodes[1].index))
    assert [s["step"].step for s in steps] == list(range(ds.episodes[1].length))
    assert steps[-1]["step"].terminated or steps[-1]["step"].truncated
    with pytest.raises(DatasetError, match="no episode 99"):
        ds.episode(99)


def test_a_lone_shard_describes_itself_with_foxglove_schemas(tiny_dataset):
    with open(tiny_dataset / "shard-00000.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name for s in summary.schemas.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert {"foxglove.RawImage", "foxglove.FrameTransform", "foxglove.CameraCalibration", "dronekt.Step"} <= schemas
    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}  # mcap's default
    assert json.loads(meta["dronekt"]["description"])["env_config"]["room_size"] == 4.0
    assert len(json.loads(meta["dronekt"]["episodes"])) == 3


def test_rerun_mcap_convert_yields_images(tiny_dataset, tmp_path):
    rrd = tmp_path / "shard.rrd"
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable))
    subprocess.run([rerun, "mcap", "convert", str(tiny_dataset / "shard-00000.mcap"), "-o", str(rrd)],
                   check=True, capture_output=True, env={**os.environ, "RERUN_ANALYTICS": "0"})
    columns = {}
    for chunk in RrdReader(rrd).stream():
        columns.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema)
    assert "Image:buffer" in columns["/camera/rgb"] and "Image:buffer" in columns["/camera/depth"]


def test_export_npz(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["dataset", "export", str(tiny_dataset), str(out)]) == 0
    data = np.load(out)
    n = len(Dataset(tiny_dataset))
    for key in ["obs_rgb", "obs_depth", "obs_rgbd", "source_obs", "logits", "value", "action", "reward",
                "terminated", "truncated", "episode"]:
        assert data[key].shape[0] == n, key
    assert data["obs_rgbd"].shape[1:] == (84, 84, 4) and data["obs_depth"].dtype == np.uint8
    assert main(["dataset", "info", str(tiny_dataset)]) == 0
    assert "episodes 6" in capsys.readouterr().out


def _copy(src, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def _fails(path, match):
    for read in (lambda: Dataset(path).load(), lambda: Dataset(path).validate()):
        with pytest.raises(DatasetError, match=match):
            read()
    assert main(["dataset", "validate", str(path)]) == 2


def test_truncated_shard(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path)
    shard = ds / "shard-00001.mcap"
    shard.write_bytes(shard.read_bytes()[:-500])
    _fails(ds, "shard-00001.mcap.*truncated")


def test_flipped_byte(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path)
    shard = ds / "shard-00000.mcap"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    _fails(ds, "shard-00000.mcap.*damaged")


def test_missing_shard(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path)
    (ds / "shard-00001.mcap").unlink()
    with pytest.raises(DatasetError, match="shard-00001.mcap.*missing"):
        Dataset(ds)


def test_manifest_that_disagrees_with_the_shards(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path)
    m = json.loads((ds / MANIFEST).read_text())
    m["episodes"][0]["length"] += 1
    m["counts"]["steps"] += 1  # the manifest agrees with itself, not with the shard
    (ds / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="episode 0's length differ from its shard shard-00000.mcap's record"):
        Dataset(ds).validate()
    with pytest.raises(DatasetError, match="manifest says"):
        Dataset(ds).load()


def test_unknown_format_version(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path)
    m = json.loads((ds / MANIFEST).read_text())
    m["format_version"] = 99
    (ds / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="manifest.json.*format_version 99"):
        Dataset(ds)


def test_existing_dataset_is_not_overwritten(tiny_dataset, tiny_source):
    before = (tiny_dataset / MANIFEST).read_bytes()
    with pytest.raises(ValueError, match="--resume"):
        collect(tiny_source, episodes=6, out=tiny_dataset, workers=1)
    assert (tiny_dataset / MANIFEST).read_bytes() == before


def test_killed_collection_resumes_without_redoing_episodes(tiny_source, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "dronekt.pipeline.cli", "collect", "--source", str(tiny_source), "--episodes", "40",
           "--workers", "1", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / MANIFEST).exists():
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = json.loads((out / MANIFEST).read_text())
    assert not partial["complete"] and 1 <= len(partial["shards"]) < 4
    listed = {s["file"] for s in partial["shards"]}
    assert {p.name for p in out.glob("*.mcap")} == listed  # no half file under a final name
    stamps = {name: (out / name).stat().st_mtime_ns for name in listed}
    manifest = collect(tiny_source, episodes=40, out=out, workers=1, resume=True)
    assert manifest["complete"] and manifest["counts"]["episodes"] == 40
    assert all((out / name).stat().st_mtime_ns == t for name, t in stamps.items())
    assert sorted(e.index for e in Dataset(out).episodes) == list(range(40))
    Dataset(out).validate()


def test_evaluate_log_writes_a_dataset(tiny_source, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", str(tiny_source), "--episodes", "2", "--log", str(out), "--json"]) == 0
    ds = Dataset(out)
    assert ds.manifest["kind"] == "eval" and len(ds.episodes) == 2
    assert ds.episodes[0].seed == 2_000_000
    assert next(ds.steps(0))["step"].actor == "policy"


def test_writer_refuses_frames_of_the_wrong_shape(tiny_dataset, tmp_path):
    from dronekt.pipeline.data.writer import ShardWriter
    from dronekt.schemas.dronekt_pb2 import Step

    cfg = Dataset(tiny_dataset).env_config
    writer = ShardWriter(tmp_path / "shard-00000.mcap", {"kind": "collect"}, cfg)
    stacked = np.zeros((84, 84, 9), np.uint8)  # an env observation of 3 frames is not one rgb8 frame
    with pytest.raises(ValueError, match=r"one rgb8 frame \(84, 84, 3\).*\(84, 84, 9\)"):
        writer.write_step(0, Step(), stacked, np.zeros((84, 84), np.uint16), np.zeros(3), np.r_[0, 0, 0, 1.0])
    writer.abort()
    assert not any(tmp_path.iterdir())


def test_each_step_places_the_camera_on_the_drone_for_foxglove_and_rerun(tiny_dataset):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    from dronekt.pipeline.sim.env import CAMERA_OFFSET

    shard = tiny_dataset / "shard-00000.mcap"
    with open(shard, "rb") as f:
        tfs = [FrameTransform.FromString(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/tf"]
    pairs = list(zip(tfs[::2], tfs[1::2]))
    steps = sum(e.length for e in Dataset(tiny_dataset).episodes if e.shard == shard.name)
    assert len(tfs) == 2 * steps and all(
        (c.parent_frame_id, c.child_frame_id, d.child_frame_id) == ("world", "camera", "drone") for c, d in pairs)
    for cam, drone in pairs:
        x, y, z, w = cam.rotation.x, cam.rotation.y, cam.rotation.z, cam.rotation.w
        forward = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])  # R @ (0, 0, 1)
        down = np.array([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])  # R @ (0, 1, 0)
        dx, dy, dz, dw = drone.rotation.x, drone.rotation.y, drone.rotation.z, drone.rotation.w
        yaw = np.arctan2(2 * (dw * dz + dx * dy), 1 - 2 * (dy * dy + dz * dz))
        np.testing.assert_allclose(forward, [np.cos(yaw), np.sin(yaw), 0], atol=1e-6)  # levelled, along the heading
        np.testing.assert_allclose(down, [0, 0, -1], atol=1e-6)
        offset = np.array([cam.translation.x - drone.translation.x, cam.translation.y - drone.translation.y,
                           cam.translation.z - drone.translation.z])
        np.testing.assert_allclose(offset, CAMERA_OFFSET * forward, atol=1e-6)
