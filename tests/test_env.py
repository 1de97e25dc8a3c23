"""The simulator: real pybullet, no mocks."""

import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import dronekt
from dronekt.pipeline.config import EnvConfig, env_config
from dronekt.pipeline.sim.env import DroneEnv
from dronekt.pipeline.sim.views import depth_u8

EMPTY = env_config("default", n_pillars=0, n_distractors=0, room_size=8.0)  # the layouts below fit 8 m


@pytest.mark.parametrize("env_id", sorted(dronekt.ENV_IDS.values()))
def test_check_env(env_id):
    env = gym.make(env_id, config="tiny")
    gym_check_env(env.unwrapped)
    sb3_check_env(env.unwrapped, warn=True)
    env.close()


def test_the_package_and_its_config_load_without_the_simulator_or_torch():
    # Run from another folder: the installed package, not the repository's folders on sys.path.
    code = ("import sys, gymnasium, dronekt.pipeline.config; print(sorted(m for m in ('pybullet', 'torch', "
            "'stable_baselines3', 'lightning') if m in sys.modules), "
            "'dronekt/TargetSearch-RGB-v0' in gymnasium.registry)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd="/").stdout
    assert out.split() == ["[]", "True"]


def test_checkpoints_of_the_old_module_names_still_load():
    # Zips pickle their policy classes by module: pipeline.policies.* before the dronekt.* namespace,
    # dronekt.pipeline.policies.* before the sub-packages.
    code = ("import dronekt, importlib; from dronekt.pipeline.agents import policies; "
            "old = ('pipeline.policies', 'dronekt.pipeline.policies'); "
            "print(*(importlib.import_module(n) is policies for n in old), "
            "importlib.import_module('pipeline.config') is importlib.import_module('dronekt.pipeline.config'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd="/").stdout
    assert out.split() == ["True", "True", "True"]


def _rollout(seed, actions, view="rgbd"):
    env = DroneEnv(view=view, config="tiny")
    out = [env.reset(seed=seed)]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append((obs, r, te, tr, info))
        if te or tr:
            out.append(env.reset())
    env.close()
    return out


def _same(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_same_seed_same_episode_other_seed_other_world():
    actions = np.random.default_rng(0).integers(5, size=100)
    first, again = _rollout(3, actions), _rollout(3, actions)
    assert _same(first, again)
    assert sum(isinstance(x[1], float) for x in first) == 100
    other = _rollout(4, actions)
    assert not np.array_equal(first[0][0], other[0][0])
    a, b = DroneEnv(config="tiny"), DroneEnv(config="tiny")
    a.reset(seed=3)
    b.reset(seed=4)
    assert not np.allclose(a.world.layout.target, b.world.layout.target)
    a.close()
    b.close()


def test_rgbd_is_rgb_stacked_with_depth():
    env = DroneEnv(view="rgbd", config="default", extra_views=("rgb", "depth", "depth_mm", "rgb8"))
    obs, info = env.reset(seed=1)
    for _ in range(3):
        obs, *_, info = env.step(0)
    v = info["views"]
    assert obs.shape == (84, 84, 4 * env.cfg.frame_stack) and obs.dtype == np.uint8
    assert np.array_equal(obs[..., -4:], np.concatenate([v["rgb"], v["depth"]], axis=-1))
    assert np.array_equal(v["rgb"], v["rgb8"])
    assert np.array_equal(v["depth"], depth_u8(v["depth_mm"], env.cfg.far_mm))
    env.close()


@pytest.mark.parametrize("k", [1, 3])
def test_image_observations_stack_the_last_frames(k):
    env = DroneEnv(view="rgbd", config=env_config("tiny", frame_stack=k), extra_views=("rgbd",))
    obs, info = env.reset(seed=2)
    frames = [info["views"]["rgbd"]] * k  # a reset repeats its first frame
    assert np.array_equal(obs, np.concatenate(frames, axis=-1))
    for action in (3, 3, 0, 4):
        obs, *_, info = env.step(action)
        frames = [*frames[1:], info["views"]["rgbd"]]
        assert obs.shape == (84, 84, 4 * k) and np.array_equal(obs, np.concatenate(frames, axis=-1))
    assert k == 1 or not np.array_equal(obs[..., :4], obs[..., -4:])  # the drone turned: frames differ
    env.close()
    assert DroneEnv(view="nav", config=env_config("tiny", frame_stack=k)).observation_space.shape == (194,)


def _velocity(env):
    return np.array(p.getBaseVelocity(env.drone.body, physicsClientId=env.client)[0])


def test_hover_forward_yaw_and_free_fall(layout):
    env = DroneEnv(view="nav", config=env_config(EMPTY, max_steps=1000))
    env.reset(options={"layout": layout(start=(-3, 0), yaw=0, target=(3.2, 3.2))})
    heights = []
    for _ in range(100):  # 10 s hovering: the yaw actions command no translation
        env.step(3 if len(heights) % 2 else 4)
        heights.append(env.pose()[0][2])
    assert max(abs(h - env.cfg.altitude) for h in heights) < 0.10
    assert np.hypot(*(env.pose()[0][:2] - np.array([-3, 0]))) < 0.10

    env.reset(options={"layout": layout(start=(-3, 0), yaw=0, target=(3.2, 3.2))})
    for _ in range(20):
        env.step(0)
    vel = _velocity(env)
    assert vel[0] == pytest.approx(env.cfg.forward_speed, rel=0.05) and abs(vel[1]) < 0.05

    env.reset(options={"layout": layout(start=(-3, 0), yaw=0, target=(3.2, 3.2))})
    for _ in range(10):  # 1 s of yaw left at 90 deg/s
        env.step(3)
    assert math.degrees(env.yaw()) == pytest.approx(90.0, abs=10.0)

    env.reset(options={"layout": layout(start=(-3, 0), yaw=0, target=(3.2, 3.2))})
    env.drone.motors_on = False
    env.step(3)  # the rotors spin down (motor lag)
    v0, t0 = _velocity(env)[2], env.sim_time
    env.step(3)
    accel = (_velocity(env)[2] - v0) / (env.sim_time - t0)
    assert accel == pytest.approx(-9.81, rel=0.05)
    env.close()


def test_depth_reads_the_distance_to_a_wall(layout):
    env = DroneEnv(view="depth", config=EMPTY, extra_views=("depth_mm", "nav"))
    obs, info = env.reset(options={"layout": layout(start=(-1, 0), yaw=0, target=(-3, 3))})
    expected = env.cfg.room_size / 2 - (-1) - env.camera.offset  # from the camera to the +x wall
    centre = obs[40:44, 40:44, 0].astype(float).mean() / 255 * env.cfg.depth_range
    assert centre == pytest.approx(expected, abs=env.cfg.depth_range / 255 + 0.02)
    assert info["views"]["depth_mm"][42, 42] / 1000 == pytest.approx(expected, abs=0.02)
    nav = info["views"]["nav"]
    assert nav[6 * 16 + 8] * env.cfg.depth_range == pytest.approx(expected, abs=0.05)
    env.close()


def test_red_target_in_front_shows_red(layout):
    env = DroneEnv(view="rgb", config=EMPTY)
    obs, _ = env.reset(options={"layout": layout(start=(-1, 0), yaw=0, target=(0.5, 0))})
    r, g, b = obs[70:80, 35:50, -3:].reshape(-1, 3).astype(int).mean(axis=0)  # the crate, below the horizon
    assert r > 120 and g < 50 and b < 50
    env.close()


def test_distractors_differ_from_the_target_in_shape_only(layout):
    """Depth sees no colour: the distractors must differ in shape, or depth search is a guess."""
    cfg = env_config(EMPTY, n_distractors=1)
    assert cfg.box_height < cfg.altitude < cfg.distractor_height  # a crate seen from above; the rest too tall
    env = DroneEnv(view="depth", config=cfg, extra_views=("depth_mm",))
    _, info = env.reset(options={"layout": layout(start=(-1, 0), yaw=0, target=(1.5, 0.7), distractors=[(1.5, -0.7)])})
    env.close()
    d = info["views"]["depth_mm"] / 1000  # the target left of centre, the distractor right
    face = d[66:72, 54:60].mean()  # rays that meet the distractor's face below the target's top
    assert d[66:72, 24:30].mean() == pytest.approx(face, abs=0.05)  # the target's face, at the same distance
    assert d[26:32, 54:60].mean() == pytest.approx(face, abs=0.1)  # above the crate the distractor goes on ...
    assert d[26:32, 24:30].mean() > face + 1.0  # ... while over the target the far wall shows
    # A config written before distractors had their own height (revision 9fe78e8): the target's.
    old = {k: v for k, v in cfg.to_dict().items() if k != "distractor_height"} | {"altitude": 0.5, "box_height": 1.0}
    assert env_config(old).distractor_height == 1.0


def test_collision_success_and_truncation(layout):
    env = DroneEnv(view="nav", config=env_config(EMPTY, n_pillars=1))
    env.reset(options={"layout": layout(start=(-2, 0), yaw=0, target=(2.5, 2.5), pillars=[(-0.8, 0)])})
    for _ in range(40):
        obs, r, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    assert terminated and info["outcome"] == "collision" and info["is_success"] is False
    assert info["hit"] == "pillar"  # what it flew into
    assert r < -env.cfg.collision_penalty + 1

    env.reset(options={"layout": layout(start=(3.0, 0), yaw=0, target=(-2.5, 2.5))})  # straight at the wall
    for _ in range(40):
        obs, r, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    assert (info["outcome"], info["hit"]) == ("collision", "wall")

    env.reset(options={"layout": layout(start=(-2, 0), yaw=0, target=(0, 0))})
    for _ in range(40):
        obs, r, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    assert terminated and info["outcome"] == "success" and info["is_success"] is True and "hit" not in info
    assert r > env.cfg.success_bonus - 1

    env = DroneEnv(view="nav", config=env_config(EMPTY, max_steps=25))
    env.reset(options={"layout": layout(start=(-2, 0), yaw=0, target=(2.5, 2.5))})
    for step in range(1, 26):
        obs, r, terminated, truncated, info = env.step(3)
        assert not terminated
        assert truncated == (step == 25)
    assert info["outcome"] == "truncated" and info["is_success"] is False
    env.close()


@pytest.mark.parametrize("kwargs, field", [
    ({"room_size": -1.0}, "room_size"),
    ({"n_pillars": 200}, "n_pillars"),
    ({"n_distractors": -1}, "n_distractors"),
    ({"max_steps": 0}, "max_steps"),
    ({"target_size": float("nan")}, "target_size"),
    ({"room_size": True}, "room_size"),  # a JSON `true` is not a size
    ({"n_partitions": True}, "n_partitions"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**kwargs)


def test_bad_task_view_and_preset():
    with pytest.raises(ValueError, match="search-thermal"):
        DroneEnv(task="search-thermal")
    with pytest.raises(ValueError, match="lidar"):
        DroneEnv(view="lidar")
    with pytest.raises(ValueError, match="huge"):
        DroneEnv(config="huge")
    with pytest.raises(ValueError, match="bogus"):
        EnvConfig.from_dict({"bogus": 1})


def test_200_envs_leave_no_client_connected():
    clients = []
    for _ in range(200):
        env = DroneEnv(config="tiny")
        clients.append(env.client)
        env.close()
    assert not any(p.isConnected(c) for c in set(clients))


def test_bench_ppo_times_the_update_in_both_precisions_and_against_sb3s_policy(capsys):
    from dronekt.pipeline.cli import main

    assert main(["speed", "ppo", "--task", "search-depth", "--config", "tiny", "--json"]) == 0
    results = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert results["iteration"]["env_steps"] == 128 and results["iteration"]["seconds"] > 0
    update = results["update"]
    times = [update[f"{name}_seconds"] for name in ("float32", "bfloat16", "sb3_cnn_policy")]
    assert [len(t) for t in times] == [2, 2, 2] and min(sum(times, [])) > 0
    # A whole PPO update (every minibatch, Adam step and clip) with SB3's CnnPolicy ends where ours does.
    assert update["identical_to_sb3"] is True


def test_bench_env_json(capsys):
    from dronekt.pipeline.cli import main

    assert main(["speed", "env", "--config", "tiny", "--steps", "200", "--json"]) == 0
    results = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(results) == {"nav", "depth", "rgb", "rgbd"}
    for row in results.values():
        assert row["steps_per_s"] > 0 and row["steps_per_s_2proc"] > 0 and row["render_ms"] > 0


def test_bench_pretrain_times_the_shifted_and_disk_batches_beside_the_plain_ones(tiny_dataset, capsys):
    from dronekt.pipeline.cli import main
    from dronekt.pipeline.config import SENSORS

    assert main(["speed", "pretrain", "--dataset", str(tiny_dataset), "--arch", "nature_cnn", "--batches", "1",
                 "--json"]) == 0
    results = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    name = "bf16" if results["auto_precision"] == "bf16-mixed" else "float32"
    assert set(results) == {*(f"{s}/{k}" for s in SENSORS for k in ("load", "nature_cnn")), "auto_precision"}
    for sensor in SENSORS:
        assert results[f"{sensor}/load"]["train_samples"] > 0
        row = results[f"{sensor}/nature_cnn"]
        assert {f"samples_per_s_{side}_{name}" for side in ("old", "new", "disk", "shift4")} <= set(row)
        assert f"epoch_seconds_disk_{name}" in row
        assert min(row.values()) > 0
