"""The `dronekt` command: one subcommand per phase, plus datasets, visualisation and benchmarks.

Every subcommand is a frozen dataclass parsed by tyro: its flags are the dataclass's fields and
those of the phase's settings inside it (EnvConfig, PPOConfig, CollectConfig, PretrainConfig), so
each default is written once, in dronekt.pipeline.config, and `--config NAME` (a preset) sets the
defaults that the other flags then change.
"""

from __future__ import annotations

import errno
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from dronekt.pipeline.benchmark import BASELINE_TASKS, METHODS, PAPER_METHODS
from dronekt.pipeline.config import (
    FINETUNE_OVERRIDES,
    PRESETS,
    SENSORS,
    TASKS,
    WORKERS,
    Arch,
    CollectConfig,
    EnvConfig,
    PPOConfig,
    PretrainConfig,
    check_count,
    env_config,
    ppo_config,
    pretrain_config,
)
from dronekt.pipeline.errors import ConfigError, DronektError
from dronekt.pipeline.runinfo import SEED_BASE

Task = Literal[tuple(TASKS)]  # type: ignore[valid-type]
Sensor = Literal[tuple(SENSORS)]  # type: ignore[valid-type]
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
Flat = tyro.conf.OmitArgPrefixes  # a phase's settings as plain flags: --max-epochs, not --settings.max-epochs
Pos = tyro.conf.Positional


def _bar(progress: bool, stream=sys.stdout) -> bool:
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
        from dronekt.pipeline.agents import load_agent
        from dronekt.pipeline.train import train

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
                  progress_bar=_bar(self.progress), device=self.device, overwrite=self.overwrite,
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

    def run(self) -> None:
        import json

        from dronekt.pipeline.agents import load_agent
        from dronekt.pipeline.train import evaluate, flight_summary

        if self.temperature != 1.0 and self.log:  # evaluate() refuses it with --deterministic
            raise ConfigError("evaluate --temperature does not go with --log, which flies the policy as collect does")
        if self.seed_base != SEED_BASE["eval"] and self.log:
            raise ConfigError("evaluate --seed-base does not go with --log, which flies the evaluation range as "
                              "collect does")
        model, meta = load_agent(self.checkpoint, self.task, device=self.device)
        if self.log:  # the same flights, logged as a dataset
            from dronekt.pipeline.collect import collect

            m = collect(self.checkpoint, self.log, episodes=self.episodes, deterministic=self.deterministic,
                        workers=1, kind="eval")
            result = {**flight_summary(m["episodes"], self.deterministic), "log": self.log}
        else:
            result = evaluate(model, meta, self.episodes, self.deterministic, seed_base=self.seed_base,
                              temperature=self.temperature)
        if self.json:
            print(json.dumps(result))
        else:
            print(f"{meta['task']}: success rate {result['success_rate']:.1%} over {self.episodes} episodes, "
                  f"mean return {result['mean_return']:.2f}, mean length {result['mean_length']:.1f}"
                  + (f"; outcomes {result['outcomes']}" if "outcomes" in result else ""))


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
        from dronekt.pipeline.collect import collect

        m = collect(self.source, self.out, self.settings, workers=self.workers, resume=self.resume,
                    env_cfg=env_config(self.config) if self.config else None,
                    progress=_bar(self.progress, sys.stderr), actor=self.actor, ray=self.ray)
        print(f"{self.out}: {m['counts']['episodes']} episodes, {m['counts']['steps']} steps, success rate "
              f"{m['success_rate']:.1%}, {m['bytes'] / 1e6:.1f} MB, {m['collect_seconds']:.1f} s")


def _info(ds) -> list[str]:
    m, lengths, damaged = ds.manifest, [e.length for e in ds.episodes], ds.size_problems()
    state = ("complete" if m.get("complete") else "INCOMPLETE") + (
        f", DAMAGED: {'; '.join(damaged)}" if damaged else "; shard sizes match (checksums: `dataset validate`)")
    lines = [f"dataset {ds.root} (format {m['format_version']}, {m.get('kind', 'collect')}, {state})",
             f"  episodes {len(ds.episodes)}, steps {len(ds)}, shards {len(ds.shards)}, "
             f"{m.get('bytes', 0) / 1e6:.1f} MB, success rate "
             + ("-" if m.get("success_rate") is None else f"{m['success_rate']:.1%}")]
    if lengths:
        lines.append(f"  episode length mean {sum(lengths) / len(lengths):.1f}, min {min(lengths)}, max {max(lengths)}")
    if m.get("actor"):
        beta = (m.get("collect_config") or {}).get("beta", 0.0)
        mixed = sum(e.get("source_steps", 0) for e in m["episodes"])
        lines.append(f"  flown by {m['actor']['path']} ({m['actor']['task']})" + (
            f" and, each step with the chance {beta}, the source: {mixed} of the steps" if beta else ""))
    return lines + [
        f"  views {', '.join(ds.views)} ({ds.env_config.image_size}x{ds.env_config.image_size}); "
        f"source_obs {m.get('source_obs_dim')}; actions {m.get('action_names')}",
        f"  source {m['source']['path']} ({m['source']['task']}, sha256 {m['source']['sha256'][:12]})",
        f"  collected in {m.get('collect_seconds') or float('nan'):.1f} s at code {m.get('code_revision')}",
        f"  env config {m['env_config']}"]


def _gap(ds, frame_stack: int | None) -> list[str]:
    import numpy as np

    from dronekt.pipeline.views import imitation_gap, target_in_view

    k = ds.env_config.frame_stack if frame_stack is None else check_count("frame_stack", frame_stack)
    f = ds.load()
    g = imitation_gap(target_in_view(f.rgb), f.episode, k)
    outcomes = np.array([e.outcome for e in sorted(ds.episodes, key=lambda e: e.index)])  # load()'s order
    failures = [(o, int((outcomes == o).sum()), int((~g["episode_shown"][outcomes == o]).sum()))
                for o in sorted(set(outcomes) - {"success"})]
    hidden = g["hidden"] or float("nan")
    return [f"imitation gap of {ds.root} ({g['steps']} steps, {g['episodes']} episodes, {k} frames per observation)",
            f"  the target shows in the step's frame {g['shown']:.1%}, in the agent's {k} frames "
            f"{g['shown_in_stack']:.1%}, at this step or an earlier one of the episode {g['seen_so_far']:.1%}",
            f"  hidden from the agent (the source still turns towards it): {g['hidden']:.1%} of the steps; of those, "
            f"{g['hidden_seen_before'] / hidden:.1%} after it showed (a memory could know where it is), "
            f"{g['hidden_before_first_sight'] / hidden:.1%} before it first showed",
            f"  episodes in which it never shows: {g['episodes_never_shown']:.1%}"] + [
            f"  {outcome or 'unrecorded'} episodes: {n}, of which {lost} never show the target"
            for outcome, n, lost in failures]


@dataclass(frozen=True)
class DatasetCmd:
    """Inspect, check or export a dataset, or measure its imitation gap (gap: how many of its steps
    hide the target from the target agent, and how many of those a memory could recover)."""

    action: Pos[Literal["info", "validate", "export", "gap"]]
    path: Pos[str]
    """dataset folder"""
    out: Pos[str | None] = None
    """export: the .npz to write"""
    frame_stack: int | None = None
    """gap: the frames the target agent sees at each step (default: the dataset's env config's)"""

    def run(self) -> None:
        from dronekt.pipeline.dataset import Dataset, export_npz

        ds = Dataset(self.path)
        if self.action == "info":
            print("\n".join(_info(ds)))
        elif self.action == "gap":
            print("\n".join(_gap(ds, self.frame_stack)))
        elif self.action == "validate":
            for line in ds.validate():
                print(f"  {line}")
            print(f"{ds.root}: valid ({len(ds.episodes)} episodes, {len(ds)} steps)")
        else:
            if not self.out:
                raise ConfigError("dataset export needs an output path: dronekt dataset export DIR OUT.npz")
            for key, (shape, dtype) in export_npz(ds, self.out).items():
                print(f"  {key}: {shape} {dtype}")
            print(f"wrote {self.out}")


@dataclass(frozen=True)
class Pretrain:
    """Phase 2: supervised pre-training of the target agent."""

    dataset: tuple[str, ...]
    """dataset folder(s) of one world: a collection and its relabel (DAgger) rounds train together"""
    sensor: Sensor
    """the target agent's camera: its observation of each logged state (depth, rgbd or rgb)"""
    settings: Flat[PretrainConfig] = PretrainConfig()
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
    """take round 0 from this finished `dronekt pretrain` run (same dataset and seed) instead of fitting it: the
    rounds (or, with none, --temperature) go on from its weights; its seconds count"""
    workers: int = WORKERS
    """processes flying each relabel round"""
    overwrite: bool = False
    """replace the run already in --out"""
    resume: bool = False
    """continue the killed run in --out from its last epoch's checkpoint, keeping its finished rounds"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.pretrain import pretrain

        out = self.out or f"runs/pretrain/{self.sensor}-{self.settings.arch}-s{self.seed}"
        s = pretrain(list(self.dataset), self.sensor, out, self.settings, seed=self.seed,
                     env_cfg=env_config(self.config) if self.config else None, frame_stack=self.frame_stack,
                     init=self.init, round0=self.round0, workers=self.workers,
                     progress=_bar(self.progress, sys.stderr), overwrite=self.overwrite, resume=self.resume)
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
    critic_warmup: int = 0
    """freeze the actor for the first N iterations while the critic learns (0: the paper's)"""
    distill: float = 0.0
    """weight of the KL to the source's actions inside PPO's loss at the first update (0: the paper's)"""
    distill_iterations: int = 10
    """updates over which the distillation weight falls linearly to 0"""
    distill_gap_weight: float = 1.0
    """weight in the distillation term of the states whose frames never show the target (0: left out)"""
    anneal: int = 0
    """take a policy pre-trained at temperature T < 1 back to 1 over the first N iterations (0: it stays sharp)"""
    actor_ramp: int = 0
    """damp the actor's first N updates after the warm-up to 1/(N+1), 2/(N+1), ... of their step (0: none)"""
    source_critic: bool = False
    """PPO's advantages from a critic on the source's view (distance and bearing to the target), started from
    the source's value network (False: the paper's camera critic)"""
    device: str = "auto"
    """auto (a CUDA GPU for the CNNs where there is one, else the CPU), cpu or cuda[:N]"""
    overwrite: bool = False
    """replace the run already in --out (its folder is cleared first); without it, it is refused"""
    resume: bool = False
    """continue the killed run in --out from its last checkpoint"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.finetune import finetune

        out = self.out or f"runs/finetune/{Path(self.pretrained).name}"
        s = finetune(self.pretrained, self.seed, out, self.ppo, sensor=self.sensor, progress_bar=_bar(self.progress),
                     device=self.device, overwrite=self.overwrite, critic_warmup=self.critic_warmup,
                     distill=self.distill, distill_iterations=self.distill_iterations,
                     distill_gap_weight=self.distill_gap_weight, anneal=self.anneal,
                     actor_ramp=self.actor_ramp, source_critic=self.source_critic, resume=self.resume).summary
        print(f"{s['task']}: {'converged' if s['converged'] else 'NOT converged'}; "
              f"phase 1 {s['collect_seconds']:.0f} s ({s['dataset_steps']} steps), phase 2 {s['pretrain_seconds']:.0f} "
              f"s ({s['pretrain_epochs']} epochs), phase 3 {s['finetune_seconds']:.0f} s ({s['finetune_timesteps']} "
              f"steps); total {s['total_seconds']:.0f} s, {s['total_timesteps']} env steps -> {out}")


def _wrote(r: dict) -> None:
    print(f"wrote {r['file']}: episodes {r['episodes']}, {r['steps']} steps, {r['bytes'] / 1e6:.1f} MB; "
          f"open it with `rerun {r['file']}`")


@dataclass(frozen=True)
class VizEpisode:
    """A Rerun recording (.rrd) of logged episodes of a dataset: the world, the drone, its camera and its labels."""

    dataset: Pos[str]
    """the dataset folder"""
    out: str
    """the .rrd to write"""
    episode: tuple[int, ...] = (0,)
    """the dataset's episode indices, recorded one after another"""
    recording_id: str | None = None
    """the Rerun recording id (default: a new UUID per file; one id merges files opened together)"""

    def run(self) -> None:
        from dronekt.viz.rerun_viz import record_episodes

        _wrote(record_episodes(self.dataset, list(self.episode), self.out, recording_id=self.recording_id))


@dataclass(frozen=True)
class VizRollout:
    """Fly a checkpoint on fresh evaluation worlds and record its episodes (.rrd)."""

    checkpoint: Pos[str]
    """a run folder or model.zip"""
    out: str
    """the .rrd to write"""
    episodes: int = 3
    """episodes to fly (one recording, in sequence)"""
    deterministic: bool = False
    """argmax actions instead of sampling"""
    recording_id: str | None = None
    """the Rerun recording id (default: a new UUID per file)"""

    def run(self) -> None:
        from dronekt.viz.rerun_viz import record_rollouts

        _wrote(record_rollouts(self.checkpoint, self.episodes, self.out, deterministic=self.deterministic,
                               recording_id=self.recording_id))


@dataclass(frozen=True)
class VizCurves:
    """Success rate per PPO iteration of train or finetune runs (.png): each iteration, its EMA, the rule met."""

    runs: Pos[tuple[str, ...]]
    """run folders of train or finetune"""
    out: str
    """the .png to write"""
    title: str = ""
    """the figure's title"""

    def run(self) -> None:
        from dronekt.viz.curves import plot_curves

        if not self.runs:
            raise ConfigError("viz curves takes one or more run folders of train or finetune")
        plot_curves(list(self.runs), self.out, title=self.title)
        print(f"wrote {self.out} ({len(self.runs)} runs)")


@dataclass(frozen=True)
class VizWorld:
    """A picture of a world (.png): a top view of one layout and the four views of one moment."""

    out: str
    """the .png to write"""
    world: Pos[PresetName] = "default"
    """the env preset"""

    def run(self) -> None:
        from dronekt.viz.world_figure import world_figure

        world_figure(self.out, config=self.world)
        print(f"wrote {self.out}")


# `dronekt viz episode|rollout|curves|world`: a subcommand each, with its own --help.
Viz = Union[  # noqa: UP007 (tyro reads a Union of annotated dataclasses as subcommands)
    Annotated[VizEpisode, tyro.conf.subcommand("episode", prefix_name=False)],
    Annotated[VizRollout, tyro.conf.subcommand("rollout", prefix_name=False)],
    Annotated[VizCurves, tyro.conf.subcommand("curves", prefix_name=False)],
    Annotated[VizWorld, tyro.conf.subcommand("world", prefix_name=False)],
]


@dataclass(frozen=True)
class Repeat:
    """A train, pretrain or finetune run again with the settings of its config.json; a dataset's collection
    again, from its manifest."""

    run_dir: Pos[str]
    """the run folder (or dataset folder) to repeat"""
    out: str
    """the new run folder"""
    overwrite: bool = False
    """replace what is already in --out"""
    progress: bool = True
    """a progress bar (on a terminal only)"""

    def run(self) -> None:
        from dronekt.pipeline.repeat import repeat

        s = repeat(self.run_dir, self.out, overwrite=self.overwrite, progress=_bar(self.progress))
        if "counts" in s:  # a dataset's manifest
            print(f"collected {self.run_dir} again: {s['counts']['episodes']} episodes, {s['counts']['steps']} "
                  f"steps, {s['collect_seconds']:.0f} s -> {self.out}")
            return
        steps = s.get("total_timesteps", s.get("timesteps", s.get("samples")))
        print(f"reran {self.run_dir} ({s.get('phase', 'train')}, {s['task']}): {steps} steps, "
              f"{s['wall_seconds']:.0f} s -> {self.out}")


@dataclass(frozen=True)
class Benchmark:
    """The paper's experiment grid (resumable) and its report."""

    action: Pos[Literal["run", "status", "report", "trade"]]
    """run: the grid's missing runs; status: how far each run got; report: reports/REPORT.md; trade: the Phase 2
    trade figure (--out PNG) and table from the cells of `run --phase2-epochs N --results RESULTS/eN`"""
    seeds: int = 3
    """N seeds of each cell, from --first-seed"""
    first_seed: int = 0
    """the first seed (3 with --seeds 3: seeds 3, 4, 5)"""
    tasks: tuple[Task, ...] = BASELINE_TASKS
    """the grid's tasks (navigation: its baseline only; a search task: its baseline and transfer cells)"""
    methods: tuple[Literal[METHODS], ...] = PAPER_METHODS  # type: ignore[valid-type]
    """this part of the grid (baselines do not depend on the transfer method; dagger goes beyond the paper)"""
    config: PresetName = "default"
    """the world and its PPO settings"""
    max_steps: int | None = None
    """step budget per PPO run (default: the preset's)"""
    episodes: int = CollectConfig.episodes
    """Phase 1 episodes per dataset"""
    workers: int = WORKERS
    """Phase 1 workers"""
    runs: str = "runs/benchmark"
    """where run folders go (not committed)"""
    results: str = "reports/results"
    """one JSON per finished run (committed)"""
    ray: str | None = None
    """each run as a Ray task: local (a Ray instance started for this command), auto or HOST:PORT (a cluster;
    --runs on storage every node mounts)"""
    source: str | None = None
    """run: a navigation run folder as the source agent instead of the grid's own (runs/source/navigation-s0)"""
    phase2_epochs: int | None = None
    """run: dagger's Phase 2 budget in epochs instead of its own (the trade study; give it its own --results)"""
    out: str = "reports/REPORT.md"
    """report: the Markdown file to write; trade: the figure (a .png, default docs/phase2-budget.png)"""

    def run(self) -> None:
        if self.action == "run":
            from dronekt.pipeline.benchmark import run_grid

            run_grid(self.seeds, self.tasks, runs=self.runs, results=self.results, config=self.config,
                     max_steps=self.max_steps, episodes=self.episodes, workers=self.workers, methods=self.methods,
                     ray=self.ray, source=self.source, first_seed=self.first_seed,
                     phase2_epochs=self.phase2_epochs, log=lambda line: print(line, flush=True))
        elif self.action == "status":
            from dronekt.pipeline.benchmark import grid_status

            print("\n".join(grid_status(self.seeds, self.tasks, self.methods, self.runs, self.results,
                                         self.first_seed)))
        elif self.action == "trade":
            from dronekt.viz.report import budget_figure

            out = self.out if self.out.endswith(".png") else "docs/phase2-budget.png"
            print("\n".join(budget_figure(self.results, out)))
            print(f"wrote {out}")
        else:
            from dronekt.viz.report import build_report

            print(f"wrote {build_report(self.results, self.out)}")


@dataclass(frozen=True)
class Speed:
    """Print speed figures."""

    what: Pos[Literal["env", "collect", "pretrain", "ppo", "viz"]]
    source: str = "runs/source/navigation-default-s0"
    """collect: the source run (make source's)"""
    dataset: str = "datasets/navigation-default-s0"
    """pretrain, viz: the dataset (make collect's)"""
    arch: tuple[Arch, ...] = ()
    """pretrain: the networks timed (default: every one)"""
    batches: int = 20
    """pretrain: timed training steps per network and side"""
    episodes: int = 20
    """collect: episodes per measurement"""
    ray: str | None = None
    """collect: the same episodes as Ray tasks too (local, or a cluster's address)"""
    task: Task = "search-rgb"
    """ppo: the task whose update is timed"""
    config: PresetName = "default"
    """env, ppo: the world preset"""
    steps: int = 2000
    """env: steps per measurement"""
    json: bool = False
    """print one JSON object"""

    def run(self) -> None:
        from dronekt.pipeline import speed

        if self.what == "env":
            results = speed.bench_env(self.config, self.steps)
        elif self.what == "collect":
            results = speed.bench_collect(self.source, self.episodes, ray=self.ray)
        elif self.what == "pretrain":
            results = speed.bench_pretrain(self.dataset, batches=self.batches, archs=self.arch or None)
        elif self.what == "ppo":
            results = speed.bench_ppo(self.task, self.config)
        else:
            results = speed.bench_viz(self.dataset)
        speed.print_table(results, self.json)


COMMANDS = {"train": Train, "evaluate": Evaluate, "collect": Collect, "dataset": DatasetCmd, "pretrain": Pretrain,
            "finetune": Finetune, "viz": Viz, "repeat": Repeat, "benchmark": Benchmark, "speed": Speed}


def _preset_name(argv: list[str]) -> str:
    """The `--config NAME` of a command line, read ahead of parsing: its preset gives the defaults that
    the command's other flags change (an unknown name is left to the parser to refuse)."""
    for arg, following in zip(argv, [*argv[1:], None]):
        flag, _, value = arg.partition("=")
        if flag == "--config" and (value or following) in PRESETS:
            return value or following
    return "default"


def defaults(name: str) -> dict[str, object]:
    """Each command's defaults under preset `name`: the world, PPO's and Phase 2's settings."""
    missing = tyro.MISSING
    return {"train": Train(task=missing, env=env_config(name), ppo=ppo_config(name)),
            "finetune": Finetune(pretrained=missing, ppo=ppo_config(name, **FINETUNE_OVERRIDES)),
            "pretrain": Pretrain(dataset=missing, sensor=missing, settings=pretrain_config(name))}


def parse(argv: list[str]):
    """The command line as one of COMMANDS' dataclasses (tyro exits on bad flags, as argparse does)."""
    preset_defaults = defaults(_preset_name(argv))
    commands = [Annotated[cls, tyro.conf.subcommand(name, prefix_name=False, **(
        {"default": preset_defaults[name]} if name in preset_defaults else {}))] for name, cls in COMMANDS.items()]
    return tyro.cli(Union[tuple(commands)], args=argv, prog="dronekt", description=__doc__.split("\n")[0])  # noqa: UP007 (a Union built at run time)


FULL = (errno.EFBIG, errno.ENOSPC, errno.EDQUOT)  # a disk or a file-size limit ran out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in argv if a in COMMANDS), "dronekt")
    try:
        command = parse(argv)
        command.run()
    except SystemExit as exit_:  # --help, or a flag the parser refused (it printed why)
        return exit_.code if isinstance(exit_.code, int) else 2
    except (DronektError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as err:
        # bad input (a setting, a file, a folder that cannot be written): one clear line; anything
        # else is a bug and shows its traceback
        print(f"dronekt {name}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.errno not in FULL:
            raise
        print(f"dronekt {name}: error: {err.strerror} writing {err.filename or 'a file'}; nothing half-written is "
              "kept: free space or lift the limit, then run the command again with --resume", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # What a phase finished is on disk (shards, checkpoints); the same command with --resume goes on.
        kept = {"collect": "the shards it finished", "evaluate": "nothing (an evaluation is flown again)"}.get(
            name, "the run's last checkpoint")
        print(f"dronekt {name}: interrupted; kept: {kept}; run the same command again with --resume to go on",
              file=sys.stderr)
        return 130
    return 0


__all__ = ["COMMANDS", "defaults", "main", "parse"]

if __name__ == "__main__":
    sys.exit(main())
