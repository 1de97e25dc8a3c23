"""What a grid has done and what it is doing: each run's result, or where a run in flight is (its PPO
iteration, its Phase 2 epoch or round), read from the run folders while the grid runs."""

from __future__ import annotations

import csv
from pathlib import Path

from dronekt.pipeline.experiments.benchmark import (
    SOURCE_JOB,
    baseline_dir,
    describe,
    method_dir,
    outcome,
    plan,
    result_path,
    sensor_of,
    source_dir,
)
from dronekt.pipeline.runinfo import read_json, read_progress


def ppo_progress(run: Path) -> str:
    rows = read_progress(run / "progress.csv") if (run / "progress.csv").is_file() else []
    if not rows:
        return "started"
    last = rows[-1]
    return f"iteration {last['iteration']:.0f}, {last['timesteps']:,.0f} steps, success {last['success_rate']:.2f}"


def phase2_progress(run: Path) -> str:
    """Phase 2's epoch, or the relabel round in flight (its agent flying, or its fit's epoch)."""
    rounds = sorted(run.glob("round-*"), key=lambda r: int(r.name.split("-")[1]))
    where, metrics = ("Phase 2", run / "logs" / "metrics.csv")
    if rounds:
        where, metrics = (f"Phase 2, round {rounds[-1].name.split('-')[1]}", rounds[-1] / "logs" / "metrics.csv")
    epochs = []
    if metrics.is_file():  # Lightning's CSVLogger; rows of the learning rate alone have no epoch
        with open(metrics, newline="") as f:
            epochs = [row["epoch"] for row in csv.DictReader(f) if row.get("epoch")]
    if epochs:
        return f"{where}, epoch {int(epochs[-1]) + 1}"
    return f"{where}, its agent flying" if rounds else f"{where}, started"


def transfer_progress(runs: Path, method: str, sensor: str, seed: int) -> str | None:
    """How far a transfer cell got, from its folders: its latest phase (None: not begun)."""
    folders = method_dir(runs, method)
    fine, pre = folders / "finetune" / sensor / f"s{seed}", folders / "pretrain" / sensor / f"s{seed}"
    if fine.is_dir():
        return f"Phase 3, {ppo_progress(fine)}"
    for run in (pre, runs / "pretrain" / sensor / f"s{seed}"):  # dagger's round 0 is proposed's Phase 2
        if run.is_dir():
            return "Phase 2 done" if (run / "summary.json").is_file() else phase2_progress(run)
    manifest = runs / "datasets" / f"s{seed}" / "manifest.json"
    if manifest.is_file():
        m = read_json(manifest)
        return f"Phase 1, {m['counts']['episodes']} of {m.get('target_episodes')} episodes"
    return None


def grid_status(seeds: int, tasks: tuple[str, ...], methods: tuple[str, ...], runs: str | Path,
                results: str | Path, first_seed: int = 0) -> list[str]:
    """A line per run of the grid: its result, how far a half-finished run got (from its folders),
    or that it waits; for a grid running in the background, or killed, before resuming it."""
    runs, results, lines = Path(runs), Path(results), []
    jobs = plan(seeds, tasks, methods, first_seed)
    if any(job[0] != "baseline" for job in jobs):  # the grid's source (none where --source gave one)
        path, run = result_path(results, *SOURCE_JOB), source_dir(runs)
        if path.is_file():
            lines.append(f"done     {describe(SOURCE_JOB)}: {outcome(read_json(path))}")
        elif run.is_dir():
            lines.append(f"begun    {describe(SOURCE_JOB)}: {ppo_progress(run)}")
    for method, task, seed in jobs:
        name, path = describe((method, task, seed)), result_path(results, method, task, seed)
        if path.is_file():
            lines.append(f"done     {name}: {outcome(read_json(path))}")
            continue
        if method == "baseline":
            run = baseline_dir(runs, task, seed)
            where = ppo_progress(run) if run.is_dir() else None
        else:
            where = transfer_progress(runs, method, sensor_of(task), seed)
        lines.append(f"begun    {name}: {where}" if where else f"waiting  {name}")
    return lines
