"""Phase 2 on Lightning's DDP: each rank fits a disjoint share of every epoch, rank 0 alone writes the run."""

import json
import os
import subprocess
import sys

import pytest
import torch

from dronekt.pipeline.agents.checkpoints import load_agent
from dronekt.pipeline.aids import Rounds
from dronekt.pipeline.config import PretrainConfig
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.ppo import evaluate


@pytest.mark.parametrize("world", [2, 3])
def test_each_rank_takes_a_disjoint_share_of_an_epochs_samples(tiny_dataset, world):
    dm = TransferDataModule(tiny_dataset, "depth", batch_size=16, seed=0)
    dm.setup()
    one = dm.train_dataloader().epoch_rows()  # one device: every training sample once
    assert sorted(one.tolist()) == sorted(dm.train_rows.tolist())
    shares = []
    for rank in range(world):
        dm.generator.manual_seed(0)  # every rank's generator is seeded alike: the same order
        dm.rank, dm.world = rank, world
        batches = dm.train_dataloader()
        shares.append(batches.epoch_rows().tolist())
        assert len(batches) == -(-len(shares[-1]) // 16)
    n, padded = len(dm.train_rows), -len(dm.train_rows) % world
    assert {len(s) for s in shares} == {(n + padded) // world}  # as many batches on every rank
    assert set().union(*shares) == set(dm.train_rows.tolist())  # the whole epoch between them
    assert sum(len(s) for s in shares) - len(set().union(*shares)) == padded  # disjoint but the wrap-round
    val = []
    for rank in range(world):  # validation: each rank its share as it falls, the losses reduced across ranks
        dm.rank = rank
        val += dm.val_dataloader().epoch_rows().tolist()
    assert sorted(val) == sorted(dm.val_rows.tolist())
    assert len(dm.val_dataloader(shared=False).epoch_rows()) == len(dm.val_rows)  # after the fit: all of them


def test_ddp_settings_are_checked_and_one_device_is_recorded_as_before():
    assert "devices" not in PretrainConfig().to_dict()  # config.json as before DDP: old runs still resume
    recorded = PretrainConfig(devices=2, strategy="ddp").to_dict()
    assert (recorded["devices"], recorded["strategy"]) == (2, "ddp")
    assert PretrainConfig.from_dict(recorded) == PretrainConfig(devices=2, strategy="ddp")
    with pytest.raises(ValueError, match="relabel rounds fly on one machine"):
        PretrainConfig(devices=2, rounds=Rounds(count=1))
    with pytest.raises(ValueError, match="devices must be a positive integer, got 0"):
        PretrainConfig(devices=0)
    with pytest.raises(ValueError, match="strategy must be auto or ddp, got 'fsdp'"):
        PretrainConfig(strategy="fsdp")


def test_pretrain_on_two_cpu_processes_writes_one_run_that_loads_and_flies(tiny_dataset, tmp_path):
    out = tmp_path / "runs" / "ddp"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE")}
    # Lightning's DDP launcher starts rank 1 as a process of the same command line.
    done = subprocess.run([sys.executable, "-m", "dronekt.pipeline.cli", "pretrain", "--dataset", str(tiny_dataset),
                           "--sensor", "depth", "--out", str(out), "--accelerator", "cpu", "--devices", "2",
                           "--strategy", "ddp", "--max-epochs", "2", "--eval-episodes", "0", "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("depth/nature_cnn: 2 epochs") == 1  # rank 0 reports, rank 1 says nothing
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["ddp"]
    summary = json.loads((out / "summary.json").read_text())
    fit = summary["rounds"][0]
    assert fit["world_size"] == 2 and fit["samples"]["train_per_rank"] == -(-fit["samples"]["train"] // 2)
    assert json.loads((out / "config.json").read_text())["devices"] == 2
    model, meta = load_agent(out / "model.zip")
    assert all(torch.isfinite(p).all() for p in model.policy.parameters())
    assert evaluate(model, meta, episodes=1)["episodes"] == 1
