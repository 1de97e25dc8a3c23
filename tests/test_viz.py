"""Rerun recordings and training curves: real .rrd files read back with Rerun's own reader."""

import os
import shutil
import subprocess
import sys

import pytest
from rerun.chunk import RrdReader

from pipeline.cli import main
from pipeline.dataset import Dataset, DatasetError
from viz.curves import plot_curves
from viz.rerun_viz import record_episodes, record_rollouts


def _read(rrd):
    rows, columns = {}, {}
    for chunk in RrdReader(rrd).stream():
        if chunk.is_static:
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        columns.setdefault(chunk.entity_path, set()).update(f.name for f in chunk.to_record_batch().schema)
    return rows, columns


def _verify(rrd):
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable))
    proc = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                          env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert proc.returncode == 0, proc.stderr


def test_episode_recording_has_one_row_per_step(tiny_dataset, tmp_path):
    ds = Dataset(tiny_dataset)
    ep = ds.episodes[1]
    out = tmp_path / "ep.rrd"
    assert main(["viz", "episode", str(tiny_dataset), "--episode", str(ep.index), "--out", str(out)]) == 0
    _verify(out)
    rows, columns = _read(out)
    n = ep.length
    assert rows["/world/camera/rgb"] == n and "Image:buffer" in columns["/world/camera/rgb"]
    assert rows["/world/camera/depth"] == n and "DepthImage:buffer" in columns["/world/camera/depth"]
    assert rows["/world/drone"] == n and "Transform3D:translation" in columns["/world/drone"]
    for entity in ["/plots/reward", "/plots/value", "/plots/action", "/plots/action_prob/forward"]:
        assert rows[entity] == n and "Scalars:scalars" in columns[entity], entity
    assert "Boxes3D:centers" in columns["/world/target"]


def test_rollout_recording(tiny_source, tmp_path):
    out = tmp_path / "rollout.rrd"
    result = record_rollouts(tiny_source, 2, out)
    _verify(out)
    rows, _ = _read(out)
    assert result["episodes"] == [0, 1] and rows["/world/camera/rgb"] == result["steps"]


def test_curves_png_has_one_line_per_run(tiny_source, tmp_path):
    out = tmp_path / "fig.png"
    fig = plot_curves([tiny_source, tiny_source], out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 2 + 1  # two runs and the threshold


def test_bad_episode_dataset_and_output(tiny_dataset, tmp_path, capsys):
    with pytest.raises(KeyError, match="no episode 42"):
        record_episodes(tiny_dataset, [42], tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    (broken / "shard-00000.mcap").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="shard-00000.mcap"):
        record_episodes(broken, [0], tmp_path / "y.rrd")
    assert main(["viz", "episode", str(tiny_dataset), "--out", str(tmp_path / "no" / "such" / "dir.rrd")]) == 2
    assert "no such folder" in capsys.readouterr().err
