"""Phase 2's decoded dataset on disk, and the frames it gathers from it.

Each shard is decoded once into arrays: the camera's frames channels first (`rgb.npy`, N x 3 x H x W,
and the depth view `depth.npy`, N x 1 x H x W, both uint8 as the env shows them) and the labels
(`labels.npz`), in a folder named by the shard's sha256 under `cache_root()`. Every sensor, frame stack,
architecture and fit reads them again without decoding MCAP, and a changed shard (another sha256) gets
a folder of its own. `dronekt dataset clean DIR` removes a dataset's folders.

FrameStore gathers the frames of a batch: from memory, where the decoded frames fit Phase 2's memory
budget, else from the files, read frame by frame (os.pread), so that resident memory does not grow
with the dataset (a memory map's pages would count in it as they are touched).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import torch

from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.errors import DatasetError
from dronekt.pipeline.sim.views import depth_u8, target_in_view

CACHE_ENV = "DRONEKT_CACHE"  # where decoded shards go (default ~/.cache/dronekt)
LABELS = ("episode", "step", "logits", "value", "source_obs")
CHANNELS = {"rgb": ("rgb",), "depth": ("depth",), "rgbd": ("rgb", "depth")}  # a view's files, in channel order


def cache_root() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "dronekt") / "decoded"


def shard_folder(ds: Dataset, shard: str) -> Path:
    return cache_root() / ds.shards[shard]["sha256"]


def decoded(ds: Dataset, shard: str) -> Path:
    """The folder of a shard's decoded arrays, decoding the shard first if it has none. Written into a
    temporary folder and renamed, so that a killed decode leaves nothing that looks finished."""
    folder = shard_folder(ds, shard)
    ds.check_shard(shard)  # the shard is still the one its folder was decoded from (its sha256)
    if (folder / "labels.npz").is_file():
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    f = ds.load([e.index for e in ds.episodes if e.shard == shard])
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name[:12]}-", dir=folder.parent))
    try:
        np.save(tmp / "rgb.npy", np.ascontiguousarray(f.rgb.transpose(0, 3, 1, 2)))
        np.save(tmp / "depth.npy", np.ascontiguousarray(depth_u8(f.depth_mm, f.far_mm).transpose(0, 3, 1, 2)))
        np.savez(tmp / "labels.npz", seen=target_in_view(f.rgb), **{k: getattr(f, k) for k in LABELS})
        os.replace(tmp, folder)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (folder / "labels.npz").is_file():  # another process finished the same shard first: keep its
            raise
    return folder


def read_array(path: Path, mmap: bool = False):
    """A decoded file (.npy, memory-mapped with `mmap`; or .npz: its arrays read now), or a DatasetError that
    says how to decode it again."""
    try:
        data = np.load(path, mmap_mode="r" if mmap else None)
        return {k: data[k] for k in data.files} if path.suffix == ".npz" else data
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise DatasetError(f"{path}: a damaged decoded shard ({type(err).__name__}: {err}); remove it with "
                           "`dronekt dataset clean` to decode it again") from None


def seen_steps(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(episode, seen) of each of the dataset's steps in (episode, step) order, `seen` whether the target
    shows in that step's frame (views.target_in_view): from the decoded shards, decoding any that have
    none, so that no more than one shard's frames are in memory at once."""
    parts = [read_array(decoded(ds, s) / "labels.npz") for s in sorted(ds.shards)]
    episode, step, seen = (np.concatenate([part[k] for part in parts]) for k in ("episode", "step", "seen"))
    order = np.lexsort((step, episode))
    return episode[order], seen[order]


def clean(ds: Dataset) -> list[Path]:
    """Remove the decoded folders of a dataset's shards; the folders removed."""
    removed = [shard_folder(ds, s) for s in sorted(ds.shards) if shard_folder(ds, s).is_dir()]
    for folder in removed:
        shutil.rmtree(folder)
    return removed


def memory_budget_gb() -> float | None:
    """Phase 2's default frame budget: half the memory the system has available now (Linux's
    MemAvailable), so that a dataset too large for the machine trains from disk instead of failing;
    None (always in memory) where the system does not say."""
    try:
        with open("/proc/meminfo") as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return None
    return kb * 1024 / 2e9


class FrameStore:
    """The frames of one image view over several decoded shards, in one row order (`order`: row r is frame
    order[r] of the shards' frames end to end), padded by `pad` pixels with their edges repeated (Phase
    2's random shift). Held as one tensor where the padded frames take at most `max_gb` (None: always),
    else each batch reads its frames from the files."""

    def __init__(self, folders: list[Path], view: str, order: np.ndarray, pad: int = 0, max_gb: float | None = None):
        self.view, self.pad = view, pad
        self.files = [[folder / f"{name}.npy" for name in CHANNELS[view]] for folder in folders]
        self.heads = [[_header(p) for p in parts] for parts in self.files]  # (data offset, shape) of each file
        self.c = sum(shape[1] for _, shape in self.heads[0])
        self.h, self.w = self.heads[0][0][1][2:]
        self.starts = np.concatenate([[0], np.cumsum([heads[0][1][0] for heads in self.heads])])
        self.order = np.asarray(order, dtype=np.int64)
        self.frame_bytes = len(self.order) * self.c * (self.h + 2 * pad) * (self.w + 2 * pad)
        self.in_memory = max_gb is None or self.frame_bytes <= max_gb * 1e9
        self.frames = torch.from_numpy(self._held()) if self.in_memory else None
        self._handles = [] if self.in_memory else [[os.open(p, os.O_RDONLY) for p in parts] for parts in self.files]

    def __len__(self) -> int:
        return len(self.order)

    def _held(self) -> np.ndarray:
        """All frames in row order, padded, in one array filled shard by shard from the files' memory maps:
        its peak is the array and one shard (a concatenation would hold each frame two or three times)."""
        p, h, w = self.pad, self.h, self.w
        frames = np.empty((len(self.order), self.c, h + 2 * p, w + 2 * p), np.uint8)
        where = np.empty_like(self.order)
        where[self.order] = np.arange(len(self.order))  # the row of each of the shards' frames
        for k, parts in enumerate(self.files):
            rows, c0 = where[self.starts[k]:self.starts[k + 1]], 0
            for path in parts:
                part = read_array(path, mmap=True)
                frames[rows, c0:c0 + part.shape[1], p:p + h, p:p + w] = part
                c0 += part.shape[1]
                del part
        if p:  # the edges repeated outwards, rows then columns, as np.pad's "edge" mode does
            frames[:, :, :p, p:p + w] = frames[:, :, p:p + 1, p:p + w]
            frames[:, :, p + h:, p:p + w] = frames[:, :, p + h - 1:p + h, p:p + w]
            frames[:, :, :, :p] = frames[:, :, :, p:p + 1]
            frames[:, :, :, p + w:] = frames[:, :, :, p + w - 1:p + w]
        return frames

    def _padded(self, frames: np.ndarray) -> np.ndarray:
        if not self.pad:
            return frames
        p = self.pad
        return np.pad(frames, ((0, 0), (0, 0), (p, p), (p, p)), mode="edge")

    def gather(self, rows: torch.Tensor) -> torch.Tensor:
        """Frames `rows` as (len(rows), C, H + 2 pad, W + 2 pad) uint8."""
        if self.frames is not None:  # index_select on (N, C*H*W) rows copies whole frames: 2x faster than
            n = len(self.frames)  # indexing the 4-D tensor with a 2-D index (RGB-D batch of 256: 5.9 against 12.4 ms)
            return torch.index_select(self.frames.view(n, -1), 0, rows).view(len(rows), *self.frames.shape[1:])
        wanted = self.order[rows.numpy()]
        unique, back = np.unique(wanted, return_inverse=True)
        out = np.empty((len(unique), self.c, self.h, self.w), np.uint8)
        part = np.searchsorted(self.starts, unique, side="right") - 1
        for i, (k, local) in enumerate(zip(part, unique - self.starts[part])):
            c0 = 0
            for fd, (offset, shape) in zip(self._handles[k], self.heads[k]):
                size = shape[1] * self.h * self.w
                data = os.pread(fd, size, offset + int(local) * size)
                if len(data) != size:
                    raise DatasetError(f"{self.files[k][0].parent}: a decoded shard is shorter than its header says; "
                                       "remove it with `dronekt dataset clean` to decode it again")
                out[i, c0:c0 + shape[1]] = np.frombuffer(data, np.uint8).reshape(shape[1], self.h, self.w)
                c0 += shape[1]
        return torch.from_numpy(self._padded(out)[back])

    def close(self) -> None:
        for parts in getattr(self, "_handles", []):
            for fd in parts:
                os.close(fd)
        self._handles = []

    def __del__(self) -> None:
        self.close()


def _header(path: Path) -> tuple[int, tuple[int, ...]]:
    """(byte offset of the data, shape) of a uint8 C-order .npy file."""
    with open(path, "rb") as f:
        major, _ = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read(f)
        if dtype != np.uint8 or fortran:
            raise DatasetError(f"{path}: not a decoded frame file (uint8, C order); remove it with "
                               "`dronekt dataset clean`")
        return f.tell(), shape
