"""The DM-Tac W2L-like tactile reading: :class:`TactileSensor` turns the native sensor's depths and
the calibrated contact resultant of each pad (:mod:`hapticwam.sim.fingertip`) into the schema's
per-finger inputs of the Heterogeneous Haptic Tokenization: 8 mechanical fields ``[2, 8, H, W]``,
the 11-d contact state ``[2, 11]`` and, on demand, gel images ``[2, H, W, 3]``
(:mod:`hapticwam.sim.gel`).  What each channel means is commented where it is computed
(:meth:`TactileSensor._read_pad`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from hapticwam.data import schema
from hapticwam.sim.fingertip import MIN_FORCE, pad_contact_wrench
from hapticwam.sim.gel import GelRenderer


@dataclass
class TactileReading:
    """One tactile tick for both fingers (finger 0 = left, 1 = right)."""
    fields: np.ndarray            # [2, 8, H, W] float32, schema.MECH_CHANNELS, mm / N per taxel
    state: np.ndarray             # [2, 11] float32, schema.CONTACT_STATE
    gel: np.ndarray | None        # [2, H, W, 3] uint8 RGB, when rendered
    time: float                   # data.time of the reading (s)


@dataclass
class _Pad:
    name: str
    sensor_adr: int
    pad_geom: int
    skin_geom: int
    face_site: int
    weld_body: int


class TactileSensor:
    """Reads both fingertips from a model built with :func:`~hapticwam.sim.fingertip.add_tactile_pad`.

    Pad frame: x along the 36 mm length, y along the 27 mm width, z the outward face normal (into
    the object), origin at the face centre; grid row ``h`` at ``y = -13.5 mm + (h + 0.5) * 27 / H``,
    column ``w`` at ``x = -18 mm + (w + 0.5) * 36 / W``.
    ``grid`` is ``(W, H)`` and must match the pads' skins.  ``noise_std`` and ``bias`` are
    the per-taxel force-field noise and fixed gain error (relative); ``seed`` seeds both.
    The sensor keeps the previous read (time, body poses, slip score): call :meth:`reset` at
    episode start.  Read right after :func:`~hapticwam.sim.fingertip.evaluate_sensors` (or an
    always-on step).
    """

    def __init__(self, model: mujoco.MjModel, pad_names=("left", "right"),
                 grid: tuple[int, int] = (48, 36), noise_std: float = 0.03, bias: float = 0.05,
                 seed: int = 0, *, tick_dt: float = 1.0 / schema.RATES["tactile"],
                 depth_threshold: float = 1e-7, slip_speed_scale: float = 0.005,
                 slip_decay: float = 0.5, gel_thickness: float = 0.003,
                 gel_shear_modulus: float = 2.0e5, bulge_gain: float = 0.5,
                 gel_blur_mm: float = 0.75):
        gw, gh = int(grid[0]), int(grid[1])
        self.grid = (gw, gh)
        if noise_std < 0 or bias < 0:
            raise ValueError(f"TactileSensor: noise_std and bias must be >= 0, got {noise_std}, {bias}")
        if not 0.0 <= slip_decay < 1.0:
            raise ValueError(f"TactileSensor.slip_decay must be in [0, 1), got {slip_decay}")
        self.pads = [self._find_pad(model, n, gw, gh) for n in pad_names]
        self.noise_std = float(noise_std)
        self.bias = float(bias)
        self.seed = int(seed)
        self.tick_dt = float(tick_dt)
        self.depth_threshold = float(depth_threshold)
        self.slip_speed_scale = float(slip_speed_scale)
        self.slip_decay = float(slip_decay)
        self._pitch = (schema.PAD_SIZE[0] / gw, schema.PAD_SIZE[1] / gh)      # m per taxel (x, y)
        self._taxel_area = self._pitch[0] * self._pitch[1]
        # deformation (mm) per unit traction (Pa): h / G, in mm
        self._compliance_mm = gel_thickness / gel_shear_modulus * 1e3
        self._bulge_mm = bulge_gain * gel_thickness * 1e3
        self._blur_px = gel_blur_mm / (min(self._pitch) * 1e3)
        self._margin = int(np.ceil(4 * self._blur_px)) + 2 if self._blur_px >= 0.3 else 2
        xs = (np.arange(gw) + 0.5) * self._pitch[0] - schema.PAD_SIZE[0] / 2
        ys = (np.arange(gh) + 0.5) * self._pitch[1] - schema.PAD_SIZE[1] / 2
        self.taxel_x, self.taxel_y = np.meshgrid(xs, ys)                      # [H, W] m, pad frame
        self._gel = GelRenderer(self.grid, schema.PAD_SIZE)
        rng = np.random.default_rng(self.seed)
        # fixed-pattern gain of the uncalibrated force field: [fingers, 3, H, W]
        self.gain = np.clip(1.0 + self.bias * rng.standard_normal((len(self.pads), 3, gh, gw)),
                            0.05, None).astype(np.float32)
        # per-read noise is drawn as random slices of this bank (4 pads' worth of samples)
        self._bank = rng.standard_normal(4 * 3 * gw * gh, dtype=np.float32)
        self.reset()

    @classmethod
    def from_config(cls, model: mujoco.MjModel, sim_cfg, seed: int = 0,
                    pad_names=("left", "right")) -> "TactileSensor":
        """Build from a :class:`hapticwam.configs.SimConfig`."""
        return cls(model, pad_names, tuple(sim_cfg.tactile_grid), sim_cfg.tactile_noise_std,
                   sim_cfg.tactile_bias, seed)

    @staticmethod
    def _find_pad(model: mujoco.MjModel, name: str, gw: int, gh: int) -> _Pad:
        ids = {}
        for key, obj in (("sensor", mujoco.mjtObj.mjOBJ_SENSOR), ("pad", mujoco.mjtObj.mjOBJ_GEOM),
                         ("skin", mujoco.mjtObj.mjOBJ_GEOM), ("face", mujoco.mjtObj.mjOBJ_SITE)):
            full = f"{name}_tactile" if key == "sensor" else f"{name}_{key}"
            ids[key] = mujoco.mj_name2id(model, obj, full)
            if ids[key] < 0:
                raise ValueError(f"TactileSensor: model has no {obj.name[6:].lower()} {full!r} "
                                 f"(build the pad with add_tactile_pad(..., name={name!r}))")
        sid = ids["sensor"]
        if model.sensor_type[sid] != mujoco.mjtSensor.mjSENS_TACTILE:
            raise ValueError(f"TactileSensor: sensor {name}_tactile is not a tactile sensor")
        if model.sensor_dim[sid] != 3 * gw * gh:
            n = model.sensor_dim[sid] // 3
            raise ValueError(f"TactileSensor: pad {name!r} has {n} taxels but grid {(gw, gh)} "
                             f"needs {gw * gh}; build the pad with the same grid")
        weld = int(model.body_weldid[model.geom_bodyid[ids["skin"]]])
        return _Pad(name, int(model.sensor_adr[sid]), ids["pad"], ids["skin"], ids["face"], weld)

    def reset(self, seed: int | None = None) -> None:
        """Forget the previous read (start of an episode).

        ``seed`` reseeds the per-read noise stream (same seed -> same noise sequence); the
        fixed per-taxel gain pattern is a property of the sensor and stays.
        """
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None   # time, xpos, xmat
        self._slip = np.zeros(len(self.pads))
        self._rng = np.random.default_rng([self.seed if seed is None else int(seed), 1])

    # -- per-pad pieces ----------------------------------------------------------------------

    def native(self, data: mujoco.MjData, pad_index: int) -> np.ndarray:
        """Raw native block of one pad -> ``[3, H, W]``: depth (m), then the two speed channels.

        ``sensordata`` holds ``3 * W * H`` values, channel-major: penetration depth (m, >= 0), then
        two unsigned speed channels; taxel index ``ix * H + iy``.
        Only the depth channel is used: in MuJoCo 4.0.1 the two speed channels are the
        relative velocity projected on the *world* x and y axes (the plate's tangents are
        not rotated by the skin's pose), unsigned -- not the pad-frame sliding speed.
        """
        gw, gh = self.grid
        adr = self.pads[pad_index].sensor_adr
        raw = data.sensordata[adr:adr + 3 * gw * gh]
        return raw.reshape(3, gw, gh).transpose(0, 2, 1)

    def sliding_displacement(self, model: mujoco.MjModel, data: mujoco.MjData, pad_index: int,
                             body: int, x: np.ndarray, y: np.ndarray,
                             dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Displacement (m) of ``body`` relative to the pad over the last ``dt``, pad frame.

        For pad-frame face points ``(x, y)`` (m, any shape): the object's material point now
        at ``(x, y)`` minus where that point was in the pad frame at the previous read
        (rigid-body poses of both bodies; the map is affine in ``(x, y)``).  Without a
        previous read: the relative velocity at ``(x, y)`` times ``dt``.
        """
        pad = self.pads[pad_index]
        rot = data.site_xmat[pad.face_site].reshape(3, 3)                     # pad axes (columns)
        centre = data.site_xpos[pad.face_site]
        if self._prev is not None:
            _, xpos0, xmat0 = self._prev
            ro, ro0 = data.xmat[body].reshape(3, 3), xmat0[body].reshape(3, 3)
            b = int(model.site_bodyid[pad.face_site])                          # pad's body
            rb, rb0 = data.xmat[b].reshape(3, 3), xmat0[b].reshape(3, 3)
            rot0 = rb0 @ rb.T @ rot                                             # face pose before
            centre0 = xpos0[b] + rb0 @ (rb.T @ (centre - data.xpos[b]))
            move = ro0 @ ro.T                                                   # object rotation since
            amat = rot0.T @ move @ rot                                          # pad-now -> pad-before
            bvec = rot0.T @ (xpos0[body] - centre0 + move @ (centre - data.xpos[body]))
            dx = x - (amat[0, 0] * x + amat[0, 1] * y + bvec[0])
            dy = y - (amat[1, 0] * x + amat[1, 1] * y + bvec[1])
            return dx, dy
        # first read: v_rel(p) = v_obj(p) - v_pad(p), affine in (x, y) on the face
        def vel(bid: int) -> tuple[np.ndarray, np.ndarray]:
            cv = data.cvel[bid]
            com = data.subtree_com[model.body_rootid[bid]]
            return cv[3:] + np.cross(cv[:3], centre - com), cv[:3]
        (v_o, w_o), (v_p, w_p) = vel(body), vel(pad.weld_body)
        k = rot.T @ (v_o - v_p)                                                 # at the face centre
        wz = float((rot.T @ (w_o - w_p))[2])
        return (k[0] - wz * y) * dt, (k[1] + wz * x) * dt

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard-normal samples: a random contiguous slice of a seeded bank (fast)."""
        n = int(np.prod(shape))
        start = int(self._rng.integers(0, self._bank.size - n + 1))
        return self._bank[start:start + n].reshape(shape)

    def _blur(self, field: np.ndarray) -> np.ndarray:
        if self._blur_px < 0.3:
            return field
        return cv2.GaussianBlur(field, (0, 0), self._blur_px, borderType=cv2.BORDER_CONSTANT)

    def _window(self, mask: np.ndarray) -> tuple[slice, slice]:
        """Rows/columns around the contact that the gel blur can reach (all else stays 0)."""
        gw, gh = self.grid
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        m = self._margin
        return (slice(max(rows[0] - m, 0), min(rows[-1] + m + 1, gh)),
                slice(max(cols[0] - m, 0), min(cols[-1] + m + 1, gw)))

    def _read_pad(self, model, data, f: int, dt: float, fields: np.ndarray) -> np.ndarray:
        """Fill ``fields`` [8, H, W] (zeros on entry) for pad ``f``; return its state [11]."""
        gw, gh = self.grid
        pad = self.pads[f]
        state = np.zeros(schema.N_CONTACT_STATE, dtype=np.float32)
        state[7:9] = np.nan
        pw = pad_contact_wrench(model, data, pad.pad_geom, pad.face_site)
        depth = self.native(data, f)[0]                                       # [H, W] m
        mask = depth > self.depth_threshold                                   # [H, W] taxels in contact
        any_depth = bool(mask.any())
        if pw.wrench[2] <= MIN_FORCE and not any_depth:
            self._slip[f] = 0.0
            return state
        if not any_depth:
            # point-like contact between taxel centres: the taxel under the CoP registers it
            ix = int(np.clip((pw.cop[0] + schema.PAD_SIZE[0] / 2) / self._pitch[0], 0, gw - 1))
            iy = int(np.clip((pw.cop[1] + schema.PAD_SIZE[1] / 2) / self._pitch[1], 0, gh - 1))
            mask = np.zeros_like(mask)
            mask[iy, ix] = True
        win = self._window(mask)
        d_w = depth[win].astype(np.float32)                                   # [h, w] m
        m_w = mask[win]
        weights = np.where(m_w, d_w, 0.0).astype(np.float32) if any_depth else m_w.astype(np.float32)
        weights /= weights.sum()
        n_on = int(np.count_nonzero(m_w))
        f3 = pw.wrench[:3].astype(np.float32)
        # force_x/y/z (N per taxel), the "uncalibrated" field: the calibrated resultant shared in
        # proportion to depth (Hertz-like: pressure ~ indentation), times the fixed per-taxel gain
        # 1 + bias N(0, 1) and per-read noise 1 + noise_std N(0, 1); its sum matches the resultant
        # to within that band, while the resultant (contact state) carries no noise
        true_force = f3[:, None, None] * weights                              # [3, h, w] N
        measured = true_force * self.gain[f][(slice(None),) + win]            # 0 off the contact
        if self.noise_std > 0:
            measured *= 1.0 + self.noise_std * self._noise(true_force.shape)
        np.maximum(measured[2], 0.0, out=measured[2])
        # deform_x/y (mm): elastic shear of the gel layer (h / G) under the traction the object puts
        # on it (-f_t / taxel area: the gel is dragged opposite to the pad's friction force on the
        # object), plus a radial bulge away from the indentation (-bulge * h * grad(depth)), both
        # spread by a Gaussian of gel_blur_mm (the layer distributes load); depth in mm
        depth_mm = d_w * 1e3
        gx = cv2.Sobel(depth_mm, cv2.CV_32F, 1, 0, ksize=1, borderType=cv2.BORDER_REPLICATE)
        gy = cv2.Sobel(depth_mm, cv2.CV_32F, 0, 1, ksize=1, borderType=cv2.BORDER_REPLICATE)
        k_t = -self._compliance_mm / self._taxel_area
        k_bx = -self._bulge_mm / (2e3 * self._pitch[0])
        k_by = -self._bulge_mm / (2e3 * self._pitch[1])
        fields[(0,) + win] = self._blur(k_t * true_force[0] + k_bx * gx)
        fields[(1,) + win] = self._blur(k_t * true_force[1] + k_by * gy)
        fields[(2,) + win] = depth_mm
        fields[(slice(5, 8),) + win] = measured
        # shear_x/y (mm): the object's sliding displacement over the contact since the previous
        # read, from the rigid-body poses of object and pad -- a displacement, not a velocity: in
        # MuJoCo's soft contact a sliding contact chatters, its instantaneous velocity swinging
        # several-fold from one 2 ms step to the next
        v_slip = 0.0
        body = max(pw.bodies, key=pw.bodies.get) if pw.bodies else None
        if body is not None and dt > 0:
            dx, dy = self.sliding_displacement(model, data, f, body, self.taxel_x[win],
                                               self.taxel_y[win], dt)         # [h, w] m
            dx = np.where(m_w, dx, 0.0)
            dy = np.where(m_w, dy, 0.0)
            fields[(3,) + win] = dx * 1e3
            fields[(4,) + win] = dy * 1e3
            v_slip = float(np.sum(weights * np.hypot(dx, dy))) / dt
        # slip in [0, 1] from the depth-weighted mean sliding speed (scale 5 mm/s: a static hold
        # creeps ~0.05 mm/s, i.e. ~0.01), peak-held so a burst stays visible a few ticks; 0 (and
        # the state cleared) without contact
        s_inst = 1.0 - np.exp(-v_slip / self.slip_speed_scale)
        self._slip[f] = max(s_inst, self.slip_decay * self._slip[f])
        # contact state: wrench (pad frame, about the face centre), area (m^2), CoP (m, NaN
        # without contact), slip, fraction of taxels in contact
        state[0:6] = pw.wrench
        state[6] = n_on * self._taxel_area
        state[7:9] = pw.cop
        state[9] = self._slip[f]
        state[10] = n_on / (gw * gh)
        return state

    def read(self, model: mujoco.MjModel, data: mujoco.MjData,
             render_gel: bool = False) -> TactileReading:
        """Read both pads from the current ``sensordata`` and contacts (evaluate sensors first)."""
        gw, gh = self.grid
        nf = len(self.pads)
        now = float(data.time)
        dt = self.tick_dt if self._prev is None else max(now - self._prev[0], 0.0)
        fields = np.zeros((nf, schema.N_MECH, gh, gw), dtype=np.float32)
        state = np.zeros((nf, schema.N_CONTACT_STATE), dtype=np.float32)
        for f in range(nf):
            state[f] = self._read_pad(model, data, f, dt, fields[f])
        self._prev = (now, data.xpos.copy(), data.xmat.copy())
        gel = self.render_gel(fields) if render_gel else None
        return TactileReading(fields, state, gel, now)

    def render_gel(self, fields: np.ndarray) -> np.ndarray:
        """Gel images ``[2, H, W, 3]`` uint8 of a reading's ``fields`` (what ``read(render_gel=True)``
        gives; the env calls it later, only when an observation needs the images)."""
        return np.stack([self._gel.render(fields[f, 2], fields[f, 0:2]) for f in range(fields.shape[0])])
