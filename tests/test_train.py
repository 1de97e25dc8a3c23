"""Training runs: the stopping rule, the run folder, checkpoints and their errors (real PPO)."""

import csv
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from stable_baselines3 import PPO

from dronekt.pipeline.agents.checkpoints import load_agent, resolve_device
from dronekt.pipeline.cli import main
from dronekt.pipeline.config import env_config, ppo_config
from dronekt.pipeline.phases.ppo import ENDS, PROGRESS_COLUMNS, StoppingRule, act, evaluate, train
from dronekt.pipeline.runinfo import cpu_seconds, steal_fraction
from dronekt.pipeline.sim.env import DroneEnv


@pytest.mark.parametrize("rates, met_at", [
    ([0.9] * 5, 4),
    ([0.95] * 4 + [0.5] + [0.9] * 5, 9),
    ([0.89, 0.9, 0.9, 0.9, 0.9, 0.9], 5),
    ([0.9, 0.9, float("nan"), 0.9, 0.9, 0.9, 0.9, 0.9], 7),
    ([0.9, None, 1.0, 1.0, 1.0, 1.0], None),
    ([1.0] * 4, None),
])
def test_stopping_rule(rates, met_at):
    rule = StoppingRule(0.9, 5)
    met = [rule.update(r) for r in rates]
    assert met.index(True) == met_at if met_at is not None else not any(met)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "nav"
    # threshold 0: every iteration in which an episode ends counts, so the rule stops the run at 5.
    ppo = ppo_config("tiny", max_steps=10_000, success_threshold=0.0)
    return train("navigation", 0, out, env_config("tiny"), ppo)


def test_steal_fraction():
    assert steal_fraction((10, 1000), (30, 1200)) == 0.1  # 20 of 200 jiffies went to other guests
    assert steal_fraction(None, (30, 1200)) is None and steal_fraction((10, 1000), (10, 1000)) is None


def _burn(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_cpu_seconds_count_workers_started_from_the_fork_server():
    # SB3's env subprocesses and collect's pool start from multiprocessing's fork server, so they
    # are not this process's children: os.times() alone would miss them.
    ctx = multiprocessing.get_context("forkserver")
    done = ctx.Event()
    worker = ctx.Process(target=_burn_then_wait, args=(0.6, done))
    worker.start()
    before = cpu_seconds()
    done.wait(30)
    after = cpu_seconds()
    worker.join()
    assert after - before >= 0.4  # the worker's burn, read while it is alive


def _burn_then_wait(seconds: float, done) -> None:
    _burn(seconds)
    done.set()
    time.sleep(0.5)  # alive while the parent reads


FREED = """
import resource, sys, torch
from dronekt.pipeline.phases.ppo import hold_freed_memory
if not hold_freed_memory():
    sys.exit(3)
faults = []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(256, 12, 84, 84)  # an RGB-D batch's input in float32, 87 MB, and its scaled copy
    y = x / 255
    del x, y
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults)
"""


def test_a_freed_batch_is_reused_without_page_faults():
    """An update's tensors are larger than glibc's largest mmap threshold (an RGB-D batch's input: 87 MB);
    held in the heap, the next batch's reuse them without the system mapping and zeroing them again.
    In a fresh process: the test process's heap holds what every test before this one left in it."""
    done = subprocess.run([sys.executable, "-c", FREED], capture_output=True, text=True, timeout=120)
    if done.returncode == 3:
        pytest.skip("not glibc: malloc's settings are the platform's")
    assert done.returncode == 0, done.stderr
    faults = [int(f) for f in done.stdout.split()]
    # the heap's layout settles within a few batches; mapped afresh, every batch would take 42,000
    assert sum(f < 2000 for f in faults[4:]) >= 3, faults


def test_device_auto_is_the_cpu_without_a_gpu_and_nonsense_is_refused():
    import torch

    if not torch.cuda.is_available():
        assert resolve_device("auto", "search-rgb") == "cpu"
        with pytest.raises(ValueError, match="no CUDA GPU on this machine"):
            resolve_device("cuda", "search-rgb")
    assert resolve_device("auto", "navigation") == "cpu"  # the MLP stays on the CPU
    with pytest.raises(ValueError, match="device 'tpu': choose auto, cpu or cuda"):
        resolve_device("tpu", "search-rgb")


def test_tiny_run_writes_every_file(tiny_run):
    out = tiny_run.run_dir
    for name in ["config.json", "command.txt", "git_revision.txt", "model.zip", "progress.csv", "summary.json"]:
        assert (out / name).is_file(), name
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert list(rows[0].keys()) == PROGRESS_COLUMNS
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5]
    assert all(float(r["value_loss"]) > 0 for r in rows)  # each row holds its own update's losses
    assert all(0 <= float(r["collision_rate"]) <= 1 - float(r["success_rate"]) for r in rows)
    assert all(0 <= float(r["cpu_steal"]) < 1 for r in rows)  # the hypervisor's share of the CPU (Linux)
    summary = json.loads((out / "summary.json").read_text())
    for key in ["task", "seed", "converged", "wall_seconds", "timesteps", "iterations", "cpu_steal", "machine"]:
        assert key in summary
    assert summary["cpu_seconds"] > 0 and summary["device"] == "cpu"
    assert summary["converged"] is True and summary["iterations"] == 5 and summary["timesteps"] == 5 * 128
    config = json.loads((out / "config.json").read_text())
    assert config["env"]["room_size"] == env_config("tiny").room_size
    assert summary["resumed"] == [] and not (out / "checkpoint").exists()  # finished: model.zip is enough


def test_a_killed_run_resumes_from_its_checkpoint_without_losing_or_repeating_an_iteration(tmp_path):
    out, n = tmp_path / "killed", 12  # 12 iterations of 128 steps; the rule cannot end it first
    args = ["train", "--task", "navigation", "--config", "tiny", "--max-steps", str(n * 128),
            "--patience", "100", "--out", str(out), "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "dronekt.pipeline.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    state = out / "checkpoint" / "state.json"
    deadline = time.time() + 600
    while time.time() < deadline and not (state.exists() and json.loads(state.read_text())["iteration"] >= 3):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # mid-run: no summary, a checkpoint of a finished iteration
    proc.wait()
    saved = json.loads(state.read_text())
    assert not (out / "summary.json").exists() and saved["iteration"] < n
    assert main([*args[:-3], "--max-steps", "999", "--out", str(out), "--resume"]) == 2  # other settings
    assert json.loads(state.read_text()) == saved  # refused, and nothing touched
    assert main([*args, "--resume"]) == 0
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert [int(r["iteration"]) for r in rows] == list(range(1, n + 1))  # none lost, none twice
    assert [int(r["timesteps"]) for r in rows] == [128 * k for k in range(1, n + 1)]
    assert all(float(a["wall_seconds"]) < float(b["wall_seconds"]) for a, b in zip(rows, rows[1:]))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timesteps"] == n * 128 and summary["iterations"] == n and not summary["converged"]
    (resumed,) = summary["resumed"]
    assert resumed["iteration"] == saved["iteration"] and resumed["timesteps"] == 128 * saved["iteration"]
    assert summary["cpu_seconds"] > saved["cpu_seconds"] and not (out / "checkpoint").exists()
    with pytest.raises(ValueError, match="finished"):
        train("navigation", 0, out, env_config("tiny"), ppo_config("tiny", max_steps=n * 128, patience=100),
              resume=True)


def test_a_checkpoint_has_a_card_beside_it_and_older_zips_still_load(tiny_run, tmp_path):
    card = json.loads((tiny_run.run_dir / "model.card.json").read_text())
    assert card == {"task": "navigation", "view": "nav", "arch": "mlp", "share_features": False,
                    "env_config": env_config("tiny").to_dict(), "trained_from": None}
    old = tmp_path / "old.zip"  # a zip written before cards: its description is inside it
    old.write_bytes((tiny_run.run_dir / "model.zip").read_bytes())
    _, meta = load_agent(old)
    assert meta["task"] == "navigation" and meta["env_config"] == card["env_config"]
    (tmp_path / "old.card.json").write_text(json.dumps({"task": "navigation"}))
    with pytest.raises(ValueError, match=r"old.card.json: a checkpoint card without view, arch"):
        load_agent(old)


def test_step_budget_ends_a_run_not_converged(tmp_path):
    result = train("navigation", 1, tmp_path / "r", env_config("tiny"), ppo_config("tiny", max_steps=256))
    assert result.summary["converged"] is False and result.summary["timesteps"] == 256


def test_run_loads_with_plain_ppo_and_evaluates(tiny_run):
    model = PPO.load(tiny_run.run_dir / "model.zip")
    assert model.observation_space.shape == (194,)
    agent, meta = load_agent(tiny_run.run_dir, task="navigation")
    result = evaluate(agent, meta, episodes=3)
    assert result["episodes"] == 3 and 0.0 <= result["success_rate"] <= 1.0
    assert sum(result["outcomes"].values()) == 3 and set(result["outcomes"]) <= {"success", "collision", "flip",
                                                                                 "altitude", "truncated"}
    assert result["outcomes"].get("success", 0) == round(3 * result["success_rate"])
    # --ends: the same flights (the extra RGB frames change nothing), each end split by the target's sight
    ends = evaluate(agent, meta, episodes=3, ends=True)
    assert {k: ends[k] for k in result} == result
    assert sum(n["seen"] + n["never seen"] for n in ends["ends"].values()) == 3
    assert set(ends["ends"]) <= set(ENDS) and list(ends["ends"]) == [e for e in ENDS if e in ends["ends"]]
    for outcome, end in (("success", "success"), ("truncated", "time-out"), ("flip", "flip")):
        assert result["outcomes"].get(outcome, 0) == sum(ends["ends"].get(end, {}).values())
    collided = sum(sum(n.values()) for e, n in ends["ends"].items() if e.startswith("collision: "))
    assert collided == result["outcomes"].get("collision", 0)


def test_a_temperature_near_zero_flies_the_argmax_policy(tiny_run, tmp_path):
    agent, meta = load_agent(tiny_run.run_dir, task="navigation")
    env = DroneEnv(task="navigation", config=env_config("tiny"))
    try:
        observations = [env.reset(seed=k)[0] for k in range(20)]
    finally:
        env.close()
    # The tiny run's policy is near uniform: sampling at T = 1 would miss the argmax often.
    rng = np.random.default_rng(0)
    assert [act(agent, o, rng, temperature=1e-6) for o in observations] == [act(agent, o, rng, deterministic=True)
                                                                           for o in observations]
    assert evaluate(agent, meta, episodes=1, temperature=0.5)["temperature"] == 0.5
    with pytest.raises(ValueError, match="temperature must be a number from 1e-06 to 100, got 0"):
        evaluate(agent, meta, episodes=1, temperature=0)
    with pytest.raises(ValueError, match="temperature 0.5: .* does not go with deterministic"):
        evaluate(agent, meta, episodes=1, deterministic=True, temperature=0.5)
    assert main(["evaluate", str(tiny_run.run_dir), "--deterministic", "--temperature", "0.5"]) == 2
    assert main(["evaluate", str(tiny_run.run_dir), "--log", str(tmp_path / "log"), "--temperature", "0.5"]) == 2
    assert not (tmp_path / "log").exists()


def test_evaluate_cli_json(tiny_run, capsys):
    assert main(["evaluate", str(tiny_run.run_dir), "--episodes", "2", "--json"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert set(json.loads(line)) >= {"success_rate", "mean_return", "episodes"}


def test_a_sampled_evaluation_repeats_and_matches_its_log(tiny_run, tmp_path, capsys):
    def flights(*extra):
        assert main(["evaluate", str(tiny_run.run_dir), "--episodes", "3", "--json", *extra]) == 0
        r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        return r["success_rate"], r["outcomes"], r["mean_length"], round(r["mean_return"], 4)

    # The tiny run's policy is near uniform, so unseeded draws would fly other episodes each time.
    first = flights()
    assert flights() == first
    assert flights("--log", str(tmp_path / "log")) == first  # collect's draws: the same episodes
    assert flights("--seed-base", "0") != first  # the training worlds
    assert main(["evaluate", str(tiny_run.run_dir), "--seed-base", "0", "--log", str(tmp_path / "log2")]) == 2
    assert "--seed-base does not go with --log" in capsys.readouterr().err


def test_bad_checkpoints_and_tasks(tiny_run, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["evaluate", str(tiny_run.run_dir), "--task", "search-rgb"]) == 2
    err = capsys.readouterr().err
    assert "model.zip" in err and "navigation" in err and "(84, 84, 9)" in err  # 3 stacked rgb frames
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.zip"):
        load_agent(junk)
    assert main(["train", "--task", "search-thermal"]) == 2
    assert "search-thermal" in capsys.readouterr().err
    with pytest.raises(ValueError, match="search-thermal"):
        train("search-thermal", 0, tmp_path / "x", env_config("tiny"), ppo_config("tiny"))


def test_train_cli_changes_the_world_with_env_flags(tmp_path, capsys):
    out = tmp_path / "wide"
    assert main(["train", "--task", "navigation", "--config", "tiny", "--env.room-size", "5", "--env.n-pillars", "2",
                 "--out", str(out), "--no-progress"]) == 0
    env = json.loads((out / "config.json").read_text())["env"]
    assert env["room_size"] == 5.0 and env["n_pillars"] == 2 and env["max_steps"] == env_config("tiny").max_steps
    for bad, named in [(["--env.nope", "1"], "nope"), (["--env.n-pillars", "two"], "n-pillars"),
                       (["--env.room-size", "-3"], "room_size")]:
        assert main(["train", "--task", "navigation", "--config", "tiny", *bad, "--out", str(tmp_path / "bad")]) == 2
        assert named in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_train_init_starts_from_the_runs_weights(tiny_run, tmp_path, capsys):
    """A rate of 1e-12 moves no weight measurably (Adam's step is about the rate), so after --init
    the run's weights are the init run's; from scratch, the same seed's are its own fresh ones."""
    flags = ["train", "--task", "navigation", "--config", "tiny", "--max-steps", "256", "--learning-rate", "1e-12",
             "--no-progress", "--out"]
    assert main([*flags, str(tmp_path / "on"), "--init", str(tiny_run.run_dir)]) == 0
    assert main([*flags, str(tmp_path / "fresh")]) == 0
    init = load_agent(tiny_run.run_dir)[0].policy.state_dict()
    on, meta = load_agent(tmp_path / "on")
    fresh = load_agent(tmp_path / "fresh")[0].policy.state_dict()
    for name, weights in on.policy.state_dict().items():
        assert np.allclose(weights, init[name], atol=1e-6), name
    assert not all(np.allclose(fresh[name], init[name], atol=1e-6) for name in init)
    assert meta["trained_from"] == str(tiny_run.run_dir)
    assert json.loads((tmp_path / "on" / "config.json").read_text())["init"] == str(tiny_run.run_dir)
    # another task's checkpoint, or another network, is refused before a folder is made
    assert main([*flags, str(tmp_path / "bad"), "--init", str(tiny_run.run_dir), "--task", "search-depth"]) == 2
    assert "navigation" in capsys.readouterr().err
    assert main([*flags, str(tmp_path / "bad"), "--init", str(tiny_run.run_dir), "--arch", "nature_cnn"]) == 2
    assert "'mlp'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_navigation_from_scratch_meets_the_rule(tmp_path):
    result = train("navigation", 0, tmp_path / "nav", env_config("default"), ppo_config("default"))
    assert result.summary["converged"], result.summary


@pytest.mark.parametrize("task, arch", [("search-depth", None), ("search-rgbd", None), ("search-rgb", None),
                                        ("search-rgb", "impala")])
def test_target_policy_computes_what_sb3s_cnn_policy_does_bit_for_bit(task, arch):
    """TargetCnnPolicy only preprocesses once: PPO's losses and gradients must not change at all."""
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dronekt.pipeline.agents.policies import TargetCnnPolicy, policy_spec
    from dronekt.pipeline.phases.ppo import build_model

    cfg, ppo = env_config("tiny"), ppo_config("tiny")
    env = DummyVecEnv([lambda: DroneEnv(task=task, config=cfg)])
    try:
        ours = build_model(task, env, ppo, seed=0, arch=arch, env_cfg=cfg)
        assert isinstance(ours.policy, TargetCnnPolicy)
        _, kwargs = policy_spec(task, arch)
        sb3 = PPO("CnnPolicy", env, policy_kwargs=kwargs, seed=0, device="cpu")
        sb3.policy.load_state_dict(ours.policy.state_dict())
        sb3.policy.to(memory_format=torch.channels_last)  # as build_model leaves ours
        frames = [ours.env.reset()]
        for step in range(7):
            frames.append(ours.env.step([step % 4])[0])
        obs = torch.as_tensor(np.concatenate(frames))  # 8 real observations, channels first, uint8
        assert obs.dtype == torch.uint8 and obs.float().std() > 0
        actions = torch.arange(8) % 4
        grads = []
        for policy in (ours.policy, sb3.policy):
            values, log_prob, entropy = policy.evaluate_actions(obs, actions)
            policy.zero_grad()
            (values.sum() + log_prob.sum() + entropy.sum()).backward()
            grads.append([values, log_prob, entropy] + [p.grad for p in policy.parameters()])
        assert all(torch.equal(a, b) for a, b in zip(*grads))
    finally:
        env.close()
