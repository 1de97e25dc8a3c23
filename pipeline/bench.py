"""Speed benchmarks that print figures (never timed assertions in tests)."""

from __future__ import annotations

import json
import time

import numpy as np
import pybullet as p

from pipeline.views import NAV_GRID, VIEWS


def _step_rate(env, steps: int, rng: np.random.Generator) -> tuple[float, float]:
    """(env steps/s, bare TinyRenderer ms per frame at the same poses)."""
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    # The bare frame: the same camera, scene and resolution, with nothing else around it.
    cam = env.camera
    w, h = (NAV_GRID[1], NAV_GRID[0]) if env.view == "nav" else (env.cfg.image_size,) * 2
    frames = max(50, steps // 4)
    pos, yaw = env.pose()[0], env.yaw()
    eye, heading = cam.pose(pos, yaw)
    view = p.computeViewMatrix(eye.tolist(), (eye + heading).tolist(), [0, 0, 1])
    t0 = time.perf_counter()
    for _ in range(frames):
        p.getCameraImage(w, h, view, cam.projection, renderer=p.ER_TINY_RENDERER,
                         flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, lightDirection=[0.4, 0.3, 1.0],
                         physicsClientId=env.client)
    return rate, (time.perf_counter() - t0) / frames * 1e3


def bench_env(config: str = "default", steps: int = 2000, views=VIEWS) -> dict:
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from pipeline.env import DroneEnv

    results = {}
    rng = np.random.default_rng(0)
    for view in views:
        n = steps if view == "nav" else max(200, steps // 4)
        env = DroneEnv(view=view, config=config)
        rate, render_ms = _step_rate(env, n, rng)
        env.close()
        vec = SubprocVecEnv([lambda v=view: DroneEnv(view=v, config=config) for _ in range(2)])
        vec.seed(0)
        vec.reset()
        t0 = time.perf_counter()
        for _ in range(n // 2):
            vec.step(rng.integers(5, size=2))
        rate2 = n / (time.perf_counter() - t0)
        vec.close()
        results[view] = {"steps_per_s": round(rate, 1), "steps_per_s_2proc": round(rate2, 1),
                         "render_ms": round(render_ms, 3), "step_ms": round(1e3 / rate, 3),
                         "step_over_render": round(1e3 / rate / render_ms, 2)}
    return results


def print_table(results: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(results))
        return
    keys = list(next(iter(results.values())).keys())
    print(f"{'':10s}" + "".join(f"{k:>20s}" for k in keys))
    for name, row in results.items():
        print(f"{name:10s}" + "".join(f"{row[k]:>20}" for k in keys))
