"""The transfer methods of the benchmark grid, each one named object: its Phase 2 settings (changes to
PretrainConfig, whose defaults are the paper's) and its Phase 3 aids (finetune's keyword arguments),
for every sensor and per sensor. `proposed` is the paper's method and changes nothing; `dagger` goes
beyond it with the options that measured best (docs/method.md, reports/lab/dagger.md)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from dronekt.pipeline.checks import check_count, check_number
from dronekt.pipeline.config import MIN_DELTA, SENSORS, PretrainConfig
from dronekt.pipeline.errors import ConfigError


@dataclass(frozen=True)
class Aids:
    """Phase 3's aids beyond the paper's PPO (`finetune --aids.NAME`), defined once for the command line,
    `finetune` and the methods. Each is off by default: all off is the paper's fine-tuning."""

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


@dataclass(frozen=True)
class Method:
    """A transfer method: Phase 1's dataset as the paper collects it, then Phase 2 under `pretrain`'s
    changes (over `by_sensor[sensor]["pretrain"]`'s) and Phase 3 with `finetune`'s aids (likewise)."""

    name: str
    about: str
    pretrain: dict[str, Any] = dataclasses.field(default_factory=dict)
    finetune: dict[str, Any] = dataclasses.field(default_factory=dict)
    by_sensor: dict[str, dict[str, dict[str, Any]]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        fields = {f.name for f in dataclasses.fields(PretrainConfig)}
        for sensor in (None, *self.by_sensor):
            if sensor is not None and sensor not in SENSORS:
                raise ConfigError(f"method {self.name}: unknown sensor {sensor!r}; choose from {list(SENSORS)}")
            unknown = set(self.pretrain_changes(sensor)) - fields
            unknown |= set(self.aids(sensor)) - {f.name for f in dataclasses.fields(Aids)}
            if unknown:
                raise ConfigError(f"method {self.name}: unknown setting(s) {sorted(unknown)}")

    def pretrain_changes(self, sensor: str | None) -> dict[str, Any]:
        """Phase 2's settings that differ from the paper's, for `sensor`."""
        return {**self.pretrain, **self.by_sensor.get(sensor, {}).get("pretrain", {})}

    def aids(self, sensor: str | None) -> dict[str, Any]:
        """Phase 3's aids for `sensor` that differ from the paper's (Aids' fields)."""
        return {**self.finetune, **self.by_sensor.get(sensor, {}).get("finetune", {})}


PROPOSED = Method("proposed", "the paper's three phases: Phase 2 under early stopping (patience 30), then PPO",
                  finetune=dict(critic_warmup=0))

# Chosen in reports/lab/dagger.md, "Measurements": the agent, sharpened to T = 0.5, flies one relabel round
# of 50 episodes, the labels of its states that hide the target are left out of the policy loss, and the
# critic warms up for 2 iterations. T = 0.25 lifted zero-shot success more but stalled Phase 3 on half the
# cells; distillation (weight 1 over 10 updates) made it worse, so it is off. The round's fit runs 3 epochs
# over all the data: 10 cost more seconds than the round saved where the paper's agent already met the rule
# in 5-7 iterations, and flew depth's agents worse ("A cheaper round"). Its fit anneals the rate along a
# cosine to 0 at epoch 60 with a least fall of MIN_DELTA, where the fit ends (reports/lab/phase2.md).
DAGGER = Method(
    "dagger", "beyond the paper: a cosine fit, relabel rounds, a sharpened policy, a critic warm-up",
    pretrain=dict(lr_schedule="cosine", min_delta=MIN_DELTA, temperature=0.5, rounds=1, round_episodes=50,
                  round_epochs=3, gap_weight=0.0),
    finetune=dict(critic_warmup=2, distill=0.0, distill_iterations=10),
    by_sensor={
        # Shifting RGB's training images by up to 4 pixels lifted its agent from 85 to 90 % before any round
        # (seed 0, the same dataset and evaluation worlds; "Shifted images for RGB"). Its states that hide the
        # target take search labels, its round's too (gap weight 1): its agent of seed 1 then met the rule in
        # 5 iterations with 3 of 3 fine-tuning seeds, against 8-11 with the source's labels ("Search labels
        # for the hidden target").
        "rgb": {"pretrain": dict(shift=4, gap_labels="search", gap_weight=1.0)},
        # RGB-D flies no round: its fit already succeeds 92-93 %, and the round's flight and fit cost more
        # seconds than Phase 3 saved (world 3, 3 seeds: "RGB-D without the round").
        "rgbd": {"pretrain": dict(rounds=0)},
    })
# Phase 3's aids per sensor: none. Annealing T back to 1 halved RGB's Phase 3 when its agents started at
# 64-80 %; from the better teacher (86-90 %) it took 10.75 iterations against 9.75 without (4 seeds).

METHODS: dict[str, Method] = {m.name: m for m in (PROPOSED, DAGGER)}


def method(name: str) -> Method:
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; choose from {list(METHODS)}")
    return METHODS[name]
