"""Shared fixtures for the data tests: small synthetic episodes and datasets."""
from __future__ import annotations

import pytest

from hapticwam.data.episode import Episode
from hapticwam.data.manifest import DatasetWriter
from hapticwam.data.synthetic import synthetic_episode

GRID = (12, 9)       # (W, H) tactile taxels: small keeps the tests fast
RGB = (16, 16)       # (H, W)


def small_episode(task="waffles", seed=0, kind="nominal", duration=8.0):
    """(arrays, meta) of a small synthetic episode."""
    return synthetic_episode(task, seed, kind, duration=duration, tactile_grid=GRID, rgb_size=RGB)


@pytest.fixture
def episode_pair():
    return small_episode()


@pytest.fixture(scope="session")
def memory_episode():
    a, m = small_episode("carton", 3)
    return Episode(a, m, None)


def build_dataset(root, tasks=("waffles", "carton", "egg"), nominal=3, failures=1):
    """A finalized dataset at ``root``; returns the writer."""
    w = DatasetWriter(root, {"name": "test", "collect": {"val_fraction": 0.11}}, ["hapticwam", "collect"])
    for task in tasks:
        for i in range(nominal + failures):
            kind = "nominal" if i < nominal else "failure"
            a, m = small_episode(task, i, kind)
            w.add(f"{task}-{kind}-{i:03d}", a, m)
    w.finalize()
    return w


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    build_dataset(root)
    return root


@pytest.fixture(scope="session")
def make_episode():
    return small_episode


@pytest.fixture(scope="session")
def make_dataset():
    return build_dataset
