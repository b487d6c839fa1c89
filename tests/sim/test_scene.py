"""The rig's MJCF: every task scene compiles and steps cleanly; gripper stroke, force limit, pads."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim import scene as scene_mod
from hapticwam.sim import fingertip, tasks
from hapticwam.sim.env import make_env
from hapticwam.sim.expert import ScriptedExpert

RANDOM_SECONDS = 1.0
RESAMPLE_STEPS = 10          # new random controls every 10 ms


def warnings_of(data: mujoco.MjData) -> dict[str, int]:
    """Every MuJoCo warning that fired, by name -> count (all entries of data.warning)."""
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}


@pytest.mark.parametrize("task", schema.TASKS)
def test_scene_compiles_and_steps_one_second_of_random_controls_without_warnings(task):
    """Menagerie-style: random controls over each actuator's range (joint range for the arm's
    position servos, which have no ctrlrange), 1 s of physics, no MuJoCo warning of any kind."""
    sc = scene_mod.build_scene(task, SimConfig(render=False))
    m = sc.model
    d = mujoco.MjData(m)
    assert m.opt.timestep == schema.PHYSICS_DT
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    lo = m.actuator_ctrlrange[:, 0].copy()
    hi = m.actuator_ctrlrange[:, 1].copy()
    for a in range(m.nu):
        if not m.actuator_ctrllimited[a]:
            j = m.actuator_trnid[a, 0]
            lo[a], hi[a] = m.jnt_range[j]
    assert np.all(hi > lo)
    rng = np.random.default_rng(schema.TASKS.index(task))
    mujoco.mj_forward(m, d)
    n = int(round(RANDOM_SECONDS / m.opt.timestep))
    for i in range(n):
        if i % RESAMPLE_STEPS == 0:
            d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
    assert d.time == pytest.approx(RANDOM_SECONDS)
    assert warnings_of(d) == {}
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))


@pytest.mark.parametrize("task", schema.TASKS)
def test_scene_at_rest_keeps_the_object_on_the_table(task):
    env = make_env(task, SimConfig(render=False))
    env.reset(seed=101)
    z0 = env.data.xpos[env.scene.object_body].copy()
    mujoco.mj_step(env.model, env.data, nstep=500)
    z1 = env.data.xpos[env.scene.object_body]
    assert np.linalg.norm(z1 - z0) < 1e-3
    assert warnings_of(env.data) == {}


def test_unknown_task_is_rejected():
    with pytest.raises(ValueError, match="unknown task 'cup'"):
        scene_mod.build_scene("cup")


# ----------------------------------------------------------------------------- gripper


@pytest.fixture(scope="module")
def lifted_env():
    """Waffles env with the hand raised 15 cm above the start pose: fingers in free space."""
    env = make_env("waffles", SimConfig(render=False))
    env.reset(seed=101)
    for _ in range(3):
        env.step(np.array([0, 0, 0.05, 0, 0, 0, 0.08], np.float32))
    return env


def pad_face_gap(env) -> float:
    """Distance between the two pad faces (m), measured between the face sites."""
    a, b = env.data.site_xpos[env.scene.pad_sites]
    return float(np.linalg.norm(a - b))


def test_gripper_stroke_is_0_to_85_mm_and_aperture_is_the_pad_gap(lifted_env):
    env = lifted_env
    m, s = env.model, env.scene
    assert np.allclose(m.actuator_ctrlrange[s.gripper_actuator], [0.0, schema.GRIPPER_MAX])
    assert np.allclose(m.jnt_range[m.joint("left_slide").id], [0.0, 0.0425])
    for cmd, want in ((0.085, 0.085), (0.0, 0.0), (0.04, 0.04), (0.2, 0.085)):
        for _ in range(20):                                   # 2 s: the full stroke takes 1.4 s
            env.step(np.array([0, 0, 0, 0, 0, 0, cmd], np.float32))
        aperture = float(env.data.qpos[s.finger_qpos].sum())
        assert aperture == pytest.approx(want, abs=5e-4), (cmd, aperture)
        assert pad_face_gap(env) == pytest.approx(aperture, abs=1e-4)
        # the fingers stay symmetric about the tool axis (equality constraint)
        left, right = env.data.qpos[s.finger_qpos]
        assert left == pytest.approx(right, abs=1e-4)


@pytest.mark.parametrize("limit_n", [20.0, 40.0])
def test_gripper_force_limit_caps_the_pinch_force(limit_n):
    """Closing to 0 mm on a carton (50 mm wide, rigid): the pinch equals the configured force
    limit (the servo alone would push kp * 50 mm = 50 N); both pads see it (mj_contactForce)."""
    cfg = SimConfig(render=False, gripper_force_limit_n=limit_n, guard_force_n=1e3)
    env = make_env("carton", cfg)
    assert np.allclose(env.model.actuator_forcerange[env.scene.gripper_actuator], [-limit_n, limit_n])
    env.reset(seed=101)
    ex = ScriptedExpert(env, "nominal", seed=101)
    while ex.phase != "close":
        env.step(ex.act())
    for _ in range(15):
        env.step(np.concatenate([np.zeros(6), [0.0]]).astype(np.float32))
    f = tasks.pad_object_forces(env.scene, env.data)
    assert f == pytest.approx([limit_n, limit_n], rel=0.03)
    assert abs(env.data.actuator_force[env.scene.gripper_actuator]) == pytest.approx(limit_n, rel=1e-6)
    # the calibrated tactile resultant reports the same squeeze
    assert env.tactile_last.state[:, 2] == pytest.approx([limit_n, limit_n], rel=0.03)


def test_pads_are_36_by_27_mm_and_face_each_other(lifted_env):
    env = lifted_env
    m, d, s = env.model, env.data, env.scene
    for g in s.pad_geoms:
        assert 2 * m.geom_size[g][:2] == pytest.approx(schema.PAD_SIZE, abs=1e-9)
    for name in ("left", "right"):
        assert m.sensor_dim[m.sensor(f"{name}_tactile").id] == 3 * 48 * 36
        skin = m.geom(f"{name}_skin").id
        assert m.geom_group[skin] == fingertip.SKIN_GROUP and m.geom_contype[skin] == 0
    n_left, n_right = (d.site_xmat[i].reshape(3, 3)[:, 2] for i in s.pad_sites)
    assert n_left @ n_right == pytest.approx(-1.0, abs=1e-6)
    # each face normal points at the other pad
    a, b = d.site_xpos[s.pad_sites]
    assert n_left @ (b - a) > 0 and n_right @ (a - b) > 0
    # the TCP sits midway between the pad faces (the finger coupling is a soft constraint: 0.1 mm)
    assert np.allclose(d.site_xpos[s.tcp_site], (a + b) / 2, atol=1e-4)


def test_full_tactile_grid_builds_384_by_288_skins():
    sc = scene_mod.build_scene("egg", SimConfig(render=False, tactile_grid=(384, 288)))
    assert sc.model.sensor_dim[sc.model.sensor("left_tactile").id] == 3 * 384 * 288
