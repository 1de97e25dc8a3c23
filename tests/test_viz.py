"""Rerun recordings and training curves: real .rrd files read back with Rerun's own reader."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from dronekt.pipeline.cli import main
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.errors import DatasetError
from dronekt.viz.curves import plot_curves
from dronekt.viz.rerun_viz import layout_of, record_episodes, record_rollouts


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
    assert rows["/camera/depth"] == n and "DepthImage:buffer" in columns["/camera/depth"]
    assert rows["/world/drone"] == n and "Transform3D:translation" in columns["/world/drone"]
    for entity in ["/plots/reward", "/plots/value", "/plots/action", "/plots/action_prob/forward"]:
        assert rows[entity] == n and "Scalars:scalars" in columns[entity], entity
    assert "Boxes3D:centers" in columns["/world/target"]
    assert _series_name(out, "/plots/value") == "value v_t (source)"


def _recording_name(rrd):
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/__properties" and "RecordingInfo:name" in batch.schema.names:
            return batch.to_pylist()[0]["RecordingInfo:name"][0]
    return None


def test_plots_break_between_episodes(tiny_dataset, tmp_path):
    ds = Dataset(tiny_dataset)
    first, second = ds.episodes[0], ds.episodes[1]
    out = tmp_path / "two.rrd"
    record_episodes(ds, [first.index, second.index], out)
    clears = [chunk.to_record_batch().select(["frame", "Clear:is_recursive"]).to_pylist()
              for chunk in RrdReader(out).stream() if chunk.entity_path == "/plots"]
    # One recursive clear of the plots, in an empty frame after the first episode: a hole in every line there.
    assert [[(r["frame"], r["Clear:is_recursive"]) for r in rows] for rows in clears] == [[(first.length, [True])]]
    frames = [chunk.to_record_batch().select(["frame"]).to_pylist() for chunk in RrdReader(out).stream()
              if chunk.entity_path == "/plots/value" and not chunk.is_static]
    logged = sorted(r["frame"] for rows in frames for r in rows)
    assert logged == [*range(first.length), *range(first.length + 1, first.length + 1 + second.length)]


def test_rollout_recording(tiny_source, tmp_path):
    out = tmp_path / "rollout.rrd"
    result = record_rollouts(tiny_source, 2, out)
    _verify(out)
    rows, _ = _read(out)
    assert result["episodes"] == [0, 1] and rows["/world/camera/rgb"] == result["steps"]
    assert _recording_name(out) == f"{tiny_source.name} rollouts: episodes 0, 1"  # not a temporary folder's
    assert _series_name(out, "/plots/value") == "value v_t (agent)"  # the agent that flew labelled itself


def _series_name(rrd, entity):
    names = [chunk.to_record_batch().column("SeriesLines:names").to_pylist() for chunk in RrdReader(rrd).stream()
             if chunk.entity_path == entity and chunk.is_static]
    return np.ravel(names[0]).tolist()[0]


def test_curves_png_has_one_line_per_run(tiny_source, tmp_path):
    out = tmp_path / "fig.png"
    fig = plot_curves([tiny_source, tiny_source], out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    lines = [line for line in ax.get_lines() if line.get_linestyle() == "-"]
    assert len(lines) == 2  # one smoothed line per run, beside its points and the threshold
    assert {line.get_label() for line in ax.get_lines()} >= {"navigation seed 0 (EMA 0.3)"}
    # The tiny source ran to its 256 steps: no star says it met its rule, and the threshold is its own (96 %).
    assert not [line for line in ax.get_lines() if line.get_marker() == "*"]
    assert any("96%" in line.get_label() for line in ax.get_lines())


def test_bad_episode_dataset_and_output(tiny_dataset, tmp_path, capsys):
    with pytest.raises(DatasetError, match="no episode 42"):
        record_episodes(tiny_dataset, [42], tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dataset, broken)
    (broken / "shard-00000.mcap").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="shard-00000.mcap"):
        record_episodes(broken, [0], tmp_path / "y.rrd")
    assert main(["viz", "episode", str(tiny_dataset), "--out", str(tmp_path / "no" / "such" / "dir.rrd")]) == 2
    assert "no such folder" in capsys.readouterr().err


def _series(rrd, entity, component):
    """(frame, value) of every logged row of one component of an entity, in frame order."""
    rows = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            rows += zip(batch.column("frame").to_pylist(), batch.column(component).to_pylist())
    return sorted(rows, key=lambda r: r[0])


def test_a_recording_of_two_episodes_shows_each_its_own_world_and_values(tiny_dataset, tmp_path):
    ds = Dataset(tiny_dataset)
    episodes = ds.episodes[:2]
    layouts = [layout_of(ds, e.seed) for e in episodes]
    assert not np.allclose(layouts[0].target, layouts[1].target)  # two worlds to tell apart
    out = tmp_path / "two.rrd"
    record_episodes(ds, [e.index for e in episodes], out)
    targets = _series(out, "/world/target", "Boxes3D:centers")
    values = _series(out, "/plots/value", "Scalars:scalars")
    # Each world at its episode's first frame, the second after the empty frame between the two.
    assert [f for f, _ in targets] == [0, episodes[0].length + 1]
    for e, layout, (first, centers) in zip(episodes, layouts, targets):
        np.testing.assert_allclose(centers[0][:2], layout.target, atol=1e-6)
        logged = [v[0] for f, v in values if first <= f < first + e.length]
        np.testing.assert_allclose(logged, ds.load([e.index]).value, rtol=1e-6)
    assert all("step" not in chunk.timeline_names for chunk in RrdReader(out).stream())


def test_the_blueprint_opens_on_frame_above_the_room_and_ids_are_unique(tiny_dataset, tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    ids = [record_episodes(tiny_dataset, [0], f)["recording_id"] for f in (a, b)]
    assert ids[0] != ids[1] and [r.recording_id for r in RrdReader(a).recordings()] == [ids[0]]
    assert record_episodes(tiny_dataset, [0], tmp_path / "c.rrd", recording_id="mine")["recording_id"] == "mine"
    reader = RrdReader(a)
    fields = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        fields.update({name: batch.column(name).to_pylist()[-1] for name in batch.schema.names
                       if name.startswith(("TimePanelBlueprint:", "EyeControls3D:"))})
    room = Dataset(tiny_dataset).env_config
    assert np.ravel(fields["TimePanelBlueprint:timeline"]).tolist() == ["frame"]
    assert np.ravel(fields["TimePanelBlueprint:fps"]).tolist() == [room.agent_hz]  # it plays in real time
    eye = np.ravel(fields["EyeControls3D:position"])
    assert eye[2] > room.wall_height and np.allclose(np.ravel(fields["EyeControls3D:look_target"]), 0)


def test_a_relabel_round_shows_the_actors_and_the_sources_probabilities(tiny_dataset, tiny_source, tmp_path):
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.phases.pretrain import pretrain
    from dronekt.viz.rerun_viz import softmax

    pretrain(tiny_dataset, "depth", tmp_path / "agent", max_epochs=1, eval_episodes=0)
    collect(tiny_source, episodes=1, out=tmp_path / "round", actor=tmp_path / "agent", round_index=1, beta=0.5)
    ds = Dataset(tmp_path / "round")
    out = tmp_path / "round.rrd"
    record_episodes(ds, [0], out)
    steps = [r["step"] for r in ds.steps(0)]
    actor = [v[0] for _, v in _series(out, "/plots/actor_prob/forward", "Scalars:scalars")]
    source = [v[0] for _, v in _series(out, "/plots/action_prob/forward", "Scalars:scalars")]
    np.testing.assert_allclose(actor, [softmax(s.actor_logits)[0] for s in steps], rtol=1e-6)
    np.testing.assert_allclose(source, [softmax(s.logits)[0] for s in steps], rtol=1e-6)
    tv = [v[0] for _, v in _series(out, "/plots/disagreement", "Scalars:scalars")]
    expected = [0.5 * np.abs(softmax(s.actor_logits) - softmax(s.logits)).sum() for s in steps]
    np.testing.assert_allclose(tv, expected, rtol=1e-6, atol=1e-9)
    assert len(tv) == len(steps) and all(0 <= x <= 1 for x in tv)
    flew = [v[0] for _, v in _series(out, "/plots/source_flew", "Scalars:scalars")]
    assert flew == [float(s.actor == "source") for s in steps]  # who flew each step of the mixture
    record_episodes(tiny_dataset, [0], tmp_path / "collection.rrd")
    assert "/plots/actor_prob/forward" not in _read(tmp_path / "collection.rrd")[0]  # the source flew: no actor
