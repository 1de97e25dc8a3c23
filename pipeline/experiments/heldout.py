"""The grid's agents flown again on held-out worlds: a success rate measured on worlds that no setting
was chosen on (the evaluation worlds of every run are the same 100, SEED_BASE["eval"] on).

For each result file of a grid, its agents (PPO from scratch; a transfer cell's pre-trained agent, as
Phase 3 starts from it, and its fine-tuned one) fly `episodes` episodes on the worlds from
SEED_BASE["heldout"], with how each ended (ppo.episode_ends). One file per cell, RESULTS/heldout/,
written after each agent: a killed run goes on from the agents it has, and an agent trained again
(other weights) is flown again."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from dronekt.pipeline.checks import check_count, check_seed
from dronekt.pipeline.config import SENSORS
from dronekt.pipeline.errors import GridError
from dronekt.pipeline.experiments.benchmark import baseline_dir, method_dir, result_path, sensor_of
from dronekt.pipeline.runinfo import SEED_BASE, git_revision, machine, read_json, utc_now, weights_sha256, write_json
from dronekt.viz.results import HELDOUT, load_results


def agent_dirs(runs: Path, method: str, task: str, seed: int, phase2_epochs: int | None = None) -> dict[str, Path]:
    """A cell's agents by name, as `benchmark run` lays out their run folders."""
    if method == "baseline":
        return {"from_scratch": baseline_dir(runs, task, seed)}
    folders, sensor = method_dir(runs, method, phase2_epochs), sensor_of(task)  # the paper's: `runs` itself
    return {"pretrained": folders / "pretrain" / sensor / f"s{seed}",
            "finetuned": folders / "finetune" / sensor / f"s{seed}"}


def fly_heldout(results: str | Path, runs: str | Path, episodes: int = 300, seed_base: int = SEED_BASE["heldout"],
                phase2_epochs: int | None = None, log: Callable[[str], None] = print) -> list[Path]:
    """Fly every agent of the search cells in `results` (their run folders under `runs`) on the held-out
    worlds; the files written or kept."""
    from dronekt.pipeline.agents.checkpoints import load_agent
    from dronekt.pipeline.phases.ppo import evaluate

    check_count("heldout episodes", episodes)
    check_seed("heldout seed_base", seed_base)
    results, runs = Path(results), Path(runs)
    cells = [r for r in load_results(results) if r["task"] in SENSORS.values()]
    written = []
    for r in sorted(cells, key=lambda r: (r["seed"], r["task"], r["method"])):
        path = result_path(results / HELDOUT, r["method"], r["task"], r["seed"])  # named as the cell's file
        record = read_json(path) if path.is_file() else {}
        if record.get("episodes") != episodes or record.get("seed_base") != seed_base:
            record = {"method": r["method"], "task": r["task"], "seed": r["seed"], "episodes": episodes,
                      "seed_base": seed_base, "agents": {}}
        for name, run in agent_dirs(runs, r["method"], r["task"], r["seed"], phase2_epochs).items():
            if not (run / "model.zip").is_file():
                raise GridError(f"{run}: no model.zip for the {name} agent of {r['_file']}; give the grid's --runs")
            weights = weights_sha256(run / "model.zip")
            if record["agents"].get(name, {}).get("weights_sha256") == weights:
                continue  # flown already
            model, meta = load_agent(run)
            flown = evaluate(model, meta, episodes, seed_base=seed_base, ends=True)
            record["agents"][name] = {"run": str(run), "weights_sha256": weights,
                                      "success_rate": flown["success_rate"], "mean_return": flown["mean_return"],
                                      "ends": flown["ends"]}
            if name == "pretrained":  # the temperature its saved policy was sharpened to: Phase 3's start
                record["agents"][name]["temperature"] = read_json(run / "summary.json").get("temperature", 1.0)
            record.update(machine=machine(), git_revision=git_revision(), finished_utc=utc_now())
            path.parent.mkdir(exist_ok=True)
            write_json(path, record)
            log(f"{r['method']} {r['task']} s{r['seed']} {name}: {flown['success_rate']:.1%} of {episodes} "
                f"held-out episodes")
        written.append(path)
    return written
