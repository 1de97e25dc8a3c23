"""Rerun recordings (.rrd), written headlessly: no viewer is started; open them with `rerun FILE.rrd`.

A recording holds one or more logged episodes of a dataset: the 3D world (floor, outlined walls,
pillars, boxes, the red target), the drone's pose and trajectory, the camera as a pinhole with the
RGB and depth streams, and time series of reward, value, action probabilities and the action.
Timelines: `frame` (steps counted through the recording, one empty frame between episodes; the one the
viewer opens on), `sim_time`
(the dataset's log time: episodes are consecutive time ranges) and `episode`. Episodes follow one
another on every timeline, each with its own world, logged at its first step; there is no
per-episode step timeline, where several episodes would share each step and their plots mix.
"""

from __future__ import annotations

import math
import tempfile
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.sim.env import ACTION_NAMES, CAMERA_OFFSET, DroneEnv
from dronekt.pipeline.sim.views import camera_pose
from dronekt.pipeline.sim.world import (
    DISTRACTOR_RGBA,
    FLOOR_RGBA,
    PARTITION_RGBA,
    PARTITION_THICKNESS,
    PILLAR_RGBA,
    TARGET_RGBA,
    WALL_RGBA,
    WALL_THICKNESS,
    Layout,
)

APP_ID = "dronekt"


def _rgb(rgba) -> list[int]:
    return [int(255 * c) for c in rgba[:3]]


def layout_of(ds: Dataset, seed: int) -> Layout:
    """The world of an episode: the env draws it again from the episode's seed."""
    env = DroneEnv(view="nav", config=ds.env_config)
    try:
        env.reset(seed=seed)
        return env.world.layout
    finally:
        env.close()


# One hue per action (matplotlib's tab10), so that five lines are five colours.
ACTION_COLORS = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189]]
ACTION_LABEL = "action taken: " + ", ".join(f"{i} {name}" for i, name in enumerate(ACTION_NAMES))


def labeller(ds: Dataset) -> str:
    """Whose logits and value a dataset logs: the source's (a collection, a relabel round) or, in a
    rollout of any checkpoint (kind `eval`), the flying agent's own."""
    return "agent" if ds.manifest.get("kind") == "eval" else "source"


# The plots name their lines' colours in their titles: a legend inside a plot covers its first frames.
COLOR_NAMES = ["blue", "orange", "green", "red", "purple"]
SHORT_NAMES = {"forward": "fwd", "forward_left": "fwd+left", "forward_right": "fwd+right", "yaw_left": "left",
               "yaw_right": "right"}  # the titles must fit the plots' width
ACTION_KEY = ", ".join(f"{c} {SHORT_NAMES.get(n, n)}" for c, n in zip(COLOR_NAMES, ACTION_NAMES))
NO_LEGEND = rrb.PlotLegend(visible=False)


def blueprint(room_size: float, agent_hz: float, relabel: bool = False, labels: str = "source") -> rrb.Blueprint:
    """The 3D view opens above a corner of the room looking at its centre; the time panel on `frame`,
    which the viewer plays at the agent's rate (real time), looping over the recording. A relabel
    round (the target agent flew, the source labelled) adds the actor's probabilities and where the
    two differ. Each plot's title says which colour is which line, and lines break between episodes."""
    eye = rrb.EyeControls3D(position=[-0.9 * room_size, -1.1 * room_size, 1.3 * room_size], look_target=[0, 0, 0],
                            eye_up=[0, 0, 1])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="world", origin="world", eye_controls=eye),
            rrb.Vertical(
                rrb.Spatial2DView(name="rgb", origin="world/camera/rgb"),
                rrb.Spatial2DView(name="depth", origin="camera/depth"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"P(action): {ACTION_KEY} ({labels}'s" + (", the labels)" if relabel else ")"),
                                   origin="plots/action_prob", plot_legend=NO_LEGEND),
                *([rrb.TimeSeriesView(name=f"P(action): {ACTION_KEY} (the actor's: it flew)",
                                      origin="plots/actor_prob", plot_legend=NO_LEGEND),
                   rrb.TimeSeriesView(name="red: total variation, source against actor (0 the same, 1 nothing in "
                                           "common); green squares: 1 where the source flew the step",
                                      contents=["plots/disagreement", "plots/source_flew"], plot_legend=NO_LEGEND)]
                  if relabel else []),
                rrb.TimeSeriesView(name=f"black: value v_t ({labels}); orange: reward r_t",
                                   contents=["plots/value", "plots/reward"], plot_legend=NO_LEGEND),
                rrb.TimeSeriesView(name="action taken: " + ", ".join(f"{i} {n}" for i, n in enumerate(ACTION_NAMES)),
                                   origin="plots/action", plot_legend=NO_LEGEND),
            ),
            column_shares=[2.4, 1, 2.6],  # the plots wide enough for their titles
        ),
        rrb.TimePanel(timeline="frame", state="expanded", fps=agent_hz, loop_mode="all"),
        collapse_panels=True,
    )


def softmax(logits) -> np.ndarray:
    z = np.asarray(logits, dtype=np.float64)
    p = np.exp(z - z.max())
    return p / p.sum()


def _log_series_styles(rec: rr.RecordingStream, relabel: bool, labels: str) -> None:
    for name, color in zip(ACTION_NAMES, ACTION_COLORS):
        rec.log(f"plots/action_prob/{name}", rr.SeriesLines(colors=[color], names=[f"P({name})"]), static=True)
        if relabel:
            rec.log(f"plots/actor_prob/{name}", rr.SeriesLines(colors=[color], names=[f"P_actor({name})"]),
                    static=True)
    if relabel:
        rec.log("plots/disagreement", rr.SeriesLines(colors=[[200, 0, 0]], names=[
            "total variation between the two: 0 the same, 1 no action in common"]), static=True)
        rec.log("plots/source_flew", rr.SeriesPoints(colors=[[0, 158, 115]], names=[
            "1: the source flew this step (a beta mixture), 0: the actor"], markers=["square"], marker_sizes=[2.0]),
                static=True)
    rec.log("plots/value", rr.SeriesLines(colors=[[0, 0, 0]], names=[f"value v_t ({labels})"]), static=True)
    rec.log("plots/reward", rr.SeriesLines(colors=[[230, 159, 0]], names=["reward r_t"]), static=True)
    rec.log("plots/action", rr.SeriesPoints(colors=[[0, 114, 178]], names=[ACTION_LABEL], markers=["circle"],
                                            marker_sizes=[3.0]), static=True)


def _log_world(rec: rr.RecordingStream, ds: Dataset, layout: Layout) -> None:
    cfg = ds.env_config
    half, h, t = cfg.room_size / 2, cfg.wall_height, WALL_THICKNESS
    rec.log("world/floor", rr.Boxes3D(centers=[[0, 0, -0.005]], half_sizes=[[half, half, 0.005]],
                                      colors=_rgb(FLOOR_RGBA), fill_mode="solid"))
    walls = [([half + t / 2, 0, h / 2], [t / 2, half + t, h / 2]),
             ([-half - t / 2, 0, h / 2], [t / 2, half + t, h / 2]),
             ([0, half + t / 2, h / 2], [half + t, t / 2, h / 2]),
             ([0, -half - t / 2, h / 2], [half + t, t / 2, h / 2])]
    # Outlined, not solid: solid walls hide the drone, its trajectory and the room from every eye outside.
    rec.log("world/walls", rr.Boxes3D(centers=[c for c, _ in walls], half_sizes=[s for _, s in walls],
                                      colors=_rgb(WALL_RGBA), fill_mode="majorwireframe"))
    s, bh = cfg.target_size / 2, cfg.box_height / 2
    rec.log("world/target", rr.Boxes3D(centers=[[*layout.target, bh]], half_sizes=[[s, s, bh]],
                                       colors=_rgb(TARGET_RGBA), fill_mode="solid", labels=["target"]))
    dh = cfg.distractor_height / 2
    rec.log("world/distractors", rr.Boxes3D(
        centers=[[*xy, dh] for xy in layout.distractors], half_sizes=[[s, s, dh]] * len(layout.distractors),
        colors=[_rgb(DISTRACTOR_RGBA[i % len(DISTRACTOR_RGBA)]) for i in range(len(layout.distractors))],
        fill_mode="solid"))
    rec.log("world/pillars", rr.Cylinders3D(
        lengths=[h] * len(layout.pillars), radii=[cfg.pillar_radius] * len(layout.pillars),
        centers=[[*xy, h / 2] for xy in layout.pillars], colors=_rgb(PILLAR_RGBA), fill_mode="solid"))
    rec.log("world/partitions", rr.Boxes3D(
        centers=[[x, y, h / 2] for x, y, _ in layout.partitions],
        half_sizes=[[cfg.partition_length / 2, PARTITION_THICKNESS / 2, h / 2]] * len(layout.partitions),
        rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw) for *_, yaw in layout.partitions],
        colors=_rgb(PARTITION_RGBA), fill_mode="solid"))


def record_episodes(dataset: str | Path | Dataset, episodes: list[int], out: str | Path,
                    recording_id: str | None = None, name: str | None = None) -> dict:
    """Write the given dataset episodes into one .rrd file; returns counts for the caller.
    Each file gets its own recording id (a new UUID unless given), so that files opened together
    stay apart in the viewer; give the same id on purpose to merge them."""
    ds = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    episodes = [ds.episode(k) for k in episodes]  # KeyError naming the episode before anything is written
    out = Path(out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: no such folder for the recording")
    cfg = ds.env_config
    n = cfg.image_size
    fy = (n / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
    recording_id = recording_id or str(uuid.uuid4())
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    tmp = out.with_name(out.name + ".tmp")
    rec.save(tmp)
    relabel = ds.manifest.get("kind") == "relabel"
    labels = labeller(ds)
    rec.send_blueprint(blueprint(cfg.room_size, cfg.agent_hz, relabel, labels))
    rec.send_recording_name(f"{name or ds.root.name}: episodes {', '.join(str(e.index) for e in episodes)}")
    _log_series_styles(rec, relabel, labels)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/drone/body", rr.Ellipsoids3D(half_sizes=[[0.15, 0.15, 0.05]], colors=[40, 40, 40],
                                                fill_mode="solid"), static=True)
    rec.log("world/camera", rr.Pinhole(focal_length=[fy * 3 / 4, fy], width=n, height=n, image_plane_distance=0.5),
            static=True)
    frame = 0
    steps = 0
    for ep in episodes:
        layout = layout_of(ds, ep.seed)
        trajectory = []
        for record in ds.steps(ep.index):
            step = record["step"]
            rec.set_time("frame", sequence=frame)
            rec.set_time("sim_time", duration=step.timestamp.seconds + step.timestamp.nanos * 1e-9)
            rec.set_time("episode", sequence=ep.index)
            if step.step == 0:
                if frame:  # an empty frame between episodes, where every plot has a hole
                    rec.log("plots", rr.Clear(recursive=True))
                    frame += 1
                    rec.set_time("frame", sequence=frame)
                _log_world(rec, ds, layout)
            pos, quat = record["position"], record["quaternion"]
            rec.log("world/drone", rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=quat)))
            trajectory.append(pos)
            rec.log("world/trajectory", rr.LineStrips3D([trajectory], colors=[255, 140, 0], radii=0.02))
            eye, rotation = camera_pose(pos, quat, CAMERA_OFFSET)
            rec.log("world/camera", rr.Transform3D(translation=eye, mat3x3=rotation))
            rec.log("world/camera/rgb", rr.Image(record["rgb"]))
            # Beside the world, not in it: back-projected, its sheets of points hid the drone from the 3D eye.
            rec.log("camera/depth", rr.DepthImage(record["depth_mm"], meter=1000.0,
                                                  depth_range=[0.0, cfg.depth_range * 1000]))
            probs = softmax(step.logits)
            for name, prob in zip(ACTION_NAMES, probs):
                rec.log(f"plots/action_prob/{name}", rr.Scalars(prob))
            if step.actor_logits:  # another agent flew (a relabel round): all its steps, or a mixture's share
                actor = softmax(step.actor_logits)
                for name, prob in zip(ACTION_NAMES, actor):
                    rec.log(f"plots/actor_prob/{name}", rr.Scalars(prob))
                rec.log("plots/disagreement", rr.Scalars(0.5 * np.abs(actor - probs).sum()))
                rec.log("plots/source_flew", rr.Scalars(float(step.actor == "source")))
            rec.log("plots/value", rr.Scalars(step.value))
            rec.log("plots/reward", rr.Scalars(step.reward))
            rec.log("plots/action", rr.Scalars(step.action))
            frame += 1
            steps += 1
    rec.flush()
    rec.disconnect()
    tmp.replace(out)
    return {"file": str(out), "episodes": [e.index for e in episodes], "steps": steps, "bytes": out.stat().st_size,
            "recording_id": recording_id}


def record_rollouts(checkpoint: str | Path, episodes: int, out: str | Path, deterministic: bool = False,
                    recording_id: str | None = None) -> dict:
    """Fly a checkpoint (logged as a dataset first, the same format as Phase 1) and record every episode."""
    from dronekt.pipeline.data.collect import collect

    with tempfile.TemporaryDirectory(prefix="dronekt-rollout-") as tmp:
        collect(checkpoint, Path(tmp) / "log", episodes=episodes, deterministic=deterministic, workers=1,
                kind="eval")
        ds = Dataset(Path(tmp) / "log")
        name = f"{Path(checkpoint).name} rollouts" + (" (argmax)" if deterministic else "")
        return record_episodes(ds, [e.index for e in ds.episodes], out, recording_id=recording_id, name=name)
