"""The subcommands around the phases: dataset (info, validate, export, gap, clean), viz (Rerun recordings,
curves, the world), repeat (a run again from its records), benchmark (the grid, its report) and speed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dronekt.pipeline.checks import check_count
from dronekt.pipeline.cli.phases import Pos, PresetName, Task, show_bar
from dronekt.pipeline.config import WORKERS, Arch, CollectConfig
from dronekt.pipeline.errors import ConfigError
from dronekt.pipeline.experiments.benchmark import BASELINE_TASKS, METHODS, PAPER_METHODS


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

    from dronekt.pipeline.data.cache import seen_steps
    from dronekt.pipeline.sim.views import imitation_gap

    k = ds.env_config.frame_stack if frame_stack is None else check_count("frame_stack", frame_stack)
    episode, seen = seen_steps(ds)
    g = imitation_gap(seen, episode, k)
    outcomes = np.array([e.outcome for e in sorted(ds.episodes, key=lambda e: e.index)])  # episode order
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
    """Inspect, check or export a dataset, measure its imitation gap (gap: how many of its steps hide
    the target from the target agent, and how many of those a memory could recover), or remove the
    decoded copy of its shards that Phase 2 made (clean; $DRONEKT_CACHE, default ~/.cache/dronekt)."""

    action: Pos[Literal["info", "validate", "export", "gap", "clean"]]
    path: Pos[str]
    """dataset folder"""
    out: Pos[str | None] = None
    """export: the .npz to write"""
    frame_stack: int | None = None
    """gap: the frames the target agent sees at each step (default: the dataset's env config's)"""

    def run(self) -> None:
        from dronekt.pipeline.data.dataset import Dataset, export_npz

        ds = Dataset(self.path)
        if self.action == "info":
            print("\n".join(_info(ds)))
        elif self.action == "gap":
            print("\n".join(_gap(ds, self.frame_stack)))
        elif self.action == "clean":
            from dronekt.pipeline.data.cache import clean

            removed = clean(ds)
            print(f"{ds.root}: removed {len(removed)} decoded shard(s)" + "".join(f"\n  {p}" for p in removed))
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
        from dronekt.pipeline.experiments.repeat import repeat

        s = repeat(self.run_dir, self.out, overwrite=self.overwrite, progress=show_bar(self.progress))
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

    action: Pos[Literal["run", "status", "report", "trade", "heldout"]]
    """run: the grid's missing runs; status: how far each run got; report: reports/REPORT.md; trade: the Phase 2
    trade figure (--out PNG) and table from the cells of `run --phase2-epochs N --results RESULTS/eN`;
    heldout: fly every search cell's agents of --results (from --runs) on --heldout-episodes held-out worlds"""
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
    heldout_episodes: int = 300
    """heldout: episodes per agent, on the worlds from 9,000,000 on (no run evaluates there)"""

    def run(self) -> None:
        if self.action == "run":
            from dronekt.pipeline.experiments.benchmark import run_grid

            run_grid(self.seeds, self.tasks, runs=self.runs, results=self.results, config=self.config,
                     max_steps=self.max_steps, episodes=self.episodes, workers=self.workers, methods=self.methods,
                     ray=self.ray, source=self.source, first_seed=self.first_seed,
                     phase2_epochs=self.phase2_epochs, log=lambda line: print(line, flush=True))
        elif self.action == "status":
            from dronekt.pipeline.experiments.status import grid_status

            print("\n".join(grid_status(self.seeds, self.tasks, self.methods, self.runs, self.results,
                                         self.first_seed)))
        elif self.action == "heldout":
            from dronekt.pipeline.experiments.heldout import fly_heldout

            files = fly_heldout(self.results, self.runs, self.heldout_episodes, phase2_epochs=self.phase2_epochs,
                                log=lambda line: print(line, flush=True))
            print(f"{len(files)} cell(s) in {self.results}/heldout")
        elif self.action == "trade":
            from dronekt.viz.figures import budget_figure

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
    batch_size: int = 256
    """pretrain: samples per step (Phase 2's batch size)"""
    compile: bool = False
    """pretrain: the same steps with torch.compile'd networks too (a side of their own)"""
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
        from dronekt.pipeline.experiments import speed

        if self.what == "env":
            results = speed.bench_env(self.config, self.steps)
        elif self.what == "collect":
            results = speed.bench_collect(self.source, self.episodes, ray=self.ray)
        elif self.what == "pretrain":
            results = speed.bench_pretrain(self.dataset, self.batch_size, self.batches, self.arch or None,
                                           compiled=self.compile)
        elif self.what == "ppo":
            results = speed.bench_ppo(self.task, self.config)
        else:
            results = speed.bench_viz(self.dataset)
        speed.print_table(results, self.json)
