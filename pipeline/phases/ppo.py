"""PPO runs (baselines, the source agent, Phase 3) with the paper's stopping rule, and evaluation."""

from __future__ import annotations

import csv
import ctypes
import math
import os
import shutil
import time
import zipfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

from dronekt.pipeline.agents.checkpoints import resolve_device, save_agent
from dronekt.pipeline.agents.policies import policy_logits, policy_spec, sample_action
from dronekt.pipeline.checks import check_count, check_seed, check_temperature
from dronekt.pipeline.config import EnvConfig, PPOConfig, env_config
from dronekt.pipeline.errors import ConfigError, RunError
from dronekt.pipeline.runinfo import (
    CHECKPOINT,
    SEED_BASE,
    cpu_jiffies,
    cpu_seconds,
    machine,
    open_run,
    read_progress,
    steal_fraction,
    utc_now,
    write_json,
)
from dronekt.pipeline.sim.env import TASKS, DroneEnv, check_task
from dronekt.pipeline.sim.views import target_in_view

PROGRESS_COLUMNS = [
    "iteration", "timesteps", "wall_seconds", "success_rate", "episodes", "collision_rate", "ep_return_mean",
    "ep_len_mean",
    "policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction", "explained_variance",
    "rollout_seconds", "update_seconds", "cpu_steal",
]
_LOSS_KEYS = {"policy_loss": "train/policy_gradient_loss", "value_loss": "train/value_loss",
              "entropy_loss": "train/entropy_loss", "approx_kl": "train/approx_kl",
              "clip_fraction": "train/clip_fraction", "explained_variance": "train/explained_variance"}


def hold_freed_memory() -> bool:
    """Keep the memory that tensors free in this process's heap for the next batch to reuse (glibc only;
    False where it has no effect). glibc's malloc maps each allocation over its mmap threshold (at most
    32 MB) afresh and hands it back to the system when it is freed, so every update's input (an RGB-D
    batch of 256 in float32: 87 MB) and the activations beside it page-fault anew: 21,000 faults per step
    and 10-14 % of a Phase 2 epoch on a 2-core EPYC, 8 % of a PPO iteration. So no allocation is mapped on
    its own (M_MMAP_MAX 0) and the heap's free top is kept (M_TRIM_THRESHOLD). The process keeps its
    peak of memory resident, which it reaches each batch anyway."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, Windows, musl)
        return False
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # malloc.h
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, 2**31 - 1))


class StoppingRule:
    """The paper's rule: success rate >= threshold in `patience` consecutive iterations.

    An iteration in which no episode ended has no success rate and breaks the streak.
    """

    def __init__(self, threshold: float = 0.9, patience: int = 5) -> None:
        self.threshold = threshold
        self.patience = patience
        self.streak = 0

    def update(self, success_rate: float | None) -> bool:
        ok = success_rate is not None and not math.isnan(success_rate) and success_rate >= self.threshold
        self.streak = self.streak + 1 if ok else 0
        return self.met

    @property
    def met(self) -> bool:
        return self.streak >= self.patience


class IterationCallback(BaseCallback):
    """Counts episodes per rollout, writes one progress.csv row per iteration, applies the rule,
    and every `checkpoint_every` iterations saves a checkpoint (`save_checkpoint`).

    `resumed` (a checkpoint's state) continues a killed run: its iterations, rows, streak and seconds
    go on from the checkpoint, and progress.csv keeps only the rows up to it."""

    def __init__(self, run_dir: Path, rule: StoppingRule, stop_on_rule: bool = True, checkpoint_every: int = 0,
                 cpu_so_far=None, resumed: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.run_dir = run_dir
        self.path = run_dir / "progress.csv"
        self.rule = rule
        self.stop_on_rule = stop_on_rule
        self.checkpoint_every = checkpoint_every
        self.cpu_so_far = cpu_so_far
        self.resumed = resumed
        self.iteration = resumed["iteration"] if resumed else 0
        self.pending: dict[str, Any] | None = None  # the last rollout's row, waiting for its losses
        self.rows: list[dict[str, Any]] = read_progress(self.path)[:self.iteration] if resumed else []
        self.converged_row: dict[str, Any] | None = None
        if resumed:
            rule.streak = resumed["streak"]

    def _on_training_start(self) -> None:
        self.t0 = time.perf_counter() - (self.resumed["wall_seconds"] if self.resumed else 0.0)
        self.jiffies0 = cpu_jiffies()
        with open(self.path, "w", newline="") as f:  # a resumed run: the rows up to its checkpoint
            writer = csv.writer(f)
            writer.writerow(PROGRESS_COLUMNS)
            writer.writerows([row[c] for c in PROGRESS_COLUMNS] for row in self.rows)

    def _on_rollout_start(self) -> None:
        self._flush()
        self.successes, self.collisions, self.returns, self.lengths = [], [], [], []
        self.rollout_t0 = time.perf_counter()
        self.rollout_jiffies = cpu_jiffies()

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.successes.append(bool(info.get("is_success", False)))
                self.collisions.append(info.get("outcome") == "collision")
                if "episode" in info:
                    self.returns.append(info["episode"]["r"])
                    self.lengths.append(info["episode"]["l"])
        return not (self.stop_on_rule and self.rule.met)

    def _on_rollout_end(self) -> None:
        self.iteration += 1
        rate = float(np.mean(self.successes)) if self.successes else float("nan")
        self.rule.update(rate)
        self.logger.record("rollout/success_rate", rate)
        self.rollout_t1 = time.perf_counter()
        self.pending = {
            "rollout_seconds": round(self.rollout_t1 - self.rollout_t0, 3),
            "iteration": self.iteration, "timesteps": self.num_timesteps, "success_rate": rate,
            "episodes": len(self.successes),
            "collision_rate": float(np.mean(self.collisions)) if self.collisions else float("nan"),
            "ep_return_mean": float(np.mean(self.returns)) if self.returns else float("nan"),
            "ep_len_mean": float(np.mean(self.lengths)) if self.lengths else float("nan"),
        }

    def _flush(self) -> None:
        """Write the pending row once its update has run (SB3 trains after on_rollout_end)."""
        if self.pending is None:
            return
        now = time.perf_counter()
        row = dict(self.pending, wall_seconds=round(now - self.t0, 3), update_seconds=round(now - self.rollout_t1, 3),
                   cpu_steal=steal_fraction(self.rollout_jiffies, cpu_jiffies()))
        values = self.model.logger.name_to_value
        row.update({k: float(values[v]) if v in values else float("nan") for k, v in _LOSS_KEYS.items()})
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in PROGRESS_COLUMNS])
        self.rows.append(row)
        if self.rule.met and self.converged_row is None:
            self.converged_row = row
        self.pending = None
        if self.checkpoint_every and not self.rule.met and self.iteration % self.checkpoint_every == 0:
            save_checkpoint(self.model, self.run_dir, {
                "iteration": self.iteration, "timesteps": int(self.num_timesteps), "streak": self.rule.streak,
                "wall_seconds": row["wall_seconds"], "cpu_seconds": round(self.cpu_so_far(), 3),
                "resumed": (self.resumed or {}).get("resumed", [])})

    def _on_training_end(self) -> None:
        self._flush()


# What a PPO run's checkpoint/state.json holds (save_checkpoint), with the types a resume reads.
PPO_STATE = {"iteration": int, "timesteps": int, "streak": int, "model": str, "wall_seconds": (int, float),
             "cpu_seconds": (int, float), "resumed": list}


def check_checkpoint_model(run_dir: Path, state: dict[str, Any]) -> None:
    """The state's model zip is its own iteration's, in its own folder, and loads: a resume never goes on
    from another run's weights or a half-written zip."""
    folder, expected = run_dir / CHECKPOINT, f"model-{state['iteration']}.zip"
    if state["model"] != expected:
        raise RunError(f"{folder / 'state.json'}: names the model {state['model']!r} where iteration "
                       f"{state['iteration']}'s is {expected!r}; run the command again with --overwrite")
    try:
        with zipfile.ZipFile(folder / expected) as z:
            bad = z.testzip()
    except (OSError, zipfile.BadZipFile) as err:
        raise RunError(f"{folder / expected}: unreadable ({err}); the run cannot resume from it: run the command "
                       "again with --overwrite") from None
    if bad is not None:
        raise RunError(f"{folder / expected}: {bad} inside it is damaged; run the command again with --overwrite")


def save_checkpoint(model: PPO, run_dir: Path, state: dict[str, Any]) -> None:
    """`checkpoint/model-ITERATION.zip` (weights, optimiser, step count) and then `state.json` naming
    it (written by rename): a run killed at any moment leaves the last complete pair to resume from."""
    folder = run_dir / CHECKPOINT
    folder.mkdir(exist_ok=True)
    name = f"model-{state['iteration']}.zip"
    model.save(folder / name)
    write_json(folder / "state.json", {**state, "model": name, "saved_utc": utc_now()})
    for old in folder.glob("model-*.zip"):
        if old.name != name:
            old.unlink()


class SourceView(gym.Wrapper):
    """Each step's `info["source_obs"]`: the source task's view (`nav`) of the state the action was
    taken in, the one PPO's rollout buffer stores the target's observation of (for distillation),
    and `info["source_seen"]`: whether the target shows in any frame of the agent's stack of that
    state (views.target_in_view, as Phase 2 splits its samples), and `info["source_next_obs"]`: the
    `nav` view of the state the step led to (an episode's last state, where it ended: the source
    critic's bootstrap at a time-out). The env renders `nav` and `rgb8` beside its own view for it
    (`extra_views`); the rgb8 frames go no further than this wrapper."""

    def __init__(self, env: DroneEnv) -> None:
        if not {"nav", "rgb8"} <= set(env.extra_views):
            raise ConfigError(f"SourceView needs an env with extra_views nav and rgb8, got {env.extra_views}")
        super().__init__(env)
        self.nav, self.seen = None, []

    def _views(self, info) -> bool:
        views = info["views"]
        self.nav = views["nav"]
        return bool(target_in_view(views.pop("rgb8")[None])[0])

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.seen = [self._views(info)] * max(1, self.env.cfg.frame_stack)  # the reset frame, stacked
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["source_obs"], info["source_seen"] = self.nav, any(self.seen)
        self.seen = [*self.seen[1:], self._views(info)]
        info["source_next_obs"] = self.nav
        return obs, reward, terminated, truncated, info


def make_vec_env(task: str, cfg: EnvConfig, n_envs: int, seed: int, subprocess: bool | None = None,
                 source_view: bool = False, offset: int = 0):
    """n_envs envs (in subprocesses when there is more than one), each seeded in the training range
    (`offset` further on: a resumed run's envs do not fly its first worlds again);
    `source_view` adds SourceView."""
    check_task(task)
    if source_view:
        fns = [lambda: SourceView(DroneEnv(task=task, config=cfg, extra_views=("nav", "rgb8"))) for _ in range(n_envs)]
    else:
        fns = [lambda: DroneEnv(task=task, config=cfg) for _ in range(n_envs)]
    if subprocess is None:
        subprocess = n_envs > 1
    vec = SubprocVecEnv(fns) if subprocess else DummyVecEnv(fns)
    vec.seed(SEED_BASE["train"] + seed * 1000 + offset)
    return VecMonitor(vec)


def build_model(task: str, env, ppo: PPOConfig, seed: int, arch: str | None = None,
                tensorboard_log: str | None = None, env_cfg: EnvConfig | None = None, device: str = "cpu") -> PPO:
    policy, kwargs = policy_spec(task, arch, ppo.share_features)
    model = PPO(policy, env, n_steps=ppo.n_steps, batch_size=ppo.batch_size, n_epochs=ppo.n_epochs,
                learning_rate=ppo.learning_rate, gamma=ppo.gamma, gae_lambda=ppo.gae_lambda,
                clip_range=ppo.clip_range, ent_coef=ppo.ent_coef, vf_coef=ppo.vf_coef,
                max_grad_norm=ppo.max_grad_norm, target_kl=ppo.target_kl, policy_kwargs=kwargs, seed=seed,
                device=resolve_device(device, task),
                tensorboard_log=tensorboard_log, verbose=0)
    model.policy.to(memory_format=torch.channels_last)  # conv weights: oneDNN's fast layout (see policies.py)
    # Saved inside model.zip, so that a lone checkpoint still says what it is.
    model.dronekt = {"task": task, "view": TASKS[task], "arch": arch or ("mlp" if task == "navigation" else
                                                                         "nature_cnn"),
                     "share_features": ppo.share_features,
                     "env_config": (env_cfg or env_config()).to_dict()}
    return model


@dataclass
class RunResult:
    run_dir: Path
    summary: dict[str, Any]


def train(task: str, seed: int, out: str | Path, env_cfg: EnvConfig, ppo: PPOConfig, arch: str | None = None,
          init_from: PPO | None = None, progress_bar: bool = False, extra_config: dict | None = None,
          callbacks: list[BaseCallback] | None = None, device: str = "auto", overwrite: bool = False,
          source_view: bool = False, resume: bool = False, checkpoint_every: int = 1,
          trained_from: str | None = None) -> RunResult:
    """PPO until the stopping rule is met or ppo.max_steps env steps; writes a complete run folder.
    `device` "auto" trains a CNN on CUDA where there is a GPU (model.zip still loads on a CPU).
    `source_view`: every step's info carries the source's view too (SourceView). `trained_from`
    (the run it starts from, for the checkpoint's card) is None from scratch.

    Every `checkpoint_every` iterations (0: never) the run saves `checkpoint/`; `resume` continues
    a killed run in `out` from it (the same settings, or it is refused), or starts it where it has
    none. A resumed run goes on from the checkpoint's iteration, steps, streak and seconds; the
    iterations flown after the checkpoint are dropped and flown again (the summary's `resumed`)."""
    check_task(task)
    check_seed("train seed", seed)
    check_count("checkpoint_every", checkpoint_every, zero=True)
    device = resolve_device(device, task)
    config = {"task": task, "seed": seed, "arch": arch, "env": env_cfg.to_dict(), "ppo": ppo.to_dict(),
              "device": device, **(extra_config or {})}
    out, state = open_run(out, config, overwrite, resume, required=PPO_STATE)
    if state is not None:
        check_checkpoint_model(out, state)
        dropped = max(0, len(read_progress(out / "progress.csv")) - state["iteration"])
        state["resumed"] = [*state["resumed"], {"iteration": state["iteration"], "timesteps": state["timesteps"],
                                                "dropped_iterations": dropped, "utc": utc_now()}]
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    hold_freed_memory()
    t_start, cpu_start = time.perf_counter(), cpu_seconds()
    cpu_before = state["cpu_seconds"] if state else 0.0
    resumes = len(state["resumed"]) if state else 0
    env = make_vec_env(task, env_cfg, ppo.n_envs, seed, source_view=source_view, offset=resumes * ppo.n_envs)
    try:
        model = build_model(task, env, ppo, seed, arch, tensorboard_log=str(out / "tb"), env_cfg=env_cfg,
                            device=device)
        model.dronekt["trained_from"] = trained_from
        if state is not None:  # weights, optimiser and step count of the checkpoint
            meta = model.dronekt
            model = PPO.load(out / CHECKPOINT / state["model"], env=env, device=device)
            model.policy.to(memory_format=torch.channels_last)
            model.dronekt = meta
            model.set_random_seed(seed + resumes)
        elif init_from is not None:
            model.policy.load_state_dict(init_from.policy.state_dict())
        rule = StoppingRule(ppo.success_threshold, ppo.patience)
        callback = IterationCallback(out, rule, checkpoint_every=checkpoint_every, resumed=state,
                                     cpu_so_far=lambda: cpu_before + cpu_seconds() - cpu_start)
        model.learn(total_timesteps=ppo.max_steps - model.num_timesteps, callback=[*(callbacks or []), callback],
                    progress_bar=progress_bar, tb_log_name="ppo", reset_num_timesteps=state is None)
    finally:
        run_cpu_seconds = cpu_before + cpu_seconds() - cpu_start  # before close: the env subprocesses still count
        env.close()
    save_agent(model, out / "model.zip")
    end = callback.converged_row or (callback.rows[-1] if callback.rows else
                                     {"timesteps": 0, "wall_seconds": 0.0, "iteration": 0})
    summary = {
        "task": task, "seed": seed, "arch": model.dronekt["arch"], "converged": callback.converged_row is not None,
        "wall_seconds": end["wall_seconds"], "timesteps": int(end["timesteps"]), "iterations": end["iteration"],
        "total_wall_seconds": round(time.perf_counter() - t_start + (state["wall_seconds"] if state else 0.0), 3),
        # The whole run's CPU, env subprocesses included: on a noisy host it moves far less than wall seconds.
        "cpu_seconds": round(run_cpu_seconds, 3), "device": device,
        "final_success_rate": callback.rows[-1]["success_rate"] if callback.rows else None,
        "cpu_steal": steal_fraction(callback.jiffies0, cpu_jiffies()),
        "resumed": state["resumed"] if state else [],
        "machine": machine(),
    }
    write_json(out / "summary.json", summary)
    shutil.rmtree(out / CHECKPOINT, ignore_errors=True)  # finished: model.zip is the run's checkpoint
    return RunResult(out, summary)


# ---- evaluation ------------------------------------------------------------------------------
def check_sampling(deterministic: bool, temperature: float) -> None:
    """A temperature changes sampled actions only: with argmax it would be recorded but never used."""
    check_temperature("temperature", temperature)
    if deterministic and temperature != 1.0:
        raise ConfigError(f"temperature {temperature}: a temperature samples actions, so it does not go "
                         "with deterministic (argmax) actions")


def act(model: PPO, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False,
        temperature: float = 1.0) -> int:
    """The policy's action: argmax, or drawn with `rng` from softmax(logits / temperature)."""
    check_sampling(deterministic, temperature)
    logits = policy_logits(model, obs)
    return int(np.argmax(logits)) if deterministic else sample_action(logits / temperature, rng)


def evaluate(model: PPO, meta: dict[str, Any], episodes: int, deterministic: bool = False,
             env_cfg: EnvConfig | None = None, seed_base: int = SEED_BASE["eval"],
             temperature: float = 1.0, ends: bool = False) -> dict[str, Any]:
    """Fly `episodes` episodes on fresh worlds (the evaluation seed range). A `temperature` below 1
    samples a sharper policy: the one `pretrain --aids.temperature T` saves (`policies.sharpen`).
    `ends` adds how the episodes ended (`episode_ends`), split by whether the target ever showed in
    the camera's RGB frame (views.target_in_view, rendered at every step whatever the agent observes).

    Episode k's world and its action draws both come from seed `seed_base + k`, as in collect: a
    rerun flies the same episodes, and so does `evaluate --log`."""
    check_sampling(deterministic, temperature)
    check_seed("evaluate seed_base", seed_base)
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"evaluate: episodes must be at least 1, got {episodes!r}")
    cfg = env_cfg or env_config(meta["env_config"])
    env = DroneEnv(task=meta["task"], config=cfg)
    flights = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed_base + k)
            rng = np.random.default_rng(seed_base + k)
            total, done, info, steps = 0.0, False, {}, 0
            seen = ends and shows_target(env)
            while not done:
                obs, reward, terminated, truncated, info = env.step(act(model, obs, rng, deterministic, temperature))
                total += reward
                steps += 1
                done = terminated or truncated
                if ends and not seen and not done:  # the frame the camera shows before the next action
                    seen = shows_target(env)
            flights.append({"success": bool(info.get("is_success")), "outcome": info.get("outcome", "truncated"),
                            "return": total, "length": steps,
                            **({"seen": seen, "hit": info.get("hit")} if ends else {})})
    finally:
        env.close()
    return flight_summary(flights, deterministic, temperature)


def shows_target(env: DroneEnv) -> bool:
    """Whether the target shows in the camera's RGB frame now (views.target_in_view), whatever the agent sees."""
    return bool(target_in_view(env.observe(("rgb8",))["rgb8"][None])[0])


def flight_summary(flights: list[dict[str, Any]], deterministic: bool, temperature: float = 1.0) -> dict[str, Any]:
    """What `evaluate` reports over its episodes, each a dict with success, outcome, return and length: the
    same for episodes flown here and for those a dataset's manifest lists (`evaluate --log`)."""
    n = len(flights)
    return {"success_rate": sum(f["success"] for f in flights) / n,
            "mean_return": float(np.mean([f["return"] for f in flights])),
            "mean_length": float(np.mean([f["length"] for f in flights])), "episodes": n,
            "deterministic": deterministic, "temperature": temperature,
            "outcomes": dict(sorted(Counter(f["outcome"] for f in flights).items())),
            **({"ends": episode_ends(flights)} if flights and "seen" in flights[0] else {})}


ENDS = ("success", "collision: wall", "collision: partition", "collision: pillar", "collision: distractor",
        "collision: floor", "collision: ceiling", "flip", "altitude", "time-out")


def episode_ends(flights: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """How many episodes ended each way (ENDS, in that order), with the target seen at some step and never:
    what a better teacher (the hidden target's steps), a memory or more RL could each remove."""
    def end(f: dict[str, Any]) -> str:
        return {"truncated": "time-out", "collision": f"collision: {f.get('hit')}"}.get(f["outcome"], f["outcome"])

    counts = Counter((end(f), f["seen"]) for f in flights)
    return {e: {"seen": counts[(e, True)], "never seen": counts[(e, False)]} for e in ENDS
            if counts[(e, True)] or counts[(e, False)]}
