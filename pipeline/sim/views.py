"""The one path from the raw sensor data (rgb8, depth in mm) to every observation view.

The env and the dataset reader both call these functions, so a view rebuilt from a
dataset equals the env's bit for bit, by construction.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from gymnasium import spaces

from dronekt.pipeline.config import EnvConfig
from dronekt.pipeline.errors import ConfigError

IMAGE_VIEWS = ("depth", "rgb", "rgbd")
VIEWS = ("nav",) + IMAGE_VIEWS
NAV_GRID = (12, 16)  # rows, columns: the paper's 640x480 depth image downsampled by 1/40
NAV_DIM = NAV_GRID[0] * NAV_GRID[1] + 2  # + distance and bearing to the target
CHANNELS = {"depth": 1, "rgb": 3, "rgbd": 4}


def check_view(view: str) -> str:
    if view not in VIEWS:
        raise ConfigError(f"unknown view {view!r}; choose from {list(VIEWS)}")
    return view


def observation_space(view: str, cfg: EnvConfig) -> spaces.Box:
    check_view(view)
    if view == "nav":
        low = np.zeros(NAV_DIM, dtype=np.float32)
        low[-1] = -1.0  # bearing
        return spaces.Box(low, np.ones(NAV_DIM, dtype=np.float32), dtype=np.float32)
    n = cfg.image_size
    return spaces.Box(0, 255, (n, n, CHANNELS[view] * cfg.frame_stack), dtype=np.uint8)


def stack_index(episode: np.ndarray, k: int) -> np.ndarray:
    """(N, k) rows of the k frames, oldest first, that the env shows at each of N steps in
    (episode, step) order; an episode's first frame stands in for the frames before it, as
    the env repeats it at a reset."""
    rows, first = np.arange(len(episode)), episode_first(episode)
    return np.stack([np.maximum(rows - lag, first) for lag in range(k - 1, -1, -1)], axis=1)


def episode_first(episode: np.ndarray) -> np.ndarray:
    """(N,) the row of each step's episode's first step, for N steps in (episode, step) order."""
    n = len(episode)
    start = np.r_[True, episode[1:] != episode[:-1]] if n else np.zeros(0, bool)
    return np.maximum.accumulate(np.where(start, np.arange(n), 0))


def target_in_view(rgb: np.ndarray, min_pixels: int = 3) -> np.ndarray:
    """(N,) whether the red target box shows in each of N rgb frames (N, H, W, 3): the one object
    whose red is far above its green and blue (pipeline.world.TARGET_RGBA; lit, it draws as about
    (205, 11, 11)). This is what the target agent could know; the source always knows the bearing."""
    r, g, b = (rgb[..., i].astype(np.int16) for i in range(3))
    red = (r > 2 * g + 30) & (r > 2 * b + 30)
    return red.reshape(len(rgb), -1).sum(1) >= min_pixels


def imitation_gap(shown: np.ndarray, episode: np.ndarray, k: int) -> dict[str, Any]:
    """How much of a dataset the target agent cannot infer: the share of its N steps whose k-frame
    stack never shows the target (`hidden`, where the source still turns towards it), and how much of
    that a memory of the whole episode could recover (`hidden_seen_before`: the target showed at an
    earlier step) or never could (`hidden_before_first_sight`); `episode_shown`: whether it shows at
    all, per episode in order. `shown` (N,) is target_in_view of each step's frame, `episode` (N,) the
    steps' episodes in (episode, step) order."""
    n = len(shown)
    if n == 0:
        raise ConfigError("imitation_gap of no steps")
    in_stack = shown[stack_index(episode, k)].any(1)
    first = episode_first(episode)
    starts = np.flatnonzero(first == np.arange(n))
    counts = np.add.reduceat(shown.astype(np.int64), starts)  # times shown, per episode
    total = np.cumsum(shown)
    so_far = total - np.where(first > 0, total[first - 1], 0) > 0  # shown at this step or before, in its episode
    hidden = ~in_stack
    return {"steps": n, "episodes": len(starts), "frames": k, "shown": float(shown.mean()),
            "shown_in_stack": float(in_stack.mean()), "seen_so_far": float(so_far.mean()),
            "hidden": float(hidden.mean()), "hidden_seen_before": float((hidden & so_far).mean()),
            "hidden_before_first_sight": float((hidden & ~so_far).mean()),
            "episodes_never_shown": float((counts == 0).mean()), "episode_shown": counts > 0}


@functools.lru_cache(maxsize=4)
def _depth_table(far_mm: int) -> np.ndarray:
    mm = np.arange(far_mm + 1, dtype=np.uint32)
    return ((mm * 255 + far_mm // 2) // far_mm).astype(np.uint8)


def depth_u8(depth_mm: np.ndarray, far_mm: int) -> np.ndarray:
    """Millimetres -> 0..255 linear over [0, far], rounded; (..., h, w) -> (..., h, w, 1).

    A lookup table: the same integers as the formula, several times faster on whole datasets.
    """
    return _depth_table(far_mm)[np.minimum(depth_mm, far_mm)][..., None]


def image_view(view: str, rgb: np.ndarray, depth_mm: np.ndarray, far_mm: int) -> np.ndarray:
    """An image view from rgb8 (..., h, w, 3) and depth_mm (..., h, w); works on batches."""
    if view == "rgb":
        return rgb
    if view == "depth":
        return depth_u8(depth_mm, far_mm)
    if view == "rgbd":
        return np.concatenate([rgb, depth_u8(depth_mm, far_mm)], axis=-1)
    raise ConfigError(f"{view!r} is not an image view; choose from {list(IMAGE_VIEWS)}")


def nav_view(depth_mm_grid: np.ndarray, far_mm: int, distance: float, bearing: float,
             max_distance: float) -> np.ndarray:
    """194 float32: the 16x12 depth grid over [0, 1], distance over [0, 1], bearing over [-1, 1]."""
    depths = np.minimum(depth_mm_grid, far_mm).astype(np.float32).ravel() / np.float32(far_mm)
    extra = np.array([min(distance / max_distance, 1.0), bearing / np.pi], dtype=np.float32)
    return np.concatenate([depths, np.clip(extra, -1.0, 1.0)])


def camera_pose(position: np.ndarray, quaternion: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """The gimbal-levelled camera in the world, `offset` ahead of the drone along its heading: its
    position and rotation matrix, whose columns are the camera's right, down and forward axes (the
    optical frame that ROS, Foxglove and Rerun share)."""
    x, y, z, w = quaternion
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return np.asarray(position) + offset * forward, np.column_stack([right, [0.0, 0.0, -1.0], forward])


def quaternion_of(m: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix (Shepperd's method: the largest of the four first)."""
    t = np.trace(m)
    if t > 0:
        s = 2 * math.sqrt(1 + t)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[i], q[j], q[k], q[3] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s, (m[k, j] - m[j, k]) / s
    return np.array(q)
