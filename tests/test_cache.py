"""Phase 2's decoded shards on disk (data.cache) and the frames it gathers from them, in memory or from disk."""

import shutil

import numpy as np
import pytest
import torch

from dronekt.pipeline.cli import main
from dronekt.pipeline.data.cache import cache_root, decoded, memory_budget_gb, shard_folder
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.pretrain import pretrain


@pytest.mark.parametrize("sensor, shift", [("depth", 0), ("rgbd", 0), ("rgb", 3)])
def test_frames_read_from_disk_make_the_same_batches_as_frames_in_memory(tiny_dataset, sensor, shift):
    held = TransferDataModule(tiny_dataset, sensor, shift=shift)
    read = TransferDataModule(tiny_dataset, sensor, shift=shift, max_memory_gb=1e-6)  # under one frame
    held.setup(), read.setup()
    assert held.store.in_memory and not read.store.in_memory and read.frames is None
    rows = torch.cat([held.train_rows, held.val_rows])
    a = held.batch(rows, torch.Generator().manual_seed(3) if shift else None)
    b = read.batch(rows, torch.Generator().manual_seed(3) if shift else None)
    assert a[0].shape == (len(rows), held.frame_stack * {"depth": 1, "rgbd": 4, "rgb": 3}[sensor], 84, 84)
    for x, y in zip(a[:4], b[:4]):
        assert torch.equal(x, y)


def test_the_frames_are_the_datasets_own(tiny_dataset):
    # The decoded arrays hold what Dataset.load decodes, in its (episode, step) order: rgb, channels first.
    dm = TransferDataModule(tiny_dataset, "rgb", frame_stack=1)
    dm.setup()
    f = Dataset(tiny_dataset).load()
    assert np.array_equal(dm.frames.numpy(), f.rgb.transpose(0, 3, 1, 2))
    assert np.array_equal(dm.logits.numpy(), f.logits) and np.array_equal(dm.value.numpy(), f.value)


def test_a_shard_is_decoded_once_and_clean_removes_it(tiny_dataset, capsys):
    ds = Dataset(tiny_dataset)
    names = sorted(ds.shards)
    folders = [decoded(ds, s) for s in names]
    assert all(f.parent == cache_root() and f.name == ds.shards[s]["sha256"] for f, s in zip(folders, names))
    stamp = [(f / "rgb.npy").stat().st_mtime_ns for f in folders]
    TransferDataModule(tiny_dataset, "depth").setup()  # another sensor reads the same arrays
    assert [(f / "rgb.npy").stat().st_mtime_ns for f in folders] == stamp
    assert main(["dataset", "clean", str(tiny_dataset)]) == 0
    assert f"removed {len(folders)} decoded shard(s)" in capsys.readouterr().out
    assert not any(f.exists() for f in folders)
    assert main(["dataset", "clean", str(tiny_dataset)]) == 0  # nothing left: nothing to do
    assert "removed 0 decoded shard(s)" in capsys.readouterr().out


def test_a_damaged_decoded_shard_is_refused_in_one_line(tiny_dataset, tmp_path, capsys):
    ds = Dataset(tiny_dataset)
    for s in sorted(ds.shards):
        decoded(ds, s)
    first = shard_folder(ds, sorted(ds.shards)[0]) / "rgb.npy"
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 2])  # cut short: its header still says the full count
    try:
        code = main(["pretrain", "--dataset", str(tiny_dataset), "--sensor", "rgb", "--out", str(tmp_path / "p"),
                     "--config", "tiny", "--max-memory-gb", "1e-6", "--eval-episodes", "0"])
        err = capsys.readouterr().err
        assert code == 2 and "shorter than its header says" in err and "dronekt dataset clean" in err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    finally:
        first.write_bytes(data)


def test_a_fit_streaming_its_frames_is_the_fit_in_memory(tiny_dataset, tmp_path):
    held = pretrain(tiny_dataset, "depth", tmp_path / "held", max_epochs=2, eval_episodes=0)
    read = pretrain(tiny_dataset, "depth", tmp_path / "read", max_epochs=2, eval_episodes=0, max_memory_gb=1e-6)
    assert read["val_policy_loss"] == held["val_policy_loss"] and read["val_value_loss"] == held["val_value_loss"]
    # by default the frames stay in memory where they take at most half of what the system has available
    assert held["frames_in_memory"] and not read["frames_in_memory"] and memory_budget_gb() > 0


def test_a_shard_changed_after_its_decoding_is_refused_not_read_from_the_cache(tiny_dataset, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_dataset, copy)
    ds = Dataset(copy)
    name = sorted(ds.shards)[0]
    decoded(ds, name)  # its arrays in the cache, under the sha256 the manifest gives
    shard = copy / name
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # the same size, another content
    shard.write_bytes(bytes(data))
    assert main(["dataset", "gap", str(copy)]) == 2
    err = capsys.readouterr().err
    assert f"{shard}: sha256 does not match the manifest" in err and len(err.strip().splitlines()) == 1
