"""The phases' subcommands: PPO from scratch (train), evaluate, collect (Phase 1), pretrain (Phase 2) and
finetune (Phase 3). Each is a frozen dataclass that tyro parses (see dronekt.pipeline.cli)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.config import (
    PRESETS,
    SENSORS,
    TASKS,
    WORKERS,
    Arch,
    CollectConfig,
    EnvConfig,
    PPOConfig,
    PretrainConfig,
    env_config,
)
from dronekt.pipeline.errors import ConfigError
from dronekt.pipeline.runinfo import SEED_BASE

Task = Literal[tuple(TASKS)]  # type: ignore[valid-type]


Sensor = Literal[tuple(SENSORS)]  # type: ignore[valid-type]


PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]


Flat = tyro.conf.OmitArgPrefixes  # a phase's settings as plain flags: --max-epochs, not --settings.max-epochs


Pos = tyro.conf.Positional


def show_bar(progress: bool, stream=sys.stdout) -> bool:
    return progress and stream.isatty()


@dataclass(frozen=True)
class Train:
    """PPO from scratch (or from --init's weights) until the stopping rule (source agent or baseline)."""

    task: Task
    """navigation (the source task) or search-SENSOR (a target task, the baseline)"""
    seed: int = 0
    """the run's seed (PPO's, and the block of training worlds it flies)"""
    out: str | None = None
    """run folder (default runs/source|baseline/TASK-CONFIG-sSEED)"""
    config: PresetName = "default"
    """the world and PPO preset; the --env.* and PPO flags change it"""
    arch: Arch | None = None
    """network (default navigation: mlp; search: nature_cnn); search: impala, or package.module:Class of any SB3
    BaseFeaturesExtractor"""
    env: EnvConfig = EnvConfig()
    ppo: Flat[PPOConfig] = PPOConfig()
    device: str = "auto"
    """auto (a CUDA GPU for the CNNs where there is one, else the CPU), cpu or cuda[:N]"""
    overwrite: bool = False
    """replace the run already in --out (its folder is cleared first); without it, it is refused"""
    resume: bool = False
    """continue the killed run in --out from its last checkpoint (the same command again, with --resume)"""
    checkpoint_every: int = 1
    """save checkpoint/ every N iterations, to --resume from (0: never)"""
    init: str | None = None
    """start from this run's policy and value weights (its task and network must be these), e.g. to train
    a source on past where it stopped; the optimiser starts afresh"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.agents.checkpoints import load_agent
        from dronekt.pipeline.phases.ppo import train

        kind = "source" if self.task == "navigation" else "baseline"
        out = self.out or f"runs/{kind}/{self.task}-{self.config}-s{self.seed}"
        init_from, arch, extra = None, self.arch, None
        if self.init is not None:
            init_from, meta = load_agent(self.init, task=self.task)
            if arch not in (None, meta["arch"]):
                raise ConfigError(f"--init {self.init}: its network is {meta['arch']!r}, not --arch {arch!r}")
            arch, extra = meta["arch"], {"init": self.init}
        s = train(self.task, self.seed, out, self.env, self.ppo, arch=arch,
                  init_from=init_from, trained_from=self.init, extra_config=extra,
                  progress_bar=show_bar(self.progress), device=self.device, overwrite=self.overwrite,
                  resume=self.resume, checkpoint_every=self.checkpoint_every).summary
        print(f"{self.task} seed {self.seed}: {'converged' if s['converged'] else 'NOT converged'} after "
              f"{s['timesteps']} steps, {s['iterations']} iterations, {s['wall_seconds']:.0f} s -> {out}")


@dataclass(frozen=True)
class Evaluate:
    """Success rate and mean return on fresh worlds."""

    checkpoint: Pos[str]
    """a run folder or a model.zip"""
    episodes: int = 100
    """episodes to fly, each in its own world"""
    deterministic: bool = False
    """argmax actions instead of sampling"""
    temperature: float = 1.0
    """sample from softmax(logits / T): below 1 sharper (--deterministic is the limit 0)"""
    seed_base: int = SEED_BASE["eval"]
    """episode k flies world seed_base + k (the evaluation range; the training range starts at 0)"""
    task: Task | None = None
    """refuse a checkpoint of another task"""
    json: bool = False
    """one JSON line"""
    log: str | None = None
    """also write the flights as a dataset folder (the same format as collect)"""
    device: str = "auto"
    """auto (a CUDA GPU for the CNNs where there is one, else the CPU), cpu or cuda[:N]"""
    ends: bool = False
    """also how the episodes ended (success, what a collision hit, flip, altitude, time-out), split by whether
    the target ever showed in the camera's frame"""

    def run(self) -> None:
        import json

        from dronekt.pipeline.agents.checkpoints import load_agent
        from dronekt.pipeline.phases.ppo import evaluate, flight_summary

        if self.temperature != 1.0 and self.log:  # evaluate() refuses it with --deterministic
            raise ConfigError("evaluate --temperature does not go with --log, which flies the policy as collect does")
        if self.ends and self.log:
            raise ConfigError("evaluate --ends does not go with --log: the logged dataset has each episode's "
                              "outcome, and `dronekt dataset gap` splits it by whether the target showed")
        if self.seed_base != SEED_BASE["eval"] and self.log:
            raise ConfigError("evaluate --seed-base does not go with --log, which flies the evaluation range as "
                              "collect does")
        model, meta = load_agent(self.checkpoint, self.task, device=self.device)
        if self.log:  # the same flights, logged as a dataset
            from dronekt.pipeline.data.collect import collect

            m = collect(self.checkpoint, self.log, episodes=self.episodes, deterministic=self.deterministic,
                        workers=1, kind="eval")
            result = {**flight_summary(m["episodes"], self.deterministic), "log": self.log}
        else:
            result = evaluate(model, meta, self.episodes, self.deterministic, seed_base=self.seed_base,
                              temperature=self.temperature, ends=self.ends)
        if self.json:
            print(json.dumps(result))
        else:
            print(f"{meta['task']}: success rate {result['success_rate']:.1%} over {self.episodes} episodes, "
                  f"mean return {result['mean_return']:.2f}, mean length {result['mean_length']:.1f}"
                  + (f"; outcomes {result['outcomes']}" if "outcomes" in result else ""))
            if "ends" in result:
                print("| episode end | target seen | never seen |\n|---|---|---|")
                for end, n in result["ends"].items():
                    print(f"| {end} | {n['seen']} | {n['never seen']} |")


@dataclass(frozen=True)
class Collect:
    """Phase 1: the source agent flies, every step is logged to MCAP."""

    source: str
    """the source run folder or model.zip"""
    out: str
    """dataset folder"""
    settings: Flat[CollectConfig] = CollectConfig()
    workers: int = WORKERS
    """processes (or Ray tasks at a time) that fly the shards"""
    resume: bool = False
    """finish an interrupted collection"""
    ray: str | None = None
    """shards as Ray tasks: local (a Ray instance started for this command), auto or HOST:PORT (a running
    cluster, `ray start --head`)"""
    config: PresetName | None = None
    """env preset (default: the source run's env config)"""
    actor: str | None = None
    """a target-task run that flies instead, the source only labelling (a DAgger round)"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.data.collect import collect

        m = collect(self.source, self.out, self.settings, workers=self.workers, resume=self.resume,
                    env_cfg=env_config(self.config) if self.config else None,
                    progress=show_bar(self.progress, sys.stderr), actor=self.actor, ray=self.ray)
        print(f"{self.out}: {m['counts']['episodes']} episodes, {m['counts']['steps']} steps, success rate "
              f"{m['success_rate']:.1%}, {m['bytes'] / 1e6:.1f} MB, {m['collect_seconds']:.1f} s")


@dataclass(frozen=True)
class Pretrain:
    """Phase 2: supervised pre-training of the target agent."""

    dataset: tuple[str, ...]
    """dataset folder(s) of one world: a collection and its relabel (DAgger) rounds train together"""
    sensor: Sensor
    """the target agent's camera: its observation of each logged state (depth, rgbd or rgb)"""
    # the paper's settings as plain flags (--max-epochs), those beyond it under their group's (--rounds.count)
    settings: Annotated[PretrainConfig, tyro.conf.arg(name="")] = PretrainConfig()
    seed: int = 0
    """the seed of the weights' initialisation, the train/validation split and the relabel rounds"""
    out: str | None = None
    """run folder (default runs/pretrain/SENSOR-ARCH-sSEED)"""
    config: PresetName | None = None
    """the preset of the Phase 2 settings and of the world, which must be the dataset's (default: the dataset's)"""
    frame_stack: int | None = None
    """frames per observation (default: the dataset's env config)"""
    init: str | None = None
    """start from this `dronekt pretrain` run's weights (default: a fresh network)"""
    round0: str | None = None
    """take round 0 from this finished `dronekt pretrain` run (same dataset and seed) instead of fitting it;
    the rounds (or, with none, --aids.temperature) go on from its weights, and its seconds count"""
    workers: int = WORKERS
    """processes flying each relabel round"""
    overwrite: bool = False
    """replace the run already in --out"""
    resume: bool = False
    """continue the killed run in --out from its last epoch's checkpoint, keeping its finished rounds"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.phases.pretrain import pretrain

        out = self.out or f"runs/pretrain/{self.sensor}-{self.settings.arch}-s{self.seed}"
        s = pretrain(list(self.dataset), self.sensor, out, self.settings, seed=self.seed,
                     env_cfg=env_config(self.config) if self.config else None, frame_stack=self.frame_stack,
                     init=self.init, round0=self.round0, workers=self.workers,
                     progress=show_bar(self.progress, sys.stderr), overwrite=self.overwrite, resume=self.resume)
        if s.get("rank"):  # a process Lightning's DDP started for another rank: rank 0 reports the run
            return
        for r in s["rounds"][1:]:
            print(f"round {r['round']}: flew {r['episodes']} episodes ({r['steps']} steps, success "
                  f"{r['flight_success_rate']:.0%}), {r['epochs']} epochs, val policy loss {r['val_policy_loss']:.4f}")
        rate = f", pre-trained success rate {s['success_rate']:.1%}" if "success_rate" in s else ""
        print(f"{self.sensor}/{self.settings.arch}: {s['epochs']} epochs in {s['wall_seconds']:.0f} s, val policy "
              f"loss {s['val_policy_loss']:.4f}, value loss {s['val_value_loss']:.4f}{rate} -> {out}")


@dataclass(frozen=True)
class Finetune:
    """Phase 3: PPO from the pre-trained policy and value networks."""

    pretrained: str
    """a `dronekt pretrain` run folder"""
    seed: int = 0
    """the run's seed (PPO's, and the block of training worlds it flies)"""
    out: str | None = None
    """run folder (default runs/finetune/<pretrained run name>)"""
    sensor: Sensor | None = None
    """refuse a run pre-trained for another sensor"""
    config: PresetName = "default"
    """the PPO preset, with config.FINETUNE_OVERRIDES over it; the PPO flags change it"""
    ppo: Flat[PPOConfig] = PPOConfig()
    aids: FinetuneAids = FinetuneAids()
    """Phase 3's aids beyond the paper (all off: the paper's fine-tuning)"""
    device: str = "auto"
    """auto (a CUDA GPU for the CNNs where there is one, else the CPU), cpu or cuda[:N]"""
    overwrite: bool = False
    """replace the run already in --out (its folder is cleared first); without it, it is refused"""
    resume: bool = False
    """continue the killed run in --out from its last checkpoint"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.phases.finetune import finetune

        out = self.out or f"runs/finetune/{Path(self.pretrained).name}"
        s = finetune(self.pretrained, self.seed, out, self.ppo, sensor=self.sensor,
                     progress_bar=show_bar(self.progress),
                     device=self.device, overwrite=self.overwrite, aids=self.aids, resume=self.resume).summary
        print(f"{s['task']}: {'converged' if s['converged'] else 'NOT converged'}; "
              f"phase 1 {s['collect_seconds']:.0f} s ({s['dataset_steps']} steps), phase 2 {s['pretrain_seconds']:.0f} "
              f"s ({s['pretrain_epochs']} epochs), phase 3 {s['finetune_seconds']:.0f} s ({s['finetune_timesteps']} "
              f"steps); total {s['total_seconds']:.0f} s, {s['total_timesteps']} env steps -> {out}")
