"""Phase 1's settings (CollectConfig): what the manifest records, the seeds they choose, and what is refused."""

import json

import numpy as np
import pytest

from dronekt.pipeline.agents.policies import sample_action
from dronekt.pipeline.config import ROUND_SEEDS, CollectConfig
from dronekt.pipeline.data.collect import collect
from dronekt.pipeline.data.format import MANIFEST
from dronekt.pipeline.errors import ConfigError
from dronekt.pipeline.runinfo import SEED_BASE


def test_the_manifest_records_the_settings_it_was_collected_with(tiny_dataset):
    m = json.loads((tiny_dataset / MANIFEST).read_text())
    assert m["collect_config"] == CollectConfig(episodes=6, episodes_per_shard=3).to_dict()
    assert CollectConfig(**m["collect_config"]).episodes == m["counts"]["episodes"] == 6
    assert [len(s["episodes"]) for s in m["shards"]] == [3, 3]


def test_settings_and_changes_to_them_are_one_collection(tiny_source, tmp_path):
    a = collect(tiny_source, tmp_path / "a", CollectConfig(episodes=2, seed=1), workers=1)
    b = collect(tiny_source, tmp_path / "b", episodes=2, seed=1, workers=1)
    assert a["seed_base"] == b["seed_base"] == SEED_BASE["collect"] + 100_000  # seed 1's block of world seeds
    assert [e["seed"] for e in a["episodes"]] == [e["seed"] for e in b["episodes"]]
    assert [e["length"] for e in a["episodes"]] == [e["length"] for e in b["episodes"]]


@pytest.mark.parametrize("changes, named", [
    ({"episodes": 0}, "collect episodes must be a positive integer, got 0"),
    ({"seed": -1}, "collect seed must be an integer from 0 to 9 (its block of collection worlds), got -1"),
    ({"seed": 10}, "got 10"),  # block 10 would be the evaluation worlds
    ({"round_index": 3}, "a relabel round is flown by a target agent (--actor RUN)"),
    ({"round_index": 10}, "rounds are 0-9"),
    ({"round_index": 1, "episodes": ROUND_SEEDS + 1}, f"of at most {ROUND_SEEDS:,} episodes"),
    ({"nope": 1}, "collect: unknown setting(s) ['nope']; CollectConfig has"),
])
def test_bad_settings_are_refused_before_a_folder_is_made(tiny_source, tmp_path, changes, named):
    with pytest.raises(ConfigError) as err:
        collect(tiny_source, tmp_path / "x", workers=1, **changes)
    assert named in str(err.value)
    assert not (tmp_path / "x").exists()


def test_actions_are_drawn_from_the_softmax_of_the_logits():
    rng = np.random.default_rng(0)
    logits = np.log(np.array([0.7, 0.2, 0.1, 1e-9], dtype=np.float32))
    draws = np.bincount([sample_action(logits, rng) for _ in range(4000)], minlength=4) / 4000
    assert np.allclose(draws, [0.7, 0.2, 0.1, 0.0], atol=0.03)
