"""The room: walls, pillars, distractor boxes, partitions and the red target, and the camera.

Bodies are created once per pybullet client and moved at every reset, so a reset costs a
few pose updates, not a scene rebuild.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from dronekt.pipeline.config import EnvConfig

TARGET_RGBA = (0.85, 0.05, 0.05, 1.0)
DISTRACTOR_RGBA = [(0.1, 0.6, 0.15, 1.0), (0.1, 0.25, 0.8, 1.0), (0.85, 0.75, 0.1, 1.0),
                   (0.9, 0.9, 0.9, 1.0), (0.5, 0.2, 0.6, 1.0)]
PILLAR_RGBA = (0.45, 0.4, 0.35, 1.0)
PARTITION_RGBA = (0.75, 0.7, 0.6, 1.0)
WALL_RGBA = (0.62, 0.62, 0.66, 1.0)
FLOOR_RGBA = (0.3, 0.3, 0.3, 1.0)
CEILING_RGBA = (0.85, 0.85, 0.85, 1.0)
WALL_THICKNESS = 0.1
PARTITION_THICKNESS = 0.1


@dataclass
class Layout:
    """Where everything is in one episode (x, y in metres; yaw in radians)."""

    start: np.ndarray  # (x, y)
    start_yaw: float
    target: np.ndarray  # (x, y)
    pillars: np.ndarray  # (n, 2)
    distractors: np.ndarray  # (n, 2)
    partitions: np.ndarray  # (n, 3): x, y, yaw


def _box(client: int, half: list[float], rgba, pos=(0, 0, -10.0)) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    return p.createMultiBody(0, col, vis, list(pos), physicsClientId=client)


def _circles_of_segment(x: float, y: float, yaw: float, length: float, radius: float) -> list[tuple]:
    n = max(2, int(math.ceil(length / radius)) + 1)
    return [(x + t * math.cos(yaw), y + t * math.sin(yaw), radius)
            for t in np.linspace(-length / 2, length / 2, n)]


class World:
    """The static scene of one pybullet client."""

    def __init__(self, client: int, cfg: EnvConfig) -> None:
        self.client = client
        self.cfg = cfg
        half = cfg.room_size / 2
        h = cfg.wall_height
        t = WALL_THICKNESS
        self.walls = [
            _box(client, [t / 2, half + t, h / 2], WALL_RGBA, (half + t / 2, 0, h / 2)),
            _box(client, [t / 2, half + t, h / 2], WALL_RGBA, (-half - t / 2, 0, h / 2)),
            _box(client, [half + t, t / 2, h / 2], WALL_RGBA, (0, half + t / 2, h / 2)),
            _box(client, [half + t, t / 2, h / 2], WALL_RGBA, (0, -half - t / 2, h / 2)),
            _box(client, [half + t, half + t, 0.05], FLOOR_RGBA, (0, 0, -0.05)),
            _box(client, [half + t, half + t, 0.05], CEILING_RGBA, (0, 0, h + 0.05)),
        ]
        s = cfg.target_size / 2
        self.target = _box(client, [s, s, cfg.box_height / 2], TARGET_RGBA)
        self.distractors = [_box(client, [s, s, cfg.distractor_height / 2], DISTRACTOR_RGBA[i % len(DISTRACTOR_RGBA)])
                            for i in range(cfg.n_distractors)]
        self.partitions = [_box(client, [cfg.partition_length / 2, PARTITION_THICKNESS / 2, h / 2], PARTITION_RGBA)
                           for _ in range(cfg.n_partitions)]
        self.pillars = []
        for _ in range(cfg.n_pillars):
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=cfg.pillar_radius, height=h, physicsClientId=client)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=cfg.pillar_radius, length=h,
                                      rgbaColor=PILLAR_RGBA, physicsClientId=client)
            self.pillars.append(p.createMultiBody(0, col, vis, [0, 0, -10], physicsClientId=client))
        self.layout: Layout | None = None

    def kind(self, body: int) -> str:
        """What the body `body` is: wall, floor, ceiling, target, distractor, partition or pillar."""
        if body == self.target:
            return "target"
        for name, bodies in (("wall", self.walls[:4]), ("floor", self.walls[4:5]), ("ceiling", self.walls[5:]),
                             ("distractor", self.distractors), ("partition", self.partitions),
                             ("pillar", self.pillars)):
            if body in bodies:
                return name
        raise ValueError(f"body {body} is not of this world")

    def sample_layout(self, rng: np.random.Generator, drone_radius: float) -> Layout:
        """Draw a layout where nothing overlaps and the drone starts clear of everything."""
        cfg = self.cfg
        half = cfg.room_size / 2
        box_r = cfg.target_size / math.sqrt(2)
        clearance = 0.6  # free space around every object, so the drone can fly between them
        for _ in range(200):
            taken: list[tuple] = []

            def free(circles, gap=clearance, taken=taken) -> bool:
                return all(math.hypot(x - a, y - b) >= r + c + gap for x, y, r in circles for a, b, c in taken)

            def draw(margin: float) -> np.ndarray:  # a point at least `margin` inside the walls
                lim = half - margin
                return rng.uniform(-lim, lim, size=2)

            partitions = []
            for _ in range(cfg.n_partitions):
                for _ in range(100):
                    xy = draw(cfg.partition_length / 2 + 0.8)
                    yaw = float(rng.choice([0.0, math.pi / 2]))
                    circles = _circles_of_segment(xy[0], xy[1], yaw, cfg.partition_length, PARTITION_THICKNESS)
                    if free(circles):
                        taken.extend(circles)
                        partitions.append((xy[0], xy[1], yaw))
                        break
            target = draw(box_r + 0.3)
            if not free([(*target, box_r)]):
                continue
            taken.append((*target, box_r))
            start = None
            for _ in range(100):
                xy = draw(0.7)
                if math.hypot(*(xy - target)) >= cfg.min_start_distance and free([(*xy, drone_radius)], 0.5):
                    start = xy
                    break
            if start is None:
                continue
            taken.append((*start, drone_radius + 0.3))
            placed = {"pillars": [], "distractors": []}
            for kind, n, radius in [("pillars", cfg.n_pillars, cfg.pillar_radius),
                                    ("distractors", cfg.n_distractors, box_r)]:
                for _ in range(n):
                    for _ in range(100):
                        xy = draw(radius + 0.3)
                        if free([(*xy, radius)]):
                            taken.append((*xy, radius))
                            placed[kind].append(xy)
                            break
            if (len(partitions) == cfg.n_partitions and len(placed["pillars"]) == cfg.n_pillars
                    and len(placed["distractors"]) == cfg.n_distractors):
                return Layout(start=start, start_yaw=float(rng.uniform(-math.pi, math.pi)), target=target,
                              pillars=np.array(placed["pillars"]).reshape(-1, 2),
                              distractors=np.array(placed["distractors"]).reshape(-1, 2),
                              partitions=np.array(partitions).reshape(-1, 3))
        raise RuntimeError(f"could not place the obstacles of {cfg} without overlap in 200 tries")

    def apply_layout(self, layout: Layout) -> None:
        """Move the bodies; bodies the layout leaves out are parked under the floor."""
        c = self.client
        cfg = self.cfg
        box_z, wall_z = cfg.box_height / 2, cfg.wall_height / 2
        parked = ([0.0, 0.0, -10.0], [0, 0, 0, 1])

        def place(bodies, poses):
            if len(poses) > len(bodies):
                raise ValueError(f"the layout has {len(poses)} objects where the config has {len(bodies)}")
            for i, body in enumerate(bodies):
                pos, quat = poses[i] if i < len(poses) else parked
                p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=c)

        upright = [0, 0, 0, 1]
        place([self.target], [([*layout.target, box_z], upright)])
        place(self.distractors, [([*xy, cfg.distractor_height / 2], upright) for xy in layout.distractors])
        place(self.pillars, [([*xy, wall_z], upright) for xy in layout.pillars])
        place(self.partitions, [([x, y, wall_z], p.getQuaternionFromEuler([0, 0, yaw]))
                                for x, y, yaw in layout.partitions])
        self.layout = layout

    def target_distance(self, xy: np.ndarray) -> float:
        """Horizontal distance from a point to the target box's surface (0 inside)."""
        d = np.abs(xy - self.layout.target) - self.cfg.target_size / 2
        return float(np.hypot(*np.maximum(d, 0.0)))


class Camera:
    """A forward camera held level by a gimbal (it follows the drone's yaw, not its tilt)."""

    def __init__(self, client: int, cfg: EnvConfig, offset: float) -> None:
        self.client = client
        self.cfg = cfg
        self.offset = offset  # ahead of the drone's centre, outside its collision sphere
        self.near = 0.05
        self.far = cfg.depth_range
        self.projection = p.computeProjectionMatrixFOV(cfg.fov_deg, 4.0 / 3.0, self.near, self.far)

    def pose(self, position: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        return position + self.offset * heading, heading

    def render(self, position: np.ndarray, yaw: float, width: int, height: int,
               rgb: bool) -> tuple[np.ndarray | None, np.ndarray]:
        """(rgb uint8 (h, w, 3) or None, depth in millimetres uint16 (h, w))."""
        eye, heading = self.pose(position, yaw)
        view = p.computeViewMatrix(eye.tolist(), (eye + heading).tolist(), [0, 0, 1])
        _, _, rgba, buf, _ = p.getCameraImage(
            width, height, view, self.projection, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, lightDirection=[0.4, 0.3, 1.0],
            physicsClientId=self.client)
        buf = np.asarray(buf, dtype=np.float64).reshape(height, width)
        metric = self.far * self.near / (self.far - (self.far - self.near) * buf)
        depth_mm = np.clip(np.rint(metric * 1000.0), 0, self.cfg.far_mm).astype(np.uint16)
        image = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy() if rgb else None
        return image, depth_mm
