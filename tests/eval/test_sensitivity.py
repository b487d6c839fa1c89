"""The start-sensitivity probe: 1 for a policy that heads for the object, 0 for one that ignores
it; the env's shift_object moves the object and re-renders the scene image."""
import numpy as np
import pytest

from hapticwam.configs import get_profile
from hapticwam.eval.sensitivity import start_sensitivity
from hapticwam.sim.env import make_env


class _Toward:
    needs_privileged = True

    def reset(self, seed=None):
        pass

    def predict_action_chunk(self, obs):
        rows = np.zeros((16, 7), np.float32)
        rows[:, :2] = (np.asarray(obs["object_pos"])[:2] - np.asarray(obs["robot_state"])[:2]) / 16
        return rows


class _Still:
    def reset(self, seed=None):
        pass

    def select_action(self, obs):
        return np.zeros(7, np.float32)


@pytest.fixture(scope="module")
def env():
    e = make_env("carton", get_profile("ci").sim)
    yield e
    e.close()


def test_shift_object_moves_the_object_and_rerenders(env):
    obs0, _ = env.reset(seed=101)
    env.privileged_obs = True
    try:
        obs1 = env.shift_object(0.02, -0.01)
        np.testing.assert_allclose(obs1["object_pos"][:2] - env.privileged()["object_pos"][:2], 0.0, atol=1e-6)
        env.reset(seed=101)
        base = env._obs()["object_pos"]
    finally:
        env.privileged_obs = False
    np.testing.assert_allclose(obs1["object_pos"][:2] - base[:2], [0.02, -0.01], atol=1e-5)
    assert not np.array_equal(obs1["rgb"], obs0["rgb"])                 # the camera sees the move
    env.step(np.zeros(7, np.float32))
    with pytest.raises(RuntimeError, match="right after reset"):
        env.shift_object(0.01, 0.0)


def test_probe_tells_following_from_ignoring(env):
    follow = start_sensitivity(_Toward(), "carton", [101], env=env)
    assert follow["slope_x"] == pytest.approx(1.0, abs=1e-3) and follow["slope_y"] == pytest.approx(1.0, abs=1e-3)
    still = start_sensitivity(_Still(), "carton", [101, 102], env=env)
    assert still["slope_xy"] == 0.0 and len(still["per_seed"]) == 2
    with pytest.raises(ValueError, match="shift_m"):
        start_sensitivity(_Still(), "carton", [101], shift_m=0.0, env=env)
