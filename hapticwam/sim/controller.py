"""The shared executor: 10 Hz action chunks -> 125 Hz pose targets -> joint servo.

Every policy (expert, teacher, student, Diffusion Policy) drives the rig through this
one executor, so safety guards and timing are identical across models.

* An action row is ``[dpos (3, m), drotvec (3, rad), aperture (1, m)]``: the pose delta
  is applied to the executor's current end-effector *target* (position added, rotation
  composed on the left in the base frame); the aperture is absolute.
* Between two actions (0.1 s) the target is interpolated linearly (slerp for rotation)
  at the 125 Hz controller rate; damped-least-squares IK turns it into joint targets for
  the joint position servos, which run with gravity compensation routed through the
  actuators (``actuatorgravcomp``).
* The gripper aperture command is rate limited (Robotiq-like closing speed).
* Tactile safety guard: when the measured pinch force exceeds ``guard_force_n`` the
  guard trips and either opens the gripper or halts the arm (``guard_action``).
* Protective stop (:class:`ProtectiveStop`, like a UR controller's): when the arm-side wrench
  estimate at the TCP exceeds a force or torque limit the arm stops where it is (the joint
  servos hold the measured joint angles of that tick), every later action's pose delta and
  aperture are ignored and the gripper command holds; it stays stopped until the next reset.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim.scene import Scene

try:                                      # the LAPACK gufunc behind np.linalg.solve
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:                       # pragma: no cover - another numpy layout
    def _solve1(a, b, signature=None):
        return np.linalg.solve(a, b)

CONTROL_DT = 1.0 / schema.RATES["robot"]      # 8 ms
ACTION_DT = 1.0 / schema.RATES["action"]      # 100 ms
GRIPPER_SPEED = 0.06                           # m/s of aperture change
MAX_STEP_POS = 0.05                            # m per action, larger deltas are clipped
MAX_STEP_ROT = 0.5                             # rad per action
# shared safety limits of the executor (every policy): TCP workspace box (m) and joint speed.
# The TCP sits at the pads' centre, PAD_HALF_LEN above their tips, so its floor is a safety plane
# 1 mm above the table top (z = 0): a target below it would press the pads into the table (up to
# the 200 N protective stop) -- the scripted expert never goes below PAD_HALF_LEN + 4 mm.
PAD_HALF_LEN = 0.018
TCP_FLOOR_Z = PAD_HALF_LEN + 0.001
WORKSPACE_LO = np.array([0.05, -0.35, TCP_FLOOR_Z])
WORKSPACE_HI = np.array([0.55, 0.35, 0.45])
MAX_JOINT_SPEED = np.array([3.14, 3.14, 3.14, 6.28, 6.28, 6.28])   # rad/s, UR3 ratings
_JOINT_STEP = MAX_JOINT_SPEED * CONTROL_DT                         # rad per controller tick


_EYE3 = np.eye(3)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.linalg.solve(a, b)`` for one float64 system, bit for bit, without its per-call checks
    (the 125 Hz controller solves up to four 6 x 6 systems a tick: about 9 us each through the
    wrapper, 4 us through the LAPACK gufunc it calls).  A singular or non-finite system goes to the wrapper, so it
    raises ``np.linalg.LinAlgError`` exactly as before."""
    with np.errstate(invalid="ignore"):                # a singular system: NaN here, raised below
        x = _solve1(a, b, signature="dd->d")
    if not math.isfinite(x.sum()):
        return np.linalg.solve(a, b)
    return x


def rotvec_to_mat(rv: np.ndarray) -> np.ndarray:
    th = float(np.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2]))
    if th < 1e-12:
        return _EYE3.copy()
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(rv, dtype=float) / th, th)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    w, x, y, z = q.tolist()
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.zeros(3)
    c = 2.0 * float(np.arctan2(s, w))            # NumPy's arctan2: math.atan2 differs in the last bit
    return np.array([c * x / s, c * y / s, c * z / s])


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return q


def slerp_mat(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    return rotvec_to_mat(s * mat_to_rotvec(R1 @ R0.T)) @ R0


def _clip_scalar(x: float, lo: float, hi: float) -> float:
    """``float(np.clip(x, lo, hi))`` for a finite scalar (NaN stays NaN)."""
    return lo if x < lo else hi if x > hi else x


class IK:
    """Damped least-squares IK on the TCP site, on a private MjData."""

    def __init__(self, scene: Scene, damping: float = 1e-4, iters: int = 3):
        self.scene, self.damping, self.iters = scene, damping, iters
        self.data = mujoco.MjData(scene.model)
        self._jp = np.zeros((3, scene.model.nv))
        self._jr = np.zeros((3, scene.model.nv))
        self._damp_eye = damping * np.eye(6)
        # views of the private data's TCP pose (updated in place by mj_kinematics)
        self._site_pos = self.data.site_xpos[scene.tcp_site]
        self._site_mat = self.data.site_xmat[scene.tcp_site].reshape(3, 3)
        self._qpos = as_index(scene.arm_qpos)
        self._dof = as_index(scene.arm_dof)
        self._J = np.empty((6, len(scene.arm_dof)), order="F")

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[self._qpos] = q
        mujoco.mj_kinematics(self.scene.model, self.data)
        return self._site_pos.copy(), self._site_mat.copy()

    def solve(self, pos: np.ndarray, R: np.ndarray, q_init: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint angles reaching (pos, R) starting from ``q_init``; returns (q, position residual m)."""
        m, d, s = self.scene.model, self.data, self.scene
        qpos, dof = self._qpos, self._dof
        q = q_init.copy()
        for _ in range(self.iters):
            d.qpos[qpos] = q
            mujoco.mj_kinematics(m, d)
            err_p_vec = pos - self._site_pos
            err_r = mat_to_rotvec(R @ self._site_mat.T)
            err_p = float(np.sqrt(err_p_vec @ err_p_vec))
            if err_p < 1e-5 and float(err_r @ err_r) < 1e-8:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jp, self._jr, s.tcp_site)
            J = self._J                  # Fortran order, as np.vstack of the fancy-indexed rows was:
            J[:3] = self._jp[:, dof]      # the layout picks the matmul kernel, so it is part of the
            J[3:] = self._jr[:, dof]      # bit-exact result
            e = np.concatenate([err_p_vec, err_r])
            dq = J.T @ solve(J @ J.T + self._damp_eye, e)
            q = q + dq
        d.qpos[qpos] = q
        mujoco.mj_kinematics(m, d)
        r = pos - self._site_pos
        return q, float(np.sqrt(r @ r))


def as_index(idx) -> slice | np.ndarray:
    """A contiguous ascending index array as a slice (the same elements, cheaper to index with)."""
    a = np.asarray(idx).reshape(-1)
    if a.size and (np.diff(a) == 1).all():
        return slice(int(a[0]), int(a[-1]) + 1)
    return a


@dataclass(frozen=True)
class ProtectiveStop:
    """Limits of the protective stop on the arm-side wrench estimate at the TCP
    (:class:`hapticwam.sim.wrench.ArmWrenchEstimator`: world frame, filtered, saturating).

    The stop fires when the force norm ``|(fx, fy, fz)|`` exceeds ``force_n`` (N), or the torque
    norm ``|(tx, ty, tz)|`` exceeds ``torque_nm`` (N m), on every controller tick for ``persist_s``
    (a non-finite estimate stops at once); ``enabled=False`` turns it off.

    Measured (seeds 1000-1004 nominal and 5000-5001 failures of every task, the ``ci`` / ``quick``
    rig, which share ``SimConfig()``; 14 s cap; 20 stable episodes): the scripted expert's estimate
    peaked at 34.1 N (waffles 1004) and 7.0 N m.  The estimate also reads inertia in free space
    (its joint acceleration is a filtered finite difference): 122 N / 26 N m under bang-bang
    translation at the executor's maximum step, 206 N / 49 N m under bang-bang rotation, but above
    200 N / 50 N m for at most 5 ticks in a row unless a random policy flails at a singular
    configuration.  Pushing the fingertips into the table reads 500-950 N for as long as it pushes.
    Hence 200 N (about 6x the expert's peak) and 50 N m (7x) held for 0.1 s.
    """
    force_n: float = 200.0
    torque_nm: float = 50.0
    persist_s: float = 0.1
    enabled: bool = True

    def __post_init__(self):
        if not (self.force_n > 0 and self.torque_nm > 0 and self.persist_s >= 0):
            raise ValueError(f"ProtectiveStop: force_n and torque_nm must be > 0 and persist_s >= 0, got "
                             f"{self.force_n} N, {self.torque_nm} N m, {self.persist_s} s")

    def over(self, wrench: np.ndarray) -> str | None:
        """Which limit ``wrench`` (6,) exceeds (``"force 212.3 N > 200 N"``), or None."""
        if not self.enabled:
            return None
        fx, fy, fz, tx, ty, tz = np.asarray(wrench, dtype=float).tolist()
        f = math.sqrt(fx * fx + fy * fy + fz * fz)
        tq = math.sqrt(tx * tx + ty * ty + tz * tz)
        if not math.isfinite(f) or f > self.force_n:
            return f"force {f:.1f} N > {self.force_n:g} N"
        if not math.isfinite(tq) or tq > self.torque_nm:
            return f"torque {tq:.2f} N m > {self.torque_nm:g} N m"
        return None


@dataclass
class StopState:
    fired: bool = False
    time: float = float("nan")
    reason: str = ""

    def outcome(self) -> dict:
        """The trial outcome's keys for the stop: empty unless it fired."""
        if not self.fired:
            return {}
        return {"protective_stop": True, "stop_time": float(self.time), "stop_reason": self.reason}


@dataclass
class GuardState:
    tripped: bool = False
    trip_time: float = float("nan")
    peak_force: float = 0.0


class Executor:
    """Holds the pose/aperture targets and turns them into actuator commands."""

    def __init__(self, scene: Scene, cfg: SimConfig, protective_stop: ProtectiveStop | None = None):
        self.scene, self.cfg = scene, cfg
        self.protective_stop = protective_stop or ProtectiveStop()
        self.ik = IK(scene)
        self.reset(np.zeros(6), schema.GRIPPER_MAX)

    # --- state ---------------------------------------------------------------------
    def reset(self, q0: np.ndarray, aperture: float, pos: np.ndarray | None = None,
              R: np.ndarray | None = None) -> None:
        if pos is None or R is None:
            pos, R = self.ik.fk(q0)
        self.q_des = q0.copy()
        self.pos_from = self.pos_to = pos.copy()
        self.R_from = self.R_to = R.copy()
        self.t_from = 0.0
        self.aperture_target = float(aperture)
        self.aperture_cmd = float(aperture)
        self.guard = GuardState()
        self.stop = StopState()
        self._over_since = None       # time the wrench estimate went over a stop limit
        self.ik_residual = 0.0
        self._new_segment()

    def _new_segment(self) -> None:
        """The segment's rotation as a rotation vector (slerp's constant part), and no cached pose."""
        self._seg_rv = mat_to_rotvec(self.R_to @ self.R_from.T)
        self._interp_at = None

    @property
    def target_pos(self) -> np.ndarray:
        return self.pos_to

    @property
    def target_R(self) -> np.ndarray:
        return self.R_to

    def set_action(self, action: np.ndarray, t: float) -> None:
        """Apply one 10 Hz action row at time ``t`` (s)."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (schema.ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {schema.ACTION_DIM} finite numbers "
                             f"[dpos(3), drotvec(3), aperture], got {np.asarray(action).tolist()}")
        dpos = a[:3]
        n = np.linalg.norm(dpos)
        if n > MAX_STEP_POS:
            dpos = dpos * (MAX_STEP_POS / n)
        drot = a[3:6]
        n = np.linalg.norm(drot)
        if n > MAX_STEP_ROT:
            drot = drot * (MAX_STEP_ROT / n)
        # start the new segment from where the interpolation is now
        if self.stop.fired:                     # protective stop: hold, ignore every later action
            return
        self.pos_from, self.R_from = self._interp(t)
        self.t_from = t
        if self.guard.tripped and self.cfg.guard_action == "halt":
            self.pos_to, self.R_to = self.pos_from.copy(), self.R_from.copy()
        else:
            self.pos_to = np.clip(self.pos_to + dpos, WORKSPACE_LO, WORKSPACE_HI)
            self.R_to = rotvec_to_mat(drot) @ self.R_to
        self.aperture_target = float(np.clip(a[6], 0.0, schema.GRIPPER_MAX))
        self._new_segment()

    def _interp(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The pose target at time ``t``: linear in position, slerp in rotation (``slerp_mat``, with
        the segment's rotation vector computed once per segment); the last call's answer is kept,
        since the tick and its tracking error ask for the same instant."""
        if self._interp_at is not None and self._interp_at[0] == t:
            return self._interp_at[1]
        s = _clip_scalar((t - self.t_from) / ACTION_DT, 0.0, 1.0)
        pose = (self.pos_from + s * (self.pos_to - self.pos_from), rotvec_to_mat(s * self._seg_rv) @ self.R_from)
        self._interp_at = (t, pose)
        return pose

    # --- 125 Hz tick ----------------------------------------------------------------
    def control_tick(self, data: mujoco.MjData, t: float, pinch_force: float,
                     wrench: np.ndarray | None = None) -> None:
        """Write actuator commands for time ``t`` given the latest measured pinch force (N) and
        the wrench estimate at the TCP (6,; None: no protective stop check this tick)."""
        s = self.scene
        self.guard.peak_force = max(self.guard.peak_force, pinch_force)
        if not self.guard.tripped and pinch_force > self.cfg.guard_force_n:
            self.guard.tripped, self.guard.trip_time = True, t
        if not self.stop.fired and wrench is not None:
            why = self.protective_stop.over(wrench)
            if why is None:
                self._over_since = None
            else:
                if self._over_since is None:
                    self._over_since = t
                held = t - self._over_since
                if held >= self.protective_stop.persist_s - 1e-9 or not np.all(np.isfinite(wrench)):
                    self._protective_stop(data, t, f"{why} for {held:.3f} s")
        if self.stop.fired:
            data.ctrl[s.arm_actuators] = self.q_des
            data.ctrl[s.gripper_actuator] = self.aperture_cmd
            return
        pos, R = self._interp(t)
        q_new, self.ik_residual = self.ik.solve(pos, R, self.q_des)
        # joint speed limit: an IK jump (e.g. a policy commanding a pose near a singularity)
        # is spread over several ticks instead of slamming the servos
        lim = _JOINT_STEP
        dq = q_new - self.q_des
        self.q_des = np.where(np.abs(dq) <= lim, q_new, self.q_des + np.minimum(np.maximum(dq, -lim), lim))
        data.ctrl[s.arm_actuators] = self.q_des
        target = self.aperture_target
        if self.guard.tripped and self.cfg.guard_action == "open":
            target = schema.GRIPPER_MAX
        step = GRIPPER_SPEED * CONTROL_DT
        self.aperture_cmd += _clip_scalar(float(target - self.aperture_cmd), -step, step)
        data.ctrl[s.gripper_actuator] = self.aperture_cmd

    def _protective_stop(self, data: mujoco.MjData, t: float, why: str) -> None:
        """Stop where the arm is: servo targets = the measured joint angles, the pose target = their
        forward kinematics (what ``ee_target`` reports from now on), the gripper command frozen."""
        self.stop = StopState(True, float(t), why)
        self.q_des = data.qpos[self.scene.arm_qpos].copy()
        pos, R = self.ik.fk(self.q_des)
        self.pos_from, self.pos_to, self.R_from, self.R_to = pos, pos.copy(), R, R.copy()
        self.t_from = t
        self.aperture_target = self.aperture_cmd
        self.ik_residual = 0.0
        self._new_segment()

    def tracking_error(self, data: mujoco.MjData, t: float) -> float:
        """Distance (m) between the interpolated TCP target and the actual TCP."""
        pos, _ = self._interp(t)
        r = pos - data.site_xpos[self.scene.tcp_site]
        return float(np.sqrt(r @ r))
