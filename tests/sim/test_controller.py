"""The shared executor: 10 Hz actions interpolated at 125 Hz, IK tracking, gripper, guard, gravcomp."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim import controller as ctl
from hapticwam.sim.env import HOME_APERTURE, make_env
from hapticwam.sim.expert import ScriptedExpert, min_jerk

TICKS_PER_ACTION = int(round(ctl.ACTION_DT / ctl.CONTROL_DT))      # 12.5 -> 12 ticks of 8 ms
HOLD = np.array([0, 0, 0, 0, 0, 0, HOME_APERTURE], np.float32)

# the realistic move: 15 cm diagonal in 1.5 s, minimum jerk (peak speed ~0.19 m/s)
MOVE = np.array([0.08, 0.10, -0.08])
MOVE_ACTIONS = 15
TRACK_MAX_M = 0.015          # bound on the servo lag during the move
TRACK_MEAN_M = 0.008
SETTLED_M = 0.001            # 0.5 s after the move ends


@pytest.fixture(scope="module")
def env():
    e = make_env("waffles", SimConfig(render=False))
    yield e
    e.close()


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rv = rng.normal(size=3)
        rv *= rng.uniform(0.01, 3.0) / np.linalg.norm(rv)
        R = ctl.rotvec_to_mat(rv)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(ctl.mat_to_rotvec(R), rv, atol=1e-9)
        R0 = ctl.rotvec_to_mat(rng.normal(size=3))
        half = ctl.slerp_mat(R0, R @ R0, 0.5)
        assert np.allclose(ctl.mat_to_rotvec(half @ R0.T), rv / 2, atol=1e-9)


def test_an_action_is_interpolated_linearly_over_the_100_ms_period(env):
    """One row at t = 0: at every 125 Hz tick the IK joint targets put the TCP on the straight
    line start + (t / 0.1 s) * dpos, and the rotation follows the slerp."""
    env.reset(seed=101)
    ex, d = env.executor, mujoco.MjData(env.model)
    p0, R0 = ex.target_pos.copy(), ex.target_R.copy()
    dpos, drot = np.array([0.02, -0.01, 0.015]), np.array([0.0, 0.0, 0.2])
    ex.set_action(np.concatenate([dpos, drot, [0.05]]), t=0.0)
    assert np.allclose(ex.target_pos, p0 + dpos) and np.allclose(ex.target_R, ctl.rotvec_to_mat(drot) @ R0)
    for k in range(1, TICKS_PER_ACTION + 2):
        t = k * ctl.CONTROL_DT
        s = min(t / ctl.ACTION_DT, 1.0)
        ex.control_tick(d, t, pinch_force=0.0)
        p, R = ex.ik.fk(ex.q_des)
        assert np.linalg.norm(p - (p0 + s * dpos)) < 1e-4, (k, p - (p0 + s * dpos))
        assert np.linalg.norm(ctl.mat_to_rotvec(R @ R0.T) - s * drot) < 1e-3
        assert np.allclose(d.ctrl[env.scene.arm_actuators], ex.q_des)
    # a row arriving mid-segment (t = 0.05 s, target half way) starts from the interpolated
    # point p0 + dpos / 2, so 50 ms later the TCP is half way from there to the new target p0
    ex.set_action(np.concatenate([-dpos, np.zeros(3), [0.05]]), t=0.05)
    assert np.allclose(ex.target_pos, p0, atol=1e-12)
    # the jump back from the end of the first segment exceeds the joint speed limit, so the
    # joint targets move at most MAX_JOINT_SPEED * CONTROL_DT per tick and arrive a few ticks later
    q_before = ex.q_des.copy()
    ex.control_tick(d, 0.1, pinch_force=0.0)
    assert np.all(np.abs(ex.q_des - q_before) <= ctl.MAX_JOINT_SPEED * ctl.CONTROL_DT + 1e-12)
    for _ in range(10):
        ex.control_tick(d, 0.1, pinch_force=0.0)
    p, _ = ex.ik.fk(ex.q_des)
    assert np.linalg.norm(p - (p0 + 0.25 * dpos)) < 1e-4


def test_large_deltas_are_clipped_and_aperture_is_clamped(env):
    env.reset(seed=101)
    ex = env.executor
    p0, R0 = ex.target_pos.copy(), ex.target_R.copy()
    ex.set_action(np.array([0.3, 0.0, 0.4, 0.0, 2.0, 0.0, 0.3]), t=0.0)
    step = ex.target_pos - p0
    assert np.linalg.norm(step) == pytest.approx(ctl.MAX_STEP_POS)
    assert np.allclose(step / np.linalg.norm(step), [0.6, 0.0, 0.8])
    assert np.linalg.norm(ctl.mat_to_rotvec(ex.target_R @ R0.T)) == pytest.approx(ctl.MAX_STEP_ROT)
    assert ex.aperture_target == schema.GRIPPER_MAX
    ex.set_action(np.array([0, 0, 0, 0, 0, 0, -0.1]), t=0.1)
    assert ex.aperture_target == 0.0


def test_the_tcp_target_never_goes_below_the_safety_plane_over_the_table(env):
    """Descending actions stop at TCP_FLOOR_Z (pad tips 1 mm above the table): the arm does not
    press the pads into the table, and the scripted expert's lowest grasp lies above the plane."""
    env.reset(seed=101)
    ex = env.executor
    assert ctl.TCP_FLOOR_Z == pytest.approx(ctl.PAD_HALF_LEN + 0.001)
    for i in range(12):                                     # 12 x 5 cm down from ~0.22 m
        ex.set_action(np.array([0, 0, -0.05, 0, 0, 0, HOME_APERTURE]), t=0.1 * i)
    assert ex.pos_to[2] == pytest.approx(ctl.TCP_FLOOR_Z)
    for _ in range(25):                                     # 2.5 s: the arm settles on the plane
        env.step(HOLD)
    tcp_z = float(env.data.site_xpos[env.scene.tcp_site][2])
    assert tcp_z >= ctl.PAD_HALF_LEN and not env.safety_outcome().get("protective_stop", False)


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros(8), np.zeros((16, 7)),
                                 np.array([0, 0, np.nan, 0, 0, 0, 0.05]),
                                 np.array([0, 0, 0, np.inf, 0, 0, 0.05])])
def test_executor_rejects_malformed_rows(env, bad):
    env.reset(seed=101)
    with pytest.raises(ValueError, match=r"action must be 7 finite numbers"):
        env.executor.set_action(bad, t=0.0)


def test_gripper_command_is_rate_limited(env):
    env.reset(seed=101)
    ex, d = env.executor, mujoco.MjData(env.model)
    ex.set_action(np.concatenate([np.zeros(6), [0.0]]), t=0.0)
    cmds = []
    for k in range(1, 200):
        ex.control_tick(d, k * ctl.CONTROL_DT, 0.0)
        cmds.append(d.ctrl[env.scene.gripper_actuator])
    steps = -np.diff(np.concatenate([[HOME_APERTURE], cmds]))
    assert steps.max() == pytest.approx(ctl.GRIPPER_SPEED * ctl.CONTROL_DT)
    n_closing = int(np.count_nonzero(steps > 1e-12))
    assert n_closing == int(np.ceil(HOME_APERTURE / (ctl.GRIPPER_SPEED * ctl.CONTROL_DT)))
    assert cmds[-1] == 0.0


def run_realistic_move(env):
    env.reset(seed=101)
    start = env.executor.target_pos.copy()
    goal = start + MOVE
    prev = start.copy()
    for k in range(1, MOVE_ACTIONS + 1):
        p = start + min_jerk(k / MOVE_ACTIONS) * MOVE
        env.step(np.concatenate([p - prev, np.zeros(3), [HOME_APERTURE]]).astype(np.float32))
        prev = p
    moving = np.asarray(env.tracking_errors).copy()
    for _ in range(5):
        env.step(HOLD)
    return moving, goal


def test_tracking_error_of_a_realistic_move(env):
    """A 15 cm minimum-jerk move in 1.5 s: servo lag behind the interpolated target stays within
    15 mm (8 mm mean); 0.5 s after the move the TCP is on the goal to 1 mm, orientation kept."""
    moving, goal = run_realistic_move(env)
    d, s = env.data, env.scene
    assert moving.max() < TRACK_MAX_M, f"max tracking error {moving.max() * 1e3:.2f} mm"
    assert moving.mean() < TRACK_MEAN_M, f"mean tracking error {moving.mean() * 1e3:.2f} mm"
    assert np.linalg.norm(d.site_xpos[s.tcp_site] - goal) < SETTLED_M
    assert env.tracking_errors[-1] < SETTLED_M
    R = d.site_xmat[s.tcp_site].reshape(3, 3)
    assert np.linalg.norm(ctl.mat_to_rotvec(R @ env.executor.target_R.T)) < 2e-3
    assert env.executor.ik_residual < 1e-4


def test_gravity_compensation_holds_the_pose_with_zero_actions(env):
    """Zero pose deltas for 2 s: TCP drift < 1 mm; the servos carry no gravity load (the joint
    position error is ~0 because gravity is compensated through the actuators)."""
    m = env.model
    assert np.all(m.jnt_actgravcomp[env.scene.arm_joint_ids])
    arm_bodies = [m.body(f"link{i}").id for i in range(1, 7)] + [m.body("gripper").id]
    assert np.all(m.body_gravcomp[arm_bodies] == 1.0)
    env.reset(seed=101)
    for _ in range(2):
        env.step(HOLD)
    p0 = env.data.site_xpos[env.scene.tcp_site].copy()
    for _ in range(20):
        env.step(HOLD)
    drift = np.linalg.norm(env.data.site_xpos[env.scene.tcp_site] - p0)
    assert drift < 1e-3, f"drift {drift * 1e3:.3f} mm over 2 s"
    q_err = np.abs(env.data.qpos[env.scene.arm_qpos] - env.executor.q_des).max()
    assert q_err < 1e-4, f"servo error {q_err:.2e} rad"


# ----------------------------------------------------------------------------- safety guard


def run_guarded_grasp(action: str, guard_n: float = 2.0, max_steps: int = 110):
    """The nominal expert on waffles seed 101 (force target ~4.8 N) with a low force cutoff."""
    env = make_env("waffles", SimConfig(render=False, guard_force_n=guard_n, guard_action=action))
    env.reset(seed=101)
    ex = ScriptedExpert(env, "nominal", seed=101)
    at_trip = None
    for _ in range(max_steps):
        _, _, _, _, info = env.step(ex.act())
        if info["guard_tripped"] and at_trip is None:
            at_trip = env.executor.target_pos.copy()
        if ex.done:
            break
    return env, ex, at_trip


def test_guard_open_trips_at_the_cutoff_and_opens_the_gripper():
    env, ex, at_trip = run_guarded_grasp("open")
    g = env.executor.guard
    assert g.tripped and at_trip is not None
    assert g.peak_force > 2.0
    assert g.peak_force < ex.f_target           # opened before the expert reached its target force
    assert env.data.qpos[env.scene.finger_qpos].sum() == pytest.approx(schema.GRIPPER_MAX, abs=1e-3)
    o = env.outcome()
    assert not o.lifted and o.level == 0


def test_guard_halt_freezes_the_arm_target():
    env, ex, at_trip = run_guarded_grasp("halt")
    assert env.executor.guard.tripped and at_trip is not None
    # the expert kept sending lift/transport deltas; none moved the target
    assert np.allclose(env.executor.target_pos, at_trip, atol=1e-9)
    assert not env.outcome().lifted


def test_guard_is_configurable_and_does_not_trip_on_a_nominal_grasp():
    env, ex, _ = run_guarded_grasp("open", guard_n=SimConfig().guard_force_n, max_steps=80)
    assert SimConfig().guard_force_n == 60.0
    assert not env.executor.guard.tripped
    assert env.executor.guard.peak_force > 0.8 * ex.f_target
    with pytest.raises(ValueError, match="guard_action"):
        SimConfig(guard_action="stop")


def test_the_controllers_solve_is_numpys_bit_for_bit_and_raises_on_a_singular_system():
    rng = np.random.default_rng(3)
    for _ in range(200):
        J = rng.normal(size=(6, 6))
        a = J @ J.T + 1e-4 * np.eye(6) if rng.uniform() < 0.5 else J
        b = rng.normal(size=6)
        assert ctl.solve(a, b).tobytes() == np.linalg.solve(a, b).tobytes()
    singular = np.ones((6, 6))
    with pytest.raises(np.linalg.LinAlgError):
        ctl.solve(singular, np.ones(6))


def test_as_index_turns_a_contiguous_index_into_the_same_slice():
    x = np.arange(20.0)
    for idx in ([3, 4, 5, 6], [0], [2, 5, 7], [4, 3]):
        sel = ctl.as_index(idx)
        assert np.array_equal(x[sel], x[np.asarray(idx)])
    assert isinstance(ctl.as_index([3, 4, 5]), slice) and not isinstance(ctl.as_index([2, 5]), slice)
