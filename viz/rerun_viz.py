"""Rerun recordings (.rrd), written headlessly: no viewer is started; open them with `rerun FILE.rrd`.

A recording holds one or more logged episodes of a dataset: the 3D world (walls, pillars,
boxes, the red target), the drone's pose and trajectory, the camera as a pinhole with the RGB
and depth streams, and time series of reward, value, action probabilities and the action.
Timelines: `step` (the step within its episode), `frame` (steps counted through the recording)
and `sim_time` (the dataset's log time: episodes are consecutive time ranges).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.dataset import Dataset
from pipeline.env import ACTION_NAMES, CAMERA_OFFSET, DroneEnv
from pipeline.world import (
    DISTRACTOR_RGBA,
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


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="world", origin="world"),
            rrb.Vertical(
                rrb.Spatial2DView(name="rgb", origin="world/camera/rgb"),
                rrb.Spatial2DView(name="depth", origin="world/camera/depth"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="action probabilities", origin="plots/action_prob"),
                rrb.TimeSeriesView(name="value and reward", contents=["plots/value", "plots/reward"]),
                rrb.TimeSeriesView(name="action", origin="plots/action"),
            ),
            column_shares=[3, 1, 2],
        ),
        collapse_panels=True,
    )


def _log_world(rec: rr.RecordingStream, ds: Dataset, layout: Layout) -> None:
    cfg = ds.env_config
    half, h, t = cfg.room_size / 2, cfg.wall_height, WALL_THICKNESS
    walls = [([half + t / 2, 0, h / 2], [t / 2, half + t, h / 2]),
             ([-half - t / 2, 0, h / 2], [t / 2, half + t, h / 2]),
             ([0, half + t / 2, h / 2], [half + t, t / 2, h / 2]),
             ([0, -half - t / 2, h / 2], [half + t, t / 2, h / 2])]
    rec.log("world/walls", rr.Boxes3D(centers=[c for c, _ in walls], half_sizes=[s for _, s in walls],
                                      colors=_rgb(WALL_RGBA), fill_mode="solid"))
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


def _camera_pose(position: np.ndarray, quaternion: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """The gimbal-levelled camera: at `offset` ahead of the drone, looking along its heading.

    Columns: the camera's right, down and forward axes (Rerun's RDF convention) in the world.
    """
    x, y, z, w = quaternion
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return position + offset * forward, np.column_stack([right, [0.0, 0.0, -1.0], forward])


def record_episodes(dataset: str | Path | Dataset, episodes: list[int], out: str | Path) -> dict:
    """Write the given dataset episodes into one .rrd file; returns counts for the caller."""
    ds = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    episodes = [ds.episode(k) for k in episodes]  # KeyError naming the episode before anything is written
    out = Path(out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out.parent}: no such folder for the recording")
    cfg = ds.env_config
    n = cfg.image_size
    fy = (n / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
    rec = rr.RecordingStream(APP_ID, recording_id=f"{ds.root.name}-{'-'.join(str(e.index) for e in episodes)}")
    tmp = out.with_name(out.name + ".tmp")
    rec.save(tmp)
    rec.send_blueprint(blueprint())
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
            rec.set_time("step", sequence=step.step)
            rec.set_time("frame", sequence=frame)
            rec.set_time("sim_time", duration=step.timestamp.seconds + step.timestamp.nanos * 1e-9)
            rec.set_time("episode", sequence=ep.index)
            if step.step == 0:
                _log_world(rec, ds, layout)
            pos, quat = record["position"], record["quaternion"]
            rec.log("world/drone", rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=quat)))
            trajectory.append(pos)
            rec.log("world/trajectory", rr.LineStrips3D([trajectory], colors=[255, 140, 0], radii=0.02))
            eye, rotation = _camera_pose(pos, quat, CAMERA_OFFSET)
            rec.log("world/camera", rr.Transform3D(translation=eye, mat3x3=rotation))
            rec.log("world/camera/rgb", rr.Image(record["rgb"]))
            rec.log("world/camera/depth", rr.DepthImage(record["depth_mm"], meter=1000.0,
                                                        depth_range=[0.0, cfg.depth_range * 1000]))
            logits = np.asarray(step.logits, dtype=np.float64)
            probs = np.exp(logits - logits.max())
            probs /= probs.sum()
            for name, prob in zip(ACTION_NAMES, probs):
                rec.log(f"plots/action_prob/{name}", rr.Scalars(prob))
            rec.log("plots/value", rr.Scalars(step.value))
            rec.log("plots/reward", rr.Scalars(step.reward))
            rec.log("plots/action", rr.Scalars(step.action))
            frame += 1
            steps += 1
    rec.flush()
    rec.disconnect()
    tmp.replace(out)
    return {"file": str(out), "episodes": [e.index for e in episodes], "steps": steps, "bytes": out.stat().st_size}


def record_rollouts(checkpoint: str | Path, episodes: int, out: str | Path, deterministic: bool = False) -> dict:
    """Fly a checkpoint (logged as a dataset first, the same format as Phase 1) and record every episode."""
    from pipeline.collect import collect

    with tempfile.TemporaryDirectory(prefix="dronekt-rollout-") as tmp:
        collect(checkpoint, episodes, Path(tmp) / "log", workers=1, deterministic=deterministic, kind="eval")
        ds = Dataset(Path(tmp) / "log")
        return record_episodes(ds, [e.index for e in ds.episodes], out)
