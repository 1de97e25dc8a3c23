"""The gymnasium env: a quadrotor in a room, flying to a red target box."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

from dronekt.pipeline.config import TASKS, EnvConfig, env_config
from dronekt.pipeline.errors import ConfigError
from dronekt.pipeline.sim.quadrotor import Quadrotor, QuadrotorParams
from dronekt.pipeline.sim.views import (
    NAV_GRID,
    camera_pose,
    check_view,
    image_view,
    nav_view,
    observation_space,
    quaternion_of,
)
from dronekt.pipeline.sim.world import Camera, Layout, World

# Discrete actions: (forward speed, yaw rate) as fractions of the config's forward_speed and yaw_rate.
ACTIONS = (
    ("forward", 1.0, 0.0),
    ("forward_left", 1.0, 1.0),
    ("forward_right", 1.0, -1.0),
    ("yaw_left", 0.0, 1.0),
    ("yaw_right", 0.0, -1.0),
)
ACTION_NAMES = tuple(a[0] for a in ACTIONS)
RAW_SENSORS = ("rgb8", "depth_mm")  # what Phase 1 stores; every image view derives from these
MAX_TILT = math.radians(60.0)
CAMERA_OFFSET = QuadrotorParams().radius + 0.02  # m ahead of the drone's centre, outside its collision sphere
MAX_ALTITUDE_ERROR = 0.4


def check_task(task: str) -> str:
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; choose from {list(TASKS)}")
    return task


class DroneEnv(gym.Env):
    """A quadrotor flies through a walled room with obstacles to a red target box.

    ## Action space
    `Discrete(5)`: 0 forward, 1 forward + yaw left, 2 forward + yaw right, 3 yaw left,
    4 yaw right. Forward means `forward_speed` m/s along the heading, yaw `yaw_rate` deg/s.
    The onboard controller holds the altitude; an action lasts 1 / `agent_hz` s.

    ## Observation space
    By `view`: `nav` is `Box(194,)` float32: the depth on a 16x12 grid of the camera over
    [0, 1] of `depth_range`, the distance to the target over the room's diagonal and the
    bearing to it over pi (target navigation). `depth` (84, 84, 1), `rgb` (84, 84, 3) and
    `rgbd` (84, 84, 4) are uint8 camera images (target search); depth is metric depth mapped
    linearly to 0..255 over [0, `depth_range`]. Image views stack the last `frame_stack` (3)
    frames, oldest first, along the channels: (84, 84, 3 x channels); at a reset the first
    frame fills the stack. `info["views"]` holds single frames.

    ## Rewards
    The same for every task, from the simulator state: `success_bonus` (+10) on reaching the
    target, `-collision_penalty` (-10) on a collision or flip, `-time_penalty` (-0.01) per step,
    and `progress_scale` (1) per metre the distance to the target's surface shrank.

    ## Starting state
    The drone hovers at `altitude` at a random pose at least `min_start_distance` from the
    target; target, pillars, distractor boxes and partitions are redrawn at every reset from
    the env's seeded RNG, with no overlaps.

    ## Episode end
    Terminated: the drone comes within `success_distance` of the target box or touches it
    (success, `info["is_success"] = True`); it touches anything else, tilts over 60 degrees
    or leaves its altitude band by 0.4 m (failure). Truncated: `max_steps` agent steps
    (`is_success` False). `info["outcome"]` names which (success, collision, flip, altitude, truncated),
    and after a collision `info["hit"]` what the drone flew into (wall, floor, ceiling, distractor,
    partition or pillar).

    ## Arguments
    `task` (a key of TASKS) or `view`; `config`: an EnvConfig, a preset name or a dict;
    `extra_views`: other views (or raw sensors `rgb8`, `depth_mm`) of the same state,
    returned in `info["views"]` at every reset and step.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str | None = None, view: str | None = None,
                 config: EnvConfig | str | dict | None = None, extra_views: tuple[str, ...] = (),
                 render_mode: str | None = None) -> None:
        if task is not None:
            view = TASKS[check_task(task)]
        self.view = check_view(view or "nav")
        for name in extra_views:
            if name not in RAW_SENSORS:
                check_view(name)
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"unknown render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.task = task
        self.cfg = env_config(config)
        self.extra_views = tuple(extra_views)
        self.observation_space = observation_space(self.view, self.cfg)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.max_distance = math.sqrt(2) * self.cfg.room_size

        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        substeps = self.cfg.physics_hz // self.cfg.control_hz
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / self.cfg.control_hz, numSubSteps=substeps,
                                    physicsClientId=self.client)
        self.world = World(self.client, self.cfg)
        self.params = QuadrotorParams()
        self.drone = Quadrotor(self.client, self.params, self.cfg.control_hz)
        self.camera = Camera(self.client, self.cfg, offset=CAMERA_OFFSET)
        self.controls_per_step = self.cfg.control_hz // self.cfg.agent_hz
        self.steps = 0
        self.control_steps = 0

    # ---- state -------------------------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated seconds since the reset."""
        return self.control_steps / self.cfg.control_hz

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Drone position (m) and orientation quaternion (x, y, z, w), world frame."""
        pos, quat = p.getBasePositionAndOrientation(self.drone.body, physicsClientId=self.client)
        return np.array(pos), np.array(quat)

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera's position and orientation quaternion (x, y, z, w) in the world, in the
        optical frame (x right, y down, z forward) that Foxglove and Rerun expect."""
        position, rotation = camera_pose(*self.pose(), CAMERA_OFFSET)
        return position, quaternion_of(rotation)

    def yaw(self) -> float:
        _, quat = self.pose()
        return p.getEulerFromQuaternion(quat)[2]

    def target_position(self) -> np.ndarray:
        return np.array([*self.world.layout.target, self.cfg.box_height / 2])

    def _distance_bearing(self) -> tuple[float, float]:
        pos, quat = self.pose()
        delta = self.world.layout.target - pos[:2]
        yaw = p.getEulerFromQuaternion(quat)[2]
        bearing = math.remainder(math.atan2(delta[1], delta[0]) - yaw, 2 * math.pi)
        return float(np.hypot(*delta)), bearing

    # ---- observations ------------------------------------------------------------------
    def observe(self, names: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Views of the current state; each camera resolution is rendered at most once."""
        pos, _ = self.pose()
        yaw = self.yaw()
        out: dict[str, np.ndarray] = {}
        if "nav" in names:
            _, grid_mm = self.camera.render(pos, yaw, NAV_GRID[1], NAV_GRID[0], rgb=False)
            out["nav"] = nav_view(grid_mm, self.cfg.far_mm, *self._distance_bearing(), self.max_distance)
        images = [n for n in names if n != "nav"]
        if images:
            need_rgb = any(n in ("rgb", "rgbd", "rgb8") for n in images)
            n = self.cfg.image_size
            rgb, depth_mm = self.camera.render(pos, yaw, n, n, rgb=need_rgb)
            for name in images:
                if name == "rgb8":
                    out[name] = rgb
                elif name == "depth_mm":
                    out[name] = depth_mm
                else:
                    out[name] = image_view(name, rgb, depth_mm, self.cfg.far_mm)
        return out

    def _observation(self, reset: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
        views = self.observe((self.view, *self.extra_views))
        info = {"views": {k: views[k] for k in self.extra_views}} if self.extra_views else {}
        obs = views[self.view]
        if self.view != "nav" and self.cfg.frame_stack > 1:
            self.frames = [obs] * self.cfg.frame_stack if reset else [*self.frames[1:], obs]
            obs = np.concatenate(self.frames, axis=-1)
        return obs, info

    # ---- gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        layout = (options or {}).get("layout")
        if layout is None:
            layout = self.world.sample_layout(self.np_random, self.params.radius)
        if not isinstance(layout, Layout):
            raise ConfigError(f"options['layout'] must be a pipeline.world.Layout, got {type(layout).__name__}")
        self.world.apply_layout(layout)
        self.drone.reset(np.array([*layout.start, self.cfg.altitude]), layout.start_yaw)
        self.steps = 0
        self.control_steps = 0
        self.prev_distance = self.world.target_distance(layout.start)
        obs, info = self._observation(reset=True)
        return obs, info

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        _, fwd, yaw = ACTIONS[int(action)]
        speed = fwd * self.cfg.forward_speed
        rate = math.radians(yaw * self.cfg.yaw_rate)
        outcome = None
        for _ in range(self.controls_per_step):
            self.drone.control(speed, rate)
            p.stepSimulation(physicsClientId=self.client)
            self.control_steps += 1
            outcome = self._outcome()
            if outcome is not None:
                break
        self.steps += 1
        cfg = self.cfg
        pos, _ = self.pose()
        distance = self.world.target_distance(pos[:2])
        reward = cfg.progress_scale * (self.prev_distance - distance) - cfg.time_penalty
        self.prev_distance = distance
        terminated = outcome is not None
        truncated = not terminated and self.steps >= cfg.max_steps
        if outcome == "success":
            reward += cfg.success_bonus
        elif terminated:
            reward -= cfg.collision_penalty
        obs, info = self._observation()
        info["distance"] = distance
        if terminated or truncated:
            info["outcome"] = outcome or "truncated"
            info["is_success"] = outcome == "success"
            if outcome == "collision":
                info["hit"] = self.hit
        return obs, float(reward), terminated, truncated, info

    def _outcome(self) -> str | None:
        contacts = p.getContactPoints(bodyA=self.drone.body, physicsClientId=self.client)
        others = {c[2] for c in contacts}
        if others - {self.world.target}:
            self.hit = self.world.kind(min(others - {self.world.target}))  # info["hit"]: what it flew into
            return "collision"
        pos, quat = self.pose()
        if others or self.world.target_distance(pos[:2]) <= self.cfg.success_distance:
            return "success"
        roll, pitch, _ = p.getEulerFromQuaternion(quat)
        if abs(roll) > MAX_TILT or abs(pitch) > MAX_TILT:
            return "flip"
        if abs(pos[2] - self.cfg.altitude) > MAX_ALTITUDE_ERROR:
            return "altitude"
        return None

    def render(self):
        if self.render_mode == "rgb_array":
            return self.observe(("rgb8",))["rgb8"]
        return None

    def close(self) -> None:
        if getattr(self, "client", None) is not None:
            if p.isConnected(self.client):
                p.disconnect(self.client)
            self.client = None

