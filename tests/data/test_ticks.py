"""Per-tick BC samples: what a policy reads in closed loop equals what it was trained on."""
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data.episode import Episode
from hapticwam.data.ticks import tick_samples


@pytest.fixture(scope="module")
def expert_run():
    """A short recorded expert episode plus the env observations it acted on."""
    from hapticwam.sim.env import make_env
    from hapticwam.sim.expert import ScriptedExpert
    env = make_env("waffles", SimConfig(episode_seconds=3.0), record=True)
    env.privileged_obs = True
    obs, _ = env.reset(seed=101)
    expert = ScriptedExpert(env, seed=101)
    seen = []
    for _ in range(30):
        seen.append({k: (np.array(v) if not isinstance(v, (str, float)) else v) for k, v in obs.items()})
        obs, *_ = env.step(expert.act())
    arrays = env.episode_arrays()
    env.close()
    meta = {"task": "waffles", "duration": 3.0, "streams_present": sorted({k.split("/")[0] for k in arrays})}
    return Episode(arrays=arrays, meta=meta, path=None), seen


def test_samples_equal_closed_loop_observations(expert_run):
    ep, seen = expert_run
    s = tick_samples(ep, n_actions=16)
    assert s["robot_state"].shape == (30, 16) and s["actions"].shape == (30, 16, 7)
    for i in (0, 5, 12, 29):
        o = seen[i]
        assert s["t"][i] == pytest.approx(o["t"])
        np.testing.assert_allclose(s["ee_target"][i], o["ee_target"], atol=1e-6)
        np.testing.assert_allclose(s["wrench"][i], o["wrench_hist"][-1], atol=1e-6)
        np.testing.assert_allclose(np.nan_to_num(s["contact_state"][i]), np.nan_to_num(o["contact_state"]), atol=1e-6)
        np.testing.assert_array_equal(s["rgb"][i], o["rgb"])
        # the episode's first frame is the image a policy saw at its first step (locator_frame="start")
        np.testing.assert_array_equal(s["rgb_start"][i], seen[0]["rgb"])
        np.testing.assert_allclose(s["prev_action"][i, :6], o["prev_action"][:6], atol=1e-7)
        # robot/state is sampled at 125 Hz: at most 4 ms older than the live observation
        np.testing.assert_allclose(s["robot_state"][i, :10], o["robot_state"][:10], atol=2e-3)
        np.testing.assert_allclose(s["robot_state"][i, 10:], o["robot_state"][10:], atol=1e-2)
        np.testing.assert_allclose(s["object_pos"][i], o["object_pos"], atol=2e-3)


def test_actions_chunk_and_padding(expert_run):
    ep, _ = expert_run
    s = tick_samples(ep, n_actions=16)
    acts = ep.arrays["action/value"]
    np.testing.assert_array_equal(s["actions"][3, :5], acts[3:8])
    # past the end of the recording: zero deltas and the last aperture
    assert np.all(s["actions"][-1, 1:, :6] == 0) and np.all(s["actions"][-1, 1:, 6] == acts[-1, 6])
