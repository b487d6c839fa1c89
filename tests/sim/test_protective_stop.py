"""The executor's protective stop (wrist-wrench limits, like a UR controller's) and the named
outcome of a simulation instability: pushing into the table stops and holds the arm, the scripted
expert never trips it, and a diverged simulation ends the episode at its last finite state.

The executor's safety plane (``controller.TCP_FLOOR_Z``, pad tips 1 mm above the table) keeps any
policy from pushing into the table, so the tests that push lower the plane to the table top for
the TCP (the workspace floor before session 7) -- and one shows the same push stopped by the plane."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data.episode import validate_episode
from hapticwam.sim.collect import record_episode
from hapticwam.sim import controller as ctl
from hapticwam.sim.controller import ProtectiveStop
from hapticwam.sim.env import HOME_APERTURE, OBJECT_SPEED_LIMIT, make_env

SIM = SimConfig(render=False)
DOWN = np.array([0, 0, -0.05, 0, 0, 0, HOME_APERTURE], np.float32)     # the executor's largest step, down


@pytest.fixture(autouse=True)
def table_top_floor(request, monkeypatch):
    """The workspace floor at the table top for the TCP (pads 18 mm into the table), except in the
    test that shows the safety plane at work."""
    if "safety_plane" not in request.node.name:
        monkeypatch.setattr(ctl, "WORKSPACE_LO", np.array([*ctl.WORKSPACE_LO[:2], 0.0]))


def force_norm(wrench: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(wrench)[..., :3], axis=-1)


@pytest.fixture(scope="module")
def carton():
    env = make_env("carton", SIM, record=True)
    yield env
    env.close()


def push_until_stop(env, seed: int = 101, steps: int = 20):
    """Reset and push the TCP straight down into the table; returns the step index the stop fired at."""
    env.reset(seed=seed)
    for i in range(steps):
        _, _, term, trunc, info = env.step(DOWN)
        if info["protective_stop"]:
            assert term and not trunc, "a protective stop terminates the episode"
            return i
        assert not term
    return None


def test_pushing_into_the_table_fires_the_stop_and_the_arm_holds(carton):
    env = carton
    lim = env.executor.protective_stop
    fired = push_until_stop(env)
    assert fired is not None, "pushing the fingertips into the table at the executor's top speed must stop the arm"
    out = env.safety_outcome()
    assert out["protective_stop"] is True and out["stop_reason"].startswith("force ")
    assert 0.3 < out["stop_time"] < 2.0
    # what tripped it was real: the estimate was over the limit for the whole persistence window
    w = np.asarray(env.streams.v["wrench/est"])
    t = np.asarray(env.streams.t["wrench"])
    window = (t > out["stop_time"] - lim.persist_s + 1e-6) & (t <= out["stop_time"] + 1e-9)
    assert window.sum() >= 10 and np.all(force_norm(w[window]) > lim.force_n)

    # the arm holds: further pushes, twists and gripper commands are ignored
    tcp0 = env.data.site_xpos[env.scene.tcp_site].copy()
    target0 = env.executor.target_pos.copy()
    aperture0 = env.executor.aperture_cmd
    for k in range(10):
        a = DOWN.copy() if k % 2 else np.array([0.05, 0, 0, 0, 0, 0.5, 0.0], np.float32)
        obs, _, term, _, info = env.step(a)
        assert term and info["protective_stop"]
    tcp1 = env.data.site_xpos[env.scene.tcp_site]
    assert np.linalg.norm(tcp1 - tcp0) < 2e-3, f"the stopped arm moved {1000 * np.linalg.norm(tcp1 - tcp0):.1f} mm"
    assert np.allclose(env.executor.target_pos, target0) and np.allclose(obs["ee_target"], target0, atol=1e-6)
    assert env.executor.aperture_cmd == aperture0
    # holding where it stopped relieves the push (the servos no longer drive towards the table)
    assert force_norm(obs["wrench_hist"][-12:]).max() < lim.force_n / 2
    assert env.safety_outcome() == out, "the stop fires once per episode, its time and reason stay"


def test_without_the_stop_the_same_push_reads_hundreds_of_newtons(carton):
    """The baseline the stop guards against (and proof that the push test can fail)."""
    env = make_env("carton", SIM, protective_stop=ProtectiveStop(enabled=False))
    try:
        env.reset(seed=101)
        peaks = []
        for _ in range(15):
            obs, _, term, _, info = env.step(DOWN)
            assert not term and not info["protective_stop"]
            peaks.append(force_norm(obs["wrench_hist"]).max())
        assert max(peaks) > 2 * ProtectiveStop().force_n and env.safety_outcome() == {}
    finally:
        env.close()


def test_the_safety_plane_keeps_the_same_push_off_the_table(carton):
    """With the executor's real floor the push that trips the stop above ends with the pad tips
    just above the table: no stop, the wrist reads far below the limit."""
    env = carton
    assert push_until_stop(env) is None and env.safety_outcome() == {}
    assert env.data.site_xpos[env.scene.tcp_site][2] >= ctl.PAD_HALF_LEN
    assert env.executor.target_pos[2] == pytest.approx(ctl.TCP_FLOOR_Z)
    w = force_norm(np.asarray(env.streams.v["wrench/est"]))
    # the top-speed descent's inertial transient stays well under the limit, and at rest on the plane
    # the wrist carries no load (pushing into the table read hundreds of newtons)
    assert w.max() < ProtectiveStop().force_n / 2 and w[-20:].max() < 5.0


def test_a_trial_records_the_stop_as_its_own_outcome(carton):
    arrays, meta = record_episode(carton, 101, source="eval", policy_fn=lambda obs: DOWN)
    o = meta["outcome"]
    assert o["protective_stop"] is True and o["stop_reason"].startswith("force ") and o["stop_time"] > 0
    assert not o["success"] and not meta["sim_unstable"] and "sim_unstable_time" not in meta
    assert meta["duration"] < 2.0, "the trial ends when the arm stops"
    validate_episode(arrays, meta)


def test_limits_are_configurable_and_checked():
    with pytest.raises(ValueError, match="force_n"):
        ProtectiveStop(force_n=0.0)
    lim = ProtectiveStop(force_n=50.0, torque_nm=5.0)
    assert lim.over(np.array([0, 0, 40.0, 0, 0, 0])) is None
    assert lim.over(np.array([0, 30.0, 45.0, 0, 0, 0])).startswith("force 54.1 N > 50 N")
    assert lim.over(np.array([0, 0, 0, 4.0, 4.0, 0])).startswith("torque 5.66 N m > 5 N m")
    assert lim.over(np.array([np.nan, 0, 0, 0, 0, 0])) is not None
    assert ProtectiveStop(enabled=False).over(np.full(6, 1e6)) is None


@pytest.mark.parametrize("task", ["waffles", "carton", "egg"])
def test_the_scripted_expert_never_trips_the_stop(task):
    env = make_env(task, SIM, record=True)
    try:
        arrays, meta = record_episode(env, 1001)
    finally:
        env.close()
    assert "protective_stop" not in meta["outcome"] and not meta["sim_unstable"]
    assert meta["outcome"]["success"]
    # a wide margin: the expert stays below a quarter of the force limit
    assert force_norm(arrays["wrench/est"]).max() < ProtectiveStop().force_n / 4


def test_a_simulation_instability_ends_the_episode_with_a_named_outcome(carton):
    """A blow-up (here: the object's velocity set to 1e12, as a contact blow-up does) is caught
    at the step it happens: the rig goes back to its last finite state, the episode ends
    (terminated, ``sim_unstable`` with its time), later steps are no-ops, nothing is NaN."""
    env = carton
    s = env.scene
    calls = []

    def policy(obs):
        calls.append(env.time)
        if len(calls) == 5:
            env.data.qvel[s.object_dof:s.object_dof + 3] = 1e12
        return np.array([0, 0, -0.01, 0, 0, 0, HOME_APERTURE], np.float32)

    arrays, meta = record_episode(env, 102, source="eval", policy_fn=policy)
    assert meta["sim_unstable"] is True and len(calls) == 5
    assert meta["sim_unstable_time"] == pytest.approx(0.4 + 0.002, abs=0.0021)
    assert meta["duration"] <= meta["sim_unstable_time"]
    for k, v in arrays.items():
        if v.dtype.kind == "f" and k != "tactile/state":
            assert np.all(np.isfinite(v)), k
    # the rig was put back to its last finite state, not left at MuJoCo's reset (q = 0) state
    d = env.data
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    np.testing.assert_allclose(d.qpos[s.arm_qpos], arrays["robot/q"][-1], atol=1e-9)
    t = env.time
    obs, _, term, trunc, info = env.step(DOWN)
    assert term and not trunc and info["sim_unstable"] and env.time == t


def test_the_expert_start_that_diverged_under_implicitfast_now_places():
    """Start 1000 of waffles diverged (MuJoCo: "Nan, Inf or huge value in QVEL") near t = 10.9 s
    with the ``implicitfast`` integrator, which leaves out the derivatives of the Coriolis and
    centripetal forces: a box spinning on its edge gained energy each step.  The ``implicit``
    integrator keeps them, and the expert places the waffles from that start."""
    env = make_env("waffles", SIM, record=True)
    try:
        assert env.model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICIT
        arrays, meta = record_episode(env, 1000)
    finally:
        env.close()
    assert meta["sim_unstable"] is False and meta["outcome"]["success"]
    assert np.all(np.isfinite(arrays["object/pos"])) and np.abs(arrays["object/pos"]).max() < 1.0


def test_an_object_thrown_faster_than_the_speed_limit_is_an_instability(carton):
    """A diverging contact throws the object at tens of m/s for several ticks before MuJoCo's own
    warning (a value beyond 1e10) fires; the rig names it at the next controller tick."""
    env = carton
    s = env.scene
    env.reset(seed=102)
    for _ in range(3):
        env.step(DOWN)
    env.data.qvel[s.object_dof:s.object_dof + 3] = [0.0, 0.0, 1.5 * OBJECT_SPEED_LIMIT]
    t = env.time
    _, _, term, trunc, info = env.step(DOWN)
    assert term and not trunc and info["sim_unstable"]
    assert t <= env.unstable_time <= t + 0.008 + 1e-9
    # below the limit nothing happens: a fast but physical object speed is not an instability
    env.reset(seed=102)
    env.step(DOWN)
    env.data.qvel[s.object_dof:s.object_dof + 3] = [0.0, 0.0, 0.5 * OBJECT_SPEED_LIMIT]
    _, _, term, _, info = env.step(DOWN)
    assert not info["sim_unstable"]


class _PushDown:
    """A minimal policy of the evaluation's interface that pushes into the table."""
    cfg = None
    replan_ms: list = []

    def reset(self, seed=None):
        pass

    def select_action(self, obs):
        return DOWN

    def record_dicts(self):
        return []

    class monitor:
        @staticmethod
        def summary():
            return {"n_flags": 0}


def test_an_evaluation_trial_carries_the_stop_into_trials_csv(carton, tmp_path):
    import csv

    from hapticwam.eval.trials import EvalPolicy, run_trial, write_trials_csv
    (tmp_path / "trials").mkdir()
    arm = EvalPolicy("pusher", "intact", "none", "test", _PushDown(), {"kind": "test"})
    summary = run_trial(carton, arm, "carton", 101, 0, tmp_path)
    assert summary["protective_stop"] is True and summary["outcome"]["stop_reason"].startswith("force ")
    rows = list(csv.DictReader(open(write_trials_csv(tmp_path))))
    assert rows[0]["protective_stop"] == "True" and rows[0]["sim_unstable"] == "False"
