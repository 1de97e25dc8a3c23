"""The benchmark grid runner (resumable) and the report built from result files."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from dronekt.pipeline.config import (
    PRESETS,
    SOURCE_SUCCESS_THRESHOLD,
    env_config,
    ppo_config,
    pretrain_config,
)
from dronekt.pipeline.errors import ConfigError, GridError
from dronekt.pipeline.experiments.benchmark import (
    METHODS,
    SOURCE_JOB,
    check_source,
    dependencies,
    plan,
    pretrain_settings,
    run_grid,
    shares_round0,
)
from dronekt.pipeline.experiments.records import check_settings
from dronekt.pipeline.experiments.status import grid_status
from dronekt.pipeline.methods import DAGGER, PROPOSED, method
from dronekt.pipeline.methods import METHODS as METHODS_BY_NAME
from dronekt.viz.report import build_report, summary_table
from dronekt.viz.results import load_results, mean_seconds


def _result(method, task, seed, converged=True, seconds=100.0, steps=1000, **extra):
    r = {"task": task, "method": method, "seed": seed, "converged": converged, "timesteps": steps,
         "wall_seconds": seconds, "machine": {"cpu": "test cpu", "cores": 2, "cpu_flags": ["avx2"]},
         "git_revision": "abc",
         "curve": [[1, 4096, 0.5], [2, 8192, 0.95]]}
    if method == "proposed":
        r.update(collect_seconds=10.0, pretrain_seconds=20.0, finetune_seconds=seconds - 30, pretrain_epochs=40,
                 pretrain_git_revision="abc",
                 pretrain_policy_loss=0.1, pretrain_value_loss=0.2, pretrain_success_rate=0.8, dataset_steps=500,
                 dataset_success_rate=0.9, finetune_timesteps=steps - 500)
    r.update(extra)
    return r


def _write(folder, results):
    folder.mkdir(parents=True, exist_ok=True)
    for r in results:
        (folder / f"{r['method']}-{r['task']}-s{r['seed']}.json").write_text(json.dumps(r))


def test_report_means_spreads_reductions_and_missing_cells(tmp_path):
    results = tmp_path / "results"
    _write(results, [
        _result("baseline", "search-rgb", 0, seconds=1000, steps=100_000),
        _result("baseline", "search-rgb", 1, seconds=3000, steps=300_000, cpu_steal=0.25),
        _result("baseline", "search-rgb", 2, converged=False, seconds=9999, steps=600_000),
        _result("proposed", "search-rgb", 0, seconds=100, steps=10_000),
        _result("proposed", "search-rgb", 1, seconds=300, steps=30_000),
        _result("baseline", "search-depth", 0, seconds=500, steps=50_000),
        _result("source", "navigation", 0, seconds=400, steps=385_024, iterations=94, success_threshold=0.96),
    ])
    text = build_report(results, tmp_path / "REPORT.md").read_text()
    assert "| navigation (the source's task: depth grid + target) | - |" in text  # the source is not a baseline
    assert "until success >= 96 % held for 5 iterations" in text and "385,024 env steps, 94 iterations, 400 s." in text
    rgb = next(line for line in text.splitlines() if line.startswith("| rgb |") and "reduction" not in line
               and "%" in line and "missing" not in line.split("|")[2])
    assert "2,000 ± 1,414" in rgb  # baseline seconds: mean and sd of the two converged runs
    assert "(1 of 3 not converged)" in rgb
    assert "200 ± 141" in rgb  # proposed total seconds
    assert "| 90.0 % (2 pairs) |" in rgb  # 1 - 200 / 2000 over the seeds of one machine and revision
    assert "| 90.00 % (converged runs only) |" in rgb  # the same in steps, over every converged seed
    depth = next(line for line in text.splitlines() if line.startswith("| depth |") and "reduction" not in line
                 and "PPO from scratch" not in line)
    assert "missing" in depth
    assert "| target search, RGB | 0, 1, 2* |" in text
    assert "| s0: 1,000 (-), s1: 3,000 (25 %), s2: 9,999 (-) |" in text  # per seed, with the hypervisor's share
    for fig in ("fig2_baseline.png", "fig3_finetune.png", "fig4_seconds.png"):
        assert (tmp_path / fig).is_file() and f"]({fig})" in text
    assert "Fig. 6" not in text  # no ladder beside these results: no hardest world to draw
    def runs(method, task):
        return [r for r in load_results(results) if (r["method"], r["task"]) == (method, task)]

    # Fig. 4's bars: the converged baselines' mean, and the transfer's mean seconds per phase.
    assert mean_seconds(runs, "search-rgb") == {"baseline": 2000.0, "proposed": [10.0, 20.0, 170.0]}
    assert mean_seconds(runs, "search-depth") == {"baseline": 500.0}
    assert "test cpu (2 cores)" in text
    phase2 = next(line for line in text.splitlines() if line.startswith("| rgb |") and "s0: 0.5, " in line)
    assert "s0: 0.5, constant (abc), s1: 0.5, constant (abc)" in phase2  # 20 s / 40 epochs, the rate, the code
    assert "| refused: no same-machine pair (2 seeds cpu seconds not recorded) |" in rgb  # none in these files


def test_report_gives_the_reduction_in_cpu_seconds_and_when_runs_finished(tmp_path):
    results = tmp_path / "results"
    _write(results, [
        _result("baseline", "search-rgb", 0, seconds=1000, cpu_seconds=4000.0, finished_utc="2026-12-01T10:00"),
        _result("proposed", "search-rgb", 0, seconds=500, cpu_seconds=1000.0, finished_utc="2026-12-15T10:00"),
    ])
    text = build_report(results, tmp_path / "REPORT.md").read_text()
    rgb = next(line for line in text.splitlines() if line.startswith("| rgb |") and "50.0 %" in line)
    assert "| 50.0 % (1 pair) | 75.0 % (1 pair) |" in rgb  # 1 - 500 / 1000 in wall s, 1 - 1000 / 4000 in CPU s
    assert ("Dates (UTC): baseline: 1 runs, 1 finished 2026-12-01, on test cpu; proposed: 1 runs, 1 finished "
            "2026-12-15, on test cpu. Seconds compare best between runs made back to back on one machine.\n") in text
    # A transfer run from another kind of CPU: the report says its seconds mix machines.
    _write(results, [_result("proposed", "search-rgb", 1, machine={"cpu": "other cpu", "cores": 2},
                                   finished_utc="2026-12-16T10:00"), _result("baseline", "search-rgb", 1)])
    text = build_report(results, tmp_path / "REPORT.md").read_text()
    assert "proposed: 2 runs, 2 finished 2026-12-15 to 2026-12-16, on other cpu and test cpu." in text
    assert "from more than one kind of CPU" in text
    assert "(1 pair; left out: 1 seed on other machines) |" in text


def test_seconds_are_compared_only_within_a_pair_of_one_machine_and_revision(tmp_path):
    results = tmp_path / "results"
    xeon = {"cpu": "Intel Xeon", "cores": 2, "cpu_flags": ["avx2", "avx512f", "avx512_bf16", "amx_bf16"]}
    epyc = {"cpu": "AMD EPYC", "cores": 2, "cpu_flags": ["avx2"]}
    _write(results, [_result("baseline", "search-rgb", 0, seconds=1000, machine=xeon),
                     _result("proposed", "search-rgb", 0, seconds=100, steps=100, machine=epyc),
                     _result("baseline", "search-depth", 0, seconds=1000, machine=epyc),
                     _result("proposed", "search-depth", 0, seconds=100, steps=100, machine=epyc, git_revision="def"),
                     _result("baseline", "search-rgbd", 0, seconds=1000, machine=epyc),
                     _result("proposed", "search-rgbd", 0, seconds=100, steps=100, machine={**epyc, "cpu_flags": []})])
    lines = build_report(results, tmp_path / "REPORT.md").read_text().splitlines()
    row = {s: next(line for line in lines if line.startswith(f"| {s} | 1,000")) for s in ("rgb", "depth", "rgbd")}
    assert "| refused: no same-machine pair (1 seed on other machines) |" in row["rgb"]
    assert "| refused: no same-machine pair (1 seed other code revisions) |" in row["depth"]
    assert "| refused: no same-machine pair (1 seed on other machines) |" in row["rgbd"]  # the same CPU without AVX2
    assert all("90.0" in line.split("|")[11] + "|" for line in row.values())  # env steps do not depend on the machine


def test_report_gives_the_stopping_rules_floor(tmp_path):
    # 10 fine-tuning iterations of 1,000 steps after a 500-step dataset: the floor is 500 + 5 x 1,000.
    results = tmp_path / "results"
    _write(results, [_result("baseline", "search-rgb", 0, steps=55_000),
                     _result("proposed", "search-rgb", 0, steps=10_500, iterations=10)])
    text = build_report(results, tmp_path / "REPORT.md").read_text()
    floor = next(line for line in text.splitlines() if line.startswith("| rgb | 1,000 |"))
    assert "| 5,500 | 90.00 % | 80.91 % |" in floor  # 1 - 5,500 / 55,000; measured 1 - 10,500 / 55,000
    assert next(line for line in text.splitlines() if line.startswith("| depth | missing | missing | missing"))


def test_the_ladder_plots_each_worlds_saving_and_a_baseline_out_of_budget_as_a_bound(tmp_path):
    results, hard = tmp_path / "results", tmp_path / "ladder" / "hard"
    _write(results, [_result("baseline", "search-rgb", 0, steps=55_000, seconds=1000),
                     _result("proposed", "search-rgb", 0, steps=10_500, iterations=10, seconds=100)])
    world = env_config("hard").to_dict()
    _write(hard, [_result("baseline", "search-rgb", 0, converged=False, steps=2_000_000, seconds=20_000,
                          cpu_seconds=40_000, env=world),
                  _result("proposed", "search-rgb", 0, steps=50_000, iterations=10, seconds=900, env=world),
                  _result("dagger", "search-rgb", 0, steps=40_000, iterations=10, seconds=500, cpu_seconds=800,
                          env=world, **{k: v for k, v in _result("proposed", "x", 0).items()
                                        if k.startswith(("dataset", "finetune", "pretrain", "collect"))})])
    text = build_report(results, tmp_path / "REPORT.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith(("| default | rgb", "| hard | rgb"))]
    # Default: 1 - 10,500 / 55,000 in steps; no CPU seconds recorded, so no saving in seconds is drawn.
    assert rows[0] == ("| default | rgb | 1, 1 | 55,000 | proposed | 10,500 | 80.9 % | refused: no same-machine pair "
                       "| 90.0 % |")
    # Hard: dagger is the best method run; the baseline never met the rule, so both savings are bounds.
    assert rows[1].startswith("| hard | rgb | 1, 1 | \u2265 2,000,000 | dagger | 40,000 | \u2265 98.0 % | "
                              "\u2265 98.0 % (1 pair) |")
    assert (tmp_path / "fig5_ladder.png").stat().st_size > 10_000
    # Fig. 6: the curves of the hardest world that ran, not the default world's.
    assert "## Fig. 6: world `hard`, the top of the ladder" in text and "](fig6_ladder_curves.png)" in text
    assert (tmp_path / "fig6_ladder_curves.png").stat().st_size > 10_000
    # A second baseline seed that met the rule: the mean over both seeds is still a bound, 1 - 40,000 / 1.5M.
    _write(hard, [_result("baseline", "search-rgb", 1, steps=1_000_000, seconds=10_000, cpu_seconds=20_000,
                          env=world)])
    rows = [line for line in build_report(results, tmp_path / "REPORT.md").read_text().splitlines()
            if line.startswith("| hard | rgb")]
    assert rows[0].startswith("| hard | rgb | 2, 1 | \u2265 1,500,000 | dagger | 40,000 | \u2265 97.3 % | ")
    # A sensor whose transfer ran to its budget without meeting the rule, and one with no baseline yet: rows
    # that say so, with no saving.
    _write(hard, [_result("baseline", "search-depth", 0, converged=False, steps=2_000_000, env=world),
                  _result("dagger", "search-depth", 0, converged=False, steps=500_000, env=world),
                  _result("dagger", "search-rgbd", 0, steps=60_000, env=world)])
    rows = [line for line in build_report(results, tmp_path / "REPORT.md").read_text().splitlines()
            if line.startswith("| hard |")]
    assert "| hard | depth | 1, 1 | not met in 2,000,000 | dagger | not met in 500,000 | - | - | - |" in rows
    assert "| hard | rgbd | 0, 1 | no result yet | dagger | 60,000 | - | - | - |" in rows
    # Seeds of which one met the rule and one ran to its budget: every seed counts, at its budget where it
    # ran out, so a mixed baseline's mean is a bound and a mixed transfer gives no saving (the mean of its
    # converged seeds alone would flatter it).
    _write(hard, [_result("baseline", "search-depth", 1, steps=1_000_000, env=world),
                  _result("dagger", "search-rgb", 1, converged=False, steps=2_000_000, env=world)])
    rows = [line for line in build_report(results, tmp_path / "REPORT.md").read_text().splitlines()
            if line.startswith("| hard |")]
    assert ("| hard | depth | 2, 1 | \u2265 1,500,000 (not met in 1 of 2 seeds) | dagger | not met in 500,000 "
            "| - | - | - |") in rows
    assert ("| hard | rgb | 2, 2 | \u2265 1,500,000 (not met in 1 of 2 seeds) | dagger | "
            "\u2265 1,020,000 (not met in 1 of 2 seeds) | - | - | - |") in rows
    # A sensor with only its baseline so far names its world's method, dagger, not the paper's.
    medium = env_config("medium").to_dict()
    _write(tmp_path / "ladder" / "medium", [_result("baseline", "search-rgb", 0, steps=300_000, env=medium),
                                            _result("dagger", "search-depth", 0, steps=50_000, env=medium)])
    rows = [line for line in build_report(results, tmp_path / "REPORT.md").read_text().splitlines()
            if line.startswith("| medium |")]
    assert "| medium | rgb | 1, 0 | 300,000 | dagger | no result yet | - | - | - |" in rows
    _write(hard, [_result("baseline", "search-depth", 0, env=env_config("medium").to_dict())])
    with pytest.raises(ValueError, match="different worlds"):
        build_report(results, tmp_path / "REPORT.md")


def test_report_rejects_a_broken_result_file(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "baseline-x-s0.json").write_text(json.dumps({"task": "x"}))
    with pytest.raises(ValueError, match="baseline-x-s0.json.*method"):
        load_results(tmp_path / "r")


def test_report_refuses_results_of_different_worlds(tmp_path):
    results = tmp_path / "results"
    _write(results, [_result("baseline", "search-rgb", 0, env={"room_size": 8.0}),
                     _result("proposed", "search-rgb", 0, env={"room_size": 6.0})])
    with pytest.raises(ValueError, match="2 different worlds.*baseline-search-rgb-s0.json"):
        build_report(results, tmp_path / "REPORT.md")
    _write(results, [_result("proposed", "search-rgb", 0, env={"room_size": 8.0})])
    assert "World (the resolved EnvConfig of the runs): room_size=8.0." in build_report(
        results, tmp_path / "REPORT.md").read_text()


def test_plan_pairs_each_baseline_with_its_transfer_cells_seed_by_seed():
    jobs = plan(2, ("navigation", "search-rgb"))
    assert jobs == [("baseline", "navigation", 0), ("baseline", "search-rgb", 0), ("proposed", "search-rgb", 0),
                    ("baseline", "navigation", 1), ("baseline", "search-rgb", 1), ("proposed", "search-rgb", 1)]
    assert plan(2, ("search-rgb",), METHODS, first_seed=3) == [
        ("baseline", "search-rgb", 3), ("proposed", "search-rgb", 3), ("dagger", "search-rgb", 3),
        ("baseline", "search-rgb", 4), ("proposed", "search-rgb", 4), ("dagger", "search-rgb", 4)]
    assert plan(2, ("navigation", "search-rgb"), ("baseline",)) == [
        ("baseline", "navigation", 0), ("baseline", "search-rgb", 0),
        ("baseline", "navigation", 1), ("baseline", "search-rgb", 1)]


def test_dagger_cells_come_after_proposed_and_only_when_asked():
    assert ("dagger", "search-rgb", 0) not in plan(1, ("search-rgb",))  # the paper's grid by default
    assert plan(1, ("search-rgb",), ("proposed", "dagger")) == [("proposed", "search-rgb", 0),
                                                                ("dagger", "search-rgb", 0)]


def test_a_dagger_cell_counts_its_rounds_and_warms_up_the_critic(tiny_dataset, tiny_source, tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_source, runs / "source" / "navigation-s0")
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")
    [_, r] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("dagger",),
                      workers=1, log=lambda _: None)  # the source's result (the fixture's run), then the cell's
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    relabel = json.loads((runs / "dagger" / "pretrain" / "depth" / "s0" / "round-1" / "dataset" /
                          "manifest.json").read_text())
    assert r["method"] == "dagger" and all(r[k] == v for k, v in DAGGER.aids("depth").items())
    assert [x["round"] for x in r["rounds"]] == list(range(1, DAGGER.pretrain["rounds"]["count"] + 1))
    # Every env step counts: the source's dataset, the agent's own flights, and Phase 3.
    assert r["relabel_steps"] == relabel["counts"]["steps"] > 0
    assert r["dataset_steps"] == manifest["counts"]["steps"] + r["relabel_steps"]
    assert r["timesteps"] == r["dataset_steps"] + r["finetune_timesteps"]
    assert (results / "dagger-search-depth-s0.json").is_file()
    assert not (results / "proposed-search-depth-s0.json").exists()
    # Its round 0 is its own cosine fit, not the paper's: no proposed fit is made for it.
    dagger = json.loads((runs / "dagger" / "pretrain" / "depth" / "s0" / "summary.json").read_text())
    assert "from" not in dagger["rounds"][0] and not (runs / "pretrain").exists()
    assert r["pretrain_seconds"] == dagger["wall_seconds"] and r["pretrain_lr_schedule"] == "cosine"


def test_a_method_that_changes_only_the_rounds_takes_the_papers_fit_as_round_0(tiny_dataset, tiny_source, tmp_path,
                                                                                 monkeypatch):
    rounds = {"aids": {"temperature": 0.5}, "rounds": DAGGER.pretrain["rounds"]}
    monkeypatch.setitem(METHODS_BY_NAME, "dagger", dataclasses.replace(DAGGER, pretrain=rounds))
    assert shares_round0("tiny", "dagger", "depth")
    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_source, runs / "source" / "navigation-s0")
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")
    [_, r] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("dagger",),
                      workers=1, log=lambda _: None)
    # Round 0 is the proposed cell's Phase 2, fitted once: its seconds count in dagger's.
    paper = json.loads((runs / "pretrain" / "depth" / "s0" / "summary.json").read_text())
    dagger = json.loads((runs / "dagger" / "pretrain" / "depth" / "s0" / "summary.json").read_text())
    assert dagger["rounds"][0]["from"] == str(runs / "pretrain" / "depth" / "s0") and not paper["rounds"][1:]
    assert r["pretrain_seconds"] == dagger["wall_seconds"] > paper["wall_seconds"]


def test_a_source_trained_apart_flies_the_grids_datasets(tiny_dataset, tiny_source, tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    with pytest.raises(GridError, match="summary.json"):  # refused before any run
        run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                 source=tmp_path / "nowhere", log=lambda _: None)
    assert not runs.exists()
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")  # the tiny source's
    [r] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                   workers=1, source=tiny_source, log=lambda _: None)
    assert r["source_run"] == str(tiny_source) and not (runs / "baseline").exists()  # no navigation baseline trained
    assert r["source_success_threshold"] == SOURCE_SUCCESS_THRESHOLD  # the fixture's, trained as the grid's
    assert not (results / "source-navigation-s0.json").exists()  # the grid trained no source of its own


def test_the_grid_trains_its_source_on_past_the_rule_and_says_what_it_cost(tiny_dataset, tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")  # flown by the tiny source: trained again, the same agent
    lines = []
    [source, r] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                           max_steps=256, workers=1, log=lines.append)
    assert lines[0] == "run  source navigation seed 0"  # a job of its own, first
    assert json.loads((results / "source-navigation-s0.json").read_text()) == source
    recorded = json.loads((runs / "source" / "navigation-s0" / "config.json").read_text())
    assert recorded["task"] == "navigation" and recorded["seed"] == 0
    assert recorded["ppo"]["success_threshold"] == source["success_threshold"] == SOURCE_SUCCESS_THRESHOLD
    assert source["method"] == "source" and 0 < source["timesteps"] <= 256 and source["cpu_seconds"] > 0
    assert r["source_run"] == str(runs / "source" / "navigation-s0")
    assert r["source_success_threshold"] == SOURCE_SUCCESS_THRESHOLD != ppo_config("tiny").success_threshold
    assert not (runs / "baseline").exists()  # the navigation baseline is a cell of its own, at the rule
    # The transfer's totals count no step of the source's training, as in the paper.
    assert r["timesteps"] == r["dataset_steps"] + r["finetune_timesteps"]
    assert source["weights_sha256"] == r["source_weights_sha256"]
    # A cell that learned from another source agent (trained again on another kind of CPU): the grid
    # refuses to add cells of this one beside it, before any Phase 2.
    _write(results, [dict(r, seed=1, source_weights_sha256="0" * 64)])
    with pytest.raises(GridError, match=r"1 finished cell\(s\) \(proposed-search-depth-s1.json\) learned from another"):
        run_grid(1, ("search-depth", "search-rgb"), runs=runs, results=results, config="tiny", methods=("proposed",),
                 max_steps=256, workers=1, log=lines.append)
    assert not (results / "proposed-search-rgb-s0.json").exists() and not (runs / "pretrain" / "rgb").exists()
    (results / "proposed-search-depth-s1.json").unlink()
    # On a new machine the run folders are gone and the result files kept: the grid trains the source again,
    # and goes on where its weights are the recorded ones...
    shutil.rmtree(runs / "source")
    (results / "proposed-search-depth-s0.json").unlink()  # a cell left to run (its folders reused)
    lines.clear()
    [again, cell] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                             max_steps=256, workers=1, log=lines.append)
    assert lines[0] == "run  source navigation seed 0"
    assert again["weights_sha256"] == source["weights_sha256"] == cell["source_weights_sha256"]
    # ...and refuses to, keeping the recorded file, where they are not (another kind of CPU).
    shutil.rmtree(runs / "source")
    (results / "proposed-search-depth-s0.json").unlink()
    recorded = dict(source, weights_sha256="1" * 64)
    (results / "source-navigation-s0.json").write_text(json.dumps(recorded))
    with pytest.raises(GridError, match="source trained again into other weights"):
        run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                 max_steps=256, workers=1, log=lines.append)
    assert json.loads((results / "source-navigation-s0.json").read_text()) == recorded
    assert not (results / "proposed-search-depth-s0.json").exists()


def test_on_a_cluster_datasets_wait_for_the_source_where_the_grid_trains_it():
    cell, dataset = ("proposed", "search-depth", 0), ("dataset", "datasets", 0)
    graph = dependencies([SOURCE_JOB, cell], "default")
    assert list(graph) == [SOURCE_JOB, dataset, cell]  # each after what it needs
    assert graph[SOURCE_JOB] == () and graph[dataset] == (SOURCE_JOB,) and graph[cell] == (dataset,)
    graph = dependencies([cell], "default")  # a source given, or trained and recorded already
    assert SOURCE_JOB not in graph and graph[dataset] == ()
    # dagger fits its own round 0 (a cosine fit): it waits for the dataset alone, beside the proposed cell
    rgb = ("proposed", "search-rgb", 0)
    graph = dependencies([cell, rgb, ("dagger", "search-depth", 0), ("dagger", "search-rgb", 0)], "default")
    assert graph[("dagger", "search-depth", 0)] == (dataset,) and graph[("dagger", "search-rgb", 0)] == (dataset,)


def test_status_reads_phase_2s_epoch_from_lightnings_metrics(tmp_path):
    runs = tmp_path / "runs"
    logs = runs / "dagger" / "pretrain" / "rgb" / "s0" / "logs"
    logs.mkdir(parents=True)
    rows = ["epoch,lr-Adam,step,val/loss", ",1e-05,0,", "0,,49,3.2", ",2e-05,50,", "1,,99,2.9", ",3e-05,100,"]
    (logs / "metrics.csv").write_text("\n".join(rows) + "\n")

    def status() -> str:
        return grid_status(1, ("search-rgb",), ("dagger",), runs, tmp_path / "results")[0]

    assert status() == "begun    dagger search-rgb seed 0: Phase 2, epoch 2"  # the last epoch logged, 1-based
    (logs.parent / "round-1").mkdir()
    assert status() == "begun    dagger search-rgb seed 0: Phase 2, round 1, its agent flying"
    (logs.parent / "round-1" / "logs").mkdir()
    (logs.parent / "round-1" / "logs" / "metrics.csv").write_text("\n".join(rows[:3]) + "\n")
    assert status() == "begun    dagger search-rgb seed 0: Phase 2, round 1, epoch 1"


def test_a_finished_folder_from_before_a_setting_existed_is_reused_at_its_old_behaviour(tmp_path):
    # config.json of a Phase 2 run written before round_beta and round_beta_decay were recorded
    (tmp_path / "config.json").write_text(json.dumps({"phase": "pretrain", "sensor": "depth", "rounds": 1}))
    check_settings(tmp_path, {"sensor": "depth", "rounds": 1, "round_beta": 0.0, "round_beta_decay": 1.0})
    with pytest.raises(GridError, match=r"round_beta_decay 1.0 \(grid: 0.5\)"):
        check_settings(tmp_path, {"sensor": "depth", "rounds": 1, "round_beta_decay": 0.5})
    with pytest.raises(GridError, match="rounds 1 \\(grid: 2\\).*move the folder away"):
        check_settings(tmp_path, {"sensor": "depth", "rounds": 2})


def test_proposed_is_the_papers_phase_2_and_dagger_goes_beyond_it():
    # `proposed` changes nothing of the paper's settings: Adam at a constant rate, any fall resets the patience.
    paper = pretrain_settings("default", "proposed", "depth")
    assert (paper.aids.lr_schedule, paper.min_delta, paper.patience, paper.rounds.count) == ("constant", 0.0, 30, 0)
    assert PROPOSED.pretrain_changes("rgb") == {} and PROPOSED.aids("rgb") == {"critic_warmup": 0}
    assert pretrain_settings("default", "dagger", "depth").aids.lr_schedule == "cosine"  # dagger's own fit
    with pytest.raises(ValueError, match="unknown method 'ours'"):
        method("ours")
    with pytest.raises(ValueError, match=r"method x pretrain: unknown setting\(s\) \['round'\]"):
        dataclasses.replace(DAGGER, name="x", pretrain={"round": 1})
    with pytest.raises(ValueError, match=r"method x pretrain rounds: unknown setting\(s\) \['round'\]"):
        dataclasses.replace(DAGGER, name="x", by_sensor={"rgb": {"pretrain": {"rounds": {"round": 1}}}})
    # Shifted images lifted RGB's agent (reports/lab/dagger.md).
    rgb = pretrain_settings("default", "dagger", "rgb")
    assert rgb.aids.shift == 4 and rgb.aids.temperature == 0.5 and rgb.rounds.episodes == 50  # merged, not replaced
    assert (rgb.aids.gap_labels, rgb.rounds.gap_weight) == ("search", 1.0)  # RGB's round keeps its hidden states
    assert pretrain_settings("default", "dagger", "depth").aids.gap_labels == "source"
    assert pretrain_settings("default", "proposed", "rgb").aids.gap_labels == "source"
    # RGB-D's paper's fit flies 92-93 %: its round cost more seconds than it saved, so it flies none.
    assert pretrain_settings("default", "dagger", "rgbd").rounds.count == 0 and not DAGGER.flies_rounds("rgbd")
    assert pretrain_settings("default", "dagger", "depth").rounds.count == DAGGER.pretrain["rounds"]["count"] >= 1
    for sensor in ("depth", "rgbd", "rgb"):
        assert pretrain_settings("default", "proposed", sensor).aids.shift == 0  # the paper's fit, unchanged
        assert not shares_round0("default", "dagger", sensor)  # a cosine fit is not the paper's
        assert "anneal" not in DAGGER.aids(sensor)  # no per-sensor Phase 3 aid measured better
        assert DAGGER.aids(sensor)["critic_warmup"] == DAGGER.finetune["critic_warmup"]
    assert shares_round0("default", "proposed", "rgb")


def test_runner_skips_finished_runs_and_redoes_half_finished_ones(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    half = runs / "baseline" / "navigation" / "s0"
    half.mkdir(parents=True)
    (half / "progress.csv").write_text("left by a killed run\n")
    done = run_grid(1, ("navigation",), runs=runs, results=results, config="tiny", log=lambda _: None)
    assert len(done) == 1 and done[0]["task"] == "navigation"
    assert "left by a killed run" not in (half / "progress.csv").read_text()
    path = results / "baseline-navigation-s0.json"
    assert json.loads(path.read_text())["env"]["room_size"] == env_config("tiny").room_size
    assert 0 <= done[0]["cpu_steal"] < 1  # the hypervisor's share of the CPU while it trained (Linux)
    stamp = path.stat().st_mtime_ns
    lines = []
    assert run_grid(1, ("navigation",), runs=runs, results=results, config="tiny", log=lines.append) == []
    assert path.stat().st_mtime_ns == stamp and lines[0].startswith("skip")
    # A finished run folder without its result file (killed in between) gives the result again, unrun...
    trained = (half / "model.zip").stat().st_mtime_ns
    path.unlink()
    [again] = run_grid(1, ("navigation",), runs=runs, results=results, config="tiny", log=lambda _: None)
    assert again == done[0] and (half / "model.zip").stat().st_mtime_ns == trained
    # ...but only under the settings the grid asks for: not a run of another step budget.
    path.unlink()
    with pytest.raises(ValueError, match=r"navigation/s0: finished under other settings.*ppo.max_steps"):
        run_grid(1, ("navigation",), runs=runs, results=results, config="tiny", max_steps=4096, log=lambda _: None)
    assert not path.exists() and (half / "model.zip").stat().st_mtime_ns == trained
    with pytest.raises(ValueError, match="search-thermal"):
        run_grid(1, ("search-thermal",), runs=runs, results=results)
    with pytest.raises(ValueError, match="distilled"):
        run_grid(1, ("navigation",), runs=runs, results=results, methods=("distilled",))
    with pytest.raises(ValueError, match="preset 'huge'"):
        run_grid(1, ("navigation",), runs=runs, results=results, config="huge")


def test_the_grid_resumes_a_half_finished_ppo_run_from_its_checkpoint(tmp_path):
    from stable_baselines3.common.callbacks import BaseCallback

    from dronekt.pipeline.config import ppo_config
    from dronekt.pipeline.phases.ppo import train

    class Crash(BaseCallback):  # the process dies as iteration 3 starts: iteration 1 is checkpointed
        starts = 0

        def _on_rollout_start(self):
            self.starts += 1
            if self.starts == 3:
                raise RuntimeError("killed")

        def _on_step(self):
            return True

    runs, results = tmp_path / "runs", tmp_path / "results"
    half = runs / "baseline" / "navigation" / "s0"
    with pytest.raises(RuntimeError, match="killed"):
        train("navigation", 0, half, env_config("tiny"), ppo_config("tiny", max_steps=6 * 128), callbacks=[Crash()])
    assert (half / "checkpoint" / "state.json").is_file() and not (half / "summary.json").exists()
    # `benchmark status` reads how far it got from its folder; the cells after it wait.
    status = grid_status(1, ("navigation", "search-depth"), ("baseline", "proposed"), runs, results)
    assert status[0].startswith("begun    baseline navigation seed 0: iteration 1, 128 steps, success")
    assert status[1:] == ["waiting  baseline search-depth seed 0", "waiting  proposed search-depth seed 0"]
    [done] = run_grid(1, ("navigation",), runs=runs, results=results, config="tiny", max_steps=6 * 128,
                      log=lambda _: None)
    assert grid_status(1, ("navigation",), ("baseline",), runs, results) == [
        f"done     baseline navigation seed 0: converged=False steps={done['timesteps']} "
        f"seconds={done['wall_seconds']:.0f}"]
    assert [r["iteration"] for r in done["resumed"]] == [1]
    assert [c[0] for c in done["curve"]] == list(range(1, done["iterations"] + 1))


def test_every_preset_sets_the_world_ppo_and_phase_2():
    # `--config NAME` picks one Preset: its world, PPO's changes and Phase 2's, each checked here.
    for name, p in PRESETS.items():
        assert env_config(name) == p.env and ppo_config(name).max_steps == p.ppo.get("max_steps", 1_000_000)
        assert pretrain_config(name).max_epochs == p.pretrain.get("max_epochs", 1000)
    settings = pretrain_config("tiny")
    assert settings.max_epochs == PRESETS["tiny"].pretrain["max_epochs"] < 10**6
    with pytest.raises(dataclasses.FrozenInstanceError):  # a caller cannot change it for the next run
        settings.max_epochs = 10**6
    # The preset wins over a method's settings: the tiny world's grid keeps dagger's rounds tiny.
    tiny = pretrain_config("tiny", **DAGGER.pretrain)
    episodes = PRESETS["tiny"].pretrain["rounds"]["episodes"]
    assert tiny.rounds.episodes == episodes < DAGGER.pretrain["rounds"]["episodes"]
    assert tiny.rounds.count == DAGGER.pretrain["rounds"]["count"]  # the preset's rounds merge into the method's
    assert pretrain_config("default", **DAGGER.pretrain).aids.temperature == DAGGER.pretrain["aids"]["temperature"]
    for make in (env_config, ppo_config, pretrain_config):
        with pytest.raises(ValueError, match="preset 'huge'"):
            make("huge")


def test_a_dataset_of_another_source_agent_is_refused_and_the_same_one_trained_again_is_not(
        tiny_dataset, tiny_source, tmp_path):
    from dronekt.pipeline.phases.ppo import train
    from dronekt.pipeline.runinfo import sha256

    recorded = json.loads((tiny_dataset / "manifest.json").read_text())["source"]
    assert check_source(tiny_dataset, tiny_source) == recorded["weights_sha256"]
    # the fixture's training again (a lost runs/ folder): another zip (SB3 stores times), the same weights
    again = train("navigation", 0, tmp_path / "again", env_config("tiny"), ppo_config("tiny", max_steps=256))
    assert sha256(again.run_dir / "model.zip") != recorded["sha256"]
    assert check_source(tiny_dataset, again.run_dir) == recorded["weights_sha256"]
    other = train("navigation", 1, tmp_path / "other", env_config("tiny"), ppo_config("tiny", max_steps=256))
    with pytest.raises(ValueError, match="collected with another source agent"):
        check_source(tiny_dataset, other.run_dir)


def test_a_proposed_run_records_every_phase_and_is_skipped_after(tiny_dataset, tiny_source, tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_source, runs / "source" / "navigation-s0")  # the source, trained by the fixture
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")  # its dataset: no collection here
    [_, r] = run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                      log=lambda _: None)
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert r["source_weights_sha256"] == manifest["source"]["weights_sha256"]
    assert r["dataset_steps"] == manifest["counts"]["steps"] and r["pretrain_epochs"] == 2  # the tiny preset's Phase 2
    assert r["timesteps"] == r["dataset_steps"] + r["finetune_timesteps"] > r["finetune_timesteps"] > 0
    assert r["wall_seconds"] == pytest.approx(r["collect_seconds"] + r["pretrain_seconds"] + r["finetune_seconds"],
                                              rel=1e-6)
    assert 0 <= r["pretrain_success_rate"] <= 1 and r["curve"][0][0] == 1
    # CPU seconds per phase: the fixture's dataset predates nothing, so every phase has them.
    assert r["cpu_seconds"] == pytest.approx(r["collect_cpu_seconds"] + r["pretrain_cpu_seconds"]
                                             + r["finetune_cpu_seconds"], rel=1e-6)
    assert r["finetune_cpu_seconds"] > 0 and r["pretrain_lr_schedule"] == "constant"
    assert json.loads((results / "proposed-search-depth-s0.json").read_text()) == r
    lines = []
    assert run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                    log=lines.append) == [] and lines[0].startswith("skip proposed")
    # Phase 2 run under another rule than the grid's (here dagger's min_delta, not the paper's 0) is not reused.
    (results / "proposed-search-depth-s0.json").unlink()
    config = runs / "pretrain" / "depth" / "s0" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "min_delta": 0.02}))
    with pytest.raises(ValueError, match=r"depth/s0: finished under other settings.*min_delta 0.02 \(grid: 0.0\)"):
        run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("proposed",),
                 log=lambda _: None)


def test_the_makefiles_source_trains_to_the_grids_threshold():
    from pathlib import Path

    makefile = (Path(__file__).parents[1] / "Makefile").read_text()
    assert f"SOURCE_THRESHOLD ?= {SOURCE_SUCCESS_THRESHOLD}\n" in makefile
    assert makefile.count("--success-threshold $(SOURCE_THRESHOLD)") == 2  # `make source` and the chain's rule


def test_the_readmes_results_table_is_the_one_the_result_files_give():
    # The README's numbers are not typed by hand: they are the report's summary of reports/results/.
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    table = "\n".join(summary_table(load_results(Path(__file__).resolve().parent.parent / "reports" / "results")))
    assert table in readme, "README's results table differs from `dronekt benchmark report`'s: copy REPORT.md's"


def test_the_phase2_trade_study_fits_each_budget_and_draws_its_seconds(tiny_dataset, tiny_source, tmp_path):
    from dronekt.viz.figures import budget_figure

    runs, results = tmp_path / "runs", tmp_path / "budget"
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")
    cells = {}
    for epochs in (2, 3):
        [cells[epochs]] = run_grid(1, ("search-depth",), runs=runs, results=results / f"e{epochs}", config="tiny",
                                   methods=("dagger",), source=tiny_source, phase2_epochs=epochs,
                                   workers=1, log=lambda _: None)
    # Each budget is dagger's own fit in its own folder, with the cosine of that many epochs.
    assert [cells[e]["pretrain_schedule_epochs"] for e in (2, 3)] == [2, 3]
    for e in (2, 3):
        assert (runs / "dagger" / f"e{e}" / "pretrain" / "depth" / "s0" / "summary.json").is_file()
    assert not (runs / "pretrain").exists()  # the paper's fit is not made: no budget shares it
    lines = budget_figure(results, tmp_path / "trade.png")
    assert (tmp_path / "trade.png").stat().st_size > 10_000
    rows = [line for line in lines if line.startswith("| depth |")]
    assert [row.split(" | ")[1] for row in rows] == ["2", "3"]
    assert all("avx2" in row or "no AVX2" in row for row in rows)  # the machine is named
    with pytest.raises(ConfigError, match="phase2_epochs must be a positive integer"):
        run_grid(1, ("search-depth",), runs=runs, results=results / "e0", config="tiny", methods=("dagger",),
                 source=tiny_source, phase2_epochs=0, log=lambda _: None)


def test_heldout_flies_every_agent_of_the_grid_on_worlds_no_run_evaluates_on(tiny_dataset, tiny_source, tmp_path,
                                                                            capsys):
    from dronekt.pipeline.cli import main
    from dronekt.pipeline.runinfo import SEED_BASE

    runs, results = tmp_path / "runs", tmp_path / "results"
    shutil.copytree(tiny_source, runs / "source" / "navigation-s0")
    shutil.copytree(tiny_dataset, runs / "datasets" / "s0")
    run_grid(1, ("search-depth",), runs=runs, results=results, config="tiny", methods=("baseline", "proposed"),
             log=lambda _: None)
    args = ["benchmark", "heldout", "--runs", str(runs), "--results", str(results), "--heldout-episodes", "3"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.count("held-out episodes") == 3  # from scratch; pre-trained and fine-tuned
    proposed = json.loads((results / "heldout" / "proposed-search-depth-s0.json").read_text())
    assert proposed["episodes"] == 3 and proposed["seed_base"] == SEED_BASE["heldout"] > SEED_BASE["eval"] + 100_000
    assert set(proposed["agents"]) == {"pretrained", "finetuned"}
    for agent in proposed["agents"].values():
        assert 0 <= agent["success_rate"] <= 1 and sum(sum(e.values()) for e in agent["ends"].values()) == 3
    assert proposed["agents"]["pretrained"]["temperature"] == 1.0  # the paper's Phase 2 saves its own logits
    assert proposed["agents"]["pretrained"]["run"] == str(runs / "pretrain" / "depth" / "s0")
    baseline = json.loads((results / "heldout" / "baseline-search-depth-s0.json").read_text())
    assert set(baseline["agents"]) == {"from_scratch"}
    assert main(args) == 0 and "held-out episodes" not in capsys.readouterr().out  # flown already: kept
    report = build_report(results, tmp_path / "REPORT.md").read_text()
    assert "## Held-out worlds" in report and "| depth | `proposed` | 1 | s0: " in report
    (runs / "finetune" / "depth" / "s0" / "model.zip").unlink()  # the paper's cell: in --runs itself
    assert main(args) == 2
    assert "no model.zip for the finetuned agent of proposed-search-depth-s0.json" in capsys.readouterr().err
