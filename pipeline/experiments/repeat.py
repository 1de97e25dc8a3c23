"""`dronekt repeat RUN --out NEW`: the same phase again with the settings a run folder recorded.

A run's config.json holds every setting its phase resolved (the world, PPO's or Phase 2's
settings, the seed, what it started from), so it reruns the run without its command line; a
dataset's manifest does the same for its collection, which gives the same bytes again."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Any

from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.config import (
    EPISODES_PER_SHARD,
    ROUND_SEEDS,
    CollectConfig,
    EnvConfig,
    PPOConfig,
    PretrainConfig,
)
from dronekt.pipeline.errors import RunError
from dronekt.pipeline.runinfo import SEED_BASE, read_json, same_agent


def phase_of(config: dict[str, Any], run: Path) -> str:
    phase = config.get("phase", "train" if "ppo" in config else None)  # PPO from scratch records none
    if phase not in ("train", "pretrain", "finetune"):
        raise RunError(f"{run / 'config.json'}: not the config of a train, pretrain or finetune run")
    return phase


def recollect(dataset: Path, out: str | Path, progress: bool = False) -> dict[str, Any]:
    """A dataset's collection again, from its manifest: the same agents, world, seeds and shards."""
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.data.format import MANIFEST

    m = read_json(dataset / MANIFEST)
    try:
        agents = {"source": m["source"], **({"actor": m["actor"]} if m.get("actor") else {})}
        if "collect_config" in m:
            settings = CollectConfig(**m["collect_config"])
        else:  # a manifest from before CollectConfig: its settings from what it recorded
            seed, rest = divmod(m["seed_base"] - SEED_BASE[m["kind"]], 100_000)
            shards = max((len(s["episodes"]) for s in m["shards"]), default=EPISODES_PER_SHARD)
            settings = CollectConfig(episodes=m.get("target_episodes") or m["counts"]["episodes"], seed=seed,
                                     round_index=rest // ROUND_SEEDS, episodes_per_shard=shards,
                                     deterministic=m.get("deterministic", False))
        call = dict(source=m["source"]["path"], settings=settings, env_cfg=EnvConfig.from_dict(m["env_config"]),
                    kind=m["kind"], actor=m["actor"]["path"] if m.get("actor") else None)
    except (KeyError, TypeError) as err:
        raise RunError(f"{dataset / MANIFEST}: cannot collect this dataset again from it ({type(err).__name__}: "
                       f"{err})") from None
    base = None
    for role, agent in agents.items():  # another agent at the same path would fly another dataset
        found = agent_base(agent["path"], dataset, m.get("cwd"))
        if found is None or not same_agent(found / agent["path"], agent):
            raise RunError(f"{dataset / MANIFEST}: its {role}, {agent['path']}, is gone or is another agent now "
                           f"(sha256 {agent['sha256'][:12]}... recorded)")
        base = base or found
    # From the folder the agents' recorded paths are relative to: the shards record those paths as they were,
    # so the bytes are the first collection's.
    out = Path(out).resolve()
    with contextlib.chdir(base or Path.cwd()):
        return collect(out=out, progress=progress, **call)


def agent_base(recorded: str, dataset: Path, cwd: str | None) -> Path | None:
    """The folder a manifest's agent path is relative to now: the one the collection ran in (newer manifests
    record it as `cwd`), this one, or, for older ones, a folder above the dataset (a dataset under datasets/
    names runs/... from the checkout's root); an absolute path's root. None where it is nowhere."""
    if Path(recorded).is_absolute():
        return Path("/") if Path(recorded).is_file() else None
    candidates = [*([Path(cwd)] if cwd else []), Path.cwd(), *dataset.resolve().parents]
    return next((c for c in candidates if (c / recorded).is_file()), None)


def repeat(run: str | Path, out: str | Path, overwrite: bool = False, progress: bool = False) -> dict[str, Any]:
    """Run `run`'s phase again into `out` with its recorded settings (a dataset: its collection);
    the new run's summary (the new dataset's manifest)."""
    run = Path(run)
    if (run / "manifest.json").is_file():
        return recollect(run, out, progress)
    config = read_json(run / "config.json")
    phase = phase_of(config, run)
    try:  # the call, from the config: a key missing here is the config's fault, not a bug
        if phase == "pretrain":
            from dronekt.pipeline.phases.pretrain import pretrain

            settings = PretrainConfig.from_dict(config)  # older runs: defaults where they record none
            call = (pretrain, (config["dataset"], config["sensor"], out, settings),
                    dict(seed=config["seed"], env_cfg=EnvConfig.from_dict(config["env"]), progress=progress,
                         **{k: config[k] for k in ("init", "round0", "frame_stack") if k in config}))
        elif phase == "finetune":
            from dronekt.pipeline.phases.finetune import finetune

            aids = {k: config[k] for k in (f.name for f in dataclasses.fields(FinetuneAids)) if k in config}
            call = (finetune, (config["pretrained"], config["seed"], out, PPOConfig(**config["ppo"])),
                    dict(device=config.get("device", "auto"), progress_bar=progress, **aids))
        else:
            from dronekt.pipeline.phases.ppo import train

            call = (train, (config["task"], config["seed"], out, EnvConfig.from_dict(config["env"]),
                            PPOConfig(**config["ppo"])),
                    dict(arch=config.get("arch"), device=config.get("device", "auto"), progress_bar=progress))
    except (KeyError, TypeError) as err:  # a config.json of another version, or edited by hand
        raise RunError(f"{run / 'config.json'}: cannot rerun this {phase} run from it ({type(err).__name__}: "
                       f"{err})") from None
    fn, args, kwargs = call
    result = fn(*args, overwrite=overwrite, **kwargs)
    return result if isinstance(result, dict) else result.summary


__all__ = ["phase_of", "recollect", "repeat"]
