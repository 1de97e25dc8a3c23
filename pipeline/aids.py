"""What goes beyond the paper, each defined once: Phase 2's aids to the fit (`pretrain --aids.NAME`), the
relabel rounds after it (`pretrain --rounds.NAME`) and Phase 3's aids to PPO (`finetune --aids.NAME`).
Every default is the paper's: with all of them left alone, the phases are the paper's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from dronekt.pipeline.checks import (
    check_count,
    check_fraction,
    check_gap_labels,
    check_number,
    check_shift,
    check_temperature,
)
from dronekt.pipeline.errors import ConfigError

# Phase 2's learning rate (fit.PretrainModule): "constant" is the paper's Adam at 5e-4 under patience 30;
# "cosine" (the dagger method's) warms up to the paper's rate over WARMUP_EPOCHS and anneals it to 0 at
# SCHEDULE_EPOCHS, where the fit ends (nothing can change at rate 0). A peak of 2e-3 over 30 epochs
# under-fitted RGB-D seed 2 (57 % zero-shot); measured in reports/lab/phase2.md.
LR_SCHEDULES = ("constant", "cosine")
WARMUP_EPOCHS, SCHEDULE_EPOCHS = 1, 60


@dataclass(frozen=True)
class PretrainAids:
    """Phase 2's aids beyond the paper's fit (`pretrain --aids.NAME`). Each is off by default: all off is
    the paper's Phase 2."""

    temperature: float = 1.0
    """the saved policy samples from softmax(logits / T): T < 1 sharpens it (the fit's losses stay the fit's)"""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """constant: the paper's Adam; cosine: warm up to the paper's rate, anneal to 0 and end the fit there"""
    warmup_epochs: int = WARMUP_EPOCHS
    """cosine: epochs of linear warm-up to the peak rate"""
    schedule_epochs: int = SCHEDULE_EPOCHS
    """cosine: the epoch where the rate reaches 0 and the fit ends"""
    gap_labels: Literal["source", "marginal", "search"] = "source"
    """policy labels of the states whose frames never show the target: the source's own; its action
    distribution averaged over the target's bearing, which the student cannot see (marginal); or the
    source's with the target a quarter turn to the left (search: one sweep the student's frames can tell)"""
    shift: int = 0
    """training images moved by up to this many pixels each way, the edge rows repeated (DrQ's random shift,
    Kostrikov et al. 2020), a new shift per sample and batch"""
    depth_aux: float = 0.0
    """weight of an auxiliary loss: the actor's features predict the source's coarse depth grid (its
    privileged view of the obstacles), as Mirowski et al. 2017 predict depth from RGB"""

    def __post_init__(self) -> None:
        check_temperature("pretrain aids.temperature", self.temperature)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"pretrain aids.lr_schedule {self.lr_schedule!r} is unknown; choose from "
                              f"{list(LR_SCHEDULES)}")
        check_count("pretrain aids.schedule_epochs", self.schedule_epochs)
        check_count("pretrain aids.warmup_epochs", self.warmup_epochs, zero=True)
        check_gap_labels(self.gap_labels)
        check_shift(self.shift)
        check_number("pretrain aids.depth_aux", self.depth_aux, zero=True)


@dataclass(frozen=True)
class Rounds:
    """Relabel rounds (DAgger, Ross et al. 2011) after Phase 2's fit (`pretrain --rounds.NAME`): in each, the
    target agent flies episodes, the source labels its states, and the fit goes on over all data so far.
    count 0 is the paper's Phase 2."""

    count: int = 0
    """relabel rounds after the fit (0 to 9)"""
    episodes: int = 100
    """episodes the target agent flies in each round"""
    epochs: int = 10
    """each round's fit: a cosine of this many epochs (aids.lr_schedule cosine), else early stopping"""
    beta: float = 0.0
    """the chance that a round's step is flown by the source (CollectConfig.beta)"""
    beta_decay: float = 1.0
    """round k's chance is beta x beta_decay^(k-1): both at p give Ross et al.'s beta_i = p^(i-1), round 0
    being their first, expert-only iteration; 1 keeps one beta for every round"""
    gap_weight: float = 1.0
    """policy-loss weight of the relabelled states whose frames never show the target (0: left out)"""

    # config.json's names, kept from when the rounds were PretrainConfig's own fields
    RECORDED = {"count": "rounds", "episodes": "round_episodes", "epochs": "round_epochs", "beta": "round_beta",
                "beta_decay": "round_beta_decay", "gap_weight": "gap_weight"}

    def __post_init__(self) -> None:
        if not isinstance(self.count, int) or isinstance(self.count, bool) or not 0 <= self.count <= 9:
            raise ConfigError(f"pretrain rounds.count must be an integer from 0 to 9, got {self.count!r}")
        check_count("pretrain rounds.episodes", self.episodes)
        check_count("pretrain rounds.epochs", self.epochs)
        check_fraction("pretrain rounds.beta", self.beta)
        check_fraction("pretrain rounds.beta_decay", self.beta_decay)
        check_number("pretrain rounds.gap_weight", self.gap_weight, zero=True)


@dataclass(frozen=True)
class FinetuneAids:
    """Phase 3's aids beyond the paper's PPO (`finetune --aids.NAME`). Each is off by default: all off is the
    paper's fine-tuning."""

    critic_warmup: int = 0
    """freeze the actor for the first N iterations while the critic learns (CriticWarmup)"""
    distill: float = 0.0
    """weight of the KL to the source's actions inside PPO's loss at the first update (Distillation)"""
    distill_iterations: int = 10
    """updates over which the distillation weight falls linearly to 0"""
    distill_gap_weight: float = 1.0
    """weight in the distillation term of the states whose frames never show the target (0: left out)"""
    anneal: int = 0
    """take a policy pre-trained at temperature T < 1 back to 1 over the first N iterations (Anneal)"""
    actor_ramp: int = 0
    """damp the actor's first N updates after the warm-up to 1/(N+1), 2/(N+1), ... of their step (ActorRamp)"""
    source_critic: bool = False
    """PPO's advantages from a critic on the source's view (distance and bearing to the target), started from
    the source's value network (SourceCritic; False: the paper's camera critic)"""

    def __post_init__(self) -> None:
        check_count("finetune critic_warmup", self.critic_warmup, zero=True)
        check_number("finetune distill", self.distill, zero=True)
        check_count("finetune distill_iterations", self.distill_iterations)
        check_number("finetune distill_gap_weight", self.distill_gap_weight, zero=True)
        if self.distill_gap_weight != 1 and not self.distill:
            raise ConfigError(f"finetune distill_gap_weight {self.distill_gap_weight} weighs the distillation "
                              "term, which is off (distill 0): give distill > 0 too")
        check_count("finetune anneal", self.anneal, zero=True)
        check_count("finetune actor_ramp", self.actor_ramp, zero=True)
        if not isinstance(self.source_critic, bool):
            raise ConfigError(f"finetune source_critic must be true or false, got {self.source_critic!r}")

    def recorded(self) -> dict[str, Any]:
        """The aids as a run's config.json records them: the warm-up and the distillation always, the others
        where they are on (so that runs recorded before them still resume and are reused)."""
        return {"critic_warmup": self.critic_warmup, "distill": self.distill,
                "distill_iterations": self.distill_iterations,
                **({"distill_gap_weight": self.distill_gap_weight} if self.distill_gap_weight != 1 else {}),
                **({"anneal": self.anneal} if self.anneal else {}),
                **({"actor_ramp": self.actor_ramp} if self.actor_ramp else {}),
                **({"source_critic": True} if self.source_critic else {})}


__all__ = ["FinetuneAids", "LR_SCHEDULES", "PretrainAids", "Rounds", "SCHEDULE_EPOCHS", "WARMUP_EPOCHS"]
