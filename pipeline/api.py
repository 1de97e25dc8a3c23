"""The Python API: the three phases and the evaluation, taking the settings dataclasses of
dronekt.pipeline.config and returning typed results (the CLI's commands call the same functions).

    import dronekt
    data = dronekt.collect("runs/source/nav", "datasets/nav-s0", dronekt.CollectConfig(episodes=300))
    pre = dronekt.pretrain(data.path, "rgbd", "runs/pretrain/rgbd", dronekt.PretrainConfig(arch="impala"))
    fine = dronekt.finetune(pre.run_dir, "runs/finetune/rgbd")
    print(dronekt.evaluate(fine.run_dir, episodes=100).success_rate)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.config import FINETUNE_OVERRIDES, WORKERS, CollectConfig, PPOConfig, PretrainConfig, ppo_config


@dataclass(frozen=True)
class CollectResult:
    """A finished Phase 1 dataset folder and what its manifest says of it."""

    path: Path
    episodes: int
    steps: int
    success_rate: float | None
    seconds: float
    manifest: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class PretrainResult:
    """A finished Phase 2 run folder (its model.zip loads into PPO) and its summary's main figures."""

    run_dir: Path
    epochs: int
    best_epoch: int
    val_policy_loss: float
    val_value_loss: float
    success_rate: float | None  # before any RL, over its evaluation episodes (None: none flown)
    seconds: float
    summary: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class FinetuneResult:
    """A finished Phase 3 run folder; steps and seconds count all three phases (the paper's totals)."""

    run_dir: Path
    converged: bool
    iterations: int
    total_timesteps: int
    total_seconds: float
    summary: dict[str, Any] = field(repr=False)


@dataclass(frozen=True)
class EvaluateResult:
    success_rate: float
    mean_return: float
    episodes: int
    summary: dict[str, Any] = field(repr=False)


def collect(source: str | Path, out: str | Path, settings: CollectConfig | None = None, *, workers: int = WORKERS,
            resume: bool = False) -> CollectResult:
    """Phase 1: the source agent (a navigation run folder or zip) flies `settings.episodes` episodes into `out`."""
    from dronekt.pipeline.data.collect import collect as run

    m = run(source, out, settings or CollectConfig(), workers=workers, resume=resume)
    return CollectResult(Path(out), m["counts"]["episodes"], m["counts"]["steps"], m["success_rate"],
                         m["collect_seconds"], m)


def pretrain(dataset: str | Path | list[str | Path], sensor: str, out: str | Path,
             settings: PretrainConfig | None = None, *, seed: int = 0, resume: bool = False) -> PretrainResult | None:
    """Phase 2: fit the target network `settings.arch` for `sensor` (depth, rgbd, rgb) to the dataset(s).
    Under DDP (`settings.devices` or `num_nodes` above 1) Lightning runs the calling script again for each
    rank above 0, where this returns None: rank 0 holds the run."""
    from dronekt.pipeline.phases.pretrain import pretrain as run

    s = run(dataset, sensor, out, settings or PretrainConfig(), seed=seed, resume=resume)
    if s.get("rank"):
        return None
    return PretrainResult(Path(out), s["epochs"], s["best_epoch"], s["val_policy_loss"], s["val_value_loss"],
                          s.get("success_rate"), s["wall_seconds"], s)


def finetune(pretrained: str | Path, out: str | Path, settings: PPOConfig | None = None, *, seed: int = 0,
             aids: FinetuneAids | None = None, resume: bool = False) -> FinetuneResult:
    """Phase 3: PPO from a Phase 2 run folder until the stopping rule (settings: the fine-tuning's PPOConfig,
    by default the paper's PPO with FINETUNE_OVERRIDES; aids: aids.FinetuneAids, by default none, the paper's)."""
    from dronekt.pipeline.phases.finetune import finetune as run

    s = run(pretrained, seed, out, settings or ppo_config(**FINETUNE_OVERRIDES), aids=aids, resume=resume).summary
    return FinetuneResult(Path(out), s["converged"], s["iterations"], s["total_timesteps"], s["total_seconds"], s)


def evaluate(agent: str | Path, episodes: int = 100, *, deterministic: bool = False,
             temperature: float = 1.0) -> EvaluateResult:
    """The success rate of a run folder's (or zip's) agent on fresh evaluation worlds."""
    from dronekt.pipeline.agents.checkpoints import load_agent
    from dronekt.pipeline.phases.ppo import evaluate as run

    model, meta = load_agent(agent)
    s = run(model, meta, episodes, deterministic, temperature=temperature)
    return EvaluateResult(s["success_rate"], s["mean_return"], episodes, s)


__all__ = ["CollectResult", "EvaluateResult", "FinetuneResult", "PretrainResult", "collect", "evaluate", "finetune",
           "pretrain"]
