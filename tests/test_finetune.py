"""Phase 3 and the whole chain: real PPO from real pre-trained weights; `make smoke`."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from dronekt.pipeline.agents.checkpoints import load_agent, pretrained_run
from dronekt.pipeline.agents.policies import logits_and_value
from dronekt.pipeline.aids import FinetuneAids
from dronekt.pipeline.config import ppo_config
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.errors import ConfigError, RunError
from dronekt.pipeline.phases.datamodule import TransferDataModule
from dronekt.pipeline.phases.finetune import ActorRamp, Distillation, actor_parameters, finetune
from dronekt.pipeline.phases.ppo import SourceView
from dronekt.pipeline.phases.pretrain import pretrain
from dronekt.pipeline.sim.env import DroneEnv
from dronekt.pipeline.sim.views import NAV_DIM, target_in_view

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def pretrained(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("pt") / "rgb"
    pretrain(tiny_dataset, "rgb", out, max_epochs=2, eval_episodes=0)
    return out


class FirstOutputs(BaseCallback):
    """Records the PPO policy's outputs on fixed frames before any update."""

    def __init__(self, obs):
        super().__init__()
        self.obs = obs

    def _on_training_start(self) -> None:
        with torch.no_grad():
            self.outputs = logits_and_value(self.model.policy, self.obs)

    def _on_step(self) -> bool:
        return True


def test_finetuning_starts_from_the_pretrained_weights(pretrained, tmp_path):
    model, _ = load_agent(pretrained)
    obs = torch.randint(0, 256, (8, *model.observation_space.shape), dtype=torch.uint8,
                        generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = logits_and_value(model.policy, obs)
    probe = FirstOutputs(obs)
    result = finetune(pretrained, 0, tmp_path / "ft", ppo_config("tiny", max_steps=128), callbacks=[probe])
    for a, b in zip(probe.outputs, expected):
        assert torch.equal(a, b)
    s = result.summary
    assert s["phase"] == "finetune" and s["task"] == "search-rgb" and s["pretrained"] == str(pretrained)
    assert s["total_seconds"] == pytest.approx(s["collect_seconds"] + s["pretrain_seconds"] + s["finetune_seconds"],
                                               abs=0.01)
    assert s["total_timesteps"] == s["dataset_steps"] + s["finetune_timesteps"]
    after, meta = load_agent(result.run_dir)
    with torch.no_grad():
        assert not np.allclose(logits_and_value(after.policy, obs)[0], expected[0])  # PPO did update it
    # Each checkpoint's card says what it was trained from: the Phase 2 run, and that run's dataset.
    assert meta["trained_from"] == str(pretrained) and meta["task"] == "search-rgb"
    pre_card = json.loads((pretrained / "model.card.json").read_text())
    assert pre_card["trained_from"] == json.loads((pretrained / "summary.json").read_text())["dataset"]


def test_another_sensor_or_a_non_pretraining_run_is_refused(pretrained, tiny_source, tmp_path):
    with pytest.raises(ValueError, match="sensor 'rgb'.*not 'depth'"):
        finetune(pretrained, 0, tmp_path / "a", ppo_config("tiny"), sensor="depth")
    with pytest.raises(ValueError, match="not a pre-training run"):
        finetune(tiny_source, 0, tmp_path / "b", ppo_config("tiny"))
    with pytest.raises(FileNotFoundError, match="summary.json"):
        finetune(tmp_path / "nothing", 0, tmp_path / "c", ppo_config("tiny"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_finetune_cli_changes_ppo_fields_over_the_finetune_defaults(pretrained, tmp_path, capsys):
    from dronekt.pipeline.cli import main

    out = tmp_path / "plain-ppo"
    assert main(["finetune", "--pretrained", str(pretrained), "--config", "tiny", "--max-steps", "128", "--out",
                 str(out), "--no-progress", "--learning-rate", "3e-4", "--target-kl", "None",
                 "--ent-coef", "0.01"]) == 0
    ppo = json.loads((out / "config.json").read_text())["ppo"]
    assert ppo["learning_rate"] == 3e-4 and ppo["target_kl"] is None and ppo["ent_coef"] == 0.01
    for bad, named in [(["--lr", "1"], "--lr"), (["--target-kl", "small"], "target-kl"),
                       (["--share-features", "yes"], "yes")]:
        assert main(["finetune", "--pretrained", str(pretrained), "--config", "tiny", "--out", str(tmp_path / "bad"),
                     *bad]) == 2
        assert named in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_make_smoke_runs_the_chain_in_one_folder(tmp_path):
    venv = Path(sys.executable).parent.parent
    # -o: never reinstall into the venv running this test (a checkout's newer pyproject.toml would
    # make `install` point the venv's editable install at that checkout). No SMOKE_DIR: the recipe
    # makes one temporary folder, and every phase must find the one before it there.
    proc = subprocess.run(["make", "-s", "-o", f"{venv}/.installed", "smoke", f"VENV={venv}", "WORKERS=2"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "RERUN_ANALYTICS": "0", "TMPDIR": str(tmp_path)})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    [folder] = [Path(line.rsplit(" ", 1)[1]) for line in proc.stdout.splitlines() if "outputs in" in line]
    assert folder.parent == tmp_path
    tmp_path = folder
    for phase, files in {
        "source": ["model.zip", "summary.json", "progress.csv", "config.json", "command.txt"],
        "dataset": ["manifest.json", "shard-00000.mcap"],
        "pretrain": ["model.zip", "summary.json", "checkpoints/best.ckpt", "logs/metrics.csv", "config.json"],
        "finetune": ["model.zip", "summary.json", "progress.csv", "config.json", "command.txt"],
    }.items():
        for name in files:
            assert (tmp_path / phase / name).is_file(), f"{phase}/{name}"
    summary = json.loads((tmp_path / "finetune" / "summary.json").read_text())
    assert summary["phase"] == "finetune" and summary["pretrain_epochs"] >= 1
    assert "success rate" in proc.stdout


def test_critic_warmup_trains_only_the_critic_and_is_off_by_default(pretrained, tmp_path):
    """Two tiny iterations: frozen for both, the actor ends as pre-trained and the critic does not;
    without the option (the paper's fine-tuning, `proposed`) both learn."""
    before = {k: v.clone() for k, v in load_agent(pretrained)[0].policy.state_dict().items()}
    actor = ("pi_features_extractor.", "mlp_extractor.policy_net.", "action_net.")

    def changed(run):
        after = load_agent(run)[0].policy.state_dict()
        moved = {k for k in before if not torch.equal(before[k], after[k])}
        return any(k.startswith(actor) for k in moved), any(k.startswith(("vf_", "value_net.")) for k in moved)

    ppo = ppo_config("tiny", max_steps=256)  # 2 iterations of 128 steps
    warm = finetune(pretrained, 0, tmp_path / "warm", ppo, critic_warmup=2)
    assert changed(warm.run_dir) == (False, True)
    assert warm.summary["critic_warmup"] == 2
    assert warm.summary["iterations"] == 2 and warm.summary["timesteps"] == 256  # the frozen iterations count
    plain = finetune(pretrained, 0, tmp_path / "plain", ppo)
    assert changed(plain.run_dir) == (True, True) and plain.summary["critic_warmup"] == 0
    with pytest.raises(ValueError, match="critic_warmup"):
        finetune(pretrained, 0, tmp_path / "bad", ppo, critic_warmup=-1)


def test_the_actor_ramp_damps_the_first_actor_update_after_the_warmup_and_is_off_by_default(pretrained, tmp_path):
    """Two tiny iterations, the first critic-only: the second update is the actor's first. Damped to
    1/3 (ramp 2), the actor ends a third of the way from its pre-trained weights to where the same
    update takes it undamped; the critic's update is untouched."""
    p0 = [p.detach().clone() for p in actor_parameters(load_agent(pretrained)[0].policy)]
    ppo = ppo_config("tiny", max_steps=256)  # 2 iterations of 128 steps
    plain = finetune(pretrained, 0, tmp_path / "plain", ppo, critic_warmup=1)
    ramp = finetune(pretrained, 0, tmp_path / "ramp", ppo, critic_warmup=1, actor_ramp=2)
    full, damped = (load_agent(r.run_dir)[0].policy for r in (plain, ramp))
    moved = [not torch.equal(a, b) for a, b in zip(p0, actor_parameters(full))]
    assert any(moved)
    for a, b, c in zip(p0, actor_parameters(full), actor_parameters(damped)):
        assert torch.allclose(c, a + (b - a) / 3, atol=1e-6)
    critic = [k for k in full.state_dict() if k.startswith(("vf_", "value_net."))]
    assert critic and all(torch.equal(full.state_dict()[k], damped.state_dict()[k]) for k in critic)
    assert ramp.summary["actor_ramp"] == 2 and ramp.summary["actor_ramp_fractions"] == [round(1 / 3, 6)]
    assert "actor_ramp" not in plain.summary
    assert [ActorRamp(2, after=1).fraction(u) for u in (1, 2, 3, 4)] == [1.0, 1 / 3, 2 / 3, 1.0]
    with pytest.raises(ValueError, match="actor_ramp"):
        finetune(pretrained, 0, tmp_path / "bad", ppo, actor_ramp=-1)


def test_the_source_view_of_each_step_is_that_of_the_state_the_action_was_taken_in():
    """`source_obs` and `source_seen` belong to the pre-step state: its nav view, and whether the
    target shows in any frame of the agent's stack of it. Yawing in place sweeps the target in
    and out of the camera, so both answers occur."""
    env = SourceView(DroneEnv(task="search-depth", config="tiny", extra_views=("nav", "rgb8")))
    k = env.unwrapped.cfg.frame_stack

    def shows() -> bool:
        return bool(target_in_view(env.unwrapped.observe(("rgb8",))["rgb8"][None])[0])

    _, info = env.reset(seed=5)
    before, stack, answers = info["views"]["nav"], [shows()] * k, set()
    assert "rgb8" not in info["views"]  # the wrapper keeps the frames it reads to itself
    for _ in range(40):
        _, _, terminated, truncated, info = env.step(3)  # yaw_left
        assert np.array_equal(info["source_obs"], before) and info["source_obs"].shape == (194,)
        assert info["source_seen"] == any(stack)
        answers.add(info["source_seen"])
        before, stack = info["views"]["nav"], [*stack[1:], shows()]
        if terminated or truncated:
            break
    assert answers == {True, False}
    env.close()
    with pytest.raises(ConfigError, match="rgb8"):
        SourceView(DroneEnv(task="search-depth", config="tiny", extra_views=("nav",)))


def test_the_distillation_gap_weight_leaves_the_hidden_states_out_of_the_term(pretrained, tiny_dataset):
    """The term's gradient at gap weight 0 is that of the KL over the states that show the target
    alone; with every state hidden it adds nothing, and at 1 it is the plain mean over all."""
    model, _, _ = pretrained_run(pretrained)
    dm = TransferDataModule(tiny_dataset, "rgb", val_fraction=0.5)
    dm.setup()
    obs = dm.batch(torch.arange(8))[0]
    targets = torch.log_softmax(torch.randn(8, model.action_space.n, generator=torch.Generator().manual_seed(0)), -1)
    seen = torch.tensor([True, False] * 4)

    def term_gradient(gap_weight: float, shown: torch.Tensor):
        d = Distillation(source=None, weight=1.0, iterations=1, gap_weight=gap_weight)
        d.init_callback(model)
        d.current, d.targets, d.batch, d.sums = 1.0, targets, (obs, torch.arange(8)), []
        d.weights = torch.where(shown, 1.0, gap_weight)
        model.policy.zero_grad(set_to_none=True)
        d.add_gradient()
        return model.policy.action_net.weight.grad

    def kl_gradient(rows: torch.Tensor):
        model.policy.zero_grad(set_to_none=True)
        agent = torch.log_softmax(model.policy.get_distribution(obs[rows]).distribution.logits, -1)
        (targets[rows].exp() * (targets[rows] - agent)).sum(-1).mean().backward()
        return model.policy.action_net.weight.grad

    assert torch.allclose(term_gradient(0.0, seen), kl_gradient(seen), atol=1e-6)
    assert torch.allclose(term_gradient(1.0, seen), kl_gradient(torch.ones(8, dtype=torch.bool)), atol=1e-6)
    assert not term_gradient(0.0, torch.zeros(8, dtype=torch.bool)).any()
    assert not torch.allclose(kl_gradient(seen), kl_gradient(~seen))  # the two halves pull differently


def test_distillation_pulls_the_agent_to_the_source_and_is_off_by_default(pretrained, tiny_dataset, tmp_path):
    """Three tiny iterations with a weight that dwarfs PPO's loss: on the source's own states the
    agent ends closer to the source's action distribution than without the term."""
    source, _ = load_agent(json.loads((tiny_dataset / "manifest.json").read_text())["source"]["path"])
    dm = TransferDataModule(tiny_dataset, "rgb", val_fraction=0.5)
    dm.setup()
    ds = Dataset(tiny_dataset)
    obs = dm.batch(torch.arange(len(ds)))[0]
    nav = torch.tensor(np.array([r["step"].source_obs for e in ds.episodes for r in ds.steps(e.index)]))

    def kl_to_source(run):
        agent, _ = load_agent(run)
        with torch.no_grad():
            target = torch.log_softmax(logits_and_value(source.policy, nav)[0], -1)
            mine = torch.log_softmax(logits_and_value(agent.policy, obs)[0], -1)
        return float((target.exp() * (target - mine)).sum(-1).mean())

    ppo = ppo_config("tiny", max_steps=384)
    taught = finetune(pretrained, 0, tmp_path / "taught", ppo, distill=50.0, distill_iterations=2)
    plain = finetune(pretrained, 0, tmp_path / "plain", ppo)
    assert kl_to_source(taught.run_dir) < 0.8 * kl_to_source(plain.run_dir)
    s = taught.summary
    assert s["distill"] == 50.0 and len(s["distill_kl"]) == 2  # 0 after two updates
    assert plain.summary["distill"] == 0 and "distill_kl" not in plain.summary
    with pytest.raises(ValueError, match="distill"):
        finetune(pretrained, 0, tmp_path / "bad", ppo, distill=-1.0)
    with pytest.raises(ValueError, match="distill_gap_weight 0.*off"):
        finetune(pretrained, 0, tmp_path / "bad", ppo, distill_gap_weight=0.0)


class RolloutLogits(BaseCallback):
    """The policy's logits on fixed frames at the start of each rollout (after the aids' changes)."""

    def __init__(self, obs):
        super().__init__()
        self.obs, self.logits = obs, []

    def _on_rollout_start(self) -> None:
        with torch.no_grad():
            self.logits.append(logits_and_value(self.model.policy, self.obs)[0].clone())

    def _on_step(self) -> bool:
        return True


def test_anneal_takes_a_sharpened_policy_back_to_temperature_1_and_is_off_by_default(pretrained, tiny_dataset,
                                                                                    tmp_path):
    sharp = tmp_path / "sharp"  # the same fit, saved at T = 0.5 (no new fit: round0 with no rounds)
    pretrain(tiny_dataset, "rgb", sharp, round0=pretrained, aids=dict(temperature=0.5), eval_episodes=0)
    env = DroneEnv(view="rgb", config="tiny")
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    env.close()
    model = load_agent(sharp)[0]
    frames = model.policy.obs_to_tensor(obs)[0]
    with torch.no_grad():
        start = logits_and_value(model.policy, frames)[0]
    # The actor frozen throughout (critic warm-up), only the temperature moves the logits:
    # 0.5, 0.75, 1, 1 over 4 rollouts, so the logits scale by 1, 2/3, 1/2, 1/2.
    probe = RolloutLogits(frames)
    run = finetune(sharp, 0, tmp_path / "anneal", ppo_config("tiny", max_steps=4 * 128), critic_warmup=4, anneal=2,
                   callbacks=[probe])
    assert run.summary["anneal_temperatures"] == [0.5, 0.75, 1.0, 1.0] and run.summary["anneal"] == 2
    for logits, factor in zip(probe.logits, [1, 2 / 3, 1 / 2, 1 / 2]):
        assert torch.allclose(logits, start * factor, atol=1e-4)
    with torch.no_grad():  # the saved agent is the unsharpened one
        saved = logits_and_value(load_agent(run.run_dir)[0].policy, frames)[0]
    assert torch.allclose(saved, start / 2, atol=1e-4)
    plain = RolloutLogits(frames)  # off by default: the sharpened policy flies as saved
    quiet = finetune(sharp, 0, tmp_path / "plain", ppo_config("tiny", max_steps=128), critic_warmup=1,
                     callbacks=[plain])
    assert torch.allclose(plain.logits[0], start)
    assert "anneal" not in quiet.summary and "anneal_temperatures" not in quiet.summary
    with pytest.raises(ValueError, match="anneal"):
        finetune(sharp, 0, tmp_path / "bad", ppo_config("tiny"), anneal=-1)


class RolloutValues(BaseCallback):
    """The buffer's values after each rollout (once the aids have made them) and the source's view of
    each of its rows. Raises at the first step of rollout `crash`, if given, as a killed run would end."""

    def __init__(self, crash: int | None = None):
        super().__init__()
        self.crash, self.rollouts, self.values, self.nav = crash, 0, [], None

    def _on_rollout_start(self) -> None:
        self.rollouts += 1
        buffer = self.model.rollout_buffer
        self.nav = np.zeros((buffer.buffer_size, buffer.n_envs, NAV_DIM), np.float32)

    def _on_step(self) -> bool:
        if self.rollouts == self.crash:
            raise RuntimeError("crash")
        if "source_obs" in self.locals["infos"][0]:
            self.nav[self.model.rollout_buffer.pos] = [info["source_obs"] for info in self.locals["infos"]]
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.values.append((buffer.values.copy(), self.nav.copy(), buffer.observations.copy()))


def test_the_source_critic_values_the_states_from_the_sources_view_and_is_off_by_default(pretrained, tiny_dataset,
                                                                                      tmp_path):
    """The first rollout's values are the source's own on its view of each state; the critic then
    learns (its saved weights differ from the source's); a resumed run needs its checkpoint's critic.
    While the actor is frozen, the agent flies the same episodes with it as without it. Without the
    option the camera critic values the states, as in the paper."""
    source, _ = load_agent(json.loads((tiny_dataset / "manifest.json").read_text())["source"]["path"])
    ppo = ppo_config("tiny", max_steps=256)  # 2 iterations of 128 steps
    probe, plain = RolloutValues(), RolloutValues()
    run = finetune(pretrained, 0, tmp_path / "critic", ppo, source_critic=True, critic_warmup=1, callbacks=[probe])
    finetune(pretrained, 0, tmp_path / "plain", ppo, critic_warmup=1, callbacks=[plain])
    assert np.array_equal(probe.values[1][2], plain.values[1][2])  # the second rollout: after a critic's fit
    values, nav, obs = probe.values[0]
    with torch.no_grad():
        expected = logits_and_value(source.policy, torch.from_numpy(nav.reshape(-1, NAV_DIM)))[1]
        frames = torch.from_numpy(obs.reshape(-1, *obs.shape[2:]))
        camera = logits_and_value(load_agent(pretrained)[0].policy, frames)[1]
    assert np.allclose(values.reshape(-1), expected.numpy(), atol=1e-5)
    assert not np.allclose(values.reshape(-1), camera.numpy(), atol=1e-3)  # the paper's critic values them otherwise
    s = run.summary
    assert s["source_critic"] is True and len(s["source_critic_value_loss"]) == 2
    critic = torch.load(run.run_dir / "source-critic.pt", weights_only=True)["critic"]
    assert not torch.equal(critic["1.weight"], source.policy.value_net.weight)  # it learnt

    assert FinetuneAids().source_critic is False  # the paper's critic

    out, lost = tmp_path / "crashed", tmp_path / "lost"
    with pytest.raises(RuntimeError, match="crash"):
        finetune(pretrained, 0, out, ppo, source_critic=True, callbacks=[RolloutValues(crash=2)])
    assert (out / "checkpoint" / "source-critic-1.pt").is_file()
    shutil.copytree(out, lost)
    resumed = finetune(pretrained, 0, out, ppo, source_critic=True, resume=True)
    assert resumed.summary["iterations"] == 2 and resumed.summary["resumed"][0]["iteration"] == 1
    assert len(resumed.summary["source_critic_value_loss"]) == 1  # the one fit since the resume
    (lost / "checkpoint" / "source-critic-1.pt").unlink()
    with pytest.raises(RunError, match="source-critic-1.pt: no such file"):
        finetune(pretrained, 0, lost, ppo, source_critic=True, resume=True)
