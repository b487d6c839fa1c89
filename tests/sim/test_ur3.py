"""UR3 kinematics: the DH table, the DH forward kinematics and the generated MJCF agree."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hapticwam.configs import SimConfig
from hapticwam.sim import scene as scene_mod
from hapticwam.sim import ur3
from hapticwam.sim.controller import IK, mat_to_rotvec

N_RANDOM = 200           # random joint configurations per check
FK_TOL_M = 1e-3          # the bound: 1 mm
FK_TOL_RAD = 1e-3


@pytest.fixture(scope="module")
def waffles_scene():
    return scene_mod.build_scene("waffles", SimConfig(render=False))


def base_transform() -> np.ndarray:
    """World <- DH base: the base body sits at the origin, turned by scene.BASE_YAW about z."""
    c, s = np.cos(scene_mod.BASE_YAW), np.sin(scene_mod.BASE_YAW)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    return T


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.linalg.norm(mat_to_rotvec(Ra @ Rb.T)))


def test_dh_table_is_the_published_ur3():
    assert np.allclose(ur3.DH_D, [0.1519, 0, 0, 0.11235, 0.08535, 0.0819])
    assert np.allclose(ur3.DH_A, [0, -0.24365, -0.21325, 0, 0, 0])
    assert np.allclose(ur3.DH_ALPHA, [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0])
    assert np.allclose(ur3.LINK_MASS, [1.98, 3.4445, 1.437, 0.871, 0.805, 0.261])


def test_dh_forward_at_zero_is_the_ur_zero_pose():
    """At q = 0 a UR arm is stretched out along base -x: flange at (a2 + a3, -(d4 + d6), d1 - d5)
    with the tool z axis along base -y (closed form, independent of the product of matrices)."""
    T = ur3.dh_forward(np.zeros(6))
    d, a = ur3.DH_D, ur3.DH_A
    assert np.allclose(T[:3, 3], [a[1] + a[2], -(d[3] + d[5]), d[0] - d[4]], atol=1e-12)
    assert np.allclose(T[:3, 2], [0.0, -1.0, 0.0], atol=1e-12)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_dh_forward_joint1_turns_the_whole_arm_about_base_z():
    q = np.array([0.0, -1.2, 1.0, -0.5, 0.3, 0.7])
    T0 = ur3.dh_forward(q)
    for th in (0.4, -2.0):
        T = ur3.dh_forward(q + np.array([th, 0, 0, 0, 0, 0]))
        Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        assert np.allclose(T[:3, 3], Rz @ T0[:3, 3], atol=1e-12)
        assert np.allclose(T[:3, :3], Rz @ T0[:3, :3], atol=1e-12)


def fk_errors(scene, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error m, rotation error rad) of MuJoCo's flange site vs base @ dh_forward(q)."""
    m = scene.model
    d = mujoco.MjData(m)
    Tb = base_transform()
    pos_err, rot_err = [], []
    for q in qs:
        d.qpos[scene.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        T = Tb @ ur3.dh_forward(q)
        pos_err.append(np.linalg.norm(d.site_xpos[scene.flange_site] - T[:3, 3]))
        rot_err.append(rotation_angle(d.site_xmat[scene.flange_site].reshape(3, 3), T[:3, :3]))
    return np.array(pos_err), np.array(rot_err)


def test_mujoco_flange_matches_dh_model_at_random_configurations(waffles_scene):
    qs = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(N_RANDOM, 6))
    pos_err, rot_err = fk_errors(waffles_scene, qs)
    assert pos_err.max() < FK_TOL_M, f"max flange position error {pos_err.max() * 1e3:.4f} mm"
    assert rot_err.max() < FK_TOL_RAD, f"max flange orientation error {rot_err.max():.2e} rad"


@pytest.mark.parametrize("task", ["carton", "egg"])
def test_every_task_scene_carries_the_same_arm(task):
    qs = np.random.default_rng(1).uniform(-np.pi, np.pi, size=(20, 6))
    pos_err, rot_err = fk_errors(scene_mod.build_scene(task, SimConfig(render=False)), qs)
    assert pos_err.max() < FK_TOL_M and rot_err.max() < FK_TOL_RAD


def test_links_carry_the_ur3e_masses_and_hinges_turn_about_local_z(waffles_scene):
    m = waffles_scene.model
    masses = [m.body_mass[m.body(f"link{i}").id] for i in range(1, 7)]
    assert np.allclose(masses, ur3.LINK_MASS)
    for jid in waffles_scene.arm_joint_ids:
        assert m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE
        assert np.allclose(m.jnt_axis[jid], [0, 0, 1])
        assert np.allclose(m.jnt_range[jid], [-2 * np.pi, 2 * np.pi], atol=1e-3)
    # joint i moves body link{i}
    assert [m.body(int(m.jnt_bodyid[j])).name for j in waffles_scene.arm_joint_ids] == \
        [f"link{i}" for i in range(1, 7)]


def test_tcp_is_the_flange_offset_along_the_tool_axis(waffles_scene):
    m = waffles_scene.model
    d = mujoco.MjData(m)
    for q in np.random.default_rng(2).uniform(-np.pi, np.pi, size=(10, 6)):
        d.qpos[waffles_scene.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        Rf = d.site_xmat[waffles_scene.flange_site].reshape(3, 3)
        expect = d.site_xpos[waffles_scene.flange_site] + scene_mod.TCP_OFFSET * Rf[:, 2]
        assert np.allclose(d.site_xpos[waffles_scene.tcp_site], expect, atol=1e-9)
        assert np.allclose(d.site_xmat[waffles_scene.tcp_site].reshape(3, 3), Rf, atol=1e-9)


def test_ik_reaches_reachable_poses_near_home(waffles_scene):
    """Targets = FK of random configurations around the home pose; IK from home reaches them."""
    ik = IK(waffles_scene, iters=50)
    rng = np.random.default_rng(3)
    residuals, rot = [], []
    for _ in range(20):
        q_goal = ur3.HOME_Q + rng.uniform(-0.4, 0.4, size=6)
        p, R = ik.fk(q_goal)
        q, res = ik.solve(p, R, ur3.HOME_Q)
        _, R_got = ik.fk(q)
        residuals.append(res)
        rot.append(rotation_angle(R_got, R))
    assert max(residuals) < 1e-4, f"IK position residuals {np.round(np.array(residuals) * 1e3, 3)} mm"
    assert max(rot) < 1e-3
