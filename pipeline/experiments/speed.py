"""Speed benchmarks that print figures (never timed assertions in tests)."""

from __future__ import annotations

import copy
import functools
import json
import time

import numpy as np
import pybullet as p

from dronekt.pipeline.sim.views import NAV_GRID, VIEWS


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

    from dronekt.pipeline.sim.env import DroneEnv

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
    for name, row in results.items():
        if isinstance(row, dict):
            print(f"{name:20s}" + "  ".join(f"{k} {v}" for k, v in row.items()))
        else:
            print(f"{name:20s}{row}")


def bench_collect(source: str, episodes: int = 20, workers=(1, 2), ray: str | None = None) -> dict:
    """Collection steps/s against the same env stepping with the same workers and no logging; with
    `ray`, the same episodes (the same shards) as Ray tasks too, and Ray's overhead against the pool.
    Ray's start-up is timed apart: a cluster pays it once, not per collection."""
    import tempfile
    from multiprocessing import get_context

    from dronekt.pipeline.data.collect import collect

    results = {}
    with tempfile.TemporaryDirectory(prefix="dronekt-bench-") as tmp:
        if ray:
            from dronekt.pipeline.cluster import connect

            t0 = time.perf_counter()
            connect(ray)
            results["ray_start_seconds"] = round(time.perf_counter() - t0, 2)
        for w in workers:
            per_shard = max(1, episodes // (2 * w))
            t0 = time.perf_counter()
            m = collect(source, f"{tmp}/w{w}", episodes=episodes, workers=w, episodes_per_shard=per_shard)
            seconds = time.perf_counter() - t0
            steps = m["counts"]["steps"]
            # The same episodes' steps without logging: the env rendering every view, the source acting.
            with get_context("forkserver").Pool(w) as pool:
                t0 = time.perf_counter()
                pool.starmap(_step_only, [(source, steps // w, k) for k in range(w)])
                bare = time.perf_counter() - t0
            results[f"workers_{w}"] = {"steps": steps, "collect_steps_per_s": round(steps / seconds, 1),
                                       "unlogged_steps_per_s": round((steps // w) * w / bare, 1),
                                       "mb_per_1000_steps": round(m["bytes"] / 1e6 / steps * 1000, 3)}
            if ray:
                t0 = time.perf_counter()
                collect(source, f"{tmp}/ray{w}", episodes=episodes, workers=w, episodes_per_shard=per_shard, ray=ray)
                rate = steps / (time.perf_counter() - t0)
                results[f"workers_{w}"].update(ray_steps_per_s=round(rate, 1), ray_overhead=round(
                    1 - rate / results[f"workers_{w}"]["collect_steps_per_s"], 3))
    one, two = results.get("workers_1"), results.get("workers_2")
    if one and two:
        results["scaling_2_over_1"] = round(two["collect_steps_per_s"] / one["collect_steps_per_s"], 2)
    return results


def _step_only(source: str, steps: int, seed: int) -> None:
    import torch

    from dronekt.pipeline.agents.checkpoints import load_agent
    from dronekt.pipeline.agents.policies import policy_outputs, sample_action
    from dronekt.pipeline.config import env_config
    from dronekt.pipeline.data.collect import logging_env

    torch.set_num_threads(1)
    model, meta = load_agent(source)
    env = logging_env(meta["task"], env_config(meta["env_config"]))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        logits, _ = policy_outputs(model, obs)
        obs, _, terminated, truncated, _ = env.step(sample_action(logits, rng))
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()


def _gather_4d(dm, rows):
    """TransferDataModule.batch as it was up to revision e08f03e: the frame stacks gathered by
    indexing the (N, C, H, W) tensor with a (B, k) index; kept here as the "old" side of the A/B."""
    import torch

    obs = dm.frames[dm.stack[rows]].flatten(1, 2)
    return obs.contiguous(memory_format=torch.channels_last), dm.logits[rows], dm.value[rows], dm.weight[rows], None


def bench_pretrain(dataset: str, batch_size: int = 256, batches: int = 20, archs=None, compiled: bool = False) -> dict:
    """Seconds to load a dataset, then per sensor and architecture the training samples/s of whole
    Phase 2 steps (batch gather, forward, backward, Adam), alternated, in the precision Phase 2's
    "auto" picks on this CPU: "old" (the 4-D gather), "new" (TransferDataModule.batch, the frames in
    memory), "disk" (the same batches, each reading its frames from the decoded shards on disk, as a
    dataset larger than `--max-memory-gb` trains) and "shift"
    (the same, each sample moved by up to methods.DAGGER's RGB shift, as dagger's RGB fit
    trains); where that precision is bfloat16, the new gather in float32 too (a CPU without native
    bfloat16 emulates it an order of magnitude slower: reports/lab/phase2.md, "Precision"). Then the
    seconds of one epoch at the new gather's, the disk's and the shift's rates. With `compiled`, the new gather's steps
    through networks that torch.compile made too (from the same weights; compiling is not timed). What an
    epoch costs, times the epochs early stopping runs, is Phase 2's seconds."""
    import torch

    from dronekt.pipeline.agents.policies import ARCHS
    from dronekt.pipeline.config import SENSORS, PretrainConfig
    from dronekt.pipeline.methods import DAGGER
    from dronekt.pipeline.phases.datamodule import TransferDataModule
    from dronekt.pipeline.phases.fit import PretrainModule, build_policy, precision
    from dronekt.pipeline.phases.ppo import hold_freed_memory

    torch.set_num_threads(max(1, __import__("os").cpu_count() or 1))
    hold_freed_memory()  # as Phase 2 runs
    auto = precision(PretrainConfig(accelerator="cpu"))  # what Phase 2 picks on this CPU
    bf16 = auto == "bf16-mixed"
    name = "bf16" if bf16 else "float32"
    pad = DAGGER.pretrain_settings("rgb").aids.shift
    results: dict = {}
    for sensor in SENSORS:
        dm = TransferDataModule(dataset, sensor, batch_size=batch_size)
        t0 = time.perf_counter()
        dm.setup()
        load = time.perf_counter() - t0
        results[f"{sensor}/load"] = {"seconds": round(load, 3), "frame_mb": round(dm.frame_bytes / 1e6, 1),
                                     "train_samples": len(dm.train_rows)}
        moved = TransferDataModule(dataset, sensor, batch_size=batch_size, shift=pad)
        moved.setup()  # its frames padded once for the shift
        disk = TransferDataModule(dataset, sensor, batch_size=batch_size, max_memory_gb=1e-9)
        disk.setup()  # no frame fits in memory: each batch reads its own
        generator = torch.Generator().manual_seed(0)
        sides = {f"old_{name}": (functools.partial(_gather_4d, dm), bf16), f"new_{name}": (dm.batch, bf16),
                 f"disk_{name}": (disk.batch, bf16),
                 f"shift{pad}_{name}": (functools.partial(moved.batch, generator=generator), bf16)}
        if bf16:
            sides["new_float32"] = (dm.batch, False)
        order = dm.train_rows[torch.randperm(len(dm.train_rows), generator=torch.Generator().manual_seed(0))]
        size = min(batch_size, len(order))
        for arch in archs or ARCHS:
            module = PretrainModule(build_policy(SENSORS[sensor], dm.env_config, arch, 0).policy)
            opt = module.configure_optimizers()
            fits = {side: (module, opt) for side in sides}  # one fit, stepped by every side in turn
            steps = dict(sides)
            if compiled:
                twin = PretrainModule(build_policy(SENSORS[sensor], dm.env_config, arch, 0).policy)
                for extractor in (twin.policy.pi_features_extractor, twin.policy.vf_features_extractor):
                    extractor.compile()
                fits[f"compiled_{name}"] = (twin, twin.configure_optimizers())
                steps[f"compiled_{name}"] = (dm.batch, bf16)
            timings: dict[str, list[float]] = {k: [] for k in steps}
            for k in range(batches + 2):
                rows = order[(k * size) % max(1, len(order) - size):][:size]
                for side, (gather, autocast) in steps.items():
                    fitted, opt = fits[side]
                    t0 = time.perf_counter()
                    batch = gather(rows)
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):  # Lightning's precision
                        policy_loss, value_loss, _ = fitted._losses(batch)
                    opt.zero_grad()
                    (policy_loss + value_loss).backward()
                    opt.step()
                    if k >= 2:  # warm-up (a compiled network compiles in its first steps)
                        timings[side].append(time.perf_counter() - t0)
            row = {f"samples_per_s_{side}": round(size / float(np.median(t)), 1) for side, t in timings.items()}
            for side in (f"new_{name}", f"disk_{name}", f"shift{pad}_{name}"):
                row[f"epoch_seconds_{side}"] = round(len(dm.train_rows) / row[f"samples_per_s_{side}"], 2)
            results[f"{sensor}/{arch}"] = row
    results["auto_precision"] = auto
    return results


def bench_ppo(task: str = "search-rgb", config: str = "default", repeats: int = 2) -> dict:
    """Seconds of one PPO rollout + update, then of the update alone over that rollout, alternated
    `repeats` times: our policy in float32, the same under bfloat16 autocast (what a bf16 update
    would save), and, for image tasks, SB3's own CnnPolicy with the same weights (what
    TargetCnnPolicy saves). Every timed update starts from the same weights, optimiser state and
    minibatch order, so `identical_to_sb3` says whether ours and SB3's ended with equal weights."""
    import torch
    from stable_baselines3.common.policies import ActorCriticCnnPolicy

    from dronekt.pipeline.agents.policies import TargetCnnPolicy
    from dronekt.pipeline.config import env_config, ppo_config
    from dronekt.pipeline.phases.ppo import build_model, hold_freed_memory, make_vec_env

    cfg, ppo = env_config(config), ppo_config(config)
    hold_freed_memory()  # as train() runs
    env = make_vec_env(task, cfg, ppo.n_envs, seed=0)
    try:
        model = build_model(task, env, ppo, seed=0, env_cfg=cfg)
        steps = ppo.n_envs * ppo.n_steps
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps)  # one iteration: fills the rollout buffer
        results = {"iteration": {"seconds": round(time.perf_counter() - t0, 3), "env_steps": steps}}
        ours = model.policy
        policies = {"float32": ours, "bfloat16": ours}
        if isinstance(ours, TargetCnnPolicy):
            sb3 = ActorCriticCnnPolicy(ours.observation_space, ours.action_space, model.lr_schedule,
                                       **model.policy_kwargs)
            sb3.to(memory_format=torch.channels_last)  # as build_model leaves ours
            policies["sb3_cnn_policy"] = sb3
        start = copy.deepcopy((ours.state_dict(), ours.optimizer.state_dict()))
        update: dict[str, list[float]] = {name: [] for name in policies}
        after: dict[str, dict] = {}
        for _ in range(repeats):
            for name, policy in policies.items():
                policy.load_state_dict(start[0])
                policy.optimizer.load_state_dict(copy.deepcopy(start[1]))  # it adopts, then steps, the tensors
                model.policy = policy
                np.random.seed(0)  # the rollout buffer's minibatch order
                t0 = time.perf_counter()
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=name == "bfloat16"):
                    model.train()  # the update PPO.learn makes after each rollout, on the same buffer
                update[name].append(round(time.perf_counter() - t0, 3))
                after[name] = copy.deepcopy(policy.state_dict())
        model.policy = ours
        results["update"] = {f"{name}_seconds": times for name, times in update.items()}
        if "sb3_cnn_policy" in after:
            results["update"]["identical_to_sb3"] = all(
                torch.equal(a, after["sb3_cnn_policy"][k]) for k, a in after["float32"].items())
    finally:
        env.close()
    return results


def bench_viz(dataset: str, episode: int = 0) -> dict:
    """Recording speed for a dataset episode against its collection speed, and .rrd size per 100 steps."""
    import tempfile

    from dronekt.pipeline.data.dataset import Dataset
    from dronekt.viz.rerun_viz import record_episodes

    ds = Dataset(dataset)
    with tempfile.TemporaryDirectory(prefix="dronekt-bench-") as tmp:
        t0 = time.perf_counter()
        r = record_episodes(ds, [episode], f"{tmp}/ep.rrd")
        seconds = time.perf_counter() - t0
    collect_rate = len(ds) / ds.manifest["collect_seconds"] / max(1, ds.manifest.get("workers", 1))
    return {"episode": {"steps": r["steps"], "record_steps_per_s": round(r["steps"] / seconds, 1),
                        "collect_steps_per_s_per_worker": round(collect_rate, 1),
                        "rrd_mb_per_100_steps": round(r["bytes"] / 1e6 / r["steps"] * 100, 3)}}
