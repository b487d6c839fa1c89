"""Shared fixtures of the training tests."""
from __future__ import annotations

import pytest

GRID = (12, 9)


def _grip_rollouts(root):
    """Two rollouts with the hidden forces the grip relabelling reads: one placed, one crushed."""
    from hapticwam.data.manifest import DatasetWriter
    from hapticwam.data.synthetic import synthetic_episode
    w = DatasetWriter(root, {"name": "rollouts"}, ["test"])
    for i in range(2):
        a, m = synthetic_episode("carton", 50 + i, "nominal", tactile_grid=GRID)
        m["source"] = "rollout"
        m["hidden"].update(min_grip_n=2.0, crush_n=9.0)
        if i:
            m["outcome"].update(success=False, level=2, grasp_label="over_grasp", damaged=True)
        w.add(f"carton_rollout_teacher_{50 + i:05d}", a, m)
    w.finalize(0.0)
    return root


@pytest.fixture
def grip_rollouts():
    """``grip_rollouts(root)`` writes the two rollouts (placed, crushed) there and returns ``root``."""
    return _grip_rollouts
