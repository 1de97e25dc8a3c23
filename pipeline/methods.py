"""The transfer methods of the benchmark grid, each one named object: its Phase 2 settings (changes to
PretrainConfig, whose defaults are the paper's, its `aids` and `rounds` among them) and its Phase 3 aids
(aids.FinetuneAids' fields), for every sensor and per sensor. `proposed` is the paper's method and changes
nothing; `dagger` goes beyond it with the options that measured best (docs/method.md, reports/lab/dagger.md)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.checks import merged, with_changes
from dronekt.pipeline.config import MIN_DELTA, SENSORS, PretrainConfig
from dronekt.pipeline.errors import ConfigError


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
        for sensor in (None, *self.by_sensor):
            if sensor is not None and sensor not in SENSORS:
                raise ConfigError(f"method {self.name}: unknown sensor {sensor!r}; choose from {list(SENSORS)}")
            self.pretrain_settings(sensor)  # each refuses a setting it does not have
            with_changes(FinetuneAids(), self.aids(sensor), f"method {self.name} finetune")

    def pretrain_changes(self, sensor: str | None) -> dict[str, Any]:
        """Phase 2's settings that differ from the paper's, for `sensor` (its `aids` and `rounds` merged)."""
        return merged(self.pretrain, self.by_sensor.get(sensor, {}).get("pretrain", {}))

    def pretrain_settings(self, sensor: str | None, base: PretrainConfig | None = None) -> PretrainConfig:
        """`base` (default: the paper's PretrainConfig) under this method's changes for `sensor`."""
        return with_changes(base or PretrainConfig(), self.pretrain_changes(sensor), f"method {self.name} pretrain")

    def flies_rounds(self, sensor: str | None) -> bool:
        """Whether this method's Phase 2 flies a relabel round for `sensor`."""
        return self.pretrain_settings(sensor).rounds.count > 0

    def aids(self, sensor: str | None) -> dict[str, Any]:
        """Phase 3's aids for `sensor` that differ from the paper's (FinetuneAids' fields)."""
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
    pretrain=dict(min_delta=MIN_DELTA, aids=dict(lr_schedule="cosine", temperature=0.5),
                  rounds=dict(count=1, episodes=50, epochs=3, gap_weight=0.0)),
    finetune=dict(critic_warmup=2, distill=0.0, distill_iterations=10),
    by_sensor={
        # Shifting RGB's training images by up to 4 pixels lifted its agent from 85 to 90 % before any round
        # (seed 0, the same dataset and evaluation worlds; "Shifted images for RGB"). Its states that hide the
        # target take search labels, its round's too (gap weight 1): its agent of seed 1 then met the rule in
        # 5 iterations with 3 of 3 fine-tuning seeds, against 8-11 with the source's labels ("Search labels
        # for the hidden target").
        "rgb": {"pretrain": dict(aids=dict(shift=4, gap_labels="search"), rounds=dict(gap_weight=1.0))},
        # RGB-D flies no round: its fit already succeeds 92-93 %, and the round's flight and fit cost more
        # seconds than Phase 3 saved (world 3, 3 seeds: "RGB-D without the round").
        "rgbd": {"pretrain": dict(rounds=dict(count=0))},
    })
# Phase 3's aids per sensor: none. Annealing T back to 1 halved RGB's Phase 3 when its agents started at
# 64-80 %; from the better teacher (86-90 %) it took 10.75 iterations against 9.75 without (4 seeds).

METHODS: dict[str, Method] = {m.name: m for m in (PROPOSED, DAGGER)}


def method(name: str) -> Method:
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; choose from {list(METHODS)}")
    return METHODS[name]
