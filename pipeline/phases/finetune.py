"""Phase 3: PPO fine-tuning from the pre-trained policy and value networks (section 2.3).

Same stopping rule, run folder and files as a baseline, so the two compare like for like;
the summary adds the earlier phases' times so that Table 2's total is in one place.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from torch import nn
from torch.nn import functional as F

from dronekt.pipeline.agents.checkpoints import load_agent, pretrained_run
from dronekt.pipeline.agents.policies import logits_and_value
from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.checks import check_seed, with_changes
from dronekt.pipeline.config import FINETUNE_OVERRIDES, SENSORS, PPOConfig, env_config, ppo_config
from dronekt.pipeline.data.dataset import Dataset, dataset_source
from dronekt.pipeline.errors import RunError
from dronekt.pipeline.phases.ppo import RunResult, train
from dronekt.pipeline.runinfo import CHECKPOINT, sum_or_none, write_json


def iterations_done(model) -> int:
    """Rollouts collected so far, the one about to train included; counted from the step count, which
    a resumed run restores from its checkpoint, so the aids' schedules go on where they were."""
    return model.num_timesteps // (model.n_steps * model.n_envs)


class CriticWarmup(BaseCallback):
    """For the first `iterations` PPO updates only the critic learns; the actor is frozen (PIRLNav,
    Ramrakhya et al. 2023). Phase 2's value head fits the source's values, which belong to the
    source's policy, not the target agent's; PPO's first advantages come from that critic, and a
    pre-trained actor updated with them loses what it was taught before the critic catches up.
    The frozen iterations fly and count like any other (steps, success, the stopping rule)."""

    def __init__(self, iterations: int) -> None:
        super().__init__()
        self.iterations = iterations
        self.updates = 0

    def _on_rollout_end(self) -> None:  # just before each update
        self.updates = iterations_done(self.model)
        for p in actor_parameters(self.model.policy):
            p.requires_grad_(self.updates > self.iterations)

    def _on_step(self) -> bool:
        return True


def actor_parameters(policy) -> list:
    """The actor's parameters: its latent layers, action head and, where the critic has its own, feature
    extractor (a shared extractor is the critic's too)."""
    parts = [policy.mlp_extractor.policy_net, policy.action_net]
    if not policy.share_features_extractor:
        parts.append(policy.pi_features_extractor)
    return [p for part in parts for p in part.parameters()]


class ActorRamp(BaseCallback):
    """The actor's first `iterations` PPO updates after the critic warm-up (`after` frozen updates) are
    damped: the j-th moves its parameters j / (iterations + 1) of the way PPO moved them, then every
    update takes its whole step (a learning-rate warm-up for the actor, as PIRLNav ramps it). Tried
    because the first full-step updates of a pre-trained RGB agent were followed by dips to 0.80-0.82;
    a quarter step dipped as deep, and the ramp did not shorten Phase 3 (reports/lab/dagger.md).
    Damping the step, not the learning rate, leaves the critic's steps and SB3's optimiser as they are
    (Adam's steps do not scale with the gradient). Checkpoints are written before an update, so a
    resumed run makes that update again and damps it by the same fraction."""

    def __init__(self, iterations: int, after: int = 0) -> None:
        super().__init__()
        self.iterations, self.after = iterations, after
        self.alpha, self.start = 1.0, None  # the coming update's fraction; the actor before it, if damped
        self.fractions: list[float] = []  # each damped update's, in order

    def fraction(self, update: int) -> float:
        j = update - self.after
        return j / (self.iterations + 1) if 1 <= j <= self.iterations else 1.0

    def _on_rollout_end(self) -> None:  # just before update number iterations_done
        self.alpha = self.fraction(iterations_done(self.model))
        self.start = ([p.detach().clone() for p in actor_parameters(self.model.policy)]
                      if self.alpha < 1 else None)

    @torch.no_grad()
    def damp(self) -> None:  # just after that update
        if self.start is not None:
            for p, p0 in zip(actor_parameters(self.model.policy), self.start):
                p.copy_(torch.lerp(p0, p, self.alpha))
            self.fractions.append(round(self.alpha, 6))
            self.start = None

    def _on_rollout_start(self) -> None:
        self.damp()

    def _on_training_end(self) -> None:  # the last update has no rollout after it
        self.damp()

    def _on_step(self) -> bool:
        return True


class Anneal(BaseCallback):
    """The pre-trained policy's temperature back to 1 over the first `iterations` PPO iterations.
    Phase 2 may save the policy sharpened (temperature T < 1: its action head scaled by 1/T), which
    lifts its success before any RL but leaves PPO less to explore with. Before rollout r the
    action head is rescaled to temperature T + (1 - T) * min(r / iterations, 1): the same policy at
    r = 0, the unsharpened one (with what PPO learnt since) from r = iterations on."""

    def __init__(self, temperature: float, iterations: int) -> None:
        super().__init__()
        self.start, self.iterations = temperature, iterations
        self.temperatures: list[float] = []  # the temperature each rollout flew at

    def at(self, rollouts: int) -> float:
        return self.start + (1 - self.start) * min(rollouts / self.iterations, 1.0)

    def _on_training_start(self) -> None:  # a resumed run's head is at the last rollout's temperature
        self.applied = self.at(max(iterations_done(self.model) - 1, 0))

    @torch.no_grad()
    def _on_rollout_start(self) -> None:
        target = self.at(iterations_done(self.model))
        head = self.model.policy.action_net
        head.weight.mul_(self.applied / target)
        head.bias.mul_(self.applied / target)
        self.applied = target
        self.temperatures.append(round(target, 6))

    def _on_step(self) -> bool:
        return True


class Distillation(BaseCallback):
    """A distillation term inside PPO's loss (kickstarting, Schmitt et al. 2018), across observation
    spaces: on every visited state, weight x KL(source || agent), the source's action distribution
    from its own view of the state (`info["source_obs"]`, train.SourceView) at `temperature`
    against the agent's from its camera. The weight falls linearly from `weight` at the first
    update to 0 after `iterations` updates, so PPO alone has the last word. `gap_weight` weighs the
    states whose frames never show the target (`info["source_seen"]`), where the source turns
    towards a target the agent cannot see: 1 is the plain term, 0 leaves them out of it (Phase 2's
    `gap_weight`, in PPO); the term is a weighted mean either way.

    It uses SB3's PPO as it is: the source's logits are stored beside the rollout buffer by
    position, each minibatch's rows are read where the buffer draws them, and the term's gradient
    is added just before each optimiser step (after PPO's own gradient clipping)."""

    def __init__(self, source, weight: float, iterations: int, temperature: float = 1.0,
                 gap_weight: float = 1.0) -> None:
        super().__init__()
        self.source, self.weight, self.iterations, self.temperature = source, weight, iterations, temperature
        self.gap_weight = gap_weight
        self.updates, self.current, self.weighed = 0, 0.0, []  # weighed: each weighed update's KL values

    def _on_training_start(self) -> None:
        buffer, policy = self.model.rollout_buffer, self.model.policy
        self.logits = np.zeros((buffer.buffer_size, buffer.n_envs, self.model.action_space.n), np.float32)
        self.seen = np.ones((buffer.buffer_size, buffer.n_envs), bool)
        draw = buffer._get_samples

        def drawn(batch_inds, env=None):  # remember which rows the minibatch holds
            samples = draw(batch_inds, env)
            self.batch = samples.observations, batch_inds
            return samples

        buffer._get_samples = drawn
        self.hook = policy.optimizer.register_step_pre_hook(lambda *_: self.add_gradient())

    def _on_step(self) -> bool:  # the buffer's next row is the state this step's action was taken in
        nav = torch.as_tensor(np.stack([info["source_obs"] for info in self.locals["infos"]]))
        with torch.no_grad():
            logits, _ = logits_and_value(self.source.policy, nav)
        self.logits[self.model.rollout_buffer.pos] = logits.numpy() / self.temperature
        self.seen[self.model.rollout_buffer.pos] = [info["source_seen"] for info in self.locals["infos"]]
        return True

    def _on_rollout_end(self) -> None:  # just before each update
        self.updates = iterations_done(self.model)
        self.current = self.weight * max(0.0, 1 - (self.updates - 1) / self.iterations)
        # The rollout buffer flattens (step, env) rows env-major; so do the logits.
        self.targets = F.log_softmax(torch.as_tensor(self.logits.swapaxes(0, 1).reshape(-1, self.logits.shape[-1])), -1)
        self.weights = torch.where(torch.as_tensor(self.seen.swapaxes(0, 1).reshape(-1)), 1.0, self.gap_weight)
        self.sums = []
        if self.current:
            self.weighed.append(self.sums)

    def add_gradient(self) -> None:
        policy = self.model.policy
        if not self.current or not policy.action_net.weight.requires_grad:  # decayed, or a frozen actor
            return
        obs, rows = self.batch
        target, weight = self.targets[rows].to(obs.device), self.weights[rows].to(obs.device)
        agent = F.log_softmax(policy.get_distribution(obs).distribution.logits, -1)
        kl = ((target.exp() * (target - agent)).sum(-1) * weight).sum() / weight.sum().clamp_min(1e-8)
        (self.current * kl).backward()
        self.sums.append(kl.item())

    @property
    def kl(self) -> list[float | None]:
        """The term's mean KL in each update while it weighed (None where the actor was frozen)."""
        return [round(float(np.mean(sums)), 5) if sums else None for sums in self.weighed]

    def _on_training_end(self) -> None:
        self.hook.remove()


class SourceCritic(BaseCallback):
    """An asymmetric critic (Pinto et al. 2017): PPO's advantages come from a value network on the
    source's view of each state (`nav`: coarse depth, distance and bearing to the target), not on
    the agent's camera; a critic is needed only in training, so it may see what the actor cannot.
    The reward follows the distance to a target that many states hide from the camera (in `hard`
    43 % of the collection's, `dronekt dataset gap`), so a camera critic has to guess it there.
    The critic starts as the source's own value network (the task's reward is the source's) and, after
    each rollout, fits that rollout's returns (PPO's epochs, minibatches, rate and gradient clipping;
    MSE) after they are computed from it, before PPO's update uses its advantages.

    SB3's PPO runs as it is: after each rollout the buffer's values, its time-out bootstraps, returns
    and advantages are made again from this critic. The camera's value head still trains on those
    returns, but decides nothing. The critic, its optimiser and its generator go into the checkpoint folder
    (`source-critic-N.pt`, N updates done), so a resumed run goes on with them, and the finished
    critic into the run folder (`source-critic.pt`).

    Measured in `hard` (depth seed 1, 30 iterations): it explains the returns better than the camera
    critic and the agent flies worse, collisions nearly doubled (reports/lab/ladder.md, "A critic that sees
    the target"); `dagger` does not use it."""

    def __init__(self, source, run_dir: str | Path) -> None:
        super().__init__()
        policy = source.policy  # SB3's MlpPolicy: value = value_net(mlp_extractor.value_net(nav))
        self.critic = nn.Sequential(copy.deepcopy(policy.mlp_extractor.value_net), copy.deepcopy(policy.value_net))
        self.run_dir = Path(run_dir)
        self.value_losses: list[float] = []  # each fit's mean MSE over its last epoch

    def _path(self, updates: int) -> Path:
        return self.run_dir / CHECKPOINT / f"source-critic-{updates}.pt"

    def _on_training_start(self) -> None:
        buffer = self.model.rollout_buffer
        self.nav = np.zeros((buffer.buffer_size, buffer.n_envs, self.critic[0][0].in_features), np.float32)
        self.optimizer = torch.optim.Adam(self.critic.parameters(), lr=self.model.lr_schedule(1.0), eps=1e-5)
        # Its own generator for the minibatch order: torch's global one draws the policy's actions, which
        # then fly the same episodes with this critic as without it while the actor is frozen.
        self.generator = torch.Generator().manual_seed(self.model.seed or 0)
        done = iterations_done(self.model)
        if done:  # a resumed run: the critic of its checkpoint's update
            path = self._path(done)
            if not path.is_file():
                raise RunError(f"{path}: no such file: the checkpoint of update {done} has no source critic")
            state = torch.load(path, weights_only=True)
            self.critic.load_state_dict(state["critic"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.generator.set_state(state["generator"])
        self.saved = done

    def _save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"critic": self.critic.state_dict(), "optimizer": self.optimizer.state_dict(),
                    "generator": self.generator.get_state()}, tmp)
        tmp.replace(path)

    def _on_rollout_start(self) -> None:  # after update `done`, before the checkpoint of it
        done = iterations_done(self.model)
        if done > self.saved:
            self._save(self._path(done))
            for old in (self.run_dir / CHECKPOINT).glob("source-critic-*.pt"):
                if old.name not in (self._path(done).name, self._path(self.saved).name):
                    old.unlink()  # keeps the last checkpoint's too, until the next one is written
            self.saved = done
        self.timeouts: list[tuple[int, int, float, np.ndarray]] = []

    def _on_step(self) -> bool:  # the buffer's next row is the state this step's action was taken in
        infos, pos = self.locals["infos"], self.model.rollout_buffer.pos
        self.nav[pos] = np.stack([info["source_obs"] for info in infos])
        self.next_nav = np.stack([info["source_next_obs"] for info in infos])
        for env, (done, info) in enumerate(zip(self.locals["dones"], infos)):
            if done and info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                # SB3 adds gamma x the camera critic's value of the last state to this reward: undone below
                obs = self.model.policy.obs_to_tensor(info["terminal_observation"])[0]
                with torch.no_grad():
                    camera = float(self.model.policy.predict_values(obs)[0, 0])
                self.timeouts.append((pos, env, camera, info["source_next_obs"]))
        return True

    def _on_rollout_end(self) -> None:  # after SB3's returns and advantages, before its update
        buffer, gamma = self.model.rollout_buffer, self.model.gamma
        rows = torch.from_numpy(self.nav.reshape(-1, self.nav.shape[-1]))
        with torch.no_grad():
            buffer.values = self.critic(rows).reshape(buffer.buffer_size, buffer.n_envs).numpy()
            last = self.critic(torch.from_numpy(self.next_nav)).squeeze(-1)
            for pos, env, camera, nav in self.timeouts:
                buffer.rewards[pos, env] += gamma * (float(self.critic(torch.from_numpy(nav))[0]) - camera)
        buffer.compute_returns_and_advantage(last_values=last, dones=self.locals["dones"])
        returns = torch.from_numpy(buffer.returns.reshape(-1))
        for group in self.optimizer.param_groups:
            group["lr"] = self.model.lr_schedule(self.model._current_progress_remaining)
        for _ in range(self.model.n_epochs):
            losses = []
            for batch in torch.randperm(len(rows), generator=self.generator).split(self.model.batch_size):
                loss = F.mse_loss(self.critic(rows[batch]).squeeze(-1), returns[batch])
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.critic.parameters(), self.model.max_grad_norm)
                self.optimizer.step()
                losses.append(loss.item())
        self.value_losses.append(round(float(np.mean(losses)), 5))

    def _on_training_end(self) -> None:
        self._save(self.run_dir / "source-critic.pt")


def pretrained_source(pre: dict[str, Any]):
    """The source agent that collected a Phase 2 run's (first) dataset."""
    dataset = pre["dataset"] if isinstance(pre["dataset"], str) else pre["dataset"][0]
    source, _ = load_agent(dataset_source(Dataset(dataset)))
    return source


def finetune(pretrained: str | Path, seed: int, out: str | Path, ppo: PPOConfig | None = None,
             sensor: str | None = None, progress_bar: bool = False, callbacks=None, device: str = "auto",
             overwrite: bool = False, aids: FinetuneAids | None = None, resume: bool = False,
             **changes: Any) -> RunResult:
    """Phase 3 from a Phase 2 run folder. `aids` (aids.FinetuneAids; default none, the paper's fine-tuning), with
    `changes` to its fields (e.g. `critic_warmup=2`): `critic_warmup` N > 0 freezes the actor for the first N
    iterations (CriticWarmup); `distill` W > 0 adds the KL to the source, weighed W at first and 0 after
    `distill_iterations`, on the states that hide the target weighed `distill_gap_weight` (Distillation);
    `anneal` N > 0 takes a sharpened policy's temperature back to 1 over the first N iterations (Anneal);
    `actor_ramp` N > 0 damps the actor's first N updates after the warm-up (ActorRamp); `source_critic` takes
    PPO's advantages from a critic on the source's view (SourceCritic).
    `resume` continues a killed run in `out` from its checkpoint (train's `resume`)."""
    check_seed("finetune seed", seed)
    a = with_changes(aids or FinetuneAids(), changes, "finetune")
    model, meta, pre = pretrained_run(pretrained, sensor)
    if sensor is not None and SENSORS[sensor] != meta["task"]:
        raise RunError(f"{pretrained}: a checkpoint of task {meta['task']}, not {SENSORS[sensor]}")
    cfg = env_config(meta["env_config"])
    ppo = ppo or ppo_config("default", **FINETUNE_OVERRIDES)
    aids = [CriticWarmup(a.critic_warmup)] if a.critic_warmup else []
    if a.actor_ramp:  # before Anneal: it damps an update before the head is rescaled for the next rollout
        aids.append(ActorRamp(a.actor_ramp, after=a.critic_warmup))
    if a.distill:
        aids.append(Distillation(pretrained_source(pre), a.distill, a.distill_iterations,
                                 pre.get("temperature", 1.0), a.distill_gap_weight))
    if a.anneal:
        aids.append(Anneal(pre.get("temperature", 1.0), a.anneal))
    if a.source_critic:
        aids.append(SourceCritic(pretrained_source(pre), out))
    settings = a.recorded()
    result = train(meta["task"], seed, out, cfg, ppo, arch=meta["arch"], init_from=model, progress_bar=progress_bar,
                   extra_config={"phase": "finetune", "pretrained": str(pretrained), **settings},
                   callbacks=[*aids, *(callbacks or [])], device=device, overwrite=overwrite,
                   source_view=bool(a.distill or a.source_critic), resume=resume, trained_from=str(pretrained))
    s = result.summary
    for aid in aids:
        if isinstance(aid, Distillation):
            s["distill_kl"] = aid.kl  # the term's mean KL in each update while it weighed
        if isinstance(aid, Anneal):
            s["anneal_temperatures"] = aid.temperatures[: s["iterations"]]  # each rollout's since the last start
        if isinstance(aid, ActorRamp):
            s["actor_ramp_fractions"] = aid.fractions  # each damped update's since the last start
        if isinstance(aid, SourceCritic):
            s["source_critic_value_loss"] = aid.value_losses  # each fit's since the last start
    collect_s = pre.get("collect_seconds") or 0.0
    s.update({
        # which method this is (the grid's name) is the caller's to say: here the settings, which the summary holds
        "phase": "finetune", "pretrained": str(pretrained), "sensor": pre["sensor"], **settings,
        "collect_seconds": collect_s, "pretrain_seconds": pre["wall_seconds"], "finetune_seconds": s["wall_seconds"],
        "total_seconds": round(collect_s + pre["wall_seconds"] + s["wall_seconds"], 3),
        "dataset_steps": pre["dataset_steps"], "finetune_timesteps": s["timesteps"],
        "total_timesteps": pre["dataset_steps"] + s["timesteps"],
        # CPU seconds of each phase (None where an input predates their recording): a noisy host moves them less.
        "collect_cpu_seconds": pre.get("collect_cpu_seconds"), "pretrain_cpu_seconds": pre.get("cpu_seconds"),
        "finetune_cpu_seconds": s["cpu_seconds"],
        "total_cpu_seconds": sum_or_none([pre.get("collect_cpu_seconds"), pre.get("cpu_seconds"), s["cpu_seconds"]]),
        "pretrain_epochs": pre["epochs"], "pretrain_policy_loss": pre["val_policy_loss"],
        "pretrain_value_loss": pre["val_value_loss"], "pretrain_success_rate": pre.get("success_rate"),
        "dataset_success_rate": pre.get("dataset_success_rate"),
    })
    write_json(result.run_dir / "summary.json", s)
    return result
