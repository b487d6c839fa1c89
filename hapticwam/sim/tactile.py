"""DM-Tac W2L-like optical-tactile fingertip built on MuJoCo's native ``tactile`` sensor.

Two parts:

* :func:`add_tactile_pad` puts one fingertip on a body of an ``MjSpec`` (colliding pad box,
  face site, hidden non-colliding skin mesh, native tactile sensor);
* :class:`TactileSensor` turns the native readings plus ``mj_contactForce`` into the
  schema's per-finger outputs: 8 mechanical fields ``[2, 8, H, W]``, the 11-d contact
  state ``[2, 11]`` and optionally gel images ``[2, H, W, 3]``.

Evaluation at 8 Hz uses the ``mjDSBL_SENSOR`` trick (:func:`disable_sensors`,
:func:`evaluate_sensors`, :class:`TactileClock`): every sensor is switched off for the
physics steps and the tactile stage is computed only on a tactile tick, right after
``mj_step``, from the same contacts, poses and velocities the step used.

Native sensor facts (MuJoCo 4.0.1, checked by ``tests/sim/test_tactile.py``)
-------------------------------------------------------------------------------
* MJCF ``<sensor><tactile name=".." mesh="SKIN_MESH" geom="SKIN_GEOM"/></sensor>``;
  ``MjSpec``: ``spec.add_sensor(type=mjSENS_TACTILE, objtype=mjOBJ_MESH, objname=mesh,
  reftype=mjOBJ_GEOM, refname=geom)``.  The mesh is ``mesh.make_plate([rx, ry])``
  (``builtin="plate"``): ``rx * ry`` vertices at the cell centres of a 2 x 2 square, flat at
  mesh ``z = -1``; with ``scale = (a, b, sz)`` the taxels lie at ``z = -sz`` of the geom.
* Stage: ``sensor_needstage == mjSTAGE_VEL`` -> computed by ``mj_sensorVel``.
* ``sensordata`` holds ``3 * rx * ry`` values, channel-major: penetration depth (m, >= 0),
  then two unsigned speed channels; taxel index ``ix * ry + iy``.  The speed channels are
  the relative velocity projected on the *world* x and y axes (the plate's tangent frame is
  not rotated by the skin geom's pose), so they are not pad-frame sliding speeds unless
  the pad is world-aligned; only the depth channel is used here.
* The sensor scans contacts of any geom on the skin's (weld) body and queries the other
  geom's SDF at every taxel: boxes, ellipsoids, cylinders work; a mesh object needs
  ``spec.mesh(name).needsdf = True``.

Conventions of the outputs (schema units)
-----------------------------------------
Pad frame: x along the 36 mm length, y along the 27 mm width, z the outward face normal
(into the object), origin at the face centre.  Grid ``[H, W]``: row ``h`` at
``y = -13.5 mm + (h + 0.5) * 27 / H``, column ``w`` at ``x = -18 mm + (w + 0.5) * 36 / W``.

* resultant wrench ``fx .. tz``: the force and torque the pad applies to the touching
  object(s), in the pad frame, torque about the face centre (so a squeeze gives fz > 0 and a
  held object's weight shows as a tangential force opposing gravity).  Exact (calibrated):
  it is ``mj_contactForce`` summed over the pad geom's contacts *on the sensing face*
  (outward contact normal within :data:`FACE_CONE_DEG` of pad +z, see
  :func:`pad_contact_wrench`); contacts on the back, the sides or the fingertip end of the
  pad box hit the rigid housing and are not sensed.  ``fz >= 0`` always.
* ``depth`` (mm): native penetration depth per taxel; ``mask = depth > depth_threshold``.
* ``force_x, force_y, force_z`` (N per taxel): the resultant force distributed over the
  taxels in proportion to depth (Hertz-like pressure ~ indentation), then multiplied by a
  fixed per-taxel gain ``1 + bias * N(0, 1)`` (seeded) and per-read noise
  ``1 + noise_std * N(0, 1)`` (a random slice of a seeded bank of normal samples, which
  keeps the full grid fast): the "uncalibrated" field.  Its sum matches ``f`` to within
  that noise/bias band, the resultant itself carries no noise.
* ``deform_x, deform_y`` (mm): in-plane gel surface displacement: the elastic shear of a
  gel layer (thickness ``gel_thickness``, shear modulus ``gel_shear_modulus``) under the
  tangential traction the object exerts on it (``-f_t / taxel area``), plus a radial bulge
  away from the indentation (``-bulge_gain * gel_thickness * grad(depth)``), both spread
  by a Gaussian of ``gel_blur_mm`` (the layer distributes load).  The gel is dragged in the
  direction opposite to the pad's friction force on the object.
* ``shear_x, shear_y`` (mm): sliding displacement of the object relative to the pad since
  the previous read, per contact taxel: the object's material point now under the taxel
  versus where it was in the pad frame at the previous read (rigid-body poses of both
  bodies; on the first read after :meth:`TactileSensor.reset`, relative velocity x
  ``tick_dt``).  A displacement, not an instantaneous velocity: in MuJoCo's soft contact
  a sliding contact chatters and the instantaneous velocity swings several-fold from one
  2 ms step to the next.
* ``slip`` in [0, 1]: ``s_inst = 1 - exp(-v / slip_speed_scale)`` with ``v`` the
  depth-weighted mean sliding speed ``|shear| / dt`` over the contact (scale 5 mm/s: a
  static hold creeps ~0.05 mm/s, i.e. ~0.01); stateful peak-hold
  ``s = max(s_inst, slip_decay * s_prev)`` so a slip burst stays visible for a few ticks;
  0 and state cleared whenever the pad has no contact.
* ``area`` (m^2) = taxels in contact x taxel area; ``mask_frac`` = their fraction;
  ``cop_x, cop_y`` (m) = normal-force-weighted mean of the pad's contact points, NaN
  without contact.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from hapticwam.data import schema
from hapticwam.sim.gel import GelRenderer

SKIN_GROUP = 5            # hidden geom group of the skin meshes (never render it)
_SKIN_SCALE_Z = 1e-3      # plate mesh z scale; the taxels sit at z = -_SKIN_SCALE_Z of the skin geom
_MIN_FORCE = 1e-9         # N; below this a pad counts as out of contact
FACE_CONE_DEG = 45.0      # a contact whose outward normal is within this of the face normal
                          # presses on the gel; others hit the back/sides (housing)
FACE_COS = float(np.cos(np.radians(FACE_CONE_DEG)))

# ----------------------------------------------------------------------------- model side


def add_tactile_pad(spec: mujoco.MjSpec, body: mujoco.MjsBody, name: str, pos, quat,
                    grid: tuple[int, int] = (48, 36), thickness: float = 0.004,
                    friction=(1.0, 0.02, 0.001), *, condim: int = 4,
                    solref=(0.004, 1.0), priority: int = 0,
                    rgba=(0.15, 0.15, 0.17, 1.0)) -> None:
    """Add one tactile fingertip to ``body``.

    ``pos`` (body frame, m) is the centre of the contact face and ``quat`` (w, x, y, z) the
    pad frame: x along the 36 mm length, y along the 27 mm width, z the outward face normal
    pointing into the grasped object.  Adds, all named from ``name``:

    * geom ``<name>_pad``: colliding box, face 36 x 27 mm at ``pos``, ``thickness`` deep
      behind it (along -z), ``condim``, ``solref`` (default ``0.004 1``), ``friction``;
      ``priority`` > 0 makes the pad's contact parameters override the object's;
    * site ``<name>_face`` at the face centre with the pad frame;
    * mesh ``<name>_skin`` (builtin plate, ``grid = (W, H)`` taxels) and geom ``<name>_skin``
      using it: non-colliding, massless, geom group 5, taxels exactly on the face;
    * sensor ``<name>_tactile``: the native tactile sensor on that skin.
    """
    gw, gh = int(grid[0]), int(grid[1])
    if gw < 2 or gh < 2:
        raise ValueError(f"add_tactile_pad({name!r}): grid must be (W, H) >= (2, 2), got {grid}")
    if condim not in (3, 4, 6):
        raise ValueError(f"add_tactile_pad({name!r}): condim must be 3, 4 or 6, got {condim}")
    if thickness <= 0:
        raise ValueError(f"add_tactile_pad({name!r}): thickness must be > 0, got {thickness}")
    pos = np.asarray(pos, dtype=float)
    quat = np.asarray(quat, dtype=float)
    quat = quat / np.linalg.norm(quat)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    normal = rot.reshape(3, 3)[:, 2]                                  # pad z in the body frame
    half_x, half_y = schema.PAD_SIZE[0] / 2, schema.PAD_SIZE[1] / 2

    body.add_geom(name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[half_x, half_y, thickness / 2], pos=pos - normal * thickness / 2,
                  quat=quat, condim=condim, friction=list(friction), solref=list(solref),
                  priority=priority, rgba=list(rgba))
    body.add_site(name=f"{name}_face", pos=pos, quat=quat, size=[0.002, 0.002, 0.002],
                  group=SKIN_GROUP)
    mesh = spec.add_mesh(name=f"{name}_skin")
    mesh.make_plate([gw, gh])
    mesh.scale = [half_x, half_y, _SKIN_SCALE_Z]
    body.add_geom(name=f"{name}_skin", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_skin",
                  pos=pos + normal * _SKIN_SCALE_Z, quat=quat, contype=0, conaffinity=0,
                  group=SKIN_GROUP, density=0.0, rgba=[0.9, 0.4, 0.1, 0.5])
    spec.add_sensor(name=f"{name}_tactile", type=mujoco.mjtSensor.mjSENS_TACTILE,
                    objtype=mujoco.mjtObj.mjOBJ_MESH, objname=f"{name}_skin",
                    reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=f"{name}_skin")


# ----------------------------------------------------------------------------- 8 Hz evaluation


def disable_sensors(model: mujoco.MjModel) -> None:
    """Switch every sensor off for ordinary physics steps (``mjDSBL_SENSOR``)."""
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


def evaluate_sensors(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Compute the velocity-stage sensors (the tactile ones) now; call right after ``mj_step``.

    Clears ``mjDSBL_SENSOR``, runs ``mj_sensorVel`` (the stage that computes the native
    tactile sensor: ``sensor_needstage == mjSTAGE_VEL``) on the contacts, poses and velocities of the step just taken, then
    restores the flag as it was.  The tactile values equal those an always-on sensor
    would have produced in that step.  Other velocity-stage sensors are computed too but
    read ``qvel`` after integration; position/acceleration-stage sensors are untouched.
    """
    flag = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    was_disabled = model.opt.disableflags & flag
    model.opt.disableflags &= ~flag
    try:
        mujoco.mj_sensorVel(model, data)
    finally:
        model.opt.disableflags |= was_disabled


class TactileClock:
    """Decides which physics steps are tactile ticks (``rate_hz``, default 8 Hz).

    ``due(time)`` is True once per period, at the first step whose time reaches the next
    tick (ticks at ``t0 + k / rate_hz``); :meth:`step` wraps ``mj_step`` and evaluates the
    sensors on a tick.
    """

    def __init__(self, rate_hz: float = schema.RATES["tactile"], t0: float = 0.0):
        if rate_hz <= 0:
            raise ValueError(f"TactileClock.rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.reset(t0)

    def reset(self, t0: float = 0.0) -> None:
        self._k = 0
        self._t0 = float(t0)

    @property
    def next_tick(self) -> float:
        return self._t0 + self._k * self.period

    def due(self, time: float) -> bool:
        if time + 1e-9 >= self.next_tick:
            # skip ticks that a long gap jumped over; one reading per call at most
            self._k = int(np.floor((time + 1e-9 - self._t0) / self.period)) + 1
            return True
        return False

    def step(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """``mj_step``; on a tactile tick also :func:`evaluate_sensors`.  Returns whether it ticked."""
        mujoco.mj_step(model, data)
        if self.due(data.time):
            evaluate_sensors(model, data)
            return True
        return False


# ----------------------------------------------------------------------------- contact wrench


@dataclass
class PadWrench:
    """Calibrated contact resultant of one pad, pad frame (see module docstring)."""
    wrench: np.ndarray        # [6] fx, fy, fz (N), tx, ty, tz (N m) about the face centre
    cop: np.ndarray           # [2] m, NaN without contact
    bodies: dict              # body id -> normal force (N) it receives from the pad


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of [n, 3] arrays (cheaper than np.cross for small n)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def on_sensing_face(data: mujoco.MjData, contacts: np.ndarray, pad_geom: int, face_site: int,
                    face_cos: float = FACE_COS) -> np.ndarray:
    """``(n,)`` bool: which of the contacts ``contacts`` (indices into ``data.contact``, each
    involving geom ``pad_geom``) lie on the pad's sensing face -- the contact normal, oriented
    out of the pad, within ``arccos(face_cos)`` of the face normal (pad +z of ``face_site``)."""
    contacts = np.asarray(contacts, dtype=np.int64)
    # the contact normal points from geom1 to geom2: out of the pad when the pad is geom1
    sign = np.where(data.contact.geom[contacts, 0] == pad_geom, 1.0, -1.0)
    normals = data.contact.frame[contacts, :3]                           # (n, 3) world
    return sign * (normals @ data.site_xmat[face_site].reshape(3, 3)[:, 2]) >= face_cos


def pad_contact_wrench(model: mujoco.MjModel, data: mujoco.MjData, pad_geom: int,
                       face_site: int, face_cos: float = FACE_COS) -> PadWrench:
    """Sum ``mj_contactForce`` over the *sensing-face* contacts of geom ``pad_geom``, pad frame.

    The pad geom is a box, but only its outer face carries the gel.  A contact counts when
    its normal, oriented out of the pad (towards the object), makes an angle of at most
    ``arccos(face_cos)`` (default :data:`FACE_CONE_DEG`) with the face normal (pad +z):
    then the object pushes the pad along -z, i.e. compresses the gel.  Contacts on the
    back (outward normal ~ -z: the object pushes the finger towards its face, through the
    rigid backing) and on the four sides / the fingertip end (normal ~ in the face plane,
    e.g. the tip pushed into a box or the table) load the rigid housing, not the gel, and
    are left out of the whole reading: force, torque, CoP and touching bodies.  Counting
    them made ``fz`` negative (back) or gave it a spurious sign from the tilt and friction
    of a tip contact.  With the cone at 45 deg a counted contact's own z force
    ``f_n cos(a) + f_t . z`` is >= 0 for friction coefficients up to 1; the summed ``fz`` is
    clamped at 0 on top of that (solver noise), so the normal force is never negative.
    """
    nan_cop = np.full(2, np.nan)
    if not data.ncon:
        return PadWrench(np.zeros(6), nan_cop, {})
    con = data.contact
    geoms = con.geom                                                     # [ncon, 2]
    hits = np.flatnonzero(((geoms[:, 0] == pad_geom) | (geoms[:, 1] == pad_geom))
                          & (con.efc_address >= 0))                      # constrained contacts only
    if hits.size == 0:
        return PadWrench(np.zeros(6), nan_cop, {})
    hits = hits[on_sensing_face(data, hits, pad_geom, face_site, face_cos)]
    if hits.size == 0:
        return PadWrench(np.zeros(6), nan_cop, {})
    res = np.zeros((hits.size, 6))
    for j, i in enumerate(hits):
        mujoco.mj_contactForce(model, data, int(i), res[j])
    frames = con.frame[hits].reshape(-1, 3, 3)                           # rows: normal, t1, t2
    # the contact-frame force acts on geom2; the pad's force on the object:
    pad_first = geoms[hits, 0] == pad_geom
    sign = np.where(pad_first, 1.0, -1.0)[:, None]
    f_w = sign * np.einsum("nji,nj->ni", frames, res[:, :3])             # [n, 3] world
    t_w = sign * np.einsum("nji,nj->ni", frames, res[:, 3:])
    t_w[con.dim[hits] <= 3] = 0.0
    rot = data.site_xmat[face_site].reshape(3, 3)                        # columns: pad axes
    r_w = con.pos[hits] - data.site_xpos[face_site]                      # [n, 3]
    f_p = f_w @ rot                                                      # [n, 3] pad frame
    force = f_p.sum(axis=0)
    force[2] = max(force[2], 0.0)
    torque = (_cross(r_w, f_w) + t_w).sum(axis=0) @ rot
    fn = np.maximum(f_p[:, 2], 0.0)
    fn_sum = float(fn.sum())
    cop = (fn @ (r_w @ rot[:, :2])) / fn_sum if fn_sum > _MIN_FORCE else nan_cop
    others = np.where(pad_first, geoms[hits, 1], geoms[hits, 0])
    bodies: dict[int, float] = {}
    for b, f in zip(model.geom_bodyid[others], fn):
        bodies[int(b)] = bodies.get(int(b), 0.0) + float(f)
    return PadWrench(np.concatenate([force, torque]), cop, bodies)


# ----------------------------------------------------------------------------- the sensor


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
    """Reads both fingertips from a model built with :func:`add_tactile_pad`.

    ``grid`` is ``(W, H)`` and must match the pads' skins.  ``noise_std`` and ``bias`` are
    the per-taxel force-field noise and fixed gain error (relative); ``seed`` seeds both.
    The sensor keeps the previous read (time, body poses, slip score): call :meth:`reset` at
    episode start.  Read right after :func:`evaluate_sensors` (or an always-on step).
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
        mask = depth > self.depth_threshold                                   # [H, W]
        any_depth = bool(mask.any())
        if pw.wrench[2] <= _MIN_FORCE and not any_depth:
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
        # distributed force: calibrated resultant shared in proportion to depth, then
        # per-taxel gain error and per-read noise (the uncalibrated field)
        true_force = f3[:, None, None] * weights                              # [3, h, w] N
        measured = true_force * self.gain[f][(slice(None),) + win]            # 0 off the contact
        if self.noise_std > 0:
            measured *= 1.0 + self.noise_std * self._noise(true_force.shape)
        np.maximum(measured[2], 0.0, out=measured[2])
        # deformation: elastic shear under the traction the object puts on the gel, plus a
        # radial bulge away from the indentation, spread by the gel layer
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
        # sliding since the previous read, from the rigid-body motion of the touching object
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
        s_inst = 1.0 - np.exp(-v_slip / self.slip_speed_scale)
        self._slip[f] = max(s_inst, self.slip_decay * self._slip[f])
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
