"""train.evaluation.window_samplers: the training windows of the demonstrations and rollouts."""
import pytest

from hapticwam.configs import get_profile
from hapticwam.data.episode import EpisodeError
from hapticwam.data.manifest import DatasetWriter
from hapticwam.data.synthetic import synthetic_episode, write_synthetic_dataset
from hapticwam.train.evaluation import window_samplers

GRID = (12, 9)


def _rollouts(root, durations):
    w = DatasetWriter(root, {"name": "rollouts", "collect": {"val_fraction": 0.0}}, ["synthetic"])
    for i, d in enumerate(durations):
        a, m = synthetic_episode("carton", 10 + i, "nominal", duration=d, tactile_grid=GRID)
        w.add(f"carton-rollout-{i:03d}", a, m)
    w.finalize()
    return root


def test_a_rollout_too_short_for_a_window_is_left_out_and_named(tmp_path):
    exp = get_profile("ci")
    data = write_synthetic_dataset(tmp_path / "data", tactile_grid=GRID)
    ro = _rollouts(tmp_path / "ro", (8.0, 3.2))                  # the second: a protective stop at 3.2 s
    base, _, info0 = window_samplers(exp, data)
    tr, _, info = window_samplers(exp, data, (ro,))
    assert info["rollout_episodes_too_short"] == ["carton-rollout-001"] and info0["rollout_episodes_too_short"] == []
    assert info["train_episodes"] == info0["train_episodes"] + 1
    assert len(tr) == len(base) + exp.window.windows_per_episode


def test_a_demonstration_too_short_for_a_window_is_still_an_error(tmp_path):
    exp = get_profile("ci")
    w = DatasetWriter(tmp_path / "d", {"name": "d", "collect": {"val_fraction": 0.2}}, ["synthetic"])
    for i, d in enumerate((3.2, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0)):
        a, m = synthetic_episode("carton", i, "nominal", duration=d, tactile_grid=GRID)
        w.add(f"carton-{i:03d}", a, m)
    w.finalize()
    with pytest.raises(EpisodeError, match=r"carton-000.*lasts 3.200 s, windows need at least"):
        window_samplers(exp, tmp_path / "d")
