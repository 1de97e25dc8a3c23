"""Phase 2's relabel rounds (DAgger across observation spaces), the imitation gap's weight, and the
end of a fit at the schedule's end: on the tiny world, with real flights, datasets and fits."""

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dronekt.pipeline.agents.checkpoints import load_agent, pretrained_run
from dronekt.pipeline.agents.policies import logits_and_value
from dronekt.pipeline.aids import PretrainAids, Rounds
from dronekt.pipeline.cli import main
from dronekt.pipeline.data.cache import seen_steps
from dronekt.pipeline.data.dataset import Dataset
from dronekt.pipeline.phases.datamodule import SEARCH_BEARING, TransferDataModule, marginal_logits, search_logits
from dronekt.pipeline.phases.fit import EARLIER, METRICS, PretrainModule, RunState, keep_metrics, val_losses
from dronekt.pipeline.phases.pretrain import pretrain
from dronekt.pipeline.runinfo import SEED_BASE
from dronekt.pipeline.sim.views import imitation_gap, target_in_view


@pytest.fixture(scope="module")
def round_run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("rounds") / "depth"
    return out, pretrain(tiny_dataset, "depth", out, max_epochs=2, eval_episodes=0, workers=1,
                         rounds=Rounds(count=1, episodes=3, epochs=2),
                         aids=PretrainAids(warmup_epochs=0, lr_schedule="cosine"))  # as dagger's rounds


def test_a_round_is_a_dataset_of_the_actors_states_with_the_sources_labels(round_run, tiny_source):
    out, s = round_run
    flown = Dataset(out / "round-1" / "dataset")
    flown.validate()  # raises on any damage
    assert flown.manifest["kind"] == "relabel" and flown.manifest["complete"] and len(flown.episodes) == 3
    # Round 1's own seeds: the relabel range, past round 0's ten thousand.
    assert [e.seed for e in flown.episodes] == [SEED_BASE["relabel"] + 10_000 + i for i in range(3)]
    source, _ = load_agent(tiny_source)
    actor, _ = load_agent(out / "round-1" / "actor.zip")
    dm = TransferDataModule(flown.root, "depth", val_fraction=0.5)
    dm.setup()
    rows = torch.arange(len(flown))
    obs = dm.batch(rows)[0]
    steps = [r["step"] for e in flown.episodes for r in flown.steps(e.index)]
    with torch.no_grad():
        nav = torch.tensor(np.array([st.source_obs for st in steps]), dtype=torch.float32)
        labels, values = logits_and_value(source.policy, nav)
        acting, _ = logits_and_value(actor.policy, obs)
    torch.testing.assert_close(torch.tensor([list(st.logits) for st in steps]), labels, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.tensor([st.value for st in steps]), values, atol=1e-5, rtol=1e-5)
    # The target agent flew: its own logits on its own frame stacks are the ones recorded.
    torch.testing.assert_close(torch.tensor([list(st.actor_logits) for st in steps]), acting, atol=1e-4, rtol=1e-4)
    assert all(st.actor == "target" for st in steps)


def test_the_round_continues_from_the_fit_and_counts_its_steps(round_run, tiny_dataset):
    out, s = round_run
    flown = Dataset(out / "round-1" / "dataset")
    first, second = s["rounds"]
    actor, _ = load_agent(out / "round-1" / "actor.zip")
    best = torch.load(out / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    for name, w in actor.policy.state_dict().items():  # the actor is round 0's best fit
        assert torch.equal(w, best[f"policy.{name}"])
    # Round 1 started from those weights, not from a fresh network: its losses before training are theirs.
    dm = TransferDataModule([tiny_dataset, flown.root], "depth")
    dm.setup()
    before = val_losses(PretrainModule(actor.policy), dm)
    assert second["untrained_val_policy_loss"] == pytest.approx(before["val_policy_loss"], rel=1e-5)
    assert second["untrained_val_policy_loss"] != pytest.approx(first["untrained_val_policy_loss"], rel=1e-3)
    assert s["relabel_steps"] == len(flown) and s["dataset_steps"] == len(Dataset(tiny_dataset)) + len(flown)
    assert second["steps"] == len(flown) and second["flight_success_rate"] == flown.manifest["success_rate"]
    assert s["epochs"] == first["epochs"] + second["epochs"] and second["stopped_by"] == "schedule end"
    model, meta, summary = pretrained_run(out)  # fine-tuning takes it like any Phase 2 run
    assert summary["rounds"] == s["rounds"] and meta["task"] == "search-depth"


def test_rounds_can_start_from_a_finished_phase_2_and_count_its_seconds(round_run, tiny_dataset, tmp_path):
    first = tmp_path / "paper"
    r0 = pretrain(tiny_dataset, "depth", first, max_epochs=2, eval_episodes=0,
                  aids=dict(warmup_epochs=0, temperature=0.5))
    s = pretrain(tiny_dataset, "depth", tmp_path / "more", eval_episodes=0, workers=1, round0=first,
                 rounds=Rounds(count=1, episodes=3, epochs=2), aids=dict(warmup_epochs=0))
    # Round 1's actor is the finished run's fit (its logits before the temperature), and no fit ran again.
    fitted, _ = load_agent(first / "model.zip")
    actor, _ = load_agent(tmp_path / "more" / "round-1" / "actor.zip")
    assert torch.allclose(actor.policy.action_net.weight, fitted.policy.action_net.weight * 0.5)
    assert torch.equal(actor.policy.features_extractor.cnn[0].weight, fitted.policy.features_extractor.cnn[0].weight)
    assert not (tmp_path / "more" / "checkpoints").exists()
    zero = s["rounds"][0]
    assert zero["from"] == str(first) and zero["epochs"] == r0["epochs"] and zero["seconds"] == r0["wall_seconds"]
    assert s["epochs"] == r0["epochs"] + s["rounds"][1]["epochs"] and s["wall_seconds"] > r0["wall_seconds"]
    # Without rounds it is the same fit at another temperature.
    cooler = pretrain(tiny_dataset, "depth", tmp_path / "cool", eval_episodes=0, round0=first,
                      aids=dict(temperature=0.25))
    assert cooler["epochs"] == r0["epochs"] and not cooler["rounds"][1:]
    again, _ = load_agent(tmp_path / "cool" / "model.zip")
    assert torch.allclose(again.policy.action_net.weight, fitted.policy.action_net.weight * 2)
    # A run with rounds of its own is not a round 0, and round0 is not an init.
    with pytest.raises(ValueError, match="not round 0"):
        pretrain(tiny_dataset, "depth", tmp_path / "x", rounds=Rounds(count=1, episodes=3), workers=1,
                 round0=round_run[0])
    with pytest.raises(ValueError, match="round0 does not go with init"):
        pretrain(tiny_dataset, "depth", tmp_path / "y", rounds=Rounds(count=1), round0=first, init=first)
    assert not (tmp_path / "y").exists()


def test_a_mixed_round_lets_the_source_fly_some_steps_and_labels_them_all(round_run, tiny_dataset, tiny_source,
                                                                         tmp_path, capsys):
    """beta-DAgger's mixture: each step is the source's with chance beta, every state the source's label."""
    from dronekt.pipeline.data.collect import collect
    from dronekt.pipeline.errors import ConfigError, DatasetError

    actor_zip = round_run[0] / "round-1" / "actor.zip"
    out = tmp_path / "mixed"
    m = collect(tiny_source, out, episodes=3, workers=1, actor=actor_zip, round_index=1, beta=0.5, deterministic=True)
    flown = Dataset(out)
    assert m["collect_config"]["beta"] == 0.5
    assert [e.seed for e in flown.episodes] == [SEED_BASE["relabel"] + 10_000 + i for i in range(3)]
    source, _ = load_agent(tiny_source)
    actor, _ = load_agent(actor_zip)
    dm = TransferDataModule(flown.root, "depth", val_fraction=0.5)
    dm.setup()
    steps = [r["step"] for e in flown.episodes for r in flown.steps(e.index)]
    with torch.no_grad():
        labels, _ = logits_and_value(source.policy, torch.tensor(np.array([st.source_obs for st in steps])))
        acting, _ = logits_and_value(actor.policy, dm.batch(torch.arange(len(flown)))[0])
    torch.testing.assert_close(torch.tensor([list(st.logits) for st in steps]), labels, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.tensor([list(st.actor_logits) for st in steps]), acting, atol=1e-4, rtol=1e-4)
    # Who flew each step is recorded, and it is whose argmax the action is (deterministic flights).
    by_source = [st.actor == "source" for st in steps]
    assert 0 < sum(by_source) < len(steps) and {st.actor for st in steps} == {"source", "target"}
    assert sum(e["source_steps"] for e in m["episodes"]) == sum(by_source)
    for st, src in zip(steps, by_source):
        assert st.action == int(np.argmax(st.logits if src else st.actor_logits))
    from dronekt.pipeline.cli import main

    assert main(["dataset", "info", str(out)]) == 0
    assert f"the chance 0.5, the source: {sum(by_source)} of the steps" in capsys.readouterr().out
    # A resume is the same mixture or none; beta needs an actor to mix with and is a chance.
    with pytest.raises(DatasetError, match=r"would mix two collections.*beta: 0.5 there, 0.25 now"):
        collect(tiny_source, out, episodes=3, workers=1, actor=actor_zip, round_index=1, beta=0.25,
                deterministic=True, resume=True)
    assert Dataset(out).manifest["collect_config"]["beta"] == 0.5
    with pytest.raises(ConfigError, match="needs an actor"):
        collect(tiny_source, tmp_path / "x", episodes=1, beta=0.5)
    with pytest.raises(ConfigError, match="beta must be a number from 0 to 1, got 1.5"):
        collect(tiny_source, tmp_path / "x", episodes=1, actor=actor_zip, beta=1.5)
    with pytest.raises(ConfigError, match="rounds.beta must be a number from 0 to 1, got -0.1"):
        pretrain(tiny_dataset, "depth", tmp_path / "x", rounds=dict(count=1, beta=-0.1))
    assert not (tmp_path / "x").exists()
    # Phase 2's rounds fly the mixture with rounds.beta, falling by rounds.beta_decay from round to round (Ross
    # et al.'s beta_i = p^(i-1)), and count the source's steps.
    s = pretrain(tiny_dataset, "depth", tmp_path / "r", max_epochs=1, eval_episodes=0, workers=1,
                 rounds=Rounds(count=2, episodes=3, epochs=1, beta=0.5, beta_decay=0.5), aids=dict(warmup_epochs=0))
    for k, beta in ((1, 0.5), (2, 0.25)):
        mixed = Dataset(tmp_path / "r" / f"round-{k}" / "dataset")
        assert mixed.manifest["collect_config"]["beta"] == s["rounds"][k]["beta"] == beta
        actors = [r["step"].actor for e in mixed.episodes for r in mixed.steps(e.index)]
        assert s["rounds"][k]["source_steps"] == actors.count("source")
    assert s["rounds"][1]["source_steps"] > 0
    with pytest.raises(ConfigError, match="rounds.beta_decay must be a number from 0 to 1, got 2"):
        pretrain(tiny_dataset, "depth", tmp_path / "x", rounds=dict(count=2, beta=0.5, beta_decay=2))


def test_adding_a_round_keeps_the_first_datasets_split(round_run, tiny_dataset):
    out, _ = round_run
    alone = TransferDataModule(tiny_dataset, "depth", seed=3)
    both = TransferDataModule([tiny_dataset, out / "round-1" / "dataset"], "depth", seed=3)
    assert both.val_episodes[0] == alone.val_episodes[0] and both.train_episodes[0] == alone.train_episodes[0]
    assert len(both.val_episodes[1]) == 1  # 10 % of 3 episodes, at least one


def test_the_gap_weight_drops_relabelled_states_that_hide_the_target(round_run, tiny_dataset):
    out, _ = round_run
    paths = [tiny_dataset, out / "round-1" / "dataset"]
    dm = TransferDataModule(paths, "depth", gap_weight=0.0)
    dm.setup()
    hidden = dm.relabel & ~dm.seen
    assert hidden.any() and torch.equal(dm.weight == 0, hidden)
    rows = torch.arange(len(dm.weight))
    module = PretrainModule(load_agent(out / "round-1" / "actor.zip")[0].policy)
    with torch.no_grad():
        policy_loss, _, _ = module._losses(dm.batch(rows))
        each, _, _ = module.per_sample(dm.batch(rows))
    assert policy_loss == pytest.approx(float(each[~hidden].mean()), rel=1e-5)
    with pytest.raises(ValueError, match="gap_weight"):
        TransferDataModule(paths, "depth", gap_weight=-1.0)


def relabelled_gap(dataset, gap_labels: str):
    """The fit's data with the source's labels and with `gap_labels`, the first state whose frames hide the
    target, and the source's view of it; checks that only the labels of such states changed."""
    plain = TransferDataModule(dataset, "depth")
    dm = TransferDataModule(dataset, "depth", gap_labels=gap_labels)
    plain.setup(), dm.setup()
    hidden = ~dm.seen
    assert hidden.any() and dm.seen.any()
    assert torch.equal(dm.logits[dm.seen], plain.logits[dm.seen])  # where the target shows: the source's own
    assert not torch.allclose(dm.logits[hidden], plain.logits[hidden])
    row = int(hidden.nonzero()[0, 0])
    return plain, dm, row, Dataset(dataset).load().source_obs[row].copy()


def test_marginal_labels_are_the_sources_actions_averaged_over_the_bearing(tiny_dataset, tiny_source):
    source, _ = load_agent(tiny_source)
    plain, dm, row, nav = relabelled_gap(tiny_dataset, "marginal")
    # By hand for one hidden state: the mean of the source's softmax over 36 bearings around the drone.
    views = np.repeat(nav[None], 36, 0)
    views[:, -1] = np.arange(36) / 18 - 1
    with torch.no_grad():
        p = torch.softmax(logits_and_value(source.policy, torch.from_numpy(views))[0], -1).mean(0)
    assert torch.allclose(torch.softmax(dm.logits[row], -1), p, atol=1e-5)
    assert dm.logits[row].mean() == pytest.approx(float(plain.logits[row].mean()), abs=1e-5)  # eq. 2's offset kept
    # The label cannot tell where the target is: another bearing in the source's view gives the same.
    turned = nav.copy()[None]
    turned[0, -1] = -turned[0, -1] + 0.3
    assert np.allclose(marginal_logits(source, turned, plain.logits[row][None].numpy()), dm.logits[row].numpy(),
                       atol=1e-5)
    with pytest.raises(ValueError, match="gap_labels"):
        TransferDataModule(tiny_dataset, "depth", gap_labels="mean")


def test_search_labels_are_the_sources_actions_with_the_target_a_quarter_turn_left(tiny_dataset, tiny_source):
    source, _ = load_agent(tiny_source)
    _, dm, row, nav = relabelled_gap(tiny_dataset, "search")
    # The label cannot tell where the target is: any bearing in the source's view gives the same.
    turned = nav.copy()[None]
    turned[0, -1] = -turned[0, -1] + 0.3
    # By hand for one hidden state: the source's logits with the bearing entry at SEARCH_BEARING.
    nav[-1] = SEARCH_BEARING
    with torch.no_grad():
        expected = logits_and_value(source.policy, torch.from_numpy(nav[None]))[0][0]
    assert torch.allclose(dm.logits[row], expected.float(), atol=1e-5)
    assert np.allclose(search_logits(source, turned), dm.logits[row].numpy(), atol=1e-5)


def test_target_in_view_agrees_with_the_bearing(tiny_dataset):
    """Seen where the target is ahead at a distance, never where it is behind the camera's field."""
    ds = Dataset(tiny_dataset)
    ahead, behind = [], []
    for e in ds.episodes:
        for r in ds.steps(e.index):
            x, y, z, w = r["quaternion"]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            d = np.array(r["step"].target_position[:2]) - r["position"][:2]
            bearing = math.degrees(math.remainder(math.atan2(d[1], d[0]) - yaw, 2 * math.pi))
            seen = bool(target_in_view(r["rgb"][None])[0])
            if abs(bearing) > 60:
                behind.append(seen)
            elif abs(bearing) < 15 and 1.0 < np.linalg.norm(d) < 3.0:
                ahead.append(seen)
    assert behind and not any(behind)
    assert ahead and np.mean(ahead) > 0.8


def test_the_imitation_gap_splits_hidden_steps_by_whether_the_target_showed_before():
    shown = np.array([0, 0, 1, 0, 0, 0, 0, 0, 0, 1, 0], bool)
    episode = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 2])
    g = imitation_gap(shown, episode, 2)
    # Episode 0 hides it at steps 0-1 (not yet shown) and 4-5 (shown at 2, out of the 2 frames
    # since); episode 1 never shows it; episode 2 shows it at its first step.
    assert g["shown_in_stack"] == pytest.approx(4 / 11) and g["seen_so_far"] == pytest.approx(6 / 11)
    assert g["hidden_seen_before"] == pytest.approx(2 / 11)
    assert g["hidden_before_first_sight"] == pytest.approx(5 / 11)
    assert g["episodes_never_shown"] == pytest.approx(1 / 3)
    assert imitation_gap(shown, episode, 1)["hidden"] == pytest.approx(9 / 11)


def test_dataset_gap_reports_the_hidden_steps_phase_2_splits_by(tiny_dataset, capsys):
    dm = TransferDataModule(tiny_dataset, "depth", frame_stack=2)
    dm.setup()
    assert main(["dataset", "gap", str(tiny_dataset), "--frame-stack", "2"]) == 0
    out = capsys.readouterr().out
    hidden = 1 - dm.seen.float().mean().item()
    assert "2 frames per observation" in out and f"{hidden:.1%} of the steps" in out
    # the steps' `seen` it reads from the decoded shards are what their frames show
    episode, seen = seen_steps(Dataset(tiny_dataset))
    frames = Dataset(tiny_dataset).load()
    assert np.array_equal(seen, target_in_view(frames.rgb)) and np.array_equal(episode, frames.episode)
    failed = [e for e in Dataset(tiny_dataset).episodes if not e.success]
    lines = re.findall(r"(\w+) episodes: (\d+), of which (\d+) never", out)
    assert sum(int(n) for _, n, _ in lines) == len(failed)
    assert all(int(lost) <= int(n) for _, n, lost in lines)
    assert main(["dataset", "gap", str(tiny_dataset), "--frame-stack", "0"]) == 2
    assert "frame_stack must be a positive integer, got 0" in capsys.readouterr().err


def test_a_cosine_fit_ends_at_the_schedules_end(tiny_dataset, tmp_path):
    """At rate 0 nothing changes: the fit stops there, not `patience` epochs later."""
    s = pretrain(tiny_dataset, "depth", tmp_path / "c", max_epochs=10, patience=10,
                 aids=dict(lr_schedule="cosine", schedule_epochs=3), eval_episodes=0, batch_size=32)
    assert (s["epochs"], s["stopped_by"]) == (3, "schedule end")
    s = pretrain(tiny_dataset, "depth", tmp_path / "k", max_epochs=4, patience=10, eval_episodes=0,
                 batch_size=32)  # the paper's constant rate
    assert (s["epochs"], s["stopped_by"]) == (4, "max_epochs")


def test_bad_round_settings_are_refused(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="rounds.count must be an integer from 0 to 9, got -1"):
        pretrain(tiny_dataset, "depth", tmp_path / "r", rounds=dict(count=-1))
    with pytest.raises(ValueError, match="rounds.episodes"):
        pretrain(tiny_dataset, "depth", tmp_path / "r", rounds=dict(count=1, episodes=0))
    # config.json's name of rounds.episodes is no setting of PretrainConfig
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['round_episodes'\]"):
        pretrain(tiny_dataset, "depth", tmp_path / "r", round_episodes=3)
    assert not (tmp_path / "r").exists()


def _killed_at(args: list[str], state: Path, reached) -> dict:
    """Run `dronekt ARGS` in a process of its own and end it by SIGKILL once its checkpoint/state.json
    satisfies `reached`; that state."""
    proc = subprocess.Popen([sys.executable, "-m", "dronekt.pipeline.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline, saved = time.time() + 600, None
    while time.time() < deadline and proc.poll() is None:
        try:
            saved = json.loads(state.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            saved = None
        if saved and reached(saved):
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"dronekt {' '.join(args)} ended before it was to be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return json.loads(state.read_text())


def test_a_killed_phase_2_resumes_its_rounds_and_fits_to_the_weights_of_an_unbroken_run(tiny_dataset, tmp_path):
    """Killed by PID in round 0's fit, and again in round 1's: no epoch is lost or fitted twice, the
    finished round is kept, and the agent is, bit for bit, the one the same command makes unbroken."""
    def args(out, *more, epochs=10):
        return ["pretrain", "--dataset", str(tiny_dataset), "--sensor", "depth", "--out", str(out),
                "--max-epochs", str(epochs), "--patience", "100", "--aids.lr-schedule", "constant",
                "--eval-episodes", "0", "--rounds.count", "1", "--rounds.episodes", "3", "--workers", "1",
                "--no-progress", *more]

    whole, out = tmp_path / "whole", tmp_path / "killed"
    # Each run in a process of its own, the unbroken one too: the same torch threads, the same arithmetic.
    subprocess.run([sys.executable, "-m", "dronekt.pipeline.cli", *args(whole)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    state = out / "checkpoint" / "state.json"
    first = _killed_at(args(out), state, lambda s: s["epochs"] >= 2)
    assert first["round"] == 0 and 2 <= first["epochs"] < 10 and not (out / "summary.json").exists()
    # last.ckpt holds the run's seconds of its own epoch: state.json's, or less where they name one epoch
    kept = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    (clock,) = [c["run"] for c in kept["callbacks"].values() if "run" in c]
    if kept["epoch"] + 1 == first["epochs"]:
        assert 0 < clock["wall_seconds"] <= first["wall_seconds"] and clock["cpu_seconds"] <= first["cpu_seconds"]
    # ... and the epoch's train losses, the row the unbroken run logged for that epoch
    row = kept["train_row"]
    with open(whole / "logs" / "metrics.csv", newline="") as f:
        logged = next(r for r in csv.DictReader(f) if r["epoch"] == str(kept["epoch"]) and r["train/policy_loss"])
    assert {k: str(v) for k, v in row.items()} == {k: v for k, v in logged.items() if v and k in row}
    assert main(args(out, "--resume", epochs=11)) == 2  # other settings
    assert json.loads(state.read_text()) == first  # refused, and nothing touched
    second = _killed_at(args(out, "--resume"), state, lambda s: s["round"] == 1 and s["epochs"] >= 2)
    assert second["round"] == 1 and 2 <= second["epochs"] < 10 and not (out / "summary.json").exists()
    subprocess.run([sys.executable, "-m", "dronekt.pipeline.cli", *args(out, "--resume")], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    s, w = (json.loads((d / "summary.json").read_text()) for d in (out, whole))
    assert [(r["round"], r["epochs"]) for r in s["resumed"]] == [(0, first["epochs"]), (1, second["epochs"])]
    assert w["resumed"] == [] and s["epochs"] == w["epochs"] == 20
    for mine, theirs in zip(s["rounds"], w["rounds"]):
        assert mine["epochs"] == theirs["epochs"] and mine["best_epoch"] == theirs["best_epoch"]
        assert mine["val_policy_loss"] == theirs["val_policy_loss"]
    # state.json follows each epoch's last.ckpt, so a kill between the two resumes one epoch further on
    assert s["rounds"][0]["resumed_after_epoch"] - first["epochs"] in (0, 1)
    assert s["rounds"][1]["resumed_after_epoch"] - second["epochs"] in (0, 1)
    assert s["rounds"][1]["steps"] == w["rounds"][1]["steps"]
    assert s["wall_seconds"] >= second["wall_seconds"] and s["cpu_seconds"] >= second["cpu_seconds"]
    mine, theirs = (load_agent(d / "model.zip")[0].policy.state_dict() for d in (out, whole))
    assert all(torch.equal(mine[k], theirs[k]) for k in theirs)
    for fit in (out, out / "round-1"):  # each epoch's validation and train rows once, in order
        with open(fit / "logs" / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        for key in ("val/loss", "train/policy_loss"):
            assert [int(r["epoch"]) for r in rows if r.get(key)] == list(range(10))
        assert not (fit / "checkpoints" / "last.ckpt").exists() and not (fit / "round.json").exists()
    assert not (out / "checkpoint").exists()  # finished: nothing to resume


def test_a_fit_killed_before_its_train_row_was_logged_gets_it_back_from_last_ckpt(tmp_path):
    """Lightning logs an epoch's train losses after last.ckpt is written: keep_metrics takes a row the kill
    lost from the checkpoint, and adds none where it was logged."""
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / METRICS).write_text("epoch,step,train/policy_loss,val/loss\n0,4,,2.5\n0,4,3.0,\n1,9,,2.0\n2,14,,1.9\n")
    row = {"epoch": 1, "step": 9, "train/policy_loss": 2.25}
    last = {"epoch": 1, "global_step": 10, "train_row": row}
    keep_metrics(logs, last)
    with open(logs / EARLIER, newline="") as f:
        rows = [(r["epoch"], r["train/policy_loss"], r["val/loss"]) for r in csv.DictReader(f)]
    assert rows == [("0", "", "2.5"), ("0", "3.0", ""), ("1", "", "2.0"), ("1", "2.25", "")]  # epoch 2 was lost
    (logs / EARLIER).unlink()  # a kill after Lightning logged the row: it is kept once, as logged
    (logs / METRICS).write_text("epoch,step,train/policy_loss,val/loss\n1,9,,2.0\n1,9,2.5,\n")
    keep_metrics(logs, last)
    with open(logs / EARLIER, newline="") as f:
        assert [r["train/policy_loss"] for r in csv.DictReader(f)] == ["", "2.5"]


def test_a_fit_resumed_from_an_epoch_state_json_had_not_counted_counts_its_seconds(tmp_path):
    """Killed after an epoch's last.ckpt and before state.json: the checkpoint's seconds of the run count,
    and a checkpoint behind state.json takes nothing away."""
    saved = {"round": 0, "round_start": 0.0, "wall_seconds": 10.0, "cpu_seconds": 4.0, "resumed": []}
    run = RunState(tmp_path, saved, time.perf_counter(), 0.0)
    run.load_state_dict({"wall_seconds": 25.0, "cpu_seconds": 9.0})
    assert 25.0 <= run.wall() < 26.0 and run.cpu() >= 9.0
    run.load_state_dict({"wall_seconds": 20.0, "cpu_seconds": 8.0})
    assert run.wall() >= 25.0 and run.cpu() >= 9.0
