"""Phase 2: supervised pre-training of the target agent on the Phase 1 dataset (section 2.2).

The network trained here IS the SB3 PPO policy of the target task, built by the same code
as for PPO: eq. (2) fits its raw logits to the source's, eq. (3) its value to the source's.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch

from dronekt.pipeline.agents.checkpoints import pretrained_run, save_agent
from dronekt.pipeline.agents.policies import sharpen
from dronekt.pipeline.checks import check_count, check_seed, with_changes
from dronekt.pipeline.config import MAX_FRAME_STACK, SENSORS, WORKERS, EnvConfig, PretrainConfig, env_config, world_diff
from dronekt.pipeline.data.dataset import dataset_source
from dronekt.pipeline.errors import ConfigError, DatasetError, RunError
from dronekt.pipeline.phases.datamodule import TransferDataModule, check_sensor
from dronekt.pipeline.phases.fit import ROUND_RECORD, DepthHead, RunState, build_policy, dataset_totals, fit
from dronekt.pipeline.phases.ppo import evaluate
from dronekt.pipeline.phases.rounds import finished_round, relabel_round
from dronekt.pipeline.runinfo import (
    CHECKPOINT,
    cpu_seconds,
    launched_rank,
    machine,
    open_run,
    read_json,
    utc_now,
    write_json,
)


def load_init(model, init: str | Path, task: str, cfg: EnvConfig) -> str:
    """Copy a Phase 2 run's weights (its fit, before any --aids.temperature) into `model`."""

    source, meta, summary = pretrained_run(init)
    if summary["task"] != task:
        raise RunError(f"{init}: pre-trained for {summary['task']}, not {task}")
    diff = world_diff(env_config(meta["env_config"]), cfg)
    if diff:
        raise DatasetError(f"{init}: pre-trained in another world than the dataset's: {diff}")
    try:
        model.policy.load_state_dict(source.policy.state_dict())
    except RuntimeError as err:  # another architecture or frame stack
        raise RunError(f"{init}: its network does not fit this run's ({str(err).splitlines()[0]})") from None
    sharpen(model.policy, 1 / summary.get("temperature", 1.0))  # back to the fit's own logits
    return str(init)


def check_round0(run: str | Path, dm: TransferDataModule, seed: int) -> dict[str, Any]:
    """The summary of a finished Phase 2 run (rounds 0) of this dataset and seed, to be round 0."""
    summary = read_json(Path(run) / "summary.json")
    if summary.get("rounds", [{}])[1:] or summary["seed"] != seed or summary["dataset"] != str(dm.paths[0]):
        raise RunError(f"{run}: not round 0 of this run (dataset {summary['dataset']}, seed {summary['seed']}, "
                         f"{len(summary.get('rounds', [{}])) - 1} rounds; this run: {dm.paths[0]}, seed {seed})")
    return summary


def round0_record(run: str | Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Round 0's entry of `rounds`, taken from the finished run's summary."""
    fields = ("dataset", "epochs", "best_epoch", "stopped_by", "device", "seconds_per_epoch", "samples")
    return {"round": 0, "from": str(run), "seconds": summary["wall_seconds"],
            "success_rate": summary.get("success_rate"), "precision": summary.get("precision"),
            **{k: summary[k] for k in fields}, **{k: v for k, v in summary.items() if k.startswith("val_")}}


def fit_summary(history: list[dict[str, Any]], dm: TransferDataModule, inputs: list) -> dict[str, Any]:
    """The summary of a Phase 2 run's fits: its epochs and last fit, and the data it fitted; the
    rounds' flights (the datasets after `inputs`) are env steps of the method, added to its dataset's."""
    last, flown = history[-1], dm.datasets[len(inputs):]
    totals = dataset_totals(inputs)
    relabel = sum(len(d) for d in flown)
    return {"epochs": sum(h["epochs"] for h in history), "best_epoch": last["best_epoch"],
            "stopped_by": last["stopped_by"], "device": last["device"], "precision": last.get("precision"),
            "seconds_per_epoch": last["seconds_per_epoch"],
            "load_seconds": last.get("load_seconds", 0.0), "frames_in_memory": last.get("frames_in_memory"),
            "samples": last["samples"], "frame_stack": dm.frame_stack,
            **{k: v for k, v in last.items() if k.startswith(("val_", "untrained_"))},
            **totals, "dataset_steps": totals["dataset_steps"] + relabel, "relabel_steps": relabel,
            "rounds": history}


def _world(dm: TransferDataModule, env_cfg: EnvConfig | None) -> EnvConfig:
    """The datasets' world, which must be the target task's (`env_cfg`, if given)."""
    diff = world_diff(env_cfg, dm.env_config) if env_cfg else {}
    if diff:
        raise DatasetError(f"{dm.paths[0]}: collected in another env config than the target task's: "
                           f"{ {k: f'task {a} vs dataset {b}' for k, (a, b) in diff.items()} }")
    return dm.env_config


def pretrain(dataset: str | Path | Sequence[str | Path], sensor: str, out: str | Path,
             settings: PretrainConfig | None = None, seed: int = 0, env_cfg: EnvConfig | None = None,
             frame_stack: int | None = None, init: str | Path | None = None, round0: str | Path | None = None,
             workers: int = WORKERS, progress: bool = False, overwrite: bool = False, resume: bool = False,
             **changes: Any) -> dict[str, Any]:
    """Phase 2 into a run folder: Lightning checkpoint, model.zip (SB3 PPO), metrics CSV, summary.json.

    `settings` (default PretrainConfig(), the paper's Phase 2) with `changes` to its fields (e.g.
    `max_epochs=2`, `rounds=Rounds(count=1)`, or `aids=dict(temperature=0.5)` to change one aid):

    `precision` "bf16-mixed" (bfloat16 autocast) with channels-last frames trains 2.4x faster on a
    CPU with AVX512-BF16 or AMX (1,630 against 675 samples/s, 3 RGB frames) and 9-15x slower on one
    without (AVX2: emulated); "32-true" is plain float32; "auto" (the default) picks by the device.
    `min_delta` is the least fall of the validation loss that counts as better and resets the
    patience (0 is the paper's rule, any fall; see MIN_DELTA).
    `accelerator` "auto" trains on a GPU where there is one (Lightning's choice), else the CPU;
    model.zip is saved from the CPU either way.
    `aids` (aids.PretrainAids) go beyond the paper's fit: `temperature` below 1 sharpens the saved policy
    (`sharpen`: it samples from softmax(logits / T); the validation losses are the fit's), `lr_schedule`
    cosine anneals the rate (PretrainModule), `shift`, `gap_labels` and `depth_aux` change the data and
    the losses (TransferDataModule, DepthHead).
    `rounds` (aids.Rounds) with count K > 0 adds K relabel rounds (DAgger, Ross et al. 2011) after the
    fit: in each, the agent flies `rounds.episodes` episodes (with `workers` processes), the source labels
    them, and the fit continues from the current weights on all data so far, with a cosine of
    `rounds.epochs`. The paper's Phase 2 is count 0.
    `frame_stack` (default: the dataset's env config) sets the target task's observation: a
    dataset holds single frames, so one serves any stack depth. Several datasets of one world
    (a collection and its relabel rounds) train together; the summary sums their steps and seconds.
    `init` starts from a Phase 2 run's weights instead of a fresh network.
    `round0` takes round 0 from a finished Phase 2 run of the same dataset, sensor and seed (no rounds)
    instead of fitting it again: its weights, and its epochs and seconds, which the summary counts
    (without rounds, the run is that fit at another temperature).
    `resume` continues a killed run in `out` (the same settings, or it is refused; RunState) or starts
    one where there is none: finished rounds are kept, a fit goes on from its last epoch's checkpoint,
    and the summary's `resumed` says where. Resumed, its seconds are those of the work it kept.
    """
    task = SENSORS[check_sensor(sensor)]
    settings = with_changes(settings or PretrainConfig(), changes, "pretrain")
    check_count("pretrain workers", workers)
    check_seed("pretrain seed", seed)
    if frame_stack is not None and not (check_count("pretrain frame_stack", frame_stack) <= MAX_FRAME_STACK):
        raise ConfigError(f"pretrain frame_stack must be at most {MAX_FRAME_STACK}, got {frame_stack}")
    if settings.accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"pretrain accelerator {settings.accelerator!r}: this machine has no CUDA GPU that "
                          "torch can use; use --accelerator auto or cpu")
    if round0 is not None and init is not None:
        raise ConfigError("pretrain round0 does not go with init: round0 is the fit that init would start from")
    t0, cpu0 = time.perf_counter(), cpu_seconds()
    dm = TransferDataModule(dataset, sensor, batch_size=settings.batch_size, seed=seed, frame_stack=frame_stack,
                            gap_weight=settings.rounds.gap_weight, gap_labels=settings.aids.gap_labels,
                            shift=settings.aids.shift, depth_grid=settings.aids.depth_aux > 0,
                            max_memory_gb=settings.max_memory_gb)
    cfg = _world(dm, env_cfg)
    earlier = check_round0(round0, dm, seed) if round0 is not None else {}
    source = dataset_source(dm.datasets[0]) if settings.rounds.count else None
    names = [str(p) for p in dm.paths]
    data = names[0] if len(names) == 1 else names
    config = {"phase": "pretrain", "dataset": data, "sensor": sensor, "task": task, "seed": seed,
              **settings.to_dict(), "init": init and str(init), "round0": round0 and str(round0),
              "frame_stack": dm.frame_stack, "env": cfg.to_dict(),
              "train_episodes": dm.train_episodes, "val_episodes": dm.val_episodes}
    world = settings.devices * settings.num_nodes
    rank = launched_rank(settings.devices) if world > 1 else 0
    # A process that Lightning's DDP started for a rank above 0 runs this command again to join the fit;
    # the run folder is rank 0's to write.
    out, state = open_run(out, config, overwrite, resume, required=RunState.FIELDS) if rank == 0 else (Path(out), None)
    if state is not None:
        state["resumed"] = [*state["resumed"], {"round": state["round"], "epochs": state["epochs"],
                                                "utc": utc_now()}]
    run = RunState(out, state, t0, cpu0)
    L.seed_everything(seed, verbose=False)
    model = build_policy(task, cfg, settings.arch, seed)
    if init is not None:
        load_init(model, init, task, cfg)
    # A round after a round0 from another run starts its head afresh: that run's head was not kept.
    depth_head = DepthHead(model.policy) if settings.aids.depth_aux else None
    inputs = list(dm.datasets)
    if round0 is not None:
        load_init(model, round0, task, cfg)
        history = [round0_record(round0, earlier)]
    else:
        record = finished_round(out, model.policy, depth_head)
        if record is None:
            record = {"round": 0, "dataset": data, **fit(model.policy, dm, out, settings, progress, depth_head,
                                                         resume=True, run=run, rank=rank)}
            if rank > 0:  # its share of the fit is done: the rest of the run is rank 0's
                return {"phase": "pretrain", "rank": rank}
            write_json(out / ROUND_RECORD, record)
        history = [record]
    for k in range(1, settings.rounds.count + 1):
        dm, record = relabel_round(k, model, dm, out, settings, progress, source, seed, workers, depth_head, run)
        history.append(record)
    sharpen(model.policy, settings.aids.temperature)
    model.dronekt["trained_from"] = data
    save_agent(model, out / "model.zip")
    summary = {"phase": "pretrain", "task": task, "sensor": sensor, "arch": settings.arch, "seed": seed,
               "dataset": data, "temperature": settings.aids.temperature,
               # round0's own seconds count: this run is its fit plus the rounds.
               "wall_seconds": round(run.wall() + earlier.get("wall_seconds", 0), 3),
               "cpu_seconds": round(run.cpu() + earlier.get("cpu_seconds", 0), 3),
               **fit_summary(history, dm, inputs), "resumed": run.resumed, "machine": machine()}
    if settings.eval_episodes:
        t1 = time.perf_counter()
        result = evaluate(model, model.dronekt, settings.eval_episodes, env_cfg=cfg)
        summary.update(success_rate=result["success_rate"], eval_mean_return=result["mean_return"],
                       eval_episodes=settings.eval_episodes, eval_seconds=round(time.perf_counter() - t1, 3))
    write_json(out / "summary.json", summary)
    # finished: the summary holds the rounds' records, and there is nothing to resume
    shutil.rmtree(out / CHECKPOINT, ignore_errors=True)
    for path in [out / ROUND_RECORD, *out.glob(f"round-*/{ROUND_RECORD}")]:
        path.unlink(missing_ok=True)
    return summary
