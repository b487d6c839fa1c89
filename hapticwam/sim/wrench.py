"""Arm-side wrench estimate from actuator effort minus inverse dynamics (no wrist sensor).

The rig has no wrist force/torque sensor: like a UR controller's motor-current based
estimate, the external wrench at the TCP is inferred from the joint efforts.  With
``tau_act`` the (noisy) measured actuator torques, ``tau_passive`` the joint damping and
``rne(q, qd, qdd)`` the rigid-body inverse dynamics of the robot (mass matrix times an
acceleration estimated by finite differences, plus Coriolis and gravity):

    J(q)^T F_ext = rne(q, qd, qdd) - tau_act - tau_passive

``F_ext = [fx, fy, fz, tx, ty, tz]`` is the wrench the environment exerts on the TCP in
the world (= base) frame; holding a payload of mass m gives ``fz ~ -m g``.  The estimate
is low-pass filtered (first order).
"""
from __future__ import annotations

import mujoco
import numpy as np

from hapticwam.sim.controller import as_index, solve
from hapticwam.sim.scene import Scene


SATURATION = np.array([1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0])   # N, N m


class ArmWrenchEstimator:
    def __init__(self, scene: Scene, noise_std: float = 0.02, filter_hz: float = 8.0,
                 abs_noise_nm: float = 0.05, seed: int = 0):
        self.scene = scene
        self.noise_std, self.abs_noise = noise_std, abs_noise_nm
        self.filter_hz = filter_hz
        self.rng = np.random.default_rng(seed)
        m = scene.model
        self._rne = np.zeros(m.nv)
        self._jp = np.zeros((3, m.nv))
        self._jr = np.zeros((3, m.nv))
        self._dof = as_index(scene.arm_dof)
        self._ndof = len(scene.arm_dof)
        self._armature = m.dof_armature[scene.arm_dof].copy()
        self._J = np.empty((6, len(scene.arm_dof)), order="F")      # [J_pos; J_rot] at the TCP
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.qd_prev = None
        self.qdd = np.zeros(len(self.scene.arm_dof))
        self.value = np.zeros(6)

    def update(self, data: mujoco.MjData, dt: float) -> np.ndarray:
        """One controller tick: returns the filtered wrench estimate (6,)."""
        m, s = self.scene.model, self.scene
        dof = self._dof
        qd = data.qvel[dof].copy()
        alpha = dt / (dt + 1.0 / (2 * np.pi * self.filter_hz))
        if self.qd_prev is not None:
            self.qdd += alpha * ((qd - self.qd_prev) / dt - self.qdd)
        self.qd_prev = qd
        # inverse dynamics with the estimated acceleration (robot dofs only)
        qacc = data.qacc
        saved = qacc.copy()
        qacc[:] = 0.0
        qacc[dof] = self.qdd
        mujoco.mj_rne(m, data, 1, self._rne)
        qacc[:] = saved                           # leave the simulation state untouched
        tau_act = data.qfrc_actuator[dof]
        n = self._ndof
        tau_meas = tau_act * (1.0 + self.noise_std * self.rng.standard_normal(n)) \
            + self.abs_noise * self.rng.standard_normal(n)
        # mj_rne leaves out the rotor inertia (armature): add it for the estimated acceleration
        tau_id = self._rne[dof] + self._armature * self.qdd
        tau_ext = tau_id - tau_meas - data.qfrc_passive[dof]
        mujoco.mj_jacSite(m, data, self._jp, self._jr, s.tcp_site)
        J = self._J
        J[:3] = self._jp[:, dof]
        J[3:] = self._jr[:, dof]
        try:
            F = solve(J.T, tau_ext)
        except np.linalg.LinAlgError:            # at a singular configuration
            F, *_ = np.linalg.lstsq(J.T, tau_ext, rcond=None)
        self.value += alpha * (F - self.value)
        # like a drive's current measurement, the estimate saturates (impacts, diverging policies)
        np.minimum(np.maximum(self.value, -SATURATION, out=self.value), SATURATION, out=self.value)
        return self.value.copy()
