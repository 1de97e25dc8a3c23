"""`dronekt rerun RUN --out NEW`: the same phase again with the settings a run folder recorded.

A run's config.json holds every setting its phase resolved (the world, PPO's or Phase 2's
settings, the seed, what it started from), so it reruns the run without its command line."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from dronekt.pipeline.config import EnvConfig, PPOConfig, PretrainConfig
from dronekt.pipeline.errors import RunError
from dronekt.pipeline.runinfo import read_json


def phase_of(config: dict[str, Any], run: Path) -> str:
    phase = config.get("phase", "train" if "ppo" in config else None)  # PPO from scratch records none
    if phase not in ("train", "pretrain", "finetune"):
        raise RunError(f"{run / 'config.json'}: not the config of a train, pretrain or finetune run")
    return phase


def rerun(run: str | Path, out: str | Path, overwrite: bool = False, progress: bool = False) -> dict[str, Any]:
    """Run `run`'s phase again into `out` with its recorded settings; the new run's summary."""
    run = Path(run)
    config = read_json(run / "config.json")
    phase = phase_of(config, run)
    try:  # the call, from the config: a key missing here is the config's fault, not a bug
        if phase == "pretrain":
            from dronekt.pipeline.pretrain import pretrain

            fields = [f.name for f in dataclasses.fields(PretrainConfig)]
            settings = PretrainConfig(**{k: config[k] for k in fields if k in config})  # older runs: defaults
            call = (pretrain, (config["dataset"], config["sensor"], out, settings),
                    dict(seed=config["seed"], env_cfg=EnvConfig.from_dict(config["env"]), progress=progress,
                         **{k: config[k] for k in ("init", "round0", "frame_stack") if k in config}))
        elif phase == "finetune":
            from dronekt.pipeline.finetune import finetune

            aids = {k: config[k] for k in ("critic_warmup", "distill", "distill_iterations", "anneal") if k in config}
            call = (finetune, (config["pretrained"], config["seed"], out, PPOConfig(**config["ppo"])),
                    dict(device=config.get("device", "auto"), progress_bar=progress, **aids))
        else:
            from dronekt.pipeline.train import train

            call = (train, (config["task"], config["seed"], out, EnvConfig.from_dict(config["env"]),
                            PPOConfig(**config["ppo"])),
                    dict(arch=config.get("arch"), device=config.get("device", "auto"), progress_bar=progress))
    except (KeyError, TypeError) as err:  # a config.json of another version, or edited by hand
        raise RunError(f"{run / 'config.json'}: cannot rerun this {phase} run from it ({type(err).__name__}: "
                       f"{err})") from None
    fn, args, kwargs = call
    result = fn(*args, overwrite=overwrite, **kwargs)
    return result if isinstance(result, dict) else result.summary


__all__ = ["phase_of", "rerun"]
