"""Phase 1: the source agent flies; every step is logged with the target's views (section 2.1).

For every step t the shard stores o_t^T (rgb8 and depth in mm, from which every target view
derives), the source observation o_t^S, y_t = pi_psi(o_t^S) (raw logits), v_t = V_phi(o_t^S),
the action a_t ~ Softmax(y_t), the reward, the episode end, the drone's pose and the target.
The same writer logs evaluation flights (`dronekt evaluate --log`).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from filelock import FileLock, Timeout

from dronekt.pipeline.agents.checkpoints import load_agent, model_path
from dronekt.pipeline.agents.policies import policy_logits, policy_outputs, sample_action
from dronekt.pipeline.checks import check_count, with_changes
from dronekt.pipeline.config import (
    EPISODES_PER_SHARD,
    ROUND_SEEDS,
    WORKERS,
    CollectConfig,
    EnvConfig,
    env_config,
    world_diff,
)
from dronekt.pipeline.data.format import FORMAT_VERSION, LOCK, MANIFEST, write_manifest
from dronekt.pipeline.data.writer import ShardWriter
from dronekt.pipeline.errors import ConfigError, DatasetError, RunError
from dronekt.pipeline.runinfo import SEED_BASE, agent_record, cpu_seconds, git_revision, read_json, sha256
from dronekt.pipeline.sim.env import ACTION_NAMES, DroneEnv
from dronekt.pipeline.sim.views import IMAGE_VIEWS, NAV_DIM
from dronekt.schemas.dronekt_pb2 import Step

# What a run folder (train, pretrain, finetune) holds and a dataset folder never does.
RUN_FILES = ("config.json", "summary.json", "model.zip", "checkpoint", "checkpoints")


def fly_episode(env: DroneEnv, writer: ShardWriter, index: int, seed: int, actor, labeller=None,
                actor_name: str = "source", deterministic: bool = False, beta: float = 0.0) -> dict[str, Any]:
    """One episode into `writer`. `actor` flies; `labeller` (default: the actor) labels each state
    from its own view of it (its logits and value become the training labels). With `beta`, each
    step is the labeller's instead with that chance (a beta-DAgger mixture): its `actor` says "source"."""
    labeller = labeller or actor
    actor_view = actor.dronekt["view"]
    label_view = labeller.dronekt["view"]
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    t0 = writer.next_episode_ns()
    target = env.target_position().tolist()
    total, t, done, start_ns, source_steps = 0.0, 0, False, None, 0
    while not done:
        views = {env.view: obs, **info["views"]}
        position, quaternion = env.pose()
        camera = env.camera_pose()  # where the frames in `views` were taken, before the step
        ns = t0 + int(round(env.sim_time * 1e9))
        start_ns = ns if start_ns is None else start_ns
        y, v = policy_outputs(labeller, views[label_view])
        if labeller is actor:
            act_logits = y
        else:
            act_logits = policy_logits(actor, views[actor_view])
        # Drawn only where there is a mixture, so that beta 0 flies the very episodes it always did.
        by_source = labeller is not actor and beta > 0 and rng.random() < beta
        source_steps += by_source
        flown = y if by_source else act_logits
        action = int(np.argmax(flown)) if deterministic else sample_action(flown, rng)
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        total += reward
        step = Step(episode=index, step=t, source_obs=np.asarray(views.get("nav", []), np.float32).tolist(),
                    logits=y.tolist(), value=v, action=action, reward=reward, terminated=terminated,
                    truncated=truncated, outcome=info.get("outcome", ""), actor="source" if by_source else actor_name,
                    actor_logits=[] if labeller is actor else act_logits.tolist(), target_position=target)
        writer.write_step(ns, step, views["rgb8"], views["depth_mm"], position, quaternion, camera=camera)
        t += 1
    entry = {"index": index, "shard": writer.path.name, "seed": seed, "length": t, "return": round(total, 6),
             "success": bool(info["is_success"]), "outcome": info["outcome"], "start_ns": start_ns,
             "end_ns": writer.last_ns, **({"source_steps": source_steps} if beta > 0 else {})}
    writer.end_episode(entry)
    return entry


@dataclass(frozen=True)
class ShardJob:
    """Everything one worker (a process of this machine or a Ray task) needs to write one shard."""
    shard: str  # its file name in `root`
    episodes: tuple[int, ...]
    seed_base: int
    root: str
    source_zip: str
    actor_zip: str | None  # None: the source flies
    env_config: dict[str, Any]
    description: dict[str, Any]
    deterministic: bool
    beta: float


def _worker_init() -> None:
    torch.set_num_threads(1)  # one core per worker: the renderer, not the network, is the cost
    _die_with_parent()


def _die_with_parent() -> None:
    """On Linux, a worker is killed when the process that forked it ends (the forkserver, which ends with
    the collection's process): a killed collection leaves no orphan writing shards into its folder."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pool's own clean-up is all there is
        pass


def logging_env(task: str, cfg: EnvConfig) -> DroneEnv:
    """An env that also returns the raw camera data and the navigation view at every step."""
    extra = ("rgb8", "depth_mm") + (() if task == "navigation" else ("nav",))
    return DroneEnv(task=task, config=cfg, extra_views=extra)


def _collect_shard(job: ShardJob) -> tuple[dict, list[dict]]:
    model, _ = load_agent(job.source_zip)
    actor = load_agent(job.actor_zip)[0] if job.actor_zip else model
    cfg = env_config(job.env_config)
    env = logging_env(actor.dronekt["task"], cfg)
    writer = ShardWriter(Path(job.root) / job.shard, job.description, cfg)
    try:
        name = {"collect": "source", "relabel": "target"}.get(job.description["kind"], "policy")
        episodes = [fly_episode(env, writer, i, job.seed_base + i, actor, labeller=model, actor_name=name,
                                deterministic=job.deterministic, beta=job.beta) for i in job.episodes]
        entry = writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    return entry, episodes


def describe(source_zip: Path, meta: dict, cfg: EnvConfig, seed_base: int, kind: str,
             actor: tuple[Path, dict] | None, settings: CollectConfig) -> dict[str, Any]:
    extra = {} if actor is None else {"actor": {**agent_record(actor[0]), "task": actor[1]["task"],
                                                 "arch": actor[1].get("arch")}}
    return {"kind": kind, "env_config": cfg.to_dict(), "source": {**agent_record(source_zip),
            "task": meta["task"], "arch": meta.get("arch")}, **extra,
            "seed_base": seed_base, "n_actions": len(ACTION_NAMES), "action_names": list(ACTION_NAMES),
            "views": list(IMAGE_VIEWS), "source_obs_dim": NAV_DIM, "agent_hz": cfg.agent_hz,
            "deterministic": settings.deterministic, "target_episodes": settings.episodes,
            "collect_config": settings.to_dict(), "code_revision": git_revision()}


def _identity(d: dict[str, Any], agent_key: str) -> dict[str, Any]:
    """What makes two collections one dataset; None where an older manifest did not record it.
    The agents are compared by `agent_key`: their weights, or their zips' bytes in older manifests."""
    return {"format_version": d.get("format_version", FORMAT_VERSION), "kind": d.get("kind"),
            "env_config": d.get("env_config"), "seed_base": d.get("seed_base"),
            f"source {agent_key}": (d.get("source") or {}).get(agent_key),
            f"actor {agent_key}": (d.get("actor") or {}).get(agent_key),
            "deterministic": d.get("deterministic"), "episodes": d.get("target_episodes"),
            "beta": (d.get("collect_config") or {}).get("beta", 0.0),  # absent before the mixture: 0
            # a shard's name stands for its episodes: another split would enter some twice or never
            "episodes_per_shard": (d.get("collect_config") or {}).get("episodes_per_shard", EPISODES_PER_SHARD)}


def _check_resume(root: Path, old: dict[str, Any], description: dict[str, Any]) -> None:
    """--resume finishes the very collection that started: anything of its identity that differs is refused."""
    key = "weights_sha256" if "weights_sha256" in (old.get("source") or {}) else "sha256"
    was, now = _identity(old, key), _identity(description, key)
    unrecorded_ok = ("deterministic", "episodes")  # absent from manifests written before they were recorded
    diff = [f"{k}: {was[k]!r} there, {now[k]!r} now" for k in now
            if was[k] != now[k] and not (was[k] is None and k in unrecorded_ok)]
    if diff:
        raise DatasetError(f"{root / MANIFEST}: --resume would mix two collections; "
                           f"{'; '.join(d if len(d) < 200 else d[:200] + '...' for d in diff)}")


def _kept_shards(root: Path, old: dict[str, Any]) -> tuple[list[dict], list[dict]]:
    """The shards (and their episodes) of an interrupted collection that are whole: the manifest's size
    and sha256. Everything else in the folder is removed here and collected again."""
    for stale in root.glob("*.tmp"):  # a killed collection's half shard
        stale.unlink()
    kept = {}
    for entry in old.get("shards", []) if old else []:
        path = root / entry["file"]
        if path.is_file() and path.stat().st_size == entry["bytes"] and sha256(path) == entry["sha256"]:
            kept[entry["file"]] = entry
    for path in root.glob("*.mcap"):
        if path.name not in kept:  # damaged, or complete on disk but never entered in the manifest
            path.unlink()
    return list(kept.values()), [e for e in old.get("episodes", []) if e["shard"] in kept]


def collect(source: str | Path, out: str | Path, settings: CollectConfig | None = None, *, workers: int = WORKERS,
            resume: bool = False, env_cfg: EnvConfig | None = None, progress: bool = False, kind: str = "collect",
            actor: str | Path | None = None, ray: str | None = None, **changes: Any) -> dict[str, Any]:
    """Collect the episodes of `settings` (CollectConfig(), with `changes` to its fields, e.g.
    `episodes=6`) with the source agent into the dataset folder `out`.

    The shards are collected by `workers` processes of this machine, or with `ray` ("local", "auto"
    or a cluster's HOST:PORT) by as many Ray tasks at a time (pipeline.cluster): the same bytes.

    With `actor` (a target-task run), that agent flies and the source only labels what it sees
    (kind "relabel": a DAgger round, Ross et al. 2011): the dataset then holds the states the
    pre-trained target agent really reaches, with the source's logits and value for each.
    `round_index` k > 0 flies round k's own seeds (of the seed's relabel range; Phase 2's rounds).
    The folder is locked while it is written (a second writer is refused; a killed one lets go).
    """
    settings = with_changes(settings or CollectConfig(), changes, "collect")
    check_count("collect workers", workers)
    if settings.round_index and actor is None:
        raise ConfigError(f"collect round_index {settings.round_index}: a relabel round is flown by a target agent "
                          "(--actor RUN); without one the source flies the collection's own worlds")
    if settings.beta and actor is None:
        raise ConfigError(f"collect beta {settings.beta}: the source's share of a flight needs an actor "
                          "(--actor) to share it with")
    source_zip = model_path(source)
    model, meta = load_agent(source_zip)
    cfg = env_cfg or env_config(meta["env_config"])
    actor_zip, actor_meta = None, None
    if actor is not None:
        actor_zip = model_path(actor)
        _, actor_meta = load_agent(actor_zip)
        actor_cfg = env_config(actor_meta["env_config"])
        diff = world_diff(actor_cfg, cfg)
        if diff:
            raise RunError(f"{actor_zip}: the actor was trained in another world than the source's: "
                             f"{ {k: f'actor {a} vs source {b}' for k, (a, b) in diff.items()} }")
        cfg = actor_cfg  # the world is the same; the env must show the actor the frame stacks it expects
        kind = "relabel"
    seed_base = (SEED_BASE[kind if kind in SEED_BASE else "collect"] + settings.seed * 100_000
                 + settings.round_index * ROUND_SEEDS)
    description = describe(source_zip, meta, cfg, seed_base, kind, None if actor is None else (actor_zip, actor_meta),
                           settings)
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root}: a file, not a dataset folder; choose another --out")
    run_files = [name for name in RUN_FILES if (root / name).exists()]
    if run_files:  # a train, pretrain or finetune run: a dataset beside its files would muddle both
        raise DatasetError(f"{root}: holds a run ({', '.join(run_files)}), not a dataset; choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    lock = FileLock(root / LOCK)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise DatasetError(f"{root}: another collection is writing this dataset (it holds {root / LOCK}); "
                           "wait for it to end or choose another --out") from None
    try:
        return _collect_locked(root, resume, description, cfg, source_zip, actor_zip, seed_base, settings,
                               workers, progress, ray)
    finally:
        lock.release()


def _collect_locked(root: Path, resume: bool, description: dict, cfg: EnvConfig, source_zip: Path,
                    actor_zip: Path | None, seed_base: int, settings: CollectConfig, workers: int,
                    progress: bool, ray: str | None = None) -> dict[str, Any]:
    episodes, episodes_per_shard, deterministic = settings.episodes, settings.episodes_per_shard, settings.deterministic
    old: dict[str, Any] = {}
    if (root / MANIFEST).exists():
        if not resume:
            raise DatasetError(f"{root}: a dataset is already there; use --resume to finish it or choose another --out")
        old = read_json(root / MANIFEST)
        if not isinstance(old, dict):
            raise DatasetError(f"{root / MANIFEST}: not a dataset manifest (a JSON {type(old).__name__})")
        _check_resume(root, old, description)
    elif any(root.glob("*.mcap")) or any(root.glob("*.mcap.tmp")):
        # Killed before its first manifest: no shard of it was ever entered, so nothing of a dataset is lost.
        if not resume:
            raise DatasetError(f"{root}: holds shards but no manifest, a collection killed before its first shard "
                               "was entered; --resume starts it again there, or choose another --out")
    done_shards, done_episodes = _kept_shards(root, old)
    done_files = {s["file"] for s in done_shards}
    jobs = []
    for k, first in enumerate(range(0, episodes, episodes_per_shard)):
        name = f"shard-{k:05d}.mcap"
        if name not in done_files:
            jobs.append(ShardJob(name, tuple(range(first, min(first + episodes_per_shard, episodes))), seed_base,
                                 str(root), str(source_zip), actor_zip and str(actor_zip), cfg.to_dict(),
                                 description, deterministic, settings.beta))
    t0, cpu0 = time.perf_counter(), cpu_seconds()
    # The seconds of the part that a killed collection finished (its last manifest's), counted once.
    before = ((old.get("collect_seconds") or 0.0), (old.get("collect_cpu_seconds") or 0.0)) if done_shards else (0, 0)
    shards, eps = list(done_shards), list(done_episodes)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=episodes, initial=len(eps), unit="episode", desc="collect")
    ctx = mp.get_context("forkserver")
    with ctx.Pool(min(workers, max(1, len(jobs))), initializer=_worker_init) if workers > 1 and len(jobs) > 1 \
            and ray is None else _Serial() as pool:
        if ray is None:
            finished = pool.imap_unordered(_collect_shard, jobs)
        else:
            from dronekt.pipeline.cluster import collect_shards
            finished = collect_shards(ray, root, jobs, workers, _collect_shard, _worker_init)
        for entry, new in finished:
            shards.append(entry)
            eps.extend(new)
            spent = {"collect_seconds": round(time.perf_counter() - t0 + before[0], 3),
                     "collect_cpu_seconds": round(cpu_seconds() - cpu0 + before[1], 3)}
            write_manifest(root, {**description, **spent}, shards, eps, complete=False)  # progress survives a kill
            if bar is not None:
                bar.update(len(new))
                steps = sum(e["length"] for e in eps)
                bar.set_postfix(steps=steps, success=f"{np.mean([e['success'] for e in eps]):.0%}")
        cpu = cpu_seconds() - cpu0  # while the workers are alive
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0 + before[0]
    cpu += before[1]
    # `cwd`: where the collection ran, the folder its agents' relative paths are relative to (`dronekt repeat`)
    return write_manifest(root, {**description, "collect_seconds": round(seconds, 3),
                                 "collect_cpu_seconds": round(cpu, 3), "workers": workers, "cwd": os.getcwd(),
                                 **({"ray": ray} if ray else {})},
                          shards, eps, complete=True)


class _Serial:
    """The Pool interface, in this process (one worker, or tests)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    @staticmethod
    def imap_unordered(fn, args):
        return map(fn, args)
