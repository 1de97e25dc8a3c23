"""Phase 2's data: the Phase 1 datasets as Lightning batches of (o^T, the source's logits and value).

A dataset holds single frames; a batch stacks them as the target task's observation, so one dataset
serves every frame stack, sensor and architecture.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from dronekt.pipeline.agents.checkpoints import load_agent
from dronekt.pipeline.agents.policies import logits_and_value
from dronekt.pipeline.checks import check_gap_labels, check_number, check_shift
from dronekt.pipeline.config import SENSORS, world_diff
from dronekt.pipeline.data.cache import FrameStore, decoded, memory_budget_gb, read_array
from dronekt.pipeline.data.dataset import Dataset, dataset_source
from dronekt.pipeline.errors import ConfigError, DatasetError
from dronekt.pipeline.sim.env import ACTION_NAMES
from dronekt.pipeline.sim.views import NAV_GRID, stack_index


def check_sensor(sensor: str) -> str:
    if sensor not in SENSORS:
        raise ConfigError(f"unknown sensor {sensor!r}; choose from {list(SENSORS)}")
    return sensor


class Batches:
    """Shuffled mini-batches straight from in-memory tensors: no DataLoader workers, no per-sample calls.

    Frames are kept once; each batch gathers its samples' frame stacks (the env's observations).
    Under DDP (`data.shard()`: this rank and the world size), every rank draws the same order from the
    same seeded generator and takes every world-th sample of it from its rank on: disjoint shares, as
    torch's DistributedSampler gives. `shared` ("train") wraps the order round to a multiple of the world
    so that every rank takes as many batches (a rank short of one would hang the others); ("val") each
    rank takes its share as it falls, the losses being reduced across ranks; (None) every rank all rows."""

    def __init__(self, data: TransferDataModule, rows: torch.Tensor, batch_size: int, shuffle: bool,
                 generator: torch.Generator, shifted: bool = False, shared: str | None = None) -> None:
        self.data = data
        self.rows = rows
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.shifted = shifted  # each batch randomly shifted by data.shift (batch, from generator)
        self.generator = generator
        self.shared = shared

    def share(self, rows: torch.Tensor) -> torch.Tensor:
        """This rank's rows of `rows` (all of them on one device)."""
        rank, world = self.data.shard() if self.shared else (0, 1)
        if world == 1:
            return rows
        if self.shared == "train" and len(rows) % world:
            rows = torch.cat([rows, rows[:world - len(rows) % world]])
        return rows[rank::world]

    def __len__(self) -> int:
        return math.ceil(len(self.share(self.rows)) / self.batch_size)

    def epoch_rows(self) -> torch.Tensor:
        """This rank's rows for the next epoch, in their order (drawn from the generator when shuffled)."""
        rows = self.rows[torch.randperm(len(self.rows), generator=self.generator)] if self.shuffle else self.rows
        return self.share(rows)

    def __iter__(self):
        rows = self.epoch_rows()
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
    auxiliary target of PretrainAids.depth_aux).
    `max_memory_gb`: the frames are held in memory if they take at most this much (None: half the memory
    available, shared among the fit's ranks: data.cache.memory_budget_gb), else
    each batch reads its frames from the decoded shards on disk; the batches are the same either way.
    """

    def __init__(self, datasets: str | Path | Sequence[str | Path], sensor: str, batch_size: int = 256,
                 val_fraction: float = 0.1, seed: int = 0, frame_stack: int | None = None,
                 gap_weight: float = 1.0, gap_labels: str = "source", shift: int = 0,
                 depth_grid: bool = False, max_memory_gb: float | None = None) -> None:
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
        self.max_memory_gb = None if max_memory_gb is None else check_number("max_memory_gb", max_memory_gb)
        self.datasets = [Dataset(p) for p in self.paths]
        first = self.datasets[0].env_config
        # The target task's config: the datasets' world with this stack depth (EnvConfig checks it).
        self.env_config = first if frame_stack is None else dataclasses.replace(first, frame_stack=frame_stack)
        self.frame_stack = self.env_config.frame_stack
        for ds in self.datasets:
            self._check(ds)
        self.train_episodes, self.val_episodes = self.split()
        self.loaded, self.load_seconds = False, 0.0
        self.rank, self.world = 0, 1  # the fit's rank and world size (devices x nodes): each rank's batches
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
        """The samples' labels in memory, and their frames in a FrameStore: from each shard's decoded
        arrays (data.cache, decoded once), held in memory if they fit `max_memory_gb`, else read per batch."""
        if self.loaded:
            return
        t0 = time.perf_counter()
        folders, order, stacks, logits, values, is_val, seen, relabel, nav = [], [], [], [], [], [], [], [], []
        offset = 0
        for ds, val_episodes in zip(self.datasets, self.val_episodes):
            shards = [decoded(ds, s) for s in sorted(ds.shards)]
            parts = [read_array(folder / "labels.npz") for folder in shards]
            label = {k: np.concatenate([part[k] for part in parts]) for k in ("episode", "step", "logits", "value",
                                                                               "seen")}
            # the dataset's steps in (episode, step) order, as Dataset.load gives them
            perm = np.lexsort((label["step"], label["episode"]))
            label = {k: v[perm] for k, v in label.items()}
            if not (np.isfinite(label["logits"]).all() and np.isfinite(label["value"]).all()):
                raise DatasetError(f"{ds.root}: NaN or infinite labels (logits or value)")
            if label["logits"].shape[1] != len(ACTION_NAMES):
                raise DatasetError(f"{ds.root}: logits of {label['logits'].shape[1]} actions, the task has "
                                   f"{len(ACTION_NAMES)}")
            folders += shards
            order.append(perm + offset)  # frame rows in the shards' files, end to end over the datasets
            stack = stack_index(label["episode"], self.frame_stack)
            seen.append(label["seen"][stack].any(1))  # in any frame the student sees at this step
            relabel.append(np.full(len(stack), ds.manifest.get("kind") == "relabel"))
            stacks.append(stack + offset)
            logits.append(label["logits"])
            values.append(label["value"])
            if self.gap_labels != "source" or self.depth_grid:  # the source's views
                nav.append(np.concatenate([part["source_obs"] for part in parts])[perm])
            is_val.append(np.isin(label["episode"], val_episodes))
            offset += len(perm)
        # With a shift, each frame's edges are repeated `shift` pixels out once, not in every batch, so that
        # batch() crops each sample's window from the frames it gathers.
        budget = self.max_memory_gb
        if budget is None and (free := memory_budget_gb()) is not None:
            budget = free / self.world  # under DDP every rank holds its own frames
        self.store = FrameStore(folders, self.sensor, np.concatenate(order), pad=self.shift, max_gb=budget)
        self.stack = torch.from_numpy(np.concatenate(stacks))
        self.logits, self.value = torch.from_numpy(np.concatenate(logits)), torch.from_numpy(np.concatenate(values))
        self.seen, self.relabel = torch.from_numpy(np.concatenate(seen)), torch.from_numpy(np.concatenate(relabel))
        self.weight = torch.where(self.relabel & ~self.seen, self.gap_weight, 1.0).float()
        nav = np.concatenate(nav) if nav else None
        # the source's view opens with its depth grid over [0, 1] (views.nav_view)
        self.grid = torch.from_numpy(nav[:, :math.prod(NAV_GRID)]) if self.depth_grid else None
        if self.gap_labels != "source":
            hidden = ~self.seen
            source, _ = load_agent(dataset_source(self.datasets[0]))
            views = nav[hidden.numpy()]
            labels = (marginal_logits(source, views, self.logits[hidden].numpy()) if self.gap_labels == "marginal"
                      else search_logits(source, views))
            self.logits[hidden] = torch.from_numpy(labels)
        val = np.concatenate(is_val)
        self.train_rows = torch.from_numpy(np.flatnonzero(~val))
        self.val_rows = torch.from_numpy(np.flatnonzero(val))
        self.load_seconds = time.perf_counter() - t0
        self.frame_bytes = self.store.frame_bytes
        self.loaded = True

    @property
    def frames(self) -> torch.Tensor | None:
        """The frames as one (N, C, H, W) tensor where they are held in memory (padded for a shift), else None."""
        return self.store.frames

    def batch(self, rows: torch.Tensor, generator: torch.Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(observations as the env shows them, channels first; logits; value; policy-loss weight;
        the source's depth grid, or None). With a `generator` (training batches of a shift), each
        sample's frame stack is moved whole by its own (dy, dx) in [-shift, shift]^2, the edge rows
        and columns repeated into the gap: DrQ's random shift, in integers (uint8 frames stay exact)."""
        obs = self.store.gather(self.stack[rows].flatten())
        _, c, h, w = obs.shape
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

    def shard(self) -> tuple[int, int]:
        """(this process's rank, the world size) of the fit, which fit() sets: (0, 1) on one device."""
        return self.rank, self.world

    def train_dataloader(self):
        return Batches(self, self.train_rows, self.batch_size, shuffle=True, generator=self.generator,
                       shifted=self.shift > 0, shared="train")

    def val_dataloader(self, shared: bool = True):
        """The validation batches: this rank's share under DDP, or (`shared` False) all of them."""
        return Batches(self, self.val_rows, 1024, shuffle=False, generator=torch.Generator(),
                       shared="val" if shared else None)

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
