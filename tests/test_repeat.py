"""`dronekt repeat`: a run folder's config.json alone runs its phase again, to the same result."""

import json
import shutil

import pytest

from dronekt.pipeline.cli import main
from dronekt.pipeline.errors import RunError
from dronekt.pipeline.experiments.repeat import repeat
from dronekt.pipeline.phases.finetune import finetune
from dronekt.pipeline.phases.pretrain import pretrain
from dronekt.pipeline.runinfo import read_progress

SUCCESS = ("iteration", "timesteps", "success_rate", "episodes", "collision_rate")


def _curve(run):
    return [{k: row[k] for k in SUCCESS} for row in read_progress(run / "progress.csv")]


def test_a_rerun_of_ppo_from_scratch_is_the_same_run(tiny_source, tmp_path, capsys):
    assert main(["repeat", str(tiny_source), "--out", str(tmp_path / "again"), "--no-progress"]) == 0
    assert "reran" in capsys.readouterr().out
    first, again = (json.loads((d / "summary.json").read_text()) for d in (tiny_source, tmp_path / "again"))
    assert again["timesteps"] == first["timesteps"] and again["iterations"] == first["iterations"]
    assert _curve(tmp_path / "again") == _curve(tiny_source)
    assert json.loads((tmp_path / "again" / "config.json").read_text()) == json.loads(
        (tiny_source / "config.json").read_text())


def test_a_rerun_of_pretrain_and_finetune_repeats_their_settings_and_results(tiny_dataset, tmp_path):
    pre = tmp_path / "pre"
    first = pretrain(tiny_dataset, "depth", pre, max_epochs=2, eval_episodes=2, learning_rate=1e-3,
                     aids=dict(temperature=0.5))
    again = repeat(pre, tmp_path / "pre-again")
    config = json.loads((tmp_path / "pre-again" / "config.json").read_text())
    assert config["learning_rate"] == 1e-3 and config["temperature"] == 0.5 and config["eval_episodes"] == 2
    assert (again["epochs"], again["samples"]) == (first["epochs"], first["samples"])
    assert again["val_policy_loss"] == pytest.approx(first["val_policy_loss"], rel=1e-3)
    fine = finetune(pre, 0, tmp_path / "fine", _tiny_ppo(), critic_warmup=1, actor_ramp=1).summary
    fine_again = repeat(tmp_path / "fine", tmp_path / "fine-again")
    config = json.loads((tmp_path / "fine-again" / "config.json").read_text())
    assert (config["critic_warmup"], config["actor_ramp"]) == (1, 1)  # every aid, as finetune.AID_SETTINGS
    assert fine_again["finetune_timesteps"] == fine["finetune_timesteps"]
    assert _curve(tmp_path / "fine-again") == _curve(tmp_path / "fine")


def _tiny_ppo():
    from dronekt.pipeline.config import ppo_config

    return ppo_config("tiny", max_steps=256)


def test_a_dataset_collected_again_from_its_manifest_is_the_same_bytes(tiny_dataset, tiny_source, tmp_path, capsys):
    assert main(["repeat", str(tiny_dataset), "--out", str(tmp_path / "again"), "--no-progress"]) == 0
    assert "collected" in capsys.readouterr().out
    shards = sorted(p.name for p in tiny_dataset.glob("*.mcap"))
    assert shards == sorted(p.name for p in (tmp_path / "again").glob("*.mcap")) and len(shards) == 2
    for name in shards:
        assert (tmp_path / "again" / name).read_bytes() == (tiny_dataset / name).read_bytes()
    moved = tmp_path / "moved"  # the source at the recorded path is another agent now: refused
    shutil.copytree(tiny_dataset, moved)
    manifest = json.loads((moved / "manifest.json").read_text())
    manifest["source"]["weights_sha256"] = "0" * 64
    (moved / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(RunError, match="its source, .* is gone or is another agent"):
        repeat(moved, tmp_path / "other")
    assert not (tmp_path / "other").exists()


def test_a_folder_that_is_no_run_is_refused_by_name(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        repeat(tmp_path, tmp_path / "x")
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "config.json").write_text(json.dumps({"phase": "collect"}))
    with pytest.raises(RunError, match="not the config of a train, pretrain or finetune run"):
        repeat(odd, tmp_path / "y")
    (odd / "config.json").write_text(json.dumps({"phase": "finetune", "seed": 0}))
    with pytest.raises(RunError, match="cannot rerun this finetune run.*pretrained"):
        repeat(odd, tmp_path / "z")
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


def test_a_dataset_of_a_relative_source_path_is_collected_again_from_another_folder(tiny_source, tmp_path,
                                                                                      monkeypatch):
    from dronekt.pipeline.data.collect import collect

    monkeypatch.chdir(tiny_source.parent)
    first = collect(tiny_source.name, tmp_path / "rel", episodes=2, workers=1)
    assert first["source"]["path"] == f"{tiny_source.name}/model.zip" and first["cwd"] == str(tiny_source.parent)
    monkeypatch.chdir(tmp_path)
    again = repeat(tmp_path / "rel", tmp_path / "again")
    assert again["counts"] == first["counts"]
    for shard in first["shards"]:
        assert (tmp_path / "again" / shard["file"]).read_bytes() == (tmp_path / "rel" / shard["file"]).read_bytes()
