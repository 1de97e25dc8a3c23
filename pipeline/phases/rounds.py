"""Relabel rounds (DAgger, Ross et al. 2011), beyond the paper: after the fit, the target agent flies,
the source labels the states it reached, and the fit goes on over all data so far."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dronekt.pipeline.agents.checkpoints import save_agent
from dronekt.pipeline.agents.policies import sharpen
from dronekt.pipeline.checks import with_changes
from dronekt.pipeline.config import (
    CollectConfig,
    PretrainConfig,
)
from dronekt.pipeline.data.collect import collect
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.data.format import collected
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.fit import ROUND_RECORD, DepthHead, RunState, fit
from dronekt.pipeline.runinfo import (
    read_json,
    write_json,
)


def fly_round(model, temperature: float, source: Path, folder: Path, episodes: int, seed: int, k: int,
              workers: int, beta: float = 0.0) -> Path:
    """Round k's dataset: the current target agent (sampling at `temperature`) flies `episodes`
    episodes on round k's relabel seeds, the source labels every state from its own view (and flies
    each step with the chance `beta`). A flight already complete in `folder` (a resumed run) is kept;
    one cut short is flown again, as RunState kept none of its seconds."""
    dataset = folder / "dataset"
    if collected(dataset):
        return dataset
    shutil.rmtree(dataset, ignore_errors=True)
    state = {name: w.clone() for name, w in model.policy.state_dict().items()}
    sharpen(model.policy, temperature)
    folder.mkdir(parents=True, exist_ok=True)
    save_agent(model, folder / "actor.zip")
    model.policy.load_state_dict(state)
    collect(source, dataset, CollectConfig(episodes, seed, round_index=k, beta=beta), workers=workers,
            actor=folder / "actor.zip")
    return dataset
def finished_round(folder: Path, policy, depth_head: DepthHead | None) -> dict[str, Any] | None:
    """The record of a round that finished before its run was killed, its best weights put into `policy`
    (and `depth_head`); None where it has not finished."""
    if not (folder / ROUND_RECORD).is_file():
        return None
    weights = torch.load(folder / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    # PretrainModule's state_dict is its policy's and its depth head's, under these names
    parts = {"policy": policy, **({"depth_head": depth_head} if depth_head is not None else {})}
    nn.ModuleDict(parts).load_state_dict(weights)
    return read_json(folder / ROUND_RECORD)


def relabel_round(k: int, model, dm: TransferDataModule, out: Path, fs: PretrainConfig, progress: bool, source,
                  seed: int, workers: int, depth_head: DepthHead | None, run: RunState
                  ) -> tuple[TransferDataModule, dict[str, Any]]:
    """Round k (DAgger): the agent flies `fs.rounds.episodes` episodes, the source labels them, and the
    fit goes on from the current weights over all data so far, with a cosine of `fs.rounds.epochs`;
    the data so far and the round's record. A round that a killed run finished is taken as it is, one
    it began goes on from its flight (if complete) and its fit's last checkpoint."""
    folder = out / f"round-{k}"
    record = finished_round(folder, model.policy, depth_head)
    run.start_round(k)
    beta = fs.rounds.beta * fs.rounds.beta_decay ** (k - 1)
    flown = Dataset(fly_round(model, fs.aids.temperature, source, folder, fs.rounds.episodes, seed, k, workers,
                             beta) if record is None else Path(record["dataset"]))
    dm = TransferDataModule([*dm.paths, flown.root], dm.sensor, batch_size=dm.batch_size, seed=seed,
                            frame_stack=dm.frame_stack, gap_weight=dm.gap_weight, gap_labels=dm.gap_labels,
                            shift=dm.shift, depth_grid=dm.depth_grid, max_memory_gb=dm.max_memory_gb)
    if record is not None:
        return dm, record
    run.save(0)
    schedule = with_changes(fs, {"aids": {"schedule_epochs": fs.rounds.epochs}}, "round")
    fitted = fit(model.policy, dm, folder, schedule, progress, depth_head, resume=True, run=run)
    mixed = {"beta": beta, "source_steps": sum(e["source_steps"] for e in flown.manifest["episodes"])} if beta else {}
    record = {"round": k, "dataset": str(flown.root), "episodes": len(flown.episodes), "steps": len(flown),
              "flight_success_rate": flown.manifest["success_rate"], **mixed,  # with rounds.beta, the mixture's
              "flight_seconds": flown.manifest["collect_seconds"], **fitted,
              "seconds": round(run.wall() - run.round_start, 3)}
    write_json(folder / ROUND_RECORD, record)
    return dm, record
