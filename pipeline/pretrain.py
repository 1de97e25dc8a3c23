"""Phase 2: supervised pre-training of the target agent on the Phase 1 dataset (section 2.2).

The network trained here IS the SB3 PPO policy of the target task, built by the same code
as for PPO: eq. (2) fits its raw logits to the source's, eq. (3) its value to the source's.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import shutil
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch import nn
from torch.nn import functional as F

from dronekt.pipeline.agents import dataset_source, load_agent, pretrained_run, save_agent
from dronekt.pipeline.collect import collect
from dronekt.pipeline.config import (
    LR_SCHEDULES,
    MAX_FRAME_STACK,
    SCHEDULE_EPOCHS,
    SENSORS,
    WARMUP_EPOCHS,
    WORKERS,
    CollectConfig,
    EnvConfig,
    PretrainConfig,
    check_count,
    check_gap_labels,
    check_number,
    check_seed,
    check_shift,
    env_config,
    ppo_config,
    with_changes,
    world_diff,
)
from dronekt.pipeline.dataset import Dataset, DatasetError, collected
from dronekt.pipeline.env import ACTION_NAMES, DroneEnv
from dronekt.pipeline.errors import ConfigError, RunError
from dronekt.pipeline.policies import features_logits_and_value, logits_and_value, sharpen
from dronekt.pipeline.runinfo import (
    CHECKPOINT,
    cpu_seconds,
    machine,
    open_run,
    read_json,
    sum_or_none,
    utc_now,
    write_json,
)
from dronekt.pipeline.train import build_model, evaluate
from dronekt.pipeline.views import NAV_GRID, stack_index, target_in_view


def check_sensor(sensor: str) -> str:
    if sensor not in SENSORS:
        raise ConfigError(f"unknown sensor {sensor!r}; choose from {list(SENSORS)}")
    return sensor


class Batches:
    """Shuffled mini-batches straight from in-memory tensors: no DataLoader workers, no per-sample calls.

    Frames are kept once; each batch gathers its samples' frame stacks (the env's observations)."""

    def __init__(self, data: TransferDataModule, rows: torch.Tensor, batch_size: int, shuffle: bool,
                 generator: torch.Generator, shifted: bool = False) -> None:
        self.data = data
        self.rows = rows
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.shifted = shifted  # each batch randomly shifted by data.shift (batch, from generator)
        self.generator = generator

    def __len__(self) -> int:
        return math.ceil(len(self.rows) / self.batch_size)

    def __iter__(self):
        rows = self.rows[torch.randperm(len(self.rows), generator=self.generator)] if self.shuffle else self.rows
        for i in range(0, len(rows), self.batch_size):
            yield self.data.batch(rows[i:i + self.batch_size], self.generator if self.shifted else None)


class TransferDataModule(L.LightningDataModule):
    """(o^T, y, v) tuples of one target view, split into training and validation BY EPISODE.

    o^T is what the target env shows: the last `frame_stack` frames of the episode, rebuilt
    from the dataset's single frames by the env's own rule (pipeline.views.stack_index).
    `datasets` may be several folders of one world (a collection and its relabel rounds, DAgger):
    their samples are pooled, each split by its own episodes, so that adding a round never moves
    an episode trained on into validation.
    `gap_weight` weighs the policy loss of relabelled samples whose frames never show the target:
    there the source turns towards a target the student cannot see (the imitation gap).
    `gap_labels` "marginal" replaces the policy labels of every such sample by the source's action
    distribution averaged over the target's bearing (marginal_logits), "search" by the source's logits
    with the target a quarter turn to the left (search_logits); "source" keeps its own.
    `depth_grid` adds to each batch the source's coarse depth grid of each sample's state (the
    auxiliary target of PretrainConfig.depth_aux).
    """

    def __init__(self, datasets: str | Path | Sequence[str | Path], sensor: str, batch_size: int = 256,
                 val_fraction: float = 0.1, seed: int = 0, frame_stack: int | None = None,
                 gap_weight: float = 1.0, gap_labels: str = "source", shift: int = 0,
                 depth_grid: bool = False) -> None:
        super().__init__()
        self.paths = [Path(datasets)] if isinstance(datasets, (str, Path)) else [Path(d) for d in datasets]
        if not self.paths:
            raise ConfigError("no dataset given")
        resolved = [p.resolve() for p in self.paths]
        twice = sorted({str(p) for p in self.paths if resolved.count(p.resolve()) > 1})
        if twice:  # its episodes would be in training and validation at once
            raise ConfigError(f"dataset {', '.join(twice)} given twice")
        self.sensor = check_sensor(sensor)
        self.batch_size = batch_size
        self.val_fraction = val_fraction
        self.seed = seed
        self.gap_weight = check_number("gap_weight", gap_weight, zero=True)
        self.gap_labels = check_gap_labels(gap_labels)
        self.shift = check_shift(shift)  # the training batches' random shift (batch)
        self.depth_grid = depth_grid
        self.datasets = [Dataset(p) for p in self.paths]
        first = self.datasets[0].env_config
        # The target task's config: the datasets' world with this stack depth (EnvConfig checks it).
        self.env_config = first if frame_stack is None else dataclasses.replace(first, frame_stack=frame_stack)
        self.frame_stack = self.env_config.frame_stack
        for ds in self.datasets:
            self._check(ds)
        self.train_episodes, self.val_episodes = self.split()
        self.loaded, self.load_seconds = False, 0.0
        # The training batches' order and shifts: in the fit's checkpoints (state_dict), so that a resumed
        # fit draws the batches the killed one would have.
        self.generator = torch.Generator().manual_seed(seed)

    def _check(self, ds: Dataset) -> None:
        """Every problem a dataset can have, before any training starts."""
        m = ds.manifest
        if not ds.episodes or len(ds) == 0:
            raise DatasetError(f"{ds.root}: the dataset is empty (no episodes)")
        if self.sensor not in ds.views:
            raise DatasetError(f"{ds.root}: has views {list(ds.views)}, not {self.sensor!r}")
        if m.get("n_actions") != len(ACTION_NAMES):
            raise DatasetError(f"{ds.root}: labels for {m.get('n_actions')} actions; the target task has "
                               f"{len(ACTION_NAMES)}")
        diff = world_diff(self.env_config, ds.env_config)
        if diff:
            raise DatasetError(f"{ds.root}: collected in another world than {self.paths[0]}: "
                               f"{ {k: f'{a} vs {b}' for k, (a, b) in diff.items()} }")
        ds.validate()  # checksums, counts, every shard readable end to end

    def split(self) -> tuple[list[list[int]], list[list[int]]]:
        """Training and validation episode indices, one list per dataset, each drawn from its own
        episodes (the first dataset's as when it is alone; a one-episode round trains only)."""
        if len(self.datasets[0].episodes) < 2:
            raise DatasetError(f"{self.paths[0]}: one episode cannot be split into training and validation")
        train, val = [], []
        for d, ds in enumerate(self.datasets):
            episodes = np.array(sorted(e.index for e in ds.episodes))
            order = np.random.default_rng(self.seed if d == 0 else [self.seed, d]).permutation(len(episodes))
            n_val = min(len(order) - 1, max(1, round(self.val_fraction * len(order))))
            val.append(sorted(episodes[order[:n_val]].tolist()))
            train.append(sorted(episodes[order[n_val:]].tolist()))
        return train, val

    def setup(self, stage: str | None = None) -> None:
        if self.loaded:
            return
        t0 = time.perf_counter()
        frames, stacks, logits, values, is_val, seen, relabel, nav, offset = [], [], [], [], [], [], [], [], 0
        for ds, val_episodes in zip(self.datasets, self.val_episodes):
            f = ds.load()  # one pass over the shards for both splits
            if not (np.isfinite(f.logits).all() and np.isfinite(f.value).all()):
                raise DatasetError(f"{ds.root}: NaN or infinite labels (logits or value)")
            if f.logits.shape[1] != len(ACTION_NAMES):
                raise DatasetError(f"{ds.root}: logits of {f.logits.shape[1]} actions, the task has "
                                   f"{len(ACTION_NAMES)}")
            frames.append(f.view(self.sensor))  # NHWC
            stack = stack_index(f.episode, self.frame_stack)
            seen.append(target_in_view(f.rgb)[stack].any(1))  # in any frame the student sees at this step
            relabel.append(np.full(len(stack), ds.manifest.get("kind") == "relabel"))
            stacks.append(stack + offset)
            logits.append(f.logits)
            values.append(f.value)
            if self.gap_labels != "source" or self.depth_grid:  # the source's views
                nav.append(f.source_obs)
            is_val.append(np.isin(f.episode, val_episodes))
            offset += len(f.episode)
        # NCHW, C-contiguous: batch() gathers whole frames as rows of (N, C*H*W). With a shift, each
        # frame's edges are repeated `shift` pixels out once here, not in every batch, so that
        # batch() crops each sample's window from the frames it gathers.
        frames = np.concatenate(frames).transpose(0, 3, 1, 2)
        if self.shift:
            frames = np.pad(frames, ((0, 0), (0, 0), (self.shift,) * 2, (self.shift,) * 2), mode="edge")
        self.frames = torch.from_numpy(np.ascontiguousarray(frames))
        self.stack = torch.from_numpy(np.concatenate(stacks))
        self.logits, self.value = torch.from_numpy(np.concatenate(logits)), torch.from_numpy(np.concatenate(values))
        self.seen, self.relabel = torch.from_numpy(np.concatenate(seen)), torch.from_numpy(np.concatenate(relabel))
        self.weight = torch.where(self.relabel & ~self.seen, self.gap_weight, 1.0).float()
        # the source's view opens with its depth grid over [0, 1] (views.nav_view)
        self.grid = torch.from_numpy(np.concatenate(nav)[:, :math.prod(NAV_GRID)]) if self.depth_grid else None
        if self.gap_labels != "source":
            hidden = ~self.seen
            source, _ = load_agent(dataset_source(self.datasets[0]))
            views = np.concatenate(nav)[hidden.numpy()]
            labels = (marginal_logits(source, views, self.logits[hidden].numpy()) if self.gap_labels == "marginal"
                      else search_logits(source, views))
            self.logits[hidden] = torch.from_numpy(labels)
        val = np.concatenate(is_val)
        self.train_rows = torch.from_numpy(np.flatnonzero(~val))
        self.val_rows = torch.from_numpy(np.flatnonzero(val))
        self.load_seconds = time.perf_counter() - t0
        self.frame_bytes = self.frames.numel()
        self.loaded = True

    def batch(self, rows: torch.Tensor, generator: torch.Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(observations as the env shows them, channels first; logits; value; policy-loss weight;
        the source's depth grid, or None). With a `generator` (training batches of a shift), each
        sample's frame stack is moved whole by its own (dy, dx) in [-shift, shift]^2, the edge rows
        and columns repeated into the gap: DrQ's random shift, in integers (uint8 frames stay exact)."""
        # index_select on (N, C*H*W) rows copies whole frames: 2x faster than indexing the 4-D tensor
        # with a 2-D index (RGB-D batch of 256: 5.9 against 12.4 ms, 17-19 % of a training step before).
        n, c, h, w = self.frames.shape
        obs = torch.index_select(self.frames.view(n, -1), 0, self.stack[rows].flatten())
        obs = obs.view(len(rows), self.frame_stack * c, h, w)  # (B, k*C, H, W), oldest frame first
        pad, (h, w) = self.shift, (h - 2 * self.shift, w - 2 * self.shift)  # the frames' padding, the env's size
        if generator is None:
            obs = obs[:, :, pad:pad + h, pad:pad + w]
        else:
            dy, dx = torch.randint(0, 2 * pad + 1, (2, len(rows)), generator=generator).tolist()
            obs = torch.stack([obs[i, :, y:y + h, x:x + w] for i, (y, x) in enumerate(zip(dy, dx))])
        grid = self.grid[rows] if self.grid is not None else None
        return (obs.contiguous(memory_format=torch.channels_last), self.logits[rows], self.value[rows],
                self.weight[rows], grid)

    def train_dataloader(self):
        return Batches(self, self.train_rows, self.batch_size, shuffle=True, generator=self.generator,
                       shifted=self.shift > 0)

    def val_dataloader(self):
        return Batches(self, self.val_rows, 1024, shuffle=False, generator=torch.Generator())

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"])


def marginal_logits(source, nav: np.ndarray, logits: np.ndarray, bearings: int = 36) -> np.ndarray:
    """(N, A) logits of the source's action distribution at each state of `nav` (its views) averaged
    over `bearings` target bearings spread evenly around the drone: what the source does there not
    knowing where the target is (its way round the obstacles it sees, and its turns on average),
    which the student's frames can tell. The logits are log-probabilities shifted to the mean of
    the source's own `logits` at each state, as eq. 2's squared error compares logits, not their
    softmax."""
    turns = np.linspace(-1.0, 1.0, bearings, endpoint=False, dtype=np.float32)  # bearing / pi
    out = np.empty_like(logits)
    for start in range(0, len(nav), 2048):
        x = np.repeat(nav[start:start + 2048, None], bearings, 1)  # (n, K, D)
        x[..., -1] = turns  # the view's last entry is the bearing (views.nav_view)
        with torch.no_grad():
            lg, _ = logits_and_value(source.policy, torch.from_numpy(x.reshape(-1, nav.shape[1])))
        p = torch.softmax(lg.float(), -1).view(len(x), bearings, -1).mean(1)
        out[start:start + 2048] = p.clamp_min(1e-8).log().numpy()
    return out - out.mean(-1, keepdims=True) + logits.mean(-1, keepdims=True)


# The target's bearing over pi that search labels assume: a quarter turn to the left, out of the camera's
# 60 degrees, where the source turns left in place or flying (forward_left / yaw_left on 91 % of RGB seed 1's
# hidden states, against 46 % left and 38 % right turns of its own labels there).
SEARCH_BEARING = 0.5


def search_logits(source, nav: np.ndarray, bearing: float = SEARCH_BEARING) -> np.ndarray:
    """(N, A) logits of the source at each state of `nav` (its views) with the target's bearing set to
    `bearing`: where the student cannot see the target, one consistent sweep that its frames can tell,
    instead of turns towards a bearing they cannot. One batch: the source is a small MLP."""
    x = nav.copy()
    x[:, -1] = bearing  # the view's last entry is the bearing (views.nav_view)
    with torch.no_grad():
        logits, _ = logits_and_value(source.policy, torch.from_numpy(x))
    return logits.float().numpy()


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
    """The auxiliary head of PretrainConfig.depth_aux: the actor's features -> the source's 16x12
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
        self.log("train/policy_loss", policy_loss, on_epoch=True, on_step=False, batch_size=n)
        self.log("train/value_loss", value_loss, on_epoch=True, on_step=False, batch_size=n)
        if depth_loss is None:
            return policy_loss + value_loss
        self.log("train/depth_loss", depth_loss, on_epoch=True, on_step=False, batch_size=n)
        return policy_loss + value_loss + self.depth_aux * depth_loss

    def validation_step(self, batch, batch_idx):
        policy_loss, value_loss, depth_loss = self._losses(batch)
        n = len(batch[0])
        self.log("val/policy_loss", policy_loss, batch_size=n)
        self.log("val/value_loss", value_loss, batch_size=n)
        self.log("val/loss", policy_loss + value_loss, prog_bar=True, batch_size=n)
        if depth_loss is not None:
            self.log("val/depth_loss", depth_loss, batch_size=n)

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
    for batch in dm.val_dataloader():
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
        depth_head: DepthHead | None = None, resume: bool = False, run: RunState | None = None
        ) -> dict[str, Any]:
    """Train `policy` (and `depth_head`, with fs.depth_aux) in place on `dm` under early stopping; it
    ends with the best checkpoint's weights. Lightning's checkpoints and metrics go to `folder`.

    Each epoch saves checkpoints/last.ckpt (weights, Adam, the schedule, early stopping's count, the
    batches' generator, the seconds so far, `run`'s) and then `run.save`; the fit's end removes it. `resume`
    continues a killed fit from its last.ckpt, if it has one."""
    t0 = time.perf_counter()
    dm.setup()
    module = PretrainModule(policy, fs.learning_rate, fs.lr_schedule, fs.warmup_epochs, fs.schedule_epochs,
                            steps_per_epoch=len(dm.train_dataloader()), depth_head=depth_head,
                            depth_aux=fs.depth_aux)
    checkpoints, logs = folder / "checkpoints", folder / "logs"
    last = checkpoints / "last.ckpt" if resume and (checkpoints / "last.ckpt").is_file() else None
    resumed = {}
    if last is None:  # a fit from its start: nothing of an earlier one stays beside it
        for stale in (checkpoints, logs):
            shutil.rmtree(stale, ignore_errors=True)
    else:
        try:
            kept = torch.load(last, map_location="cpu", weights_only=True)
            if not isinstance(kept, dict) or not isinstance(kept.get("epoch"), int):
                raise ValueError("no epoch")
        except Exception as err:  # torch raises several types on a truncated or altered file
            raise RunError(f"{last}: unreadable ({type(err).__name__}); the fit cannot resume from it: run the "
                           "command again with --overwrite") from None
        keep_metrics(logs, kept)
        resumed = {"resumed_after_epoch": kept["epoch"] + 1}  # the epochs the killed fit kept
    before = val_losses(module, dm)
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
        max_epochs=fs.max_epochs, accelerator=fs.accelerator, devices=1, precision=precision(fs),
        # every row on disk as it is logged (a few per epoch): a killed fit keeps its metrics
        logger=CSVLogger(folder, name="", version="logs", flush_logs_every_n_steps=1),
        # last after best: last.ckpt holds the best checkpoint's record of its own epoch
        callbacks=[early_stopping, schedule_end, clock, checkpoint, LastCheckpoint(checkpoints, run),
                   LearningRateMonitor("epoch")],
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0,
        log_every_n_steps=1, deterministic=False)
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=last)
    except SystemExit:  # Lightning's answer to Ctrl-C, after it shut down: the epochs saved are kept
        raise KeyboardInterrupt from None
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
              "seconds_per_epoch": round(fit_seconds / max(1, trainer.current_epoch), 3),
              "samples": {"train": len(dm.train_rows), "val": len(dm.val_rows)},
              "load_seconds": round(dm.load_seconds, 3), **resumed,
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


def load_init(model, init: str | Path, task: str, cfg: EnvConfig) -> str:
    """Copy a Phase 2 run's weights (its fit, before any --temperature) into `model`."""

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
    """Round k (DAgger): the agent flies `fs.round_episodes` episodes, the source labels them, and the
    fit goes on from the current weights over all data so far, with a cosine of `fs.round_epochs`;
    the data so far and the round's record. A round that a killed run finished is taken as it is, one
    it began goes on from its flight (if complete) and its fit's last checkpoint."""
    folder = out / f"round-{k}"
    record = finished_round(folder, model.policy, depth_head)
    run.start_round(k)
    beta = fs.round_beta * fs.round_beta_decay ** (k - 1)
    flown = Dataset(fly_round(model, fs.temperature, source, folder, fs.round_episodes, seed, k, workers,
                             beta) if record is None else Path(record["dataset"]))
    dm = TransferDataModule([*dm.paths, flown.root], dm.sensor, batch_size=dm.batch_size, seed=seed,
                            frame_stack=dm.frame_stack, gap_weight=dm.gap_weight, gap_labels=dm.gap_labels,
                            shift=dm.shift, depth_grid=dm.depth_grid)
    if record is not None:
        return dm, record
    run.save(0)
    fitted = fit(model.policy, dm, folder, dataclasses.replace(fs, schedule_epochs=fs.round_epochs), progress,
                 depth_head, resume=True, run=run)
    mixed = {"beta": beta, "source_steps": sum(e["source_steps"] for e in flown.manifest["episodes"])} if beta else {}
    record = {"round": k, "dataset": str(flown.root), "episodes": len(flown.episodes), "steps": len(flown),
              "flight_success_rate": flown.manifest["success_rate"], **mixed,  # with round_beta, the mixture's
              "flight_seconds": flown.manifest["collect_seconds"], **fitted,
              "seconds": round(run.wall() - run.round_start, 3)}
    write_json(folder / ROUND_RECORD, record)
    return dm, record


def fit_summary(history: list[dict[str, Any]], dm: TransferDataModule, inputs: list) -> dict[str, Any]:
    """The summary of a Phase 2 run's fits: its epochs and last fit, and the data it fitted; the
    rounds' flights (the datasets after `inputs`) are env steps of the method, added to its dataset's."""
    last, flown = history[-1], dm.datasets[len(inputs):]
    totals = dataset_totals(inputs)
    relabel = sum(len(d) for d in flown)
    return {"epochs": sum(h["epochs"] for h in history), "best_epoch": last["best_epoch"],
            "stopped_by": last["stopped_by"], "device": last["device"], "precision": last.get("precision"),
            "seconds_per_epoch": last["seconds_per_epoch"],
            "load_seconds": last.get("load_seconds", 0.0), "samples": last["samples"], "frame_stack": dm.frame_stack,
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

    `settings` (default PretrainConfig()) with `changes` to its fields (e.g. `max_epochs=2`):

    `precision` "bf16-mixed" (bfloat16 autocast) with channels-last frames trains 2.4x faster on a
    CPU with AVX512-BF16 or AMX (1,630 against 675 samples/s, 3 RGB frames) and 9-15x slower on one
    without (AVX2: emulated); "32-true" is plain float32; "auto" (the default) picks by the device.
    `min_delta` is the least fall of the validation loss that counts as better and resets the
    patience (0 is the paper's rule, any fall; see MIN_DELTA).
    `temperature` below 1 sharpens the saved policy (`sharpen`): it samples from softmax(logits / T),
    the source's own policy at temperature T where the fit is good; the validation losses are the fit's.
    `frame_stack` (default: the dataset's env config) sets the target task's observation: a
    dataset holds single frames, so one serves any stack depth. Several datasets of one world
    (a collection and its relabel rounds) train together; the summary sums their steps and seconds.
    `lr_schedule`, `warmup_epochs`, `schedule_epochs`: see PretrainModule ("constant" is the paper's).
    `accelerator` "auto" trains on a GPU where there is one (Lightning's choice), else the CPU;
    model.zip is saved from the CPU either way.
    `init` starts from a Phase 2 run's weights instead of a fresh network.
    `rounds` K > 0 adds K relabel rounds (DAgger, Ross et al. 2011) after the fit: in each, the
    agent flies `round_episodes` episodes (with `workers` processes), the source labels them, and
    the fit continues from the current weights on all data so far, with a cosine of `round_epochs`.
    `gap_weight`: see TransferDataModule. The paper's Phase 2 is rounds 0.
    `round0` takes round 0 from a finished Phase 2 run of the same dataset, sensor and seed (rounds
    0) instead of fitting it again: its weights, and its epochs and seconds, which the summary counts
    (with rounds 0, the run is that fit at another temperature).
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
                            gap_weight=settings.gap_weight, gap_labels=settings.gap_labels, shift=settings.shift,
                            depth_grid=settings.depth_aux > 0)
    cfg = _world(dm, env_cfg)
    earlier = check_round0(round0, dm, seed) if round0 is not None else {}
    source = dataset_source(dm.datasets[0]) if settings.rounds else None
    names = [str(p) for p in dm.paths]
    data = names[0] if len(names) == 1 else names
    config = {"phase": "pretrain", "dataset": data, "sensor": sensor, "task": task, "seed": seed,
              **settings.to_dict(), "init": init and str(init), "round0": round0 and str(round0),
              "frame_stack": dm.frame_stack, "env": cfg.to_dict(),
              "train_episodes": dm.train_episodes, "val_episodes": dm.val_episodes}
    out, state = open_run(out, config, overwrite, resume, required=RunState.FIELDS)
    if state is not None:
        state["resumed"] = [*state["resumed"], {"round": state["round"], "epochs": state["epochs"],
                                                "utc": utc_now()}]
    run = RunState(out, state, t0, cpu0)
    L.seed_everything(seed, verbose=False)
    model = build_policy(task, cfg, settings.arch, seed)
    if init is not None:
        load_init(model, init, task, cfg)
    # A round after a round0 from another run starts its head afresh: that run's head was not kept.
    depth_head = DepthHead(model.policy) if settings.depth_aux else None
    inputs = list(dm.datasets)
    if round0 is not None:
        load_init(model, round0, task, cfg)
        history = [round0_record(round0, earlier)]
    else:
        record = finished_round(out, model.policy, depth_head)
        if record is None:
            record = {"round": 0, "dataset": data, **fit(model.policy, dm, out, settings, progress, depth_head,
                                                         resume=True, run=run)}
            write_json(out / ROUND_RECORD, record)
        history = [record]
    for k in range(1, settings.rounds + 1):
        dm, record = relabel_round(k, model, dm, out, settings, progress, source, seed, workers, depth_head, run)
        history.append(record)
    sharpen(model.policy, settings.temperature)
    model.dronekt["trained_from"] = data
    save_agent(model, out / "model.zip")
    summary = {"phase": "pretrain", "task": task, "sensor": sensor, "arch": settings.arch, "seed": seed,
               "dataset": data, "temperature": settings.temperature,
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
