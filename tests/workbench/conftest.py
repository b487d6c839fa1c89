import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import viser


@pytest.fixture
def server():
    """A Viser server on a free localhost port, stopped after the test."""
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


ROOT = Path(__file__).resolve().parents[2]
DATASET_EPISODE = ROOT / "data_samples/dataset/episodes/waffles_nominal_01000.npz"
RECORD_TIMES = (3.0, 1.0, 5.0)          # written out of order: the replay sorts them


def replan_record(index: int, t: float, ee: np.ndarray, k: int = 3):
    """A ReplanRecord with a known package (hold, hold, slip; one NaN CoP) and K straight candidate paths."""
    from hapticwam.policy.replan import ReplanRecord
    rng = np.random.default_rng(index)
    actions = np.zeros((k, 16, 7), np.float32)
    actions[..., 1] = 0.003 * np.arange(1, k + 1)[:, None]
    actions[..., 6] = 0.08
    actions[k - 1, 8:, 6] = 0.03                                  # the last candidate closes at row 8 (vetoed)
    package = {"c_cop": np.array([[[0.004, -0.003], [np.nan, np.nan]], [[0.006, 0.002], [-0.005, 0.001]],
                                  [[0.0, 0.0], [0.01, -0.008]]], np.float32),
               "c_wrench": np.concatenate([rng.uniform(-3, 3, (3, 2, 2)), rng.uniform(2, 12, (3, 2, 1)),
                                           np.zeros((3, 2, 3))], -1).astype(np.float32),
               "c_event": np.array([2, 2, 3])}
    z = np.zeros(k, np.float32)
    return ReplanRecord(
        index=index, t=float(t), wall_ms=1.0, first=index == 0, ee_pos=ee.astype(np.float32), aperture=0.08,
        actions=actions, polylines=(ee[None, None] + np.cumsum(actions[..., :3], 1)).astype(np.float32),
        event_probs=np.full((k, 3, 5), 0.2, np.float32), log_sigma_mean=z, p_contact=z, penalty_contact=z,
        penalty_descent=z, continuity=z, scores=z, rejected=np.zeros(k, bool),
        vetoed=np.array([False] * (k - 1) + [True]),
        gate=0.5, p_evt=np.full(5, 0.2, np.float32), chosen=index % k, veto_applied=False, playback=8,
        chunk=actions[0].copy(), package=package)


@pytest.fixture
def recorded_trial(tmp_path):
    """A dataset episode copied as an evaluation trial ``trial.npz`` with ``trial.records.json``
    beside it: three replan records at ``RECORD_TIMES`` (their ``ee_pos`` the recorded TCP)."""
    from hapticwam.data.episode import load_episode
    path = tmp_path / "trial.npz"
    shutil.copyfile(DATASET_EPISODE, path)
    ep = load_episode(path)
    rt, ee = ep.arrays["robot/t"], ep.arrays["robot/ee_pos"]
    records = [replan_record(i, t, ee[np.searchsorted(rt, t)].astype(np.float64))
               for i, t in enumerate(sorted(RECORD_TIMES))]
    by_t = {r.t: r for r in records}
    (tmp_path / "trial.records.json").write_text(json.dumps({"records": [by_t[t].to_dict() for t in RECORD_TIMES]}))
    return path, records
