"""Phase 2's fit (section 2.2): eq. (2) fits the target policy's raw logits to the source's, eq. (3) its
value to the source's, with Lightning: early stopping (patience 30), checkpoints, precision and resume.

The network trained here IS the SB3 PPO policy of the target task, built by the same code as for PPO.
"""

from __future__ import annotations

import csv
import logging
import math
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch import nn
from torch.nn import functional as F

from dronekt.pipeline.agents.policies import features_logits_and_value, logits_and_value
from dronekt.pipeline.aids import LR_SCHEDULES, SCHEDULE_EPOCHS, WARMUP_EPOCHS
from dronekt.pipeline.config import EnvConfig, PretrainConfig, ppo_config
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.errors import ConfigError, RunError
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.ppo import build_model, hold_freed_memory
from dronekt.pipeline.runinfo import (
    CHECKPOINT,
    cpu_seconds,
    sum_or_none,
    utc_now,
    write_json,
)
from dronekt.pipeline.sim.env import DroneEnv
from dronekt.pipeline.sim.views import NAV_GRID


def build_policy(task: str, cfg: EnvConfig, arch: str, seed: int, share_features: bool = False):
    """The target task's PPO model (the policy is what Phase 2 trains); uses a real env for its spaces."""
    env = DroneEnv(task=task, config=cfg)
    try:
        model = build_model(task, env, ppo_config(share_features=share_features), seed, arch, env_cfg=cfg)
    finally:
        env.close()
    return model


def lr_factor(step: int, warmup_steps: int, schedule_steps: int, final: float = 0.0) -> float:
    """The learning rate's multiple of alpha at an optimiser step: a linear warm-up to 1 over
    `warmup_steps`, then a cosine down to `final` at `schedule_steps`, and `final` after that.

    `final` 0 stops the fit at the schedule's end. With 1 % of alpha left, the validation loss of
    depth seed 0 kept creeping down by the 0.02 of min_delta every 20-30 epochs, each time
    resetting the patience: 133 epochs and counting, against 71 at the paper's constant rate."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    if step >= schedule_steps:
        return final
    progress = (step - warmup_steps) / max(1, schedule_steps - warmup_steps)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))


class DepthHead(nn.Linear):
    """The auxiliary head of PretrainAids.depth_aux: the actor's features -> the source's 16x12
    depth grid. Built once per run, so that a relabel round's fit goes on with the head it left."""

    def __init__(self, policy) -> None:
        super().__init__(policy.pi_features_extractor.features_dim, math.prod(NAV_GRID))


class PretrainModule(L.LightningModule):
    """Eq. (2) + eq. (3): MSE of the raw logits and of the value against the source's.

    `lr_schedule` "constant" is the paper's Adam at alpha; "cosine" warms up to alpha over
    `warmup_epochs` and anneals to 0 at `schedule_epochs` (steps per epoch from the DataModule):
    the fit gets to its best within the schedule, and early stopping (patience 30) ends the run
    at the latest 30 epochs after it, instead of chasing falls of a few per cent for a hundred.

    `depth_head` (a DepthHead) with `depth_aux` W > 0 adds W x ||g - h(f(o))||_2^2 to the training
    loss: the actor's features f predict the source's coarse depth grid g of the state. It shapes
    the features only: early stopping watches eq. 2 + eq. 3 alone, and the head is not the policy's
    (model.zip has no trace of it)."""

    def __init__(self, policy, learning_rate: float = 5e-4, lr_schedule: str = "constant",
                 warmup_epochs: int = WARMUP_EPOCHS, schedule_epochs: int = SCHEDULE_EPOCHS,
                 steps_per_epoch: int = 1, depth_head: nn.Module | None = None, depth_aux: float = 0.0) -> None:
        super().__init__()
        if depth_aux and depth_head is None:
            raise ConfigError("pretrain depth_aux needs a depth head")
        self.depth_head = depth_head if depth_aux else None
        self.depth_aux = depth_aux
        if lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"unknown lr_schedule {lr_schedule!r}; choose from {list(LR_SCHEDULES)}")
        self.policy = policy
        self.learning_rate = learning_rate
        self.lr_schedule = lr_schedule
        self.warmup_steps = warmup_epochs * steps_per_epoch
        self.schedule_steps = schedule_epochs * steps_per_epoch

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return logits_and_value(self.policy, obs)

    def per_sample(self, batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Each sample's ||y - pi(o)||_2^2 (eq. 2), (v - V(o))^2 (eq. 3) and, with a depth head,
        ||g - h(f(o))||_2^2 (else None)."""
        obs, logits, value, _, grid = batch
        features, pred_logits, pred_value = features_logits_and_value(self.policy, obs)
        depth = None
        if self.depth_head is not None:
            depth = F.mse_loss(self.depth_head(features).float(), grid, reduction="none").sum(-1)
        return (F.mse_loss(pred_logits, logits, reduction="none").sum(-1),
                F.mse_loss(pred_value, value, reduction="none"), depth)

    def _losses(self, batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        policy, value, depth = self.per_sample(batch)
        weight = batch[3]  # 1 everywhere but where a relabelled state hides the target (gap_weight)
        policy_loss = (policy * weight).sum() / weight.sum().clamp_min(1e-8)
        return policy_loss, value.mean(), None if depth is None else depth.mean()

    def training_step(self, batch, batch_idx):
        policy_loss, value_loss, depth_loss = self._losses(batch)
        n = len(batch[0])
        # sync_dist: under DDP the epoch's means over every rank's share (one device: as they are)
        self.log("train/policy_loss", policy_loss, on_epoch=True, on_step=False, batch_size=n, sync_dist=True)
        self.log("train/value_loss", value_loss, on_epoch=True, on_step=False, batch_size=n, sync_dist=True)
        if depth_loss is None:
            return policy_loss + value_loss
        self.log("train/depth_loss", depth_loss, on_epoch=True, on_step=False, batch_size=n, sync_dist=True)
        return policy_loss + value_loss + self.depth_aux * depth_loss

    def validation_step(self, batch, batch_idx):
        policy_loss, value_loss, depth_loss = self._losses(batch)
        n = len(batch[0])
        # reduced across ranks before early stopping and the best checkpoint read them (one device: as they are)
        self.log("val/policy_loss", policy_loss, batch_size=n, sync_dist=True)
        self.log("val/value_loss", value_loss, batch_size=n, sync_dist=True)
        self.log("val/loss", policy_loss + value_loss, prog_bar=True, batch_size=n, sync_dist=True)
        if depth_loss is not None:
            self.log("val/depth_loss", depth_loss, batch_size=n, sync_dist=True)

    def configure_optimizers(self):
        parameters = [*self.policy.parameters(), *(self.depth_head.parameters() if self.depth_head else [])]
        optimizer = torch.optim.Adam(parameters, lr=self.learning_rate)
        if self.lr_schedule == "constant":
            return optimizer
        schedule = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: lr_factor(step, self.warmup_steps, self.schedule_steps))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


class ScheduleEnd(Callback):
    """Ends the fit once the cosine schedule has brought the rate to 0. From then on Adam's steps are
    0 and the validation loss cannot change, so the epochs that patience 30 would still run change
    nothing: the best checkpoint is the one early stopping would keep. Depth seed 0 ran 55 epochs,
    epochs 30-54 at rate 0 with one validation loss, to the fit of epoch 25 (reports/lab/phase2.md)."""

    def on_validation_end(self, trainer, module) -> None:
        if module.lr_schedule != "constant" and trainer.global_step >= module.schedule_steps:
            trainer.should_stop = True
            self.stopped_epoch = trainer.current_epoch


def dataset_totals(datasets: list[Dataset]) -> dict[str, Any]:
    """Phase 1's cost and quality over the datasets trained on: steps and seconds add up
    (a relabel round's actor, pre-trained beforehand, is not counted here)."""
    steps = [len(ds) for ds in datasets]
    seconds = [ds.manifest.get("collect_seconds") for ds in datasets]
    cpu = [ds.manifest.get("collect_cpu_seconds") for ds in datasets]  # None: a dataset written before it was recorded
    episodes = [e for ds in datasets for e in ds.episodes]
    return {"collect_seconds": sum_or_none(seconds), "collect_cpu_seconds": sum_or_none(cpu),
            "dataset_steps": sum(steps),
            "dataset_success_rate": sum(e.success for e in episodes) / len(episodes)}


@torch.no_grad()
def val_losses(module: PretrainModule, dm: TransferDataModule) -> dict[str, float | None]:
    """Mean validation losses over all samples (the policy loss weighted as in training), and the
    policy loss where the student's frames show the target and where they do not (unweighted):
    the second is what the imitation gap costs."""
    module.eval()
    policy, value, weight, depth = [], [], [], []
    for batch in dm.val_dataloader(shared=False):  # every sample, on one process
        p, v, d = module.per_sample(batch)
        policy.append(p.float())
        value.append(v.float())
        weight.append(batch[3])
        depth += [] if d is None else [d]
    policy, value, weight = torch.cat(policy), torch.cat(value), torch.cat(weight)
    seen = dm.seen[dm.val_rows]

    def mean(x: torch.Tensor) -> float | None:
        return float(x.mean()) if len(x) else None

    return {"val_policy_loss": float((policy * weight).sum() / weight.sum().clamp_min(1e-8)),
            "val_value_loss": float(value.mean()), "val_policy_loss_seen": mean(policy[seen]),
            "val_policy_loss_hidden": mean(policy[~seen]), "val_hidden_fraction": float((~seen).float().mean()),
            **({"val_depth_loss": mean(torch.cat(depth))} if depth else {})}


class FitClock(Callback):
    """The fit's seconds so far, kept in each of its checkpoints: a resumed fit counts the seconds of the
    epochs it keeps, not of those it lost."""

    def __init__(self) -> None:
        self.earlier, self.start = 0.0, time.perf_counter()

    def seconds(self) -> float:
        return self.earlier + time.perf_counter() - self.start

    def state_dict(self) -> dict[str, float]:
        return {"seconds": self.seconds()}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.earlier = state["seconds"]


class LastCheckpoint(ModelCheckpoint):
    """checkpoints/last.ckpt at each epoch's end (`save_last` writes it only in the epochs whose validation
    loss is the best so far), then `run.save(epochs done)`: the run's state.json follows the file it names.
    The checkpoint holds the run's seconds too (RunState.state_dict): a kill between the two writes
    resumes from an epoch that state.json has not counted, and RunState counts it from there. It holds the
    epoch's train losses as well (`train_row`, at its top level): Lightning logs them after this callback,
    so a kill in between would lose that row of metrics.csv, and keep_metrics puts it back."""

    def __init__(self, dirpath: Path, run: RunState | None = None) -> None:
        super().__init__(dirpath=dirpath, filename="last", save_top_k=1)  # no monitor: every epoch, the newest
        self.run = run

    def on_train_epoch_end(self, trainer, module) -> None:
        super().on_train_epoch_end(trainer, module)
        if self.run:
            self.run.save(trainer.current_epoch + 1)

    def on_save_checkpoint(self, trainer, module, checkpoint: dict[str, Any]) -> None:
        """The metrics.csv row Lightning will log for the epoch ending now (its epoch-end train means)."""
        checkpoint["train_row"] = {"epoch": trainer.current_epoch, "step": trainer.global_step - 1,
                                   **{k: float(v) for k, v in trainer.callback_metrics.items()
                                      if k.startswith("train/")}}

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), **({"run": self.run.state_dict()} if self.run else {})}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if self.run and "run" in state:
            self.run.load_state_dict(state["run"])


METRICS, EARLIER = "metrics.csv", "metrics-before-resume.csv"


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    fields = sorted({k for row in rows for k in row})
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def keep_metrics(logs: Path, last: dict[str, Any]) -> None:
    """Before a fit resumes from `last` (its last.ckpt): the metrics rows so far that the checkpoint covers go
    to EARLIER, as Lightning's CSVLogger starts metrics.csv afresh; rows of the epochs it lost are dropped
    (a row without an epoch, the learning rate's, goes by its optimiser step). The checkpoint's epoch's
    train row, if the kill came before Lightning logged it, comes from the checkpoint (LastCheckpoint)."""
    def covered(row: dict[str, str]) -> bool:
        return int(row["epoch"]) <= last["epoch"] if row.get("epoch") else int(row["step"]) < last["global_step"]

    def trains(row: dict[str, str], epoch: int) -> bool:
        return row.get("epoch") == str(epoch) and any(v for k, v in row.items() if k.startswith("train/"))

    logs.mkdir(parents=True, exist_ok=True)
    rows = [r for r in _rows(logs / EARLIER) + _rows(logs / METRICS) if covered(r)]
    row = last.get("train_row")
    if row and row["epoch"] == last["epoch"] and not any(trains(r, row["epoch"]) for r in rows):
        rows.append({k: str(v) for k, v in row.items()})
    _write_rows(logs / EARLIER, rows)


def fit(policy, dm: TransferDataModule, folder: Path, fs: PretrainConfig, progress: bool = False,
        depth_head: DepthHead | None = None, resume: bool = False, run: RunState | None = None, rank: int = 0
        ) -> dict[str, Any]:
    """Train `policy` (and `depth_head`, with fs.aids.depth_aux) in place on `dm` under early stopping; it
    ends with the best checkpoint's weights. Lightning's checkpoints and metrics go to `folder`.

    Each epoch saves checkpoints/last.ckpt (weights, Adam, the schedule, early stopping's count, the
    batches' generator, the seconds so far, `run`'s) and then `run.save`; the fit's end removes it. `resume`
    continues a killed fit from its last.ckpt, if it has one. Under DDP `rank` is this process's (its
    caller's runinfo.launched_rank): the others fit their shares and return {}."""
    t0 = time.perf_counter()
    world = fs.devices * fs.num_nodes  # `rank`: this process's among them; rank 0 alone writes the fit's files
    hold_freed_memory()  # before the frames are loaded: they stay in the heap with the batches
    # each rank's share of the batches (Batches: the schedule's steps per epoch) and of the memory (setup)
    dm.rank, dm.world = rank, world
    dm.setup()
    module = PretrainModule(policy, fs.learning_rate, fs.aids.lr_schedule, fs.aids.warmup_epochs,
                            fs.aids.schedule_epochs, steps_per_epoch=len(dm.train_dataloader()),
                            depth_head=depth_head, depth_aux=fs.aids.depth_aux)
    checkpoints, logs = folder / "checkpoints", folder / "logs"
    last = checkpoints / "last.ckpt" if resume and (checkpoints / "last.ckpt").is_file() else None
    resumed = {}
    if last is None:  # a fit from its start: nothing of an earlier one stays beside it
        for stale in (checkpoints, logs) if rank == 0 else ():
            shutil.rmtree(stale, ignore_errors=True)
    else:
        try:
            kept = torch.load(last, map_location="cpu", weights_only=True)
            if not isinstance(kept, dict) or not isinstance(kept.get("epoch"), int):
                raise ValueError("no epoch")
        except Exception as err:  # torch raises several types on a truncated or altered file
            raise RunError(f"{last}: unreadable ({type(err).__name__}); the fit cannot resume from it: run the "
                           "command again with --overwrite") from None
        if rank == 0:
            keep_metrics(logs, kept)
        resumed = {"resumed_after_epoch": kept["epoch"] + 1}  # the epochs the killed fit kept
    before = val_losses(module, dm) if rank == 0 else {}
    module.train()  # val_losses (and SB3) leave the policy in eval mode
    # Lightning's INFO lines (accelerator summary, a litlogger advert) and a torch deprecation it
    # triggers say nothing about this run.
    logging.getLogger("lightning.pytorch.utilities.rank_zero").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    warnings.filterwarnings("ignore", message=r".*Experiment logs directory.*exists and is not empty.*")
    checkpoint = ModelCheckpoint(dirpath=checkpoints, filename="best", monitor="val/loss", mode="min",
                                 save_top_k=1)
    early_stopping = EarlyStopping(monitor="val/loss", patience=fs.patience, min_delta=fs.min_delta, mode="min")
    schedule_end, clock = ScheduleEnd(), FitClock()
    trainer = L.Trainer(
        max_epochs=fs.max_epochs, accelerator=fs.accelerator, precision=precision(fs),
        # one device as always; several: Lightning's DDP, each rank started as a process of the same command
        devices=fs.devices, num_nodes=fs.num_nodes, strategy="ddp" if world > 1 else fs.strategy,
        # every row on disk as it is logged (a few per epoch): a killed fit keeps its metrics
        logger=CSVLogger(folder, name="", version="logs", flush_logs_every_n_steps=1),
        # last after best: last.ckpt holds the best checkpoint's record of its own epoch
        callbacks=[early_stopping, schedule_end, clock, checkpoint,
                   LastCheckpoint(checkpoints, run if rank == 0 else None),
                   LearningRateMonitor("epoch")],
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0,
        log_every_n_steps=1, deterministic=False)
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=last)
    except SystemExit:  # Lightning's answer to Ctrl-C, after it shut down: the epochs saved are kept
        raise KeyboardInterrupt from None
    if rank > 0:  # the fit's weights and record are rank 0's to keep
        return {}
    fit_seconds = clock.seconds()
    if last:  # the rows before the resume, then this process's
        _write_rows(logs / METRICS, _rows(logs / EARLIER) + _rows(logs / METRICS))
        (logs / EARLIER).unlink()
    # EarlyStopping stops; it does not restore: the best checkpoint is the one kept.
    best = torch.load(checkpoint.best_model_path, map_location="cpu", weights_only=True)
    module.cpu()  # where fit ran on a GPU: model.zip, the validation losses and evaluation are the CPU's
    module.load_state_dict(best["state_dict"])
    stopped_by = ("schedule end" if hasattr(schedule_end, "stopped_epoch") else
                  "early stopping" if early_stopping.stopped_epoch else "max_epochs")
    record = {"epochs": trainer.current_epoch, "best_epoch": int(best["epoch"]) + 1, "stopped_by": stopped_by,
              "seconds": round(time.perf_counter() - t0 + clock.earlier, 3),
              "device": str(trainer.strategy.root_device), "precision": trainer.precision,
              **({"world_size": world} if world > 1 else {}),
              "seconds_per_epoch": round(fit_seconds / max(1, trainer.current_epoch), 3),
              "samples": {"train": len(dm.train_rows), "val": len(dm.val_rows),
                          **({"train_per_rank": len(dm.train_dataloader().share(dm.train_rows))} if world > 1 else {})},
              "load_seconds": round(dm.load_seconds, 3), "frames_in_memory": dm.store.in_memory, **resumed,
              **val_losses(module, dm), **{f"untrained_{k}": v for k, v in before.items() if k.endswith("_loss")}}
    (checkpoints / "last.ckpt").unlink(missing_ok=True)  # finished: best.ckpt is the fit
    return record


def native_bf16(device: str) -> bool:
    """Whether `device` ("cpu" or "cuda") computes in bfloat16 natively, not emulated."""
    if device == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    cpu = torch.cpu  # torch's own probes of the CPU's instruction sets
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(cpu, probe, lambda: False)() for probe in probes)


def precision(fs: PretrainConfig) -> str:
    """Lightning's precision for Phase 2: `fs.precision`, with "auto" resolved for the device it trains on."""
    if fs.precision != "auto":
        return fs.precision
    on_gpu = fs.accelerator in ("gpu", "cuda") or (fs.accelerator == "auto" and torch.cuda.is_available())
    return "bf16-mixed" if native_bf16("cuda" if on_gpu else "cpu") else "32-true"
ROUND_RECORD = "round.json"  # a round's record, in its folder once it has finished (round 0's: the run folder)


class RunState:
    """A Phase 2 run's checkpoint/state.json: how far it got (the round, the epochs of that round's fit) and the
    wall and CPU seconds of the work it keeps, saved after each epoch's last.ckpt and each round's flight.
    A killed run resumes from there; the seconds of the work it lost are not counted."""

    FIELDS = {"round": int, "epochs": int, "round_start": (int, float), "wall_seconds": (int, float),
              "cpu_seconds": (int, float), "resumed": list}  # state.json's, with the types a resume reads

    def __init__(self, out: Path, state: dict[str, Any] | None, t0: float, cpu0: float) -> None:
        """`t0`, `cpu0`: this process's perf_counter and cpu_seconds when the run (or its resume) began."""
        state = state or {"round": 0, "round_start": 0.0, "wall_seconds": 0.0, "cpu_seconds": 0.0, "resumed": []}
        self.path = out / CHECKPOINT / "state.json"
        self.t0, self.cpu0 = t0 - state["wall_seconds"], cpu0 - state["cpu_seconds"]
        self.counted = {"wall_seconds": state["wall_seconds"], "cpu_seconds": state["cpu_seconds"]}
        self.round, self.round_start, self.resumed = state["round"], state["round_start"], state["resumed"]

    def wall(self) -> float:
        return time.perf_counter() - self.t0

    def cpu(self) -> float:
        return cpu_seconds() - self.cpu0

    def start_round(self, k: int) -> None:
        if k != self.round:  # a round the killed run had begun keeps its start
            self.round, self.round_start = k, self.wall()

    def state_dict(self) -> dict[str, float]:
        return {"wall_seconds": self.wall(), "cpu_seconds": self.cpu()}

    def load_state_dict(self, kept: dict[str, float]) -> None:
        """A fit resumes from a checkpoint that held the run's seconds `kept`: where state.json counted
        less (the run was killed after the checkpoint and before state.json), the difference counts too."""
        self.t0 -= max(0.0, kept["wall_seconds"] - self.counted["wall_seconds"])
        self.cpu0 -= max(0.0, kept["cpu_seconds"] - self.counted["cpu_seconds"])
        self.counted = dict(kept)

    def save(self, epochs: int) -> None:
        self.path.parent.mkdir(exist_ok=True)
        write_json(self.path, {"round": self.round, "epochs": epochs, "round_start": round(self.round_start, 3),
                               "wall_seconds": round(self.wall(), 3), "cpu_seconds": round(self.cpu(), 3),
                               "resumed": self.resumed, "saved_utc": utc_now()})
