import numpy as np
import pytest

from pipeline.world import Layout


def make_layout(start=(0.0, 0.0), yaw=0.0, target=(1.5, 1.5), pillars=(), distractors=()) -> Layout:
    return Layout(start=np.array(start, float), start_yaw=float(yaw), target=np.array(target, float),
                  pillars=np.array(pillars, float).reshape(-1, 2),
                  distractors=np.array(distractors, float).reshape(-1, 2), partitions=np.zeros((0, 3)))


@pytest.fixture
def layout():
    return make_layout
