"""Gymnasium-style env: reset/step contract, observation keys and shapes, bad actions, recording."""
from __future__ import annotations

import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.data import tasks as reg
from hapticwam.data.episode import validate_episode
from hapticwam.data.tasks import registered
from hapticwam.sim.collect import record_episode
from hapticwam.sim.env import HOME_APERTURE, HOME_TCP, STEPS_PER_ACTION, make_env, tool_down_rotation

STUDENT_KEYS = {"rgb", "robot_state", "wrench_hist", "prev_action", "ee_target"}
TEACHER_KEYS = {"gel", "fields", "fields_prev", "contact_state", "cop_defined"}
WRENCH_K = 32
HOLD = np.array([0, 0, 0, 0, 0, 0, HOME_APERTURE], np.float32)


def expected_shapes(grid=(48, 36), rgb=(64, 64)) -> dict:
    gw, gh = grid
    return {
        "rgb": ((*rgb, 3), np.uint8),
        "robot_state": ((schema.ROBOT_STATE_DIM,), np.float32),
        "wrench_hist": ((WRENCH_K, schema.WRENCH_DIM), np.float32),
        "prev_action": ((schema.ACTION_DIM,), np.float32),
        "ee_target": ((3,), np.float32),
        "gel": ((schema.N_FINGERS, gh, gw, 3), np.uint8),
        "fields": ((schema.N_FINGERS, schema.N_MECH, gh, gw), np.float32),
        "fields_prev": ((schema.N_FINGERS, schema.N_MECH, gh, gw), np.float32),
        "contact_state": ((schema.N_FINGERS, schema.N_CONTACT_STATE), np.float32),
        "cop_defined": ((schema.N_FINGERS,), np.int8),
    }


@pytest.fixture(scope="module")
def env():
    """Rendering on: the observation images are part of the contract under test."""
    e = make_env("carton", SimConfig())
    yield e
    e.close()


def check_obs(obs: dict, shapes: dict) -> None:
    assert set(obs) == STUDENT_KEYS | TEACHER_KEYS | {"t", "task"}
    for k, (shape, dtype) in shapes.items():
        assert obs[k].shape == shape and obs[k].dtype == dtype, (k, obs[k].shape, obs[k].dtype)
        assert np.all(np.isfinite(obs[k])), k                       # NaN CoP is 0 + cop_defined


def test_reset_returns_obs_and_info_with_the_documented_keys(env):
    obs, info = env.reset(seed=101)
    check_obs(obs, expected_shapes())
    assert obs["t"] == 0.0 and obs["task"] == "carton"
    assert info["seed"] == 101 and info["guard_tripped"] is False and info["t"] == 0.0
    assert obs["rgb"].std() > 5                        # a rendered scene, not a blank frame
    assert np.array_equal(obs["fields_prev"], obs["fields"])    # first tick: no earlier reading
    assert np.all(obs["contact_state"][:, 7:9] == 0) and np.all(obs["cop_defined"] == 0)   # no contact: no CoP
    assert np.array_equal(obs["prev_action"], HOLD)
    # robot state: TCP at the home pose, tool pointing down, gripper at the home aperture
    rs = obs["robot_state"]
    assert rs[:3] == pytest.approx(HOME_TCP, abs=1e-5)
    R0 = tool_down_rotation(0.0)                                             # z down, fingers along y
    assert rs[3:9] == pytest.approx(np.concatenate([R0[:, 0], R0[:, 1]]), abs=1e-4)
    assert rs[10:] == pytest.approx(env.data.qpos[env.scene.arm_qpos], abs=1e-6)
    assert rs[9] == pytest.approx(HOME_APERTURE, abs=1e-6)


def test_step_is_gymnasium_style_and_advances_0_1_s(env):
    env.reset(seed=101)
    a = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.06], np.float32)
    out = env.step(a)
    assert len(out) == 5
    obs, reward, terminated, truncated, info = out
    check_obs(obs, expected_shapes())
    assert isinstance(reward, float) and terminated is False and truncated is False
    assert obs["t"] == pytest.approx(0.1) and info["t"] == pytest.approx(0.1)
    assert env.step_count == STEPS_PER_ACTION
    assert np.array_equal(obs["prev_action"], a)
    assert np.any(obs["wrench_hist"][-1] != 0)
    # the TCP moved toward +x on the way to the 1 cm target
    assert 0.0 < obs["robot_state"][0] - HOME_TCP[0] <= 0.0101


def test_episode_truncates_at_its_time_limit():
    env = make_env("egg", SimConfig(render=False, episode_seconds=1.5))
    env.reset(seed=0)
    flags = [env.step(HOLD)[3] for _ in range(15)]
    assert flags == [False] * 14 + [True]


@pytest.mark.parametrize("bad", [
    np.zeros(6), np.zeros(8), np.zeros((16, 7)), [0, 0, 0, 0, 0, 0, np.nan],
    [0, 0, 0, np.inf, 0, 0, 0.05], None,
])
def test_bad_actions_are_rejected_with_a_clear_value_error(env, bad):
    env.reset(seed=101)
    with pytest.raises(ValueError, match=r"action must be 7 finite numbers \[dpos\(3\), drotvec\(3\), aperture\]"):
        env.step(bad)
    assert env.time == 0.0                                    # nothing was executed


def test_non_numeric_action_is_a_value_error(env):
    env.reset(seed=101)
    with pytest.raises(ValueError):
        env.step(["up"] * 7)
    assert env.time == 0.0


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match=r"make_env: unknown task 'cup'"):
        make_env("cup")


def rollout(env, seed: int, n: int = 12) -> list[dict]:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(0)
    for _ in range(n):
        a = np.concatenate([rng.uniform(-0.01, 0.01, 3), rng.uniform(-0.05, 0.05, 3), [0.06]])
        out.append(env.step(a.astype(np.float32))[0])
    return out


def test_reset_seed_is_deterministic_and_seeds_differ():
    env = make_env("waffles", SimConfig(render=False))
    a, b = rollout(env, 5), rollout(env, 5)
    for oa, ob in zip(a, b):
        for k in STUDENT_KEYS | TEACHER_KEYS:
            assert np.array_equal(oa[k], ob[k], equal_nan=True), k
    p5 = env.privileged()["object_pos"]
    env.reset(seed=6)
    assert not np.allclose(env.privileged()["object_pos"], p5)


def test_render_off_gives_blank_images_of_the_same_shapes():
    env = make_env("waffles", SimConfig(render=False))
    obs, _ = env.reset(seed=1)
    check_obs(obs, expected_shapes())
    assert obs["rgb"].max() == 0 and obs["gel"].max() == 0


def test_recorded_streams_follow_the_data_contract(env):
    """A 1.5 s recorded rollout (rendering on) passes the episode validator: every stream at its
    native rate with timestamps, schema shapes and dtypes."""
    rec = make_env("egg", SimConfig(episode_seconds=1.5), record=True)
    arrays, meta = record_episode(rec, seed=3, policy_fn=lambda obs: HOLD, source="test")
    validate_episode(arrays, meta, source="recorded")
    for stream, rate in schema.RATES.items():
        t = arrays[f"{stream}/t"]
        assert np.median(np.diff(t)) == pytest.approx(1.0 / rate, rel=0.02), stream
    assert len(arrays["action/t"]) == 15 and len(arrays["rgb/t"]) == int(np.ceil(1.5 * 15))
    assert meta["streams_present"] == sorted(schema.RATES)
    rec.close()


# --- a real Gymnasium env ---------------------------------------------------------------------

def test_haptic_env_is_a_gymnasium_env_that_passes_check_env():
    import gymnasium
    from gymnasium.utils.env_checker import check_env
    env = make_env("egg", SimConfig(render=False, episode_seconds=2.0))
    assert isinstance(env, gymnasium.Env)
    check_env(env, skip_render_check=True)
    env.privileged_obs = True                                    # the ladder's state rung: its keys too
    obs, _ = env.reset(seed=3)
    assert {"object_pos", "object_quat", "min_grip_n", "crush_n"} <= set(obs) and obs in env.observation_space
    env.close()


def test_every_observation_of_a_grasp_lies_in_the_space_even_with_contact():
    from hapticwam.sim.expert import ScriptedExpert
    env = make_env("egg", SimConfig(render=False))
    obs, _ = env.reset(seed=1000)
    expert = ScriptedExpert(env, seed=1000)
    touched = False
    while env.time < 6.0 and not expert.done:
        obs, _, term, trunc, _ = env.step(expert.act())
        assert obs in env.observation_space, {k: v for k, v in obs.items() if k not in env.observation_space}
        touched |= bool(obs["cop_defined"].any())
        if term or trunc:
            break
    assert touched                                               # a contact was seen and described
    env.close()


@pytest.mark.parametrize("task", schema.TASKS)
def test_every_task_is_registered_with_gymnasium(task):
    import gymnasium
    import hapticwam.sim  # noqa: F401  (registers)
    env = gymnasium.make(f"HapticWAM/{task.capitalize()}-v0", cfg=SimConfig(render=False))
    assert env.unwrapped.task == task
    obs, _ = env.reset(seed=5)
    assert obs["task"] == task and obs in env.observation_space
    env.close()




def test_a_task_registered_after_import_gets_a_gymnasium_id_while_registered(block_task):
    import gymnasium
    import hapticwam.sim as sim
    assert "block" not in sim.GYM_IDS
    with registered(block_task):
        assert sim.GYM_IDS == {**{t: f"HapticWAM/{t.capitalize()}-v0" for t in reg.ORIGINAL_TASKS},
                               "block": "HapticWAM/Block-v0"}
        assert sim.gym_id("block") == "HapticWAM/Block-v0" and "HapticWAM/Block-v0" in gymnasium.registry
        for env in (sim.gym_make("block", cfg=SimConfig(render=False)),
                    gymnasium.make("HapticWAM/Block-v0", cfg=SimConfig(render=False))):
            assert env.unwrapped.task == "block"
            obs, _ = env.reset(seed=5)
            assert obs["task"] == "block" and obs in env.observation_space
            env.close()
    assert "block" not in sim.GYM_IDS
    with pytest.raises(ValueError, match="unknown task 'block'"):
        sim.gym_id("block")


def test_pose_arm_puts_the_tcp_there_and_rerenders_only_after_reset():
    env = make_env("egg", SimConfig(render=True))
    try:
        obs0, _ = env.reset(seed=3)
        target = np.array([0.31, -0.15, 0.08])
        obs = env.pose_arm(target, 0.3, 0.05)
        np.testing.assert_allclose(obs["robot_state"][:3], target, atol=1e-3)
        assert abs(float(env.data.qpos[env.scene.finger_qpos].sum()) - 0.05) < 1e-9
        assert np.abs(obs["rgb"].astype(int) - obs0["rgb"].astype(int)).max() > 50
        with pytest.raises(ValueError, match="aperture"):
            env.pose_arm(target, 0.0, 0.2)
        env.step(np.array([0, 0, 0, 0, 0, 0, 0.05], np.float32))
        with pytest.raises(RuntimeError, match="after reset"):
            env.pose_arm(target, 0.0, 0.05)
    finally:
        env.close()
