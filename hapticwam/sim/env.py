"""The simulated rig for one task as a ``gymnasium.Env``: ``make_env(task)``, then
``reset(seed=...)`` (the seed's hidden physics and start pose) and ``step(action)`` (one 10 Hz
action row through the shared executor, the streams sampled at their native rates on the physics
clock).  Its spaces are :mod:`hapticwam.sim.spaces`; its Gymnasium ids :func:`hapticwam.sim.gym_id`.
"""
from __future__ import annotations

import math
from collections import deque

import gymnasium
import mujoco
import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.sim import tasks as tasks_mod
from hapticwam.sim import ur3
from hapticwam.sim.controller import Executor, ProtectiveStop, mat_to_quat
from hapticwam.sim.fingertip import disable_sensors, evaluate_sensors
from hapticwam.sim.scene import CAMERA_NAME, build_scene
from hapticwam.sim.spaces import WRENCH_HISTORY, env_spaces
from hapticwam.sim.tactile import TactileSensor
from hapticwam.sim.wrench import ArmWrenchEstimator

# an object faster than this (m/s) was shot out by a diverging contact, not moved by the gripper: the
# rig's objects never pass about 2 m/s in a grasp, a drop or a push, while a diverging contact throws
# them at tens to thousands of m/s for several ticks before MuJoCo's own warning fires
OBJECT_SPEED_LIMIT = 20.0
# on the 1 ms physics clock: controller / wrench / object at 125 Hz, actions at 10 Hz (the tactile
# stream samples at 8 Hz and the scene camera at 15 Hz, on their own next-sample times)
STEPS_PER_TICK = int(round(1.0 / schema.RATES["robot"] / schema.PHYSICS_DT))       # 8
STEPS_PER_ACTION = int(round(1.0 / schema.RATES["action"] / schema.PHYSICS_DT))    # 100
HOME_TCP = np.array([0.30, -0.02, 0.22])     # start pose of the TCP (m), tool pointing down
HOME_APERTURE = 0.080


def robot_state_vector(ee_pos: np.ndarray, ee_R: np.ndarray, aperture: float, q: np.ndarray) -> np.ndarray:
    """The 16-dim model state: ee position, first two columns of R, aperture, joints."""
    return np.concatenate([ee_pos, ee_R[:, 0], ee_R[:, 1], [aperture], q]).astype(np.float32)


def tool_down_rotation(yaw: float) -> np.ndarray:
    """Tool frame with z pointing down and the finger axis (tool y) at ``yaw`` in the plane."""
    y = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


class _Streams:
    """Per-stream lists of (t, fields) that become the episode arrays."""

    def __init__(self):
        self.t: dict[str, list] = {k: [] for k in ("robot", "wrench", "object", "action", "rgb", "tactile")}
        self.v: dict[str, list] = {}

    def add(self, stream: str, t: float, **fields) -> None:
        self.t[stream].append(t)
        for k, val in fields.items():
            self.v.setdefault(f"{stream}/{k}", []).append(val)

    def arrays(self, spec: dict) -> dict[str, np.ndarray]:
        out = {f"{s}/t": np.asarray(ts, dtype=np.float64) for s, ts in self.t.items() if ts}
        for key, vals in self.v.items():
            shape, dtype = spec[key]
            out[key] = np.asarray(vals).astype(dtype).reshape((len(vals),) + tuple(shape))
        return out


class HapticEnv(gymnasium.Env):
    """The simulated UR3 tactile rig for one task (observation keys: :func:`~hapticwam.sim.spaces.env_spaces`).

    Safety, the same for every policy: the executor's tactile pinch guard and its protective stop
    (``protective_stop``, :class:`~hapticwam.sim.controller.ProtectiveStop`), and the instability
    stop (:meth:`_diverged`); either ends the episode (``terminated=True``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": schema.RATES["rgb"]}

    def __init__(self, task: str, cfg: SimConfig | None = None, record: bool = False,
                 render_mode: str | None = None, protective_stop: ProtectiveStop | None = None):
        if task not in schema.TASKS:
            raise ValueError(f"make_env: unknown task {task!r}; expected one of {schema.TASKS}")
        self.task, self.cfg, self.record = task, cfg or SimConfig(), record
        self.scene = build_scene(task, self.cfg)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        # live views of MuJoCo's "Nan, Inf or huge value" warning counters (checked every step)
        counts = self.data.warning.number
        self._bad_state_counts = tuple(counts[i:i + 1] for i in _BAD_STATE_WARNINGS)
        od = self.scene.object_dof
        self._object_lin_vel = self.data.qvel[od:od + 3]          # a live view (the free joint's velocity)
        self.executor = Executor(self.scene, self.cfg, protective_stop)
        self.wrench = ArmWrenchEstimator(self.scene, self.cfg.wrench_noise_std, self.cfg.wrench_filter_hz)
        self.tactile = TactileSensor(self.model, ("left", "right"), tuple(self.cfg.tactile_grid),
                                     noise_std=self.cfg.tactile_noise_std, bias=self.cfg.tactile_bias)
        disable_sensors(self.model)
        self.renderer = None
        if self.cfg.render:
            h, w = self.cfg.rgb_size
            self.renderer = mujoco.Renderer(self.model, h, w)
        self._spec = schema.stream_spec(tuple(self.cfg.tactile_grid), tuple(self.cfg.rgb_size))
        if render_mode not in (None, "rgb_array") or (render_mode and not self.cfg.render):
            raise ValueError(f"HapticEnv: render_mode {render_mode!r}: expected None or 'rgb_array' "
                             f"(which needs SimConfig.render)")
        self.render_mode = render_mode
        self.seed = None
        self.privileged_obs = False    # True: observations also carry object_pos / object_quat (ladder rung 1)
        # None: render the scene camera at 15 Hz and the gel images at 8 Hz (recordings, the expert).
        # A callable () -> the image keys ("rgb", "gel") the *next* observation will be read for
        # (a policy's image_keys): the scene is still captured at every 15 Hz tick (6 us) but drawn
        # only for an observation that needs it, gel images likewise, so what a policy reads is
        # exactly the full-rate image; images not asked for are blank, and not recorded.
        self.image_demand = None
        self.action_space, _ = env_spaces(self.cfg)

    @property
    def privileged_obs(self) -> bool:
        return self._privileged

    @privileged_obs.setter
    def privileged_obs(self, value: bool) -> None:
        """True: observations also carry the privileged keys, and the space describes them."""
        self._privileged = bool(value)
        self.observation_space = env_spaces(self.cfg, privileged=self._privileged)[1]

    # --- gym API --------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        seed = 0 if seed is None else int(seed)
        self.seed = seed
        self.hidden, self.start = tasks_mod.sample_task(self.task, seed, self.cfg.physics)
        if options and "hidden" in options:
            self.hidden = tasks_mod.HiddenPhysics(**{**self.hidden.__dict__, **options["hidden"]})
        tasks_mod.apply_hidden_physics(self.scene, self.hidden)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        R0 = tool_down_rotation(0.0)
        q0, _ = self.executor.ik.solve(HOME_TCP, R0, ur3.HOME_Q)
        for _ in range(20):
            q0, res = self.executor.ik.solve(HOME_TCP, R0, q0)
        d.qpos[self.scene.arm_qpos] = q0
        d.qpos[self.scene.finger_qpos] = HOME_APERTURE / 2
        # servo targets at the start pose before anything reads actuator efforts
        d.ctrl[self.scene.arm_actuators] = q0
        d.ctrl[self.scene.gripper_actuator] = HOME_APERTURE
        tasks_mod.place_object(self.scene, d, self.start)
        mujoco.mj_forward(m, d)
        self.executor.reset(q0, HOME_APERTURE, HOME_TCP.copy(), R0)
        self.wrench.reset(seed=seed + 1_000_003)
        self.tactile.reset(seed=seed + 2_000_003) if _accepts_seed(self.tactile.reset) else self.tactile.reset()
        self.monitor = tasks_mod.TaskMonitor(self.scene, self.hidden)
        self.monitor.reset(d)
        self.step_count = 0
        self._sampled_step = -1
        self.next_tactile = 0.0
        self.next_rgb = 0.0
        self.prev_action = np.array([0, 0, 0, 0, 0, 0, HOME_APERTURE], dtype=np.float32)
        k = WRENCH_HISTORY
        self.wrench_hist = deque([np.zeros(6, np.float32)] * k, maxlen=k)
        self.tactile_last = None
        self.tactile_prev = None
        self.rgb_last = None
        self._rgb_stale = False         # lazy images: a captured scene not drawn yet
        self._gel_cache = None          # lazy images: (reading, gel images)
        self.pinch_measured = 0.0
        self.streams = _Streams() if self.record else None
        self.tracking_errors = []
        self.unstable_time = None      # physics time (s) of a detected instability
        self._good = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy(), d.time)
        self._advance(0)   # log t = 0 samples (controller tick, tactile, rgb)
        return self._obs(), self._info()

    def step(self, action):
        """One action row ``[dpos(3), drotvec(3), aperture]`` -> 100 physics steps (0.1 s).  After a
        protective stop (the wrench estimate at the TCP past its limits: the arm holds, later actions
        are ignored; ``info["protective_stop"]``, :meth:`safety_outcome`) or an instability
        (``info["sim_unstable"]``: every later step is a no-op) ``terminated`` is True."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        t = self.time
        if self.unstable_time is not None:       # the physics clock stopped at the instability
            return self._obs(), 0.0, True, False, self._info()
        self.executor.set_action(a, t)
        self.prev_action = a.astype(np.float32)
        if self.streams is not None:
            self.streams.add("action", t, value=a.astype(np.float32))
        self._advance(STEPS_PER_ACTION)
        terminated = self.unstable_time is not None or self.executor.stop.fired
        truncated = not terminated and self.time >= self.cfg.episode_seconds - 1e-9
        return self._obs(), 0.0, terminated, truncated, self._info()

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    @property
    def time(self) -> float:
        return self.step_count * schema.PHYSICS_DT

    def outcome(self) -> tasks_mod.Outcome:
        return self.monitor.finish(self.data)

    def safety_outcome(self) -> dict:
        """The outcome keys of the executor's protective stop (``protective_stop``, ``stop_time``,
        ``stop_reason``), only when it fired this episode: ``{}`` otherwise."""
        return self.executor.stop.outcome()

    @property
    def unstable(self) -> bool:
        """Whether the simulation diverged in this episode (MuJoCo's warning, or a non-finite state)."""
        return self.unstable_time is not None or _mujoco_unstable(self.data)

    # --- the physics clock -------------------------------------------------------------
    def _advance(self, n_steps: int) -> None:
        """Run ``n_steps`` physics steps; each stream samples at the start of the step where
        its next sample time falls (the t = 0 samples are taken by ``_advance(0)`` in reset)."""
        m, d = self.model, self.data
        dt = schema.PHYSICS_DT
        bad = self._bad_state_counts
        step = mujoco.mj_step
        for _ in range(max(n_steps, 1)):
            if self._sampled_step != self.step_count:
                self._sampled_step = self.step_count
                t = self.step_count * dt
                if self.step_count % STEPS_PER_TICK == 0:
                    self._control_tick(t)
                    if self.unstable_time is not None:
                        return
                if t >= self.next_tactile - 1e-9:
                    self._tactile_tick(t)
                    self.next_tactile += 1.0 / schema.RATES["tactile"]
                if self.renderer is not None and t >= self.next_rgb - 1e-9:
                    self._rgb_tick(t)
                    self.next_rgb += 1.0 / schema.RATES["rgb"]
            if n_steps == 0 or self.unstable_time is not None:
                return
            step(m, d)
            if bad[0] or bad[1] or bad[2]:          # _mujoco_unstable(d), on a live view of the counters
                self._diverged((self.step_count + 1) * dt)
                return
            self.step_count += 1

    def _diverged(self, t: float) -> None:
        """The physics diverged at time ``t`` (MuJoCo's "Nan, Inf or huge value" warnings, a non-finite
        ``qpos`` / ``qvel``, or the object faster than ``OBJECT_SPEED_LIMIT``): MuJoCo has reset the
        data (or left NaN); put the rig back to the last controller tick's state (never the reset
        state, never a NaN) and stop the clock there."""
        m, d = self.model, self.data
        self.unstable_time = float(t)
        qpos, qvel, act, ctrl, t_good = self._good
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = qpos, qvel, act, ctrl
        d.time = t_good
        d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(m, d)
        self.step_count = int(round(t_good / schema.PHYSICS_DT))

    def _control_tick(self, t: float) -> None:
        d, s = self.data, self.scene
        if not math.isfinite(d.qpos.sum() + d.qvel.sum()):       # a NaN or an infinity in the state
            self._diverged(t)
            return
        v = self._object_lin_vel
        if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > OBJECT_SPEED_LIMIT * OBJECT_SPEED_LIMIT:
            self._diverged(t)
            return
        ctrl_dt = STEPS_PER_TICK * schema.PHYSICS_DT
        self.monitor.tick(d, t, ctrl_dt)
        w = self.wrench.update(d, ctrl_dt).astype(np.float32)
        self.wrench_hist.append(w)
        self.executor.control_tick(d, t, self.pinch_measured, w)
        self._good = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy(), d.time)
        self.tracking_errors.append(self.executor.tracking_error(d, t))
        if self.streams is not None:
            ee_pos = d.site_xpos[s.tcp_site].copy()
            R = d.site_xmat[s.tcp_site].reshape(3, 3)
            ap = float(d.qpos[s.finger_qpos].sum())
            q = d.qpos[s.arm_qpos].copy()
            self.streams.add("robot", t, q=q, qd=d.qvel[s.arm_dof].copy(), ee_pos=ee_pos, ee_quat=mat_to_quat(R),
                             gripper=[ap], state=robot_state_vector(ee_pos, R, ap, q),
                             target_pos=self.executor.target_pos.copy())
            self.streams.add("wrench", t, est=w)
            self.streams.add("object", t, pos=d.xpos[s.object_body].copy(), quat=d.xquat[s.object_body].copy())

    def _tactile_tick(self, t: float) -> None:
        evaluate_sensors(self.model, self.data)
        r = self.tactile.read(self.model, self.data, render_gel=self.cfg.render and self.image_demand is None)
        self.tactile_prev = self.tactile_last if self.tactile_last is not None else r
        self.tactile_last = r
        st = r.state
        self.pinch_measured = float(np.nan_to_num(st[:, 2]).mean()) if st[:, 2].min() > 0 else float(st[:, 2].max() / 2)
        self.monitor.tactile_tick(st)
        if self.streams is not None:
            gel = r.gel if r.gel is not None else np.zeros(self._spec["tactile/gel"][0], np.uint8)
            self.streams.add("tactile", t, fields=r.fields, state=r.state, gel=gel)

    def _rgb_tick(self, t: float) -> None:
        self.renderer.update_scene(self.data, camera=CAMERA_NAME)
        if self.image_demand is not None:          # drawn when an observation needs it (_obs)
            self._rgb_stale = True
            return
        self.rgb_last = self.renderer.render().copy()
        if self.streams is not None:
            self.streams.add("rgb", t, frames=self.rgb_last)

    def _images(self) -> tuple[np.ndarray, np.ndarray]:
        """The observation's scene image and gel images (full rate, or drawn on demand)."""
        h, w = self.cfg.rgb_size
        r = self.tactile_last
        blank_gel = np.zeros(self._spec["tactile/gel"][0], np.uint8)
        if self.image_demand is None:
            rgb = self.rgb_last if self.rgb_last is not None else np.zeros((h, w, 3), np.uint8)
            return rgb, (r.gel if r.gel is not None else blank_gel)
        need = set(self.image_demand())
        bad = need - {"rgb", "gel"}
        if bad:
            raise ValueError(f"HapticEnv.image_demand: unknown image keys {sorted(bad)}; expected 'rgb' / 'gel'")
        rgb, gel = np.zeros((h, w, 3), np.uint8), blank_gel
        if "rgb" in need and self.renderer is not None:
            if self._rgb_stale or self.rgb_last is None:
                self.rgb_last = self.renderer.render().copy()
                self._rgb_stale = False
            rgb = self.rgb_last
        if "gel" in need and self.cfg.render:
            if self._gel_cache is None or self._gel_cache[0] is not r:
                self._gel_cache = (r, r.gel if r.gel is not None else self.tactile.render_gel(r.fields))
            gel = self._gel_cache[1]
        return rgb, gel

    # --- observations -------------------------------------------------------------------
    def robot_state(self) -> np.ndarray:
        d, s = self.data, self.scene
        return robot_state_vector(d.site_xpos[s.tcp_site].copy(), d.site_xmat[s.tcp_site].reshape(3, 3),
                                  float(d.qpos[s.finger_qpos].sum()), d.qpos[s.arm_qpos].copy())

    def _obs(self) -> dict:
        rgb, gel = self._images()
        r, rp = self.tactile_last, self.tactile_prev
        state = r.state.astype(np.float32)                                  # (2, 11), NaN CoP without contact
        cop = list(schema.COP_COLUMNS)
        defined = np.isfinite(state[:, cop]).all(-1)                        # (2,)
        state[:, cop] = np.where(defined[:, None], state[:, cop], 0.0)
        return {
            "rgb": rgb,
            "robot_state": self.robot_state(),
            "wrench_hist": np.stack(self.wrench_hist).astype(np.float32),
            "prev_action": self.prev_action.copy(),
            "ee_target": self.executor.target_pos.astype(np.float32),
            "t": np.float64(self.time),
            "task": self.task,
            "gel": gel,
            "fields": r.fields.astype(np.float32),
            "fields_prev": rp.fields.astype(np.float32),
            "contact_state": state,
            "cop_defined": defined.astype(np.int8),
            **(self._privileged_obs() if self.privileged_obs else {}),
        }

    def _privileged_obs(self) -> dict:
        d, s = self.data, self.scene
        return {"object_pos": d.xpos[s.object_body].astype(np.float32),
                "object_quat": d.xquat[s.object_body].astype(np.float32),
                "min_grip_n": np.float32(self.hidden.min_grip_n), "crush_n": np.float32(self.hidden.crush_n)}

    def _info(self) -> dict:
        return {"t": self.time, "guard_tripped": self.executor.guard.tripped, "seed": self.seed,
                "ik_residual": self.executor.ik_residual, "protective_stop": self.executor.stop.fired,
                "sim_unstable": self.unstable_time is not None}

    def privileged(self) -> dict:
        """State the scripted expert may use (never given to a learned policy)."""
        d, s = self.data, self.scene
        return {
            "object_pos": d.xpos[s.object_body].copy(),
            "object_R": d.xmat[s.object_body].reshape(3, 3).copy(),
            "pad_forces": tasks_mod.pad_object_forces(s, d),
            "hidden": self.hidden,
            "target_pos": self.executor.target_pos.copy(),
            "target_R": self.executor.target_R.copy(),
            "aperture": float(d.qpos[s.finger_qpos].sum()),
            "target_center": s.target["center"].copy(),
            "target_floor_z": float(s.target["floor_z"]),
        }

    def shift_object(self, dx: float, dy: float) -> dict:
        """Move the object's start by ``(dx, dy)`` m right after :meth:`reset` (before any step) and
        return the observation with the scene image re-rendered: the start-sensitivity probe of
        :mod:`hapticwam.eval.sensitivity` (does a policy's first chunk follow the object?)."""
        if self.step_count != 0:
            raise RuntimeError("HapticEnv.shift_object: only right after reset(), before any step")
        if self.streams is not None:
            raise RuntimeError("HapticEnv.shift_object: not on a recording rig (make_env(record=False))")
        import dataclasses
        self.start = dataclasses.replace(self.start, x=self.start.x + float(dx), y=self.start.y + float(dy))
        tasks_mod.place_object(self.scene, self.data, self.start)
        mujoco.mj_forward(self.model, self.data)
        self.monitor.reset(self.data)
        self._rgb_tick(0.0)
        return self._obs()

    def pose_arm(self, tcp_pos, yaw: float, aperture: float) -> dict:
        """Put the arm at the TCP pose ``tcp_pos`` (m), tool down turned by ``yaw`` (rad), the
        fingers at ``aperture`` (m), right after :meth:`reset` (before any step), and return the
        observation with the scene image re-rendered; nothing is simulated.  Frames of the arm near
        an object whose position it does not follow (object locator training,
        :func:`hapticwam.train.locator.near_frames`)."""
        if self.step_count != 0:
            raise RuntimeError("HapticEnv.pose_arm: only right after reset(), before any step")
        if self.streams is not None:
            raise RuntimeError("HapticEnv.pose_arm: not on a recording rig (make_env(record=False))")
        pos = np.asarray(tcp_pos, np.float64).reshape(3)
        if not np.all(np.isfinite(pos)) or not math.isfinite(float(yaw)):
            raise ValueError(f"HapticEnv.pose_arm: tcp_pos {pos} and yaw {yaw} must be finite")
        if not 0.0 <= float(aperture) <= schema.GRIPPER_MAX:
            raise ValueError(f"HapticEnv.pose_arm: aperture {aperture} m outside [0, {schema.GRIPPER_MAX}]")
        s, d = self.scene, self.data
        R = tool_down_rotation(float(yaw))
        q = d.qpos[s.arm_qpos].copy()
        for _ in range(20):
            q, _ = self.executor.ik.solve(pos, R, q)
        d.qpos[s.arm_qpos] = q
        d.qpos[s.finger_qpos] = float(aperture) / 2
        mujoco.mj_forward(self.model, d)
        if self.renderer is not None:
            self._rgb_tick(0.0)
        return self._obs()

    def episode_arrays(self) -> dict[str, np.ndarray]:
        """Every stream kept by a ``record=True`` rig, in the dataset format of :mod:`hapticwam.data.schema`."""
        if self.streams is None:
            raise RuntimeError("episode_arrays() needs make_env(..., record=True)")
        return self.streams.arrays(self._spec)

    def render(self):
        if self._rgb_stale and self.renderer is not None:      # lazy images: draw the last capture
            self.rgb_last = self.renderer.render().copy()
            self._rgb_stale = False
        return self.rgb_last


_BAD_STATE_WARNINGS = tuple(int(k) for k in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                                              mujoco.mjtWarning.mjWARN_BADQPOS))


def _mujoco_unstable(d: mujoco.MjData) -> bool:
    """MuJoCo flagged a diverged state ("Nan, Inf or huge value in QACC/QVEL/QPOS")."""
    w = d.warning
    return w[_BAD_STATE_WARNINGS[0]].number > 0 or w[_BAD_STATE_WARNINGS[1]].number > 0 \
        or w[_BAD_STATE_WARNINGS[2]].number > 0


def _accepts_seed(fn) -> bool:
    import inspect
    try:
        return "seed" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def make_env(task: str, cfg: SimConfig | None = None, record: bool = False,
             protective_stop: ProtectiveStop | None = None) -> HapticEnv:
    """The rig for a registered ``task`` ("waffles", "carton", "egg", ...), a ``gymnasium.Env``;
    ``protective_stop``: the executor's wrist-wrench limits (default :class:`ProtectiveStop`'s)."""
    return HapticEnv(task, cfg, record=record, protective_stop=protective_stop)

