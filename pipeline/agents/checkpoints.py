"""The agents: a checkpoint's zip and card, loading it for a task and a device, and the run folders
that name one (a Phase 2 run). Every phase and the data layer load agents through here;
nothing here trains one."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from stable_baselines3 import PPO

from dronekt.pipeline.config import TASKS, env_config, recorded_world
from dronekt.pipeline.errors import ConfigError, RunError
from dronekt.pipeline.runinfo import Card, card_path, read_json, write_json
from dronekt.pipeline.sim.env import check_task
from dronekt.pipeline.sim.views import observation_space


def resolve_device(device: str, task: str) -> str:
    """"auto": CUDA for the target-search CNNs where a GPU is present, else the CPU. The navigation
    MLP stays on the CPU, where SB3 itself says an MLP policy runs best."""
    if device == "auto":
        return "cuda" if task != "navigation" and torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r}: no CUDA GPU on this machine (use auto or cpu)")
    if not (device == "cpu" or device.startswith("cuda")):
        raise ConfigError(f"device {device!r}: choose auto, cpu or cuda[:N]")
    return device


def save_agent(model: PPO, zip_path: str | Path) -> None:
    """The SB3 zip and, beside it, its card (runinfo.Card) from what the model records of itself."""
    model.save(zip_path)
    m = model.dronekt
    card = Card(task=m["task"], view=m["view"], arch=m["arch"], share_features=bool(m.get("share_features")),
                env_config=m["env_config"], trained_from=m.get("trained_from"))
    write_json(card_path(zip_path), dataclasses.asdict(card))


def model_path(path: str | Path) -> Path:
    """A run folder or a model.zip -> the model.zip, with a clear error if there is none."""
    path = Path(path)
    zip_path = path / "model.zip" if path.is_dir() else path
    if not zip_path.is_file():
        raise FileNotFoundError(f"{zip_path}: no such checkpoint (give a run folder with model.zip or a .zip)")
    return zip_path


def load_agent(path: str | Path, task: str | None = None, device: str = "cpu") -> tuple[PPO, dict[str, Any]]:
    """Load a checkpoint and its description; refuse one whose observation space is not the task's.
    It loads on the CPU (a zip saved on a GPU too) and then moves to `device` ("auto": see resolve_device)."""
    zip_path = model_path(path)
    try:
        model = PPO.load(zip_path, device="cpu")
    except Exception as err:  # a zip that is not an SB3 model: say which file
        raise RunError(f"{zip_path}: not a readable SB3 PPO checkpoint ({err})") from err
    meta = getattr(model, "dronekt", None)
    card = card_path(zip_path)
    if card.is_file():  # the card beside the zip; older zips carry the same inside (model.dronekt)
        meta = {**(meta or {}), **dataclasses.asdict(Card.read(card))}
        model.dronekt = meta
    elif meta is None:
        run_cfg = zip_path.parent / "config.json"
        if not run_cfg.is_file():
            raise RunError(f"{zip_path}: not a dronekt checkpoint (no task recorded, no config.json beside it)")
        cfg = read_json(run_cfg)
        meta = {"task": cfg["task"], "view": TASKS[cfg["task"]], "arch": cfg.get("arch"), "env_config": cfg["env"]}
        model.dronekt = meta  # callers (Phase 1, fine-tuning) read the description from the model
    # The world it was trained in, read strictly: callers fly and train in it (Phase 1, fine-tuning).
    meta = {**meta, "env_config": recorded_world(meta.get("env_config"), str(card if card.is_file() else zip_path))
            .to_dict()}
    model.dronekt = meta
    if task is not None:
        check_task(task)
        expected = observation_space(TASKS[task], env_config(meta["env_config"])).shape
        got = model.observation_space.shape
        if got not in (expected, expected[-1:] + expected[:-1]):  # SB3 keeps images channels-first
            raise RunError(f"{zip_path}: a {meta['task']} checkpoint with observations {got}; "
                             f"task {task} needs {expected}")
        if meta["task"] != task:
            raise RunError(f"{zip_path}: a checkpoint of task {meta['task']}, not {task}")
    device = resolve_device(device, meta["task"])
    if device != "cpu":
        model.policy.to(device)
        model.device = torch.device(device)
    return model, meta


def pretrained_run(path: str | Path, sensor: str | None = None) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(model, meta, pre-training summary) of a Phase 2 run folder; refuses any other kind of run."""
    path = Path(path)
    summary_path = path / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"{summary_path}: no such file (give a `dronekt pretrain` run folder)")
    summary = read_json(summary_path)
    if summary.get("phase") != "pretrain":
        raise RunError(f"{path}: not a pre-training run (its summary says task {summary.get('task')!r}, "
                         f"phase {summary.get('phase')!r}); fine-tuning starts from `dronekt pretrain` output")
    if sensor is not None and summary["sensor"] != sensor:
        raise RunError(f"{path}: pre-trained for sensor {summary['sensor']!r} (task {summary['task']}), "
                         f"not {sensor!r}")
    model, meta = load_agent(path, task=summary["task"])
    return model, meta, summary
