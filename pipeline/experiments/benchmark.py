"""The paper's experiment grid, resumable: one result file per finished run under reports/results/.

Cells: PPO from scratch (baseline) for navigation and the three target-search sensors
(Table 1), and the proposed method for the three sensors (Tables 2-6): the source is navigation,
seed 0, trained on past the rule (config.SOURCE_SUCCESS_THRESHOLD); each seed collects one dataset
that serves all three sensors; each (sensor, seed) pre-trains and fine-tunes. A finished run leaves its result
file and is skipped on a re-run; a run interrupted half-way is deleted and redone; a finished
run folder (or phase) is reused only if its config.json has the settings the grid asks for.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from dronekt.pipeline.checks import check_count, merged
from dronekt.pipeline.config import (
    FINETUNE_OVERRIDES,
    SENSORS,
    SOURCE_SUCCESS_THRESHOLD,
    TASKS,
    WORKERS,
    CollectConfig,
    PretrainConfig,
    env_config,
    ppo_config,
    preset,
    pretrain_config,
)
from dronekt.pipeline.errors import ConfigError, GridError
from dronekt.pipeline.experiments.records import check_settings, curve_of, finished_utc, revision_of, world_of
from dronekt.pipeline.methods import METHODS as TRANSFER_METHODS
from dronekt.pipeline.runinfo import CHECKPOINT, read_json, same_agent, weights_sha256, write_json

BASELINE_TASKS = tuple(TASKS)
METHODS = ("baseline", *TRANSFER_METHODS)  # the grid's: PPO from scratch, then each transfer method
PAPER_METHODS = ("baseline", "proposed")  # the grid by default: "dagger" goes beyond the paper
RESULTS = Path("reports/results")


_SENSOR_OF = {task: sensor for sensor, task in SENSORS.items()}


def sensor_of(task: str) -> str:
    """The target's sensor of a search task ("search-rgbd": "rgbd"), the inverse of config.SENSORS."""
    return _SENSOR_OF[task]


def result_path(results: Path, method: str, task: str, seed: int) -> Path:
    return results / f"{method}-{task}-s{seed}.json"


def _fresh(path: Path, resumable: bool = False) -> Path:
    """A run folder without a summary is a half-finished run: a PPO or Phase 2 run (`resumable`) with
    a checkpoint goes on from it, anything else starts again from nothing."""
    if path.exists() and not (path / "summary.json").exists():
        if not (resumable and (path / CHECKPOINT / "state.json").exists()):
            shutil.rmtree(path)
    return path


# The Phase 2 settings a finished pre-training folder must share to be reused: PretrainConfig's but
# the accelerator and the memory budget (the machine's; the same fit) and the evaluation's episodes (not
# recorded before 163cf77).
CHECKED = tuple(k for k in PretrainConfig().to_dict() if k not in ("accelerator", "max_memory_gb", "eval_episodes"))


def pretrain_settings(config: str, method: str, sensor: str, phase2_epochs: int | None = None) -> PretrainConfig:
    """A method's Phase 2 settings under a preset: dagger's for the sensor (its fit's budget of epochs
    `phase2_epochs` where given: the cosine schedule's length), then the preset's (tiny keeps its rounds tiny).
    The paper's `proposed` keeps its own rule whatever `phase2_epochs` says."""
    if method == "proposed":
        return pretrain_config(config)
    changes = TRANSFER_METHODS[method].pretrain_changes(sensor)
    if phase2_epochs is not None:
        changes = merged(changes, {"aids": {"schedule_epochs": phase2_epochs}})
    return pretrain_config(config, **changes)


# Phase 2's settings (as config.json names them) that only relabel rounds (and the saved policy's temperature) use.
ROUND_ONLY = ("temperature", "rounds", "round_episodes", "round_epochs", "round_beta", "round_beta_decay",
              "gap_weight")


def shares_round0(config: str, method: str, sensor: str, phase2_epochs: int | None = None) -> bool:
    """Whether a method's round 0 is the paper's Phase 2 fit (the proposed cell's, fitted once and counted
    in both): its settings differ from the paper's in ROUND_ONLY alone."""
    ours = pretrain_settings(config, method, sensor, phase2_epochs)
    paper = pretrain_settings(config, "proposed", sensor)
    ours, paper = ours.to_dict(), paper.to_dict()
    return all(ours[k] == paper[k] for k in CHECKED if k not in ROUND_ONLY)


def check_source(dataset: Path, source: Path) -> str:
    """The source agent's weights' sha256, if the dataset was collected with it: a dataset of a source
    agent since trained again into other weights would mix two sources in one table (trained again
    with the same seed and code, it is the same agent)."""
    from dronekt.pipeline.agents.checkpoints import model_path

    zip_path, recorded = model_path(source), read_json(dataset / "manifest.json")["source"]
    if not same_agent(zip_path, recorded):
        raise GridError(f"{dataset}: collected with another source agent (sha256 {recorded['sha256'][:12]}) than "
                         f"{source}; move the dataset away to collect it again with this source")
    return recorded.get("weights_sha256") or weights_sha256(zip_path)  # same_agent compared them already


def check_one_source(results: Path, weights: str, source: Path) -> None:
    """A grid's transfer cells all learn from one source agent. The same seed and code train the same
    agent on one kind of CPU, not across kinds (their floating point differs), so a grid resumed on
    another machine could otherwise mix two teachers in one table."""
    other = sorted(p.name for p in results.glob("*.json")
                   if read_json(p).get("source_weights_sha256") not in (None, weights))
    if other:
        listed = ", ".join(other[:3]) + ", ..." * (len(other) > 3)
        raise GridError(f"{results}: {len(other)} finished cell(s) ({listed}) learned from another source agent "
                        f"than {source} (weights sha256 {weights[:12]}); pass that agent's run folder as "
                        "--source, or move those files to an archive folder")


def run_baseline(task: str, seed: int, runs: Path, results: Path, config: str, max_steps: int | None) -> dict:
    from dronekt.pipeline.phases.ppo import train

    out = _fresh(baseline_dir(runs, task, seed), resumable=True)
    env, ppo = env_config(config), ppo_config(config, max_steps=max_steps)
    if (out / "summary.json").exists():
        check_settings(out, {"task": task, "seed": seed, "env": env.to_dict(), "ppo": ppo.to_dict()})
        s = read_json(out / "summary.json")
    else:
        s = train(task, seed, out, env, ppo, resume=True).summary
    result = {"task": task, "method": "baseline", "seed": seed, "converged": s["converged"],
              "timesteps": s["timesteps"], "wall_seconds": s["wall_seconds"], "cpu_seconds": s.get("cpu_seconds"),
              "iterations": s["iterations"], "resumed": s.get("resumed", []),
              "config": config, "env": world_of(out), "curve": curve_of(out), "cpu_steal": s.get("cpu_steal"),
              "machine": s["machine"], "git_revision": revision_of(out), "finished_utc": finished_utc(out)}
    write_json(result_path(results, "baseline", task, seed), result)
    return result


def pretrain_cell(folders: Path, method: str, dataset: Path, sensor: str, seed: int, config: str, workers: int,
                  phase2_epochs: int | None = None, **extra: Any) -> Path:
    """A method's Phase 2 folder for (sensor, seed): reused if finished under the same settings."""
    from dronekt.pipeline.phases.pretrain import pretrain

    pre = _fresh(folders / "pretrain" / sensor / f"s{seed}", resumable=True)
    settings = pretrain_settings(config, method, sensor, phase2_epochs)
    if (pre / "summary.json").exists():
        recorded = settings.to_dict()
        check_settings(pre, {"sensor": sensor, "seed": seed, "init": None,
                             **{k: recorded[k] for k in CHECKED}, **extra})
    else:
        pretrain(dataset, sensor, pre, settings, seed=seed, workers=workers, resume=True, **extra)
    return pre


def baseline_dir(runs: Path, task: str, seed: int) -> Path:
    return runs / "baseline" / task / f"s{seed}"


def method_dir(runs: Path, method: str, phase2_epochs: int | None = None) -> Path:
    """Where a transfer method's Phase 2 and 3 folders go: the paper's in `runs`, ours beside it (a
    Phase 2 budget of dagger's other than its own in a folder of that budget: runs/dagger/e5)."""
    if method == "proposed":
        return runs
    return runs / method if phase2_epochs is None else runs / method / f"e{phase2_epochs}"


def source_dir(runs: Path, source: str | Path | None = None) -> Path:
    """The grid's source agent: `source`, a navigation run trained apart, else the grid's own."""
    return Path(source) if source is not None else runs / "source" / "navigation-s0"


def train_source(runs: Path, results: Path, config: str, max_steps: int | None) -> dict:
    """The grid's source agent: navigation, seed 0, PPO until SOURCE_SUCCESS_THRESHOLD holds for the
    rule's iterations (or max_steps). Its result file says what it cost; no transfer total counts it,
    as in the paper: the old task's agent is trained once, for every target."""
    from dronekt.pipeline.agents.checkpoints import model_path
    from dronekt.pipeline.phases.ppo import train

    out = _fresh(source_dir(runs), resumable=True)
    env = env_config(config)
    ppo = ppo_config(config, max_steps=max_steps, success_threshold=SOURCE_SUCCESS_THRESHOLD)
    if (out / "summary.json").exists():  # max_steps only bounds it: a source that met its rule is reused under any
        check_settings(out, {"task": "navigation", "seed": 0, "env": env.to_dict(),
                             "ppo": {k: v for k, v in ppo.to_dict().items() if k != "max_steps"}})
        s = read_json(out / "summary.json")
    else:
        s = train("navigation", 0, out, env, ppo, resume=True).summary
    result = {"task": "navigation", "method": "source", "seed": 0, "converged": s["converged"],
              "success_threshold": SOURCE_SUCCESS_THRESHOLD, "weights_sha256": weights_sha256(model_path(out)),
              "timesteps": s["timesteps"],
              "wall_seconds": s["wall_seconds"], "cpu_seconds": s.get("cpu_seconds"), "iterations": s["iterations"],
              "resumed": s.get("resumed", []), "config": config, "env": world_of(out), "curve": curve_of(out),
              "machine": s["machine"], "git_revision": revision_of(out), "finished_utc": finished_utc(out)}
    path = result_path(results, "source", "navigation", 0)
    recorded = read_json(path).get("weights_sha256") if path.exists() else None
    if recorded not in (None, result["weights_sha256"]):  # the folder's cells learned from the recorded one
        raise GridError(f"{path}: the source trained again into other weights (sha256 {result['weights_sha256'][:12]} "
                        f"against the recorded {recorded[:12]}; the same seed gives the same agent on one kind of CPU "
                        f"only): results go on in another folder, or pass the recorded agent with --source")
    write_json(path, result)
    return result


def check_source_run(source: str | Path) -> None:
    """A source given to the grid is a finished navigation run, before any run starts."""
    summary = Path(source) / "summary.json"
    if not summary.is_file():
        raise GridError(f"{summary}: no such file; --source takes a finished `dronekt train --task navigation` "
                        "run folder")
    task = read_json(summary).get("task")
    if task != "navigation":
        raise GridError(f"{source}: a run of task {task!r}; the source agent is a navigation run")


def dataset_cell(seed: int, runs: Path, results: Path, config: str, max_steps: int | None, episodes: int,
                 workers: int, source: str | None = None) -> Path:
    """Seed's dataset, flown by the source (the grid's, trained first if it is not, or `source`),
    serving all three sensors."""
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.data.format import collected

    if source is None and not (source_dir(runs) / "summary.json").exists():  # a dataset job run alone
        train_source(runs, results, config, max_steps)
    source = source_dir(runs, source)
    dataset = runs / "datasets" / f"s{seed}"
    if not collected(dataset):
        collect(source, dataset, CollectConfig(episodes, seed), workers=workers, resume=dataset.exists())
    return dataset


def run_transfer(method: str, sensor: str, seed: int, runs: Path, results: Path, config: str,
                 max_steps: int | None, episodes: int, workers: int, source: str | None = None,
                 phase2_epochs: int | None = None) -> dict:
    """One cell of a transfer method: "proposed" (the paper's three phases) or "dagger" (the same
    dataset, then Phase 2's relabel rounds and Phase 3's aids: methods.DAGGER), each in its
    own run folders. `phase2_epochs`: dagger's Phase 2 budget, where it is not the method's own."""
    if method != "dagger":
        phase2_epochs = None
    from dronekt.pipeline.phases.finetune import finetune

    dataset = dataset_cell(seed, runs, results, config, max_steps, episodes, workers, source)
    source = source_dir(runs, source)
    source_weights = check_source(dataset, source)
    check_one_source(results, source_weights, source)
    folders = method_dir(runs, method, phase2_epochs)
    # dagger's round 0: the proposed cell's Phase 2 (fitted once, its seconds counted in both), or its own fit
    paper = method == "proposed" or shares_round0(config, method, sensor, phase2_epochs)
    round0 = pretrain_cell(runs, "proposed", dataset, sensor, seed, config, workers) if paper else None
    pre = round0 if method == "proposed" else pretrain_cell(
        folders, method, dataset, sensor, seed, config, workers, phase2_epochs, round0=round0 and str(round0))
    pre_summary, pre_config = read_json(pre / "summary.json"), read_json(pre / "config.json")
    fine = _fresh(folders / "finetune" / sensor / f"s{seed}", resumable=True)
    ppo = ppo_config(config, **FINETUNE_OVERRIDES, max_steps=max_steps)
    aids = TRANSFER_METHODS[method].aids(sensor)
    if (fine / "summary.json").exists():
        check_settings(fine, {"pretrained": str(pre), "seed": seed, "ppo": ppo.to_dict(), **aids})
        s = read_json(fine / "summary.json")
    else:
        s = finetune(pre, seed, fine, ppo, **aids, resume=True).summary
    keys = ["converged", "collect_seconds", "pretrain_seconds", "finetune_seconds", "pretrain_epochs",
            "pretrain_policy_loss", "pretrain_value_loss", "pretrain_success_rate", "dataset_steps",
            "dataset_success_rate", "finetune_timesteps", "iterations"]
    cpu_keys = ["collect_cpu_seconds", "pretrain_cpu_seconds", "finetune_cpu_seconds"]  # None in older runs
    rounds = [{k: r.get(k) for k in ("round", "steps", "flight_success_rate", "epochs", "seconds")}
              for r in pre_summary.get("rounds", [])[1:]]
    result = {"task": SENSORS[sensor], "method": method, "seed": seed, **{k: s[k] for k in keys},
              "relabel_steps": pre_summary.get("relabel_steps", 0), "rounds": rounds, **aids,
              "resumed": s.get("resumed", []),
              **{k: s.get(k) for k in cpu_keys}, "timesteps": s["total_timesteps"], "wall_seconds": s["total_seconds"],
              "cpu_seconds": s.get("total_cpu_seconds"), "pretrain_best_epoch": pre_summary["best_epoch"],
              "pretrain_seconds_per_epoch": pre_summary.get("seconds_per_epoch"),
              "pretrain_lr_schedule": pre_config.get("lr_schedule", "constant"),
              "pretrain_temperature": pre_config.get("temperature", 1.0),
              "pretrain_shift": pre_config.get("shift", 0),
              "pretrain_schedule_epochs": pre_config.get("schedule_epochs"), "config": config,
              "env": world_of(fine), "curve": curve_of(fine), "cpu_steal": s.get("cpu_steal"), "machine": s["machine"],
              "git_revision": revision_of(fine), "pretrain_git_revision": revision_of(pre),
              "source_weights_sha256": source_weights, "source_run": str(source),
              "source_success_threshold": read_json(source / "config.json").get("ppo", {}).get("success_threshold"),
              "finished_utc": finished_utc(fine)}
    write_json(result_path(results, method, SENSORS[sensor], seed), result)
    return result


def plan(seeds: int, tasks: tuple[str, ...], methods: tuple[str, ...] = PAPER_METHODS,
         first_seed: int = 0) -> list[tuple[str, str, int]]:
    """(method, task, seed) for seeds first_seed .. first_seed + seeds - 1, in the order of `tasks`:
    each (task, seed)'s baseline, then its transfer cells, back to back, so that a reduction in seconds
    compares runs made on one machine at one code revision, one after the other (a pair).

    `methods` picks a part of the grid, e.g. only the baselines, which do not depend on the transfer method."""
    jobs = []
    for seed in range(first_seed, first_seed + seeds):
        for task in tasks:
            if task == "navigation":
                jobs.append(("baseline", task, seed))
            else:
                jobs += [("baseline", task, seed), ("proposed", task, seed), ("dagger", task, seed)]
    return [job for job in jobs if job[0] in methods]


Job = tuple[str, str, int]  # (method, task, seed); "dataset": Phase 1 of a seed; "source": the grid's source


def run_job(job: Job, runs: Path, results: Path, config: str, max_steps: int | None, episodes: int,
            workers: int, source: str | None = None, phase2_epochs: int | None = None) -> dict | None:
    """One job of the grid, here or on a Ray worker: its result (None for a dataset)."""
    method, task, seed = job
    if method == "baseline":
        return run_baseline(task, seed, runs, results, config, max_steps)
    if method == "source":
        return train_source(runs, results, config, max_steps)
    if method == "dataset":
        dataset_cell(seed, runs, results, config, max_steps, episodes, workers, source)
        return None
    return run_transfer(method, sensor_of(task), seed, runs, results, config, max_steps, episodes,
                        workers, source, phase2_epochs)


SOURCE_JOB: Job = ("source", "navigation", 0)  # the grid's source agent: train_source


def dependencies(jobs: list[Job], config: str, phase2_epochs: int | None = None) -> dict[Job, tuple[Job, ...]]:
    """What each job must wait for on a cluster, in an order that lists a job after what it needs:
    a seed's dataset waits for the source agent where the grid trains it (SOURCE_JOB in `jobs`), the
    transfer cells for their seed's dataset, and a dagger cell for the proposed cell whose Phase 2 is
    its round 0 (they would fit it twice at once; shares_round0)."""
    graph: dict[Job, tuple[Job, ...]] = {}
    trains_source = SOURCE_JOB in jobs
    for job in jobs:
        method, task, seed = job
        if method in ("baseline", "source"):
            graph.setdefault(job, ())
            continue
        dataset: Job = ("dataset", "datasets", seed)
        graph.setdefault(dataset, (SOURCE_JOB,) if trains_source else ())
        proposed: Job = ("proposed", task, seed)
        waits = method == "dagger" and proposed in jobs and shares_round0(config, method, sensor_of(task),
                                                                         phase2_epochs)
        graph[job] = (proposed,) if waits else (dataset,)
    return graph


def job_cpus(job: Job, config: str, workers: int) -> int:
    """The CPUs a job asks Ray for: Phase 1's workers, or PPO's environments (one process each)."""
    return workers if job[0] == "dataset" else ppo_config(config).n_envs


def run_grid(seeds: int = 3, tasks: tuple[str, ...] = BASELINE_TASKS, runs: str | Path = "runs/benchmark",
             results: str | Path = RESULTS, config: str = "default", max_steps: int | None = None,
             episodes: int = 300, workers: int = WORKERS, methods: tuple[str, ...] = PAPER_METHODS,
             ray: str | None = None, source: str | Path | None = None, first_seed: int = 0,
             phase2_epochs: int | None = None, log=print) -> list[dict[str, Any]]:
    """The grid's runs not finished yet, one after another, or with `ray` ("local", "auto" or HOST:PORT)
    as Ray tasks, as many at a time as the cluster's CPUs allow (pipeline.cluster.run_jobs).
    `source`: a navigation run folder to use as the source agent instead of the grid's own (train_source).
    `seeds` seeds from `first_seed`; `phase2_epochs`: dagger's Phase 2 budget instead of its own (the
    Phase 2 trade study: its cells in their own run folders, `results` a folder of that budget)."""
    runs, results = Path(runs), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    unknown = sorted(set(tasks) - set(BASELINE_TASKS))
    if unknown:
        raise ConfigError(f"unknown benchmark task(s) {unknown}; choose from {list(BASELINE_TASKS)}")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ConfigError(f"unknown benchmark method(s) {unknown}; choose from {list(METHODS)}")
    preset(config)  # an unknown preset fails here, before any run
    if source is not None:
        check_source_run(source)
        source = str(source)
    jobs = []
    if phase2_epochs is not None:
        check_count("benchmark phase2_epochs", phase2_epochs)
    for method, task, seed in plan(seeds, tasks, methods, first_seed):
        path = result_path(results, method, task, seed)
        if path.exists():
            log(f"skip {method} {task} seed {seed}: {path} exists")
        else:
            jobs.append((method, task, seed))
    transfers = any(job[0] != "baseline" for job in jobs)
    trained = result_path(results, *SOURCE_JOB).exists() and (source_dir(runs) / "summary.json").exists()
    if source is None and transfers and not trained:  # trained again where its run folder is gone (a new machine)
        jobs.insert(0, SOURCE_JOB)  # its result file says what the transfer's teacher cost
    settings = dict(runs=runs, results=results, config=config, max_steps=max_steps, episodes=episodes,
                    workers=workers, source=source, phase2_epochs=phase2_epochs)
    if ray is not None:
        from dronekt.pipeline.cluster import Grid, run_jobs

        graph = dependencies(jobs, config, phase2_epochs)
        return run_jobs(ray, Grid(run_job, describe, outcome, result_path), graph, settings,
                        {job: job_cpus(job, config, workers) for job in graph}, log)
    done = []
    for job in jobs:
        log(f"run  {describe(job)}")
        r = run_job(job, **settings)
        log(f"done {describe(job)}: {outcome(r)}")
        done.append(r)
    return done


def describe(job: Job) -> str:
    method, task, seed = job
    if method == "dataset":
        return f"dataset seed {seed}"
    # a method that flies relabel rounds, but not for this sensor, says so (dagger on RGB-D)
    m = TRANSFER_METHODS.get(method)
    quiet = m is not None and any(map(m.flies_rounds, SENSORS)) and not m.flies_rounds(sensor_of(task))
    return f"{method} {task} seed {seed}" + (" (no relabel round)" if quiet else "")


def outcome(result: dict | None) -> str:
    if result is None:
        return "collected"
    return f"converged={result['converged']} steps={result['timesteps']} seconds={result['wall_seconds']:.0f}"


