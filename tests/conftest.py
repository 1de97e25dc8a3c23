import os
import tempfile

import numpy as np
import pytest

from dronekt.pipeline.sim.world import Layout

os.environ.setdefault("RERUN_ANALYTICS", "0")  # tests never phone home
# Phase 2's decoded shards (data.cache) go to a folder of the test session, not the user's ~/.cache.
os.environ["DRONEKT_CACHE"] = tempfile.mkdtemp(prefix="dronekt-test-cache-")


def make_layout(start=(0.0, 0.0), yaw=0.0, target=(1.5, 1.5), pillars=(), distractors=()) -> Layout:
    return Layout(start=np.array(start, float), start_yaw=float(yaw), target=np.array(target, float),
                  pillars=np.array(pillars, float).reshape(-1, 2),
                  distractors=np.array(distractors, float).reshape(-1, 2), partitions=np.zeros((0, 3)))


@pytest.fixture
def layout():
    return make_layout


@pytest.fixture(scope="session")
def tiny_source(tmp_path_factory):
    """A navigation source agent on the tiny world (barely trained: labels need not be good here), under
    the grid's source settings, so that a grid reuses it as its own."""
    from dronekt.pipeline.config import SOURCE_SUCCESS_THRESHOLD, env_config, ppo_config
    from dronekt.pipeline.phases.ppo import train

    out = tmp_path_factory.mktemp("source") / "navigation"
    ppo = ppo_config("tiny", max_steps=256, success_threshold=SOURCE_SUCCESS_THRESHOLD)
    return train("navigation", 0, out, env_config("tiny"), ppo).run_dir


@pytest.fixture(scope="session")
def tiny_dataset(tiny_source, tmp_path_factory):
    from dronekt.pipeline.data.collect import collect

    out = tmp_path_factory.mktemp("datasets") / "tiny"
    collect(tiny_source, episodes=6, out=out, workers=1, episodes_per_shard=3)
    return out
