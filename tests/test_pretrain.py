"""Phase 2: Lightning pre-training of SB3 policies from one dataset, for every sensor and architecture."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from dronekt.pipeline.agents.checkpoints import load_agent
from dronekt.pipeline.agents.policies import ARCHS, features_logits_and_value, logits_and_value
from dronekt.pipeline.config import env_config
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.data.format import MANIFEST, write_manifest
from dronekt.pipeline.data.writer import ShardWriter
from dronekt.pipeline.errors import DatasetError
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.fit import DepthHead, PretrainModule, build_policy, native_bf16
from dronekt.pipeline.phases.pretrain import pretrain
from dronekt.pipeline.sim.env import DroneEnv
from dronekt.pipeline.sim.views import NAV_GRID
from dronekt.schemas.dronekt_pb2 import Step


@pytest.fixture(scope="module")
def rgbd_run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain") / "rgbd"
    return out, pretrain(tiny_dataset, "rgbd", out, max_epochs=3, eval_episodes=3)


def test_model_zip_equals_the_lightning_checkpoint(rgbd_run, tiny_dataset):
    out, summary = rgbd_run
    dm = TransferDataModule(tiny_dataset, "rgbd")
    dm.setup()
    obs = dm.batch(dm.val_rows[:16])[0]
    ppo = PPO.load(out / "model.zip", device="cpu")
    module = PretrainModule(build_policy("search-rgbd", dm.env_config, "nature_cnn", 1).policy)
    state = torch.load(out / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    module.load_state_dict(state["state_dict"])
    with torch.no_grad():
        a = logits_and_value(ppo.policy, obs)
        b = module(obs)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    assert summary["epochs"] == 3 and 0 <= summary["success_rate"] <= 1
    for key in ["epochs", "wall_seconds", "val_policy_loss", "val_value_loss", "samples"]:
        assert key in summary
    assert (out / "logs" / "metrics.csv").is_file()


def test_a_temperature_sharpens_the_saved_policy_only(tiny_dataset, tmp_path):
    out = tmp_path / "t"
    s = pretrain(tiny_dataset, "depth", out, max_epochs=1, eval_episodes=0, aids=dict(temperature=0.5))
    assert s["temperature"] == 0.5 and json.loads((out / "config.json").read_text())["temperature"] == 0.5
    dm = TransferDataModule(tiny_dataset, "depth")
    dm.setup()
    obs = dm.batch(dm.val_rows[:16])[0]
    module = PretrainModule(build_policy("search-depth", dm.env_config, "nature_cnn", 0).policy)
    module.load_state_dict(torch.load(out / "checkpoints" / "best.ckpt", map_location="cpu",
                                      weights_only=True)["state_dict"])
    with torch.no_grad():
        logits, value = logits_and_value(PPO.load(out / "model.zip", device="cpu").policy, obs)
        fit_logits, fit_value = module(obs)
    torch.testing.assert_close(logits, fit_logits / 0.5)  # the saved policy: the fit at T = 0.5
    assert torch.equal(value, fit_value) and torch.equal(logits.argmax(-1), fit_logits.argmax(-1))
    with pytest.raises(ValueError, match="temperature must be a number from 1e-06 to 100, got -1"):
        pretrain(tiny_dataset, "depth", tmp_path / "bad", aids=dict(temperature=-1))
    assert not (tmp_path / "bad").exists()  # refused before the run folder is made


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("sensor", ["depth", "rgbd", "rgb"])
def test_short_pretraining_lowers_the_validation_loss(tiny_dataset, tmp_path, sensor, arch):
    # A warm-up keeps the first steps small: at the paper's constant 5e-4 from the first step, RGB-D's value
    # loss on the tiny dataset's 2 validation episodes rose above the untrained network's.
    s = pretrain(tiny_dataset, sensor, tmp_path / "r", arch=arch, max_epochs=8, eval_episodes=0, batch_size=32,
                 aids=dict(lr_schedule="cosine", schedule_epochs=8))
    before = s["untrained_val_policy_loss"] + s["untrained_val_value_loss"]
    assert s["val_policy_loss"] + s["val_value_loss"] < before
    channels = {"depth": 1, "rgb": 3, "rgbd": 4}[sensor] * s["frame_stack"]
    assert PPO.load(tmp_path / "r" / "model.zip").observation_space.shape[0] == channels


def test_a_fall_below_min_delta_does_not_reset_the_patience(tiny_dataset, tmp_path):
    # Epoch 1 beats "no loss yet"; no later fall is 1e9, so patience 1 stops the run after epoch 2
    # (the checkpoint still keeps the lower of the two losses).
    s = pretrain(tiny_dataset, "depth", tmp_path / "d", max_epochs=8, patience=1, min_delta=1e9, eval_episodes=0)
    assert s["epochs"] == 2 and s["best_epoch"] in (1, 2)
    assert json.loads((tmp_path / "d" / "config.json").read_text())["min_delta"] == 1e9


def test_one_dataset_serves_another_stack_depth(tiny_dataset, tiny_source, tmp_path):
    s = pretrain(tiny_dataset, "rgb", tmp_path / "k1", frame_stack=1, max_epochs=1, eval_episodes=2)
    model = PPO.load(tmp_path / "k1" / "model.zip")
    assert s["frame_stack"] == 1 and model.observation_space.shape == (3, 84, 84)
    assert model.dronekt["env_config"]["frame_stack"] == 1  # evaluation and fine-tuning build this env
    from dronekt.pipeline.data.collect import collect

    m = collect(tiny_source, episodes=1, out=tmp_path / "relabel", actor=tmp_path / "k1")  # flies single frames
    assert m["env_config"]["frame_stack"] == 1 and m["counts"]["episodes"] == 1
    with pytest.raises(ValueError, match="frame_stack must be a positive integer, got 0"):
        TransferDataModule(tiny_dataset, "rgb", frame_stack=0)


def test_split_is_by_episode(tiny_dataset):
    dm = TransferDataModule(tiny_dataset, "rgb", seed=3)
    (train,), (val,) = dm.train_episodes, dm.val_episodes
    assert set(train).isdisjoint(val)
    assert sorted(train + val) == sorted(e.index for e in dm.datasets[0].episodes)
    dm.setup()
    frames = dm.datasets[0].load(val)
    newest = dm.batch(dm.val_rows)[0][:, -3:]  # the last frame of each stack is the step's own
    assert torch.equal(newest, torch.from_numpy(frames.view("rgb").transpose(0, 3, 1, 2).copy()))


def test_training_observations_are_the_envs(tiny_dataset):
    """Replaying a logged episode in the target env shows exactly the frame stacks Phase 2 trains on."""
    dm = TransferDataModule(tiny_dataset, "rgbd")
    dm.setup()
    ds = dm.datasets[0]
    episode = ds.episodes[1]
    frames = ds.load([episode.index])
    env = DroneEnv(task="search-rgbd", config=ds.env_config)
    obs, _ = env.reset(seed=episode.seed)
    start = sum(e.length for e in ds.episodes if e.index < episode.index)  # rows are in episode order
    stacks = dm.batch(torch.arange(start, start + episode.length))[0]
    assert dm.frame_stack == 3 and stacks.shape[1] == 12
    for t, action in enumerate(frames.action):
        assert torch.equal(stacks[t], torch.from_numpy(obs.transpose(2, 0, 1).copy())), f"step {t}"
        obs, *_ = env.step(int(action))
    env.close()


def test_shifted_training_stacks_are_the_envs_moved_whole_and_validation_is_not(tiny_dataset):
    """--aids.shift: every training sample is its frame stack moved by one (dy, dx) within the shift, the
    edges repeated (np.pad "edge"); the shifts vary; validation batches and shift 0 are untouched."""
    pad = 3
    dm = TransferDataModule(tiny_dataset, "rgbd", batch_size=64, shift=pad)
    dm.setup()
    (obs, logits, *_), = [next(iter(dm.train_dataloader()))]
    first = torch.randperm(len(dm.train_rows), generator=torch.Generator().manual_seed(dm.seed))
    rows = dm.train_rows[first[:64]]  # the first batch's samples
    plain = dm.batch(rows)[0].numpy()
    assert torch.equal(logits, dm.logits[rows])
    moves = set()
    for x, y in zip(obs.numpy(), plain):
        padded = np.pad(y, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        found = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                 if np.array_equal(padded[:, dy:dy + y.shape[1], dx:dx + y.shape[2]], x)]
        assert found, "a sample is not its stack moved within the shift"
        moves.add(found[0])
    assert len(moves) > 10  # 49 possible moves over 64 samples
    val = next(iter(dm.val_dataloader()))[0]
    assert torch.equal(val, dm.batch(dm.val_rows[:1024])[0])
    unshifted = TransferDataModule(tiny_dataset, "rgbd", batch_size=64)
    unshifted.setup()
    assert torch.equal(next(iter(unshifted.train_dataloader()))[0], dm.batch(rows)[0])


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_the_depth_aux_loss_fits_the_sources_depth_grid_through_the_actors_features(tiny_dataset, tmp_path):
    """--aids.depth-aux W: W x ||g - h(f(o))||^2 joins the training loss, g the source's 16x12 depth grid of
    the state (its view's first entries), f the actor's features; the critic's do not feel it, early
    stopping watches eq. 2 + eq. 3 alone, the head stays out of model.zip, and 0 (the paper's) adds nothing."""
    dm = TransferDataModule(tiny_dataset, "rgb", depth_grid=True)
    dm.setup()
    frames = Dataset(tiny_dataset).load()
    assert torch.equal(dm.grid, torch.from_numpy(frames.source_obs[:, :NAV_GRID[0] * NAV_GRID[1]]))
    policy = build_policy("search-rgb", dm.env_config, "nature_cnn", 0).policy
    head = DepthHead(policy)
    module = PretrainModule(policy, depth_head=head, depth_aux=2.0)
    batch = dm.batch(dm.train_rows[:32])
    policy_loss, value_loss, depth = module.per_sample(batch)
    features, _, _ = features_logits_and_value(policy, batch[0])
    assert torch.allclose(depth, ((head(features) - batch[4]) ** 2).sum(-1))
    loss = module.training_step(batch, 0)
    assert loss.item() == pytest.approx((policy_loss.mean() + value_loss.mean() + 2.0 * depth.mean()).item(), rel=1e-5)
    policy.zero_grad()
    depth.mean().backward()
    assert policy.pi_features_extractor.cnn[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.vf_features_extractor.parameters())
    assert all(p.grad is None for p in policy.action_net.parameters())
    # Off: no grid in the batches, no depth term.
    plain = TransferDataModule(tiny_dataset, "rgb")
    plain.setup()
    assert plain.batch(plain.train_rows[:4])[4] is None
    assert PretrainModule(policy).per_sample(plain.batch(plain.train_rows[:4]))[2] is None
    # A run: the head learns the grid, the validation loss stays eq. 2 + eq. 3, model.zip is the policy's.
    out = tmp_path / "aux"
    s = pretrain(tiny_dataset, "rgb", out, max_epochs=4, aids=dict(warmup_epochs=0, depth_aux=1.0), eval_episodes=0)
    assert s["val_depth_loss"] < s["untrained_val_depth_loss"]
    with open(out / "logs" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["val/loss"]]
    assert all(float(r["val/loss"]) == pytest.approx(float(r["val/policy_loss"]) + float(r["val/value_loss"]),
                                                      rel=1e-5) for r in rows)
    model, _ = load_agent(out / "model.zip")
    assert not any("depth" in name for name in model.policy.state_dict())
    assert "val_depth_loss" not in pretrain(tiny_dataset, "rgb", tmp_path / "paper", max_epochs=1, eval_episodes=0)


def _edit_manifest(src, tmp_path, **changes):
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    m = json.loads((dst / MANIFEST).read_text())
    m.update(changes)
    (dst / MANIFEST).write_text(json.dumps(m))
    return dst


def test_view_the_dataset_lacks(tiny_dataset, tmp_path):
    ds = _edit_manifest(tiny_dataset, tmp_path, views=["rgb"])
    with pytest.raises(DatasetError, match="not 'depth'"):
        pretrain(ds, "depth", tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_action_count_and_env_config_that_do_not_fit(tiny_dataset, tmp_path):
    ds = _edit_manifest(tiny_dataset, tmp_path, n_actions=7)
    with pytest.raises(DatasetError, match="n_actions is 7, not the 5 actions"):
        pretrain(ds, "rgb", tmp_path / "r")
    with pytest.raises(DatasetError, match="room_size"):
        pretrain(tiny_dataset, "rgb", tmp_path / "r2", env_cfg=env_config("default"))


def _synthetic(tmp_path, episodes, logit=0.0, n_logits=5):
    """A dataset written by the real writer with crafted labels."""
    root = tmp_path / "synthetic"
    root.mkdir(parents=True)
    cfg = env_config("tiny")
    desc = {"kind": "collect", "env_config": cfg.to_dict(), "n_actions": 5, "views": ["depth", "rgb", "rgbd"],
            "source": {"path": "-", "sha256": "-", "task": "navigation"}}
    shards, eps = [], []
    if episodes:
        env = DroneEnv(view="rgb", config=cfg, extra_views=("rgb8", "depth_mm"))
        writer = ShardWriter(root / "shard-00000.mcap", desc, cfg)
        for k in range(episodes):
            obs, info = env.reset(seed=k)
            start = writer.next_episode_ns()
            for t in range(3):
                writer.write_step(start + t * 100_000_000, Step(episode=k, step=t, logits=[logit] * n_logits,
                                                                               value=1.0),
                                  info["views"]["rgb8"], info["views"]["depth_mm"], *env.pose())
            entry = {"index": k, "shard": writer.path.name, "seed": k, "length": 3, "return": 0.0, "success": False,
                     "start_ns": start, "end_ns": writer.last_ns}
            writer.end_episode(entry)
            eps.append(entry)
        shards.append(writer.close())
        env.close()
    write_manifest(root, desc, shards, eps, complete=True)
    return root


def test_empty_dataset_and_nan_labels(tmp_path):
    with pytest.raises(DatasetError, match="empty"):
        pretrain(_synthetic(tmp_path / "a", 0), "rgb", tmp_path / "r")
    with pytest.raises(DatasetError, match="NaN"):
        pretrain(_synthetic(tmp_path / "b", 3, logit=float("nan")), "rgb", tmp_path / "r")
    s = pretrain(_synthetic(tmp_path / "c", 3), "rgb", tmp_path / "ok", max_epochs=1, eval_episodes=0)
    assert s["samples"] == {"train": 6, "val": 3}


def test_damaged_shard_is_refused_before_training(tiny_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    data = bytearray((ds / "shard-00001.mcap").read_bytes())
    data[100] ^= 1
    (ds / "shard-00001.mcap").write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="shard-00001.mcap"):
        pretrain(ds, "rgb", tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_relabel_round_flies_the_target_agent_and_keeps_source_labels(rgbd_run, tiny_source, tmp_path):
    """A DAgger round: the pre-trained target agent flies, the source labels each state it reaches."""
    from dronekt.pipeline.agents.checkpoints import load_agent
    from dronekt.pipeline.agents.policies import policy_logits, policy_outputs
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.data.dataset import Dataset

    out = tmp_path / "relabel"
    m = collect(tiny_source, episodes=2, out=out, workers=1, actor=rgbd_run[0])
    assert m["kind"] == "relabel" and m["actor"]["task"] == "search-rgbd" and m["actor"]["sha256"]
    ds = Dataset(out)
    assert ds.episodes[0].seed == 3_000_000
    source, _ = load_agent(tiny_source)
    actor, _ = load_agent(rgbd_run[0])
    env = DroneEnv(task="search-rgbd", config=ds.env_config)
    obs, _ = env.reset(seed=ds.episodes[0].seed)
    for record in ds.steps(ds.episodes[0].index):
        step = record["step"]
        assert step.actor == "target"
        np.testing.assert_allclose(step.actor_logits, policy_outputs(actor, obs)[0], atol=1e-5)
        # the actor's logits alone (two CNNs: the critic's is not run) are its full pass's, bit for bit
        assert not actor.policy.share_features_extractor
        np.testing.assert_array_equal(policy_logits(actor, obs), policy_outputs(actor, obs)[0])
        np.testing.assert_allclose(step.logits, policy_outputs(source, np.array(step.source_obs, np.float32))[0],
                                   atol=1e-5)
        obs, *_ = env.step(step.action)
    env.close()

    from dronekt.pipeline.config import env_config, ppo_config
    from dronekt.pipeline.phases.ppo import train

    other = train("navigation", 0, tmp_path / "other", env_config("tiny", room_size=5.0),
                  ppo_config("tiny", max_steps=128)).run_dir
    with pytest.raises(ValueError, match=r"another world.*room_size.*actor 4.0 vs source 5.0"):
        collect(other, episodes=1, out=tmp_path / "x", actor=rgbd_run[0])
    assert not (tmp_path / "x").exists()


def test_a_collection_and_its_relabel_round_train_together(rgbd_run, tiny_dataset, tiny_source, tmp_path):
    """DAgger's aggregation: two datasets pooled, each sample's frame stack from its own episode."""
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.data.dataset import Dataset

    relabel = tmp_path / "relabel"
    collect(tiny_source, episodes=3, out=relabel, actor=rgbd_run[0])
    both = TransferDataModule([tiny_dataset, relabel], "rgbd", seed=1)
    both.setup()
    first, second = Dataset(tiny_dataset), Dataset(relabel)
    assert len(both.train_rows) + len(both.val_rows) == len(first) + len(second)
    # Each dataset split by its own episodes (10 %, at least one): a new round never moves old episodes.
    assert [len(v) for v in both.val_episodes] == [max(1, round(0.1 * len(d.episodes))) for d in (first, second)]
    alone = TransferDataModule(relabel, "rgbd")
    alone.setup()
    rows = torch.arange(len(second))
    assert torch.equal(both.batch(rows + len(first))[0], alone.batch(rows)[0])  # stacks never cross datasets
    assert torch.equal(both.batch(rows + len(first))[1], alone.batch(rows)[1])
    s = pretrain([tiny_dataset, relabel], "rgbd", tmp_path / "r", max_epochs=1, eval_episodes=0)
    assert s["dataset"] == [str(tiny_dataset), str(relabel)] and s["dataset_steps"] == len(first) + len(second)
    assert s["collect_seconds"] == pytest.approx(first.manifest["collect_seconds"] + second.manifest["collect_seconds"])

    other = _synthetic(tmp_path / "other", 2)  # the tiny world with another room
    m = json.loads((other / MANIFEST).read_text())
    m["env_config"]["room_size"] = 5.0
    (other / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"another world than .*room_size"):
        TransferDataModule([tiny_dataset, other], "rgbd")


def test_logits_and_value_are_sb3s_and_bf16_stays_close_to_float32():
    policy = build_policy("search-rgbd", env_config("tiny"), "nature_cnn", 0).policy
    obs = torch.randint(0, 256, (8, *policy.observation_space.shape), dtype=torch.uint8,
                        generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        logits, value = logits_and_value(policy, obs)
        assert torch.allclose(torch.log_softmax(logits, -1), policy.get_distribution(obs).distribution.logits,
                              atol=1e-6)
        assert torch.allclose(value, policy.predict_values(obs).squeeze(-1), atol=1e-6)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # Phase 2's precision: images go to bf16 directly
            logits16, value16 = logits_and_value(policy, obs)
    assert logits16.dtype == torch.bfloat16
    assert torch.allclose(logits16.float(), logits, atol=0.02) and torch.allclose(value16.float(), value, atol=0.02)


def test_lr_factor_warms_up_then_anneals_to_zero():
    from dronekt.pipeline.phases.fit import lr_factor

    f = [lr_factor(step, warmup_steps=4, schedule_steps=20) for step in range(30)]
    assert f[:4] == [0.25, 0.5, 0.75, 1.0]
    assert all(a > b for a, b in zip(f[4:20], f[5:20]))  # the cosine only falls
    assert f[12] == pytest.approx(0.5)  # half way down
    assert f[20:] == [0.0] * 10  # the fit stops: nothing is left to reset the patience


@pytest.mark.parametrize("schedule", ["cosine", "constant"])
def test_the_schedule_sets_adams_rate_at_every_step(tiny_dataset, tmp_path, schedule):
    from dronekt.pipeline.phases.fit import lr_factor

    s = pretrain(tiny_dataset, "depth", tmp_path / "r", max_epochs=4, eval_episodes=0, batch_size=32,
                 learning_rate=2e-3, aids=dict(lr_schedule=schedule, warmup_epochs=1, schedule_epochs=3), patience=10)
    rows = [r for r in csv.DictReader(open(tmp_path / "r" / "logs" / "metrics.csv")) if r.get("lr-Adam")]
    steps = -(-s["samples"]["train"] // 32)  # batches per epoch
    epochs = 3 if schedule == "cosine" else 4  # a cosine fit ends where its rate reaches 0
    expected = [2e-3 * (lr_factor(e * steps, steps, 3 * steps) if schedule == "cosine" else 1) for e in range(epochs)]
    assert [float(r["lr-Adam"]) for r in rows] == pytest.approx(expected)  # the rate each epoch starts at
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert (config["lr_schedule"], config["warmup_epochs"], config["schedule_epochs"]) == (schedule, 1, 3)
    assert s["device"] == "cpu" and 0 < s["cpu_seconds"] and s["seconds_per_epoch"] > 0


def test_phase_2_computes_in_bfloat16_only_where_the_cpu_does_natively(tiny_dataset, tmp_path):
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("reads the CPU's instruction sets from /proc/cpuinfo")
    native = bool(set(cpuinfo.read_text().split()) & {"avx512_bf16", "amx_bf16"})
    assert native_bf16("cpu") == native  # elsewhere (AVX2) bfloat16 is emulated, 9-15x slower
    s = pretrain(tiny_dataset, "depth", tmp_path / "auto", max_epochs=1, eval_episodes=0, accelerator="cpu")
    assert s["precision"] == ("bf16-mixed" if native else "32-true")  # what it trained in, recorded
    s = pretrain(tiny_dataset, "depth", tmp_path / "bf16", max_epochs=1, eval_episodes=0, accelerator="cpu",
                 precision="bf16-mixed")
    assert s["precision"] == "bf16-mixed"  # asked by name: as asked, on any CPU


def test_bad_phase2_settings_are_refused_before_the_run_folder(tiny_dataset, tmp_path):
    for kwargs, message in [({"aids": {"lr_schedule": "step"}}, "aids.lr_schedule 'step' is unknown"),
                            ({"batch_size": 0}, "batch_size must be a positive integer, got 0"),
                            ({"max_epochs": 0}, "max_epochs must be a positive integer, got 0"),
                            ({"aids": {"warmup_epochs": 20, "schedule_epochs": 20}},
                             "aids.warmup_epochs must be below aids.schedule_epochs and rounds.epochs"),
                            ({"aids": {"shift": -1}}, "aids.shift must be an integer from 0 to 16 pixels, got -1"),
                            ({"aids": {"depth_aux": -0.5}}, "aids.depth_aux must be a non-negative number, got -0.5"),
                            ({"aids": {"temperature": 0.5, "shfit": 1}},
                             r"pretrain aids: unknown setting\(s\) \['shfit'\]"),
                            ({"rounds": 1}, "pretrain rounds must be a Rounds, got 1")]:
        with pytest.raises(ValueError, match=message):
            pretrain(tiny_dataset, "depth", tmp_path / "bad", **kwargs)
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['max_epoch'\]"):  # a typo is not ignored
        pretrain(tiny_dataset, "depth", tmp_path / "bad", max_epoch=2)
    assert not (tmp_path / "bad").exists()
