"""Scripted expert: the teleoperation stand-in, with privileged state.

The expert plans a pick-and-place as phases of minimum-jerk pose segments and issues
10 Hz actions (pose deltas against the executor's target + absolute aperture).  It is
*force-aware*: it closes the gripper until the pinch force reaches a target chosen from
the hidden physics, as an operator watching force feedback would.

* ``kind="nominal"``: the target force lies inside the feasible window
  ``[min_grip, crush]`` with margin; timing, waypoints and force vary per seed.
* ``kind="failure"``: a deliberate over-grasp (force beyond the crush/crack force) or
  under-grasp (force below what holds the object in the lift), labelled as such.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from hapticwam.data import schema
from hapticwam.data.tasks import get_task
from hapticwam.sim.controller import MAX_STEP_POS, PAD_HALF_LEN, mat_to_rotvec
from hapticwam.sim.env import HapticEnv, tool_down_rotation
from hapticwam.sim.scene import GRIPPER_KP

CONTACT_N = 0.3     # both pads above this normal force (N): the expert squeezes on the measured pinch


def nominal_force_target(min_grip_n: float, crush_n: float) -> float:
    """The nominal expert's pinch target (N) at the middle of its random draws: a margin over the
    static minimum grip for the lift's acceleration, at most 0.7 of the crushing force
    (:meth:`ScriptedExpert.force_target`)."""
    return float(min(1.6 * min_grip_n + 0.35, 0.7 * crush_n))



def min_jerk(s: float) -> float:
    s = float(np.clip(s, 0.0, 1.0))
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


@dataclass
class Segment:
    name: str
    duration: float
    pos: np.ndarray | None = None      # end position (None: hold)
    aperture: float | None = None      # end aperture (None: keep)


class ScriptedExpert:
    def __init__(self, env: HapticEnv, kind: str = "nominal", failure_mode: str | None = None,
                 seed: int = 0, fixed_squeeze: float | None = None):
        """``fixed_squeeze`` (m): instead of closing on force, close to the object's visible
        width minus this squeeze and keep that aperture -- a grip chosen from the image alone."""
        if kind not in schema.KINDS:
            raise ValueError(f"expert kind must be one of {schema.KINDS}, got {kind!r}")
        if kind == "failure" and failure_mode not in schema.FAILURE_MODES:
            raise ValueError(f"a failure demonstration needs failure_mode in {schema.FAILURE_MODES}, got {failure_mode!r}")
        self.env, self.kind, self.failure_mode = env, kind, failure_mode
        self.fixed_squeeze = fixed_squeeze
        self.rng = np.random.default_rng([int(seed), 424242])
        self.done = False
        self._plan()

    # --- planning ---------------------------------------------------------------
    def force_target(self) -> float:
        hp = self.env.hidden
        lo, hi = hp.min_grip_n, hp.crush_n
        if self.kind == "failure":
            if self.failure_mode == "over_grasp":
                return hi * self.rng.uniform(1.25, 1.6)
            return lo * self.rng.uniform(0.25, 0.55)
        # a margin over the static minimum for the lift's acceleration, well below the crush force
        # (nominal_force_target is this at the middle of both draws)
        f = lo * self.rng.uniform(1.5, 1.7) + self.rng.uniform(0.2, 0.5)
        return float(min(f, 0.7 * hi))

    def _plan(self) -> None:
        env, rng = self.env, self.rng
        p = env.privileged()
        spec = get_task(env.task)
        o = spec.object
        self.obj_half_width = spec.grip_width / 2
        obj = p["object_pos"]
        R = p["object_R"]
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        self.R_grasp = tool_down_rotation(yaw + rng.normal(0.0, 0.02))
        grasp_z = max(obj[2] + rng.uniform(-0.002, 0.004), PAD_HALF_LEN + 0.004)
        jitter = rng.uniform(-0.003, 0.003, size=2)
        grasp = np.array([obj[0] + jitter[0], obj[1] + jitter[1], grasp_z])
        pre = grasp + np.array([0, 0, rng.uniform(0.08, 0.11)])
        lift = grasp + np.array([0, 0, rng.uniform(0.09, 0.12)])
        tc = p["target_center"] + rng.uniform(-0.01, 0.01, size=2)
        place_z = p["target_floor_z"] + (grasp_z - (obj[2] - o.size[2])) + 0.012
        above = np.array([tc[0], tc[1], max(lift[2], place_z + 0.08)])
        place = np.array([tc[0], tc[1], place_z])
        w = 2 * self.obj_half_width
        self.open_aperture = float(min(schema.GRIPPER_MAX, w + rng.uniform(0.02, 0.03)))
        self.f_target = self.force_target()
        u = rng.uniform
        self.pre_segments = [
            Segment("approach", u(1.8, 2.6), pre, self.open_aperture),
            Segment("descend", u(1.1, 1.5), grasp),
        ]
        self.post_segments = [
            Segment("settle", u(0.3, 0.5)),
            Segment("lift", u(1.2, 1.6), lift),
            Segment("transport", u(1.8, 2.4), above),
            Segment("lower", u(1.0, 1.4), place),
            Segment("release", u(0.5, 0.7), None, self.open_aperture),
            Segment("retreat", u(0.7, 1.0), place + np.array([0, 0, 0.08])),
        ]
        self.phase = "pre"
        self.seg_i, self.seg_t = 0, 0.0
        self.seg_start_pos = p["target_pos"].copy()
        self.seg_start_R = p["target_R"].copy()
        self.seg_start_ap = float(env.executor.aperture_target)
        self.aperture = self.seg_start_ap
        self.close_t = 0.0
        self.closing_done = False
        self.at_force = 0

    # --- acting --------------------------------------------------------------------
    def _desired_from_segments(self, segs: list[Segment], dt: float):
        seg = segs[self.seg_i]
        self.seg_t += dt
        s = min_jerk(self.seg_t / seg.duration)
        pos = self.seg_start_pos if seg.pos is None else self.seg_start_pos + s * (seg.pos - self.seg_start_pos)
        rv = mat_to_rotvec(self.R_grasp @ self.seg_start_R.T)
        from hapticwam.sim.controller import rotvec_to_mat
        R = rotvec_to_mat(s * rv) @ self.seg_start_R
        ap = self.seg_start_ap if seg.aperture is None else self.seg_start_ap + s * (seg.aperture - self.seg_start_ap)
        finished = self.seg_t >= seg.duration - 1e-9
        if finished:
            self.seg_start_pos = pos.copy() if seg.pos is None else seg.pos.copy()
            self.seg_start_R = R.copy()
            self.seg_start_ap = ap
            self.seg_i += 1
            self.seg_t = 0.0
        return pos, R, ap

    def act(self) -> np.ndarray:
        """The next 10 Hz action row."""
        env = self.env
        dt = 1.0 / schema.RATES["action"]
        p = env.privileged()
        if self.phase == "pre":
            pos, R, ap = self._desired_from_segments(self.pre_segments, dt)
            self.aperture = ap
            if self.seg_i >= len(self.pre_segments):
                self.phase, self.seg_i = "close", 0
        elif self.phase == "close":
            pos, R = self.seg_start_pos, self.R_grasp
            f = p["pad_forces"]
            pinch = float(f.mean()) if f.min() > CONTACT_N else 0.0
            self.close_t += dt
            if self.fixed_squeeze is not None:
                goal = 2 * self.obj_half_width - self.fixed_squeeze
                self.aperture = float(max(goal, self.aperture - 0.004))
                self.closing_done = self.close_t >= 1.5
            elif pinch <= 0.0:
                # free closing: fast until a few mm from the (privileged) object width, then slow
                near = self.aperture <= 2 * self.obj_half_width + 0.003
                self.aperture -= 0.0006 if near else 0.004
            elif pinch < self.f_target:
                # proportional squeeze on the estimated pad-object compliance
                self.aperture -= float(np.clip((self.f_target - pinch) / (0.6 * GRIPPER_KP), 0.0001, 0.0015))
                self.at_force = 0
            else:
                self.at_force += 1
                self.closing_done = self.at_force >= 2
            self.aperture = float(max(self.aperture, 0.0))
            if self.closing_done or self.close_t > 4.0:
                self.phase = "post"
                self.seg_start_ap = self.aperture
        elif self.phase == "post":
            pos, R, ap = self._desired_from_segments(self.post_segments, dt)
            self.aperture = ap
            if self.seg_i >= len(self.post_segments):
                self.done = True
        else:
            pos, R = p["target_pos"], p["target_R"]
        dpos = pos - p["target_pos"]
        n = np.linalg.norm(dpos)
        if n > MAX_STEP_POS:
            dpos *= MAX_STEP_POS / n
        drot = mat_to_rotvec(R @ p["target_R"].T)
        return np.concatenate([dpos, drot, [self.aperture]]).astype(np.float32)


def run_expert_episode(env: HapticEnv, seed: int, kind: str = "nominal", failure_mode: str | None = None,
                       max_steps: int | None = None, fixed_squeeze: float | None = None,
                       reset_options: dict | None = None, on_step: Callable[[HapticEnv], None] | None = None):
    """Reset ``env`` to ``seed`` and let the expert finish the task; returns (outcome, n_steps, expert).

    ``on_step(env)``, when given, is called once after the reset and after every 10 Hz step
    (:func:`hapticwam.sim.video.episode_gif` renders its frames there)."""
    env.reset(seed=seed, options=reset_options)
    if on_step is not None:
        on_step(env)
    expert = ScriptedExpert(env, kind, failure_mode, seed=seed, fixed_squeeze=fixed_squeeze)
    limit = max_steps or int(env.cfg.episode_seconds * schema.RATES["action"])
    n = 0
    expert.trace = {"t": [], "action": [], "tcp": []}   # what it issued, and where the TCP was then

    def step(a):
        tr = expert.trace
        tr["t"].append(env.time)
        tr["action"].append(np.asarray(a, np.float32))
        tr["tcp"].append(env.data.site_xpos[env.scene.tcp_site].astype(np.float32))
        out = env.step(a)
        if on_step is not None:
            on_step(env)
        return out

    while not expert.done and n < limit:
        _, _, term, trunc, _ = step(expert.act())
        n += 1
        if term or trunc:
            break
    # let the scene settle for a moment after the retreat so placement is scored at rest
    for _ in range(3):
        if env.time >= env.cfg.episode_seconds - 1e-9:
            break
        step(np.concatenate([np.zeros(6), [expert.aperture]]).astype(np.float32))
        n += 1
    return env.outcome(), n, expert


def expert_trace(env: HapticEnv, seed: int) -> dict[str, np.ndarray]:
    """The nominal expert's episode from start ``seed``: ``{"t" (n,), "actions" (n, 7), "tcp" (n, 3),
    "success" ()}`` -- the rows it issued, the TCP position when each was issued, and its outcome.
    Replaying ``actions`` from the same start reproduces the episode (ladder rung 0)."""
    outcome, _, expert = run_expert_episode(env, seed)
    tr = expert.trace
    return {"t": np.asarray(tr["t"], np.float64), "actions": np.stack(tr["action"]).astype(np.float32),
            "tcp": np.stack(tr["tcp"]).astype(np.float32), "success": np.asarray(bool(outcome.success))}


class ExpertTraces:
    """:func:`expert_trace` per (task, seed), computed once on a private non-rendering rig per task;
    kept in memory, and on disk as ``<cache_dir>/<task>__<seed>__<cap>s.npz`` when ``cache_dir`` is given
    (the episode cap is in the name: a 3 s expert never places; a physics other than ``"uniform"``
    adds ``__<physics>``: the same start is another episode there)."""

    def __init__(self, sim=None, cache_dir=None):
        import dataclasses
        from pathlib import Path
        from hapticwam.configs import SimConfig
        self.sim = dataclasses.replace(sim or SimConfig(), render=False)
        self.dir = None if cache_dir is None else Path(cache_dir)
        self._envs: dict = {}
        self._mem: dict = {}

    def path(self, task: str, seed: int):
        if self.dir is None:
            return None
        physics = "" if self.sim.physics == "uniform" else f"__{self.sim.physics}"
        return self.dir / f"{task}__{int(seed)}__{self.sim.episode_seconds:g}s{physics}.npz"

    def cached_success(self, task: str, seed: int) -> bool | None:
        """Whether the expert placed from this start, if its trace is cached on disk (else None)."""
        p = self.path(task, seed)
        if p is None or not p.is_file():
            return None
        with np.load(p) as z:
            return bool(z["success"])

    def get(self, task: str, seed: int) -> dict:
        key = (task, int(seed))
        if key in self._mem:
            return self._mem[key]
        p = self.path(task, seed)
        if p is not None and p.is_file():
            with np.load(p) as z:
                tr = {k: z[k] for k in z.files}
        else:
            from hapticwam.sim.env import make_env
            env = self._envs.get(task) or self._envs.setdefault(task, make_env(task, self.sim))
            tr = expert_trace(env, int(seed))
            if p is not None:
                from hapticwam.fileio import atomic_write
                atomic_write(p, lambda f: np.savez(f, **tr))
        self._mem[key] = tr
        return tr

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs = {}
