"""The DM-Tac W2L-like fingertip on the MuJoCo side: the pad with MuJoCo's native ``tactile``
sensor (:func:`add_tactile_pad`), its 8 Hz evaluation (:class:`TactileClock`) and the calibrated
contact resultant of the sensing face (:func:`pad_contact_wrench`).  :mod:`hapticwam.sim.tactile`
turns these into the schema's per-finger readings.  Native-sensor facts (MuJoCo 4.0.1) are checked
by ``tests/sim/test_tactile.py``.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hapticwam.data import schema

SKIN_GROUP = 5            # hidden geom group of the skin meshes (never render it)
_SKIN_SCALE_Z = 1e-3      # plate mesh z scale; the taxels sit at z = -_SKIN_SCALE_Z of the skin geom
MIN_FORCE = 1e-9          # N; below this a pad counts as out of contact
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

    Native sensor (MJCF ``<tactile mesh=".." geom=".."/>``): ``make_plate([W, H])`` puts one taxel
    at each cell centre of a 2 x 2 plate at mesh ``z = -1``, so with ``scale = (a, b, sz)`` the
    taxels lie at ``z = -sz`` of the skin geom.  It scans the contacts of every geom on the skin's
    (weld) body and queries the other geom's SDF at each taxel: boxes, ellipsoids, cylinders work;
    a mesh object needs ``spec.mesh(name).needsdf = True``.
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
    """Switch every sensor off for ordinary physics steps (``mjDSBL_SENSOR``): the tactile stage is
    then computed only on a tactile tick (:func:`evaluate_sensors`, :class:`TactileClock`), right
    after ``mj_step``, from the same contacts, poses and velocities the step used."""
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


def evaluate_sensors(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Compute the velocity-stage sensors (the tactile ones) now; call right after ``mj_step``.

    Clears ``mjDSBL_SENSOR``, runs ``mj_sensorVel`` (the stage that computes the native
    tactile sensor: ``sensor_needstage == mjSTAGE_VEL``) on the contacts, poses and velocities
    of the step just taken, then restores the flag as it was.  The tactile values equal those an always-on sensor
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
    """Calibrated contact resultant of one pad (:func:`pad_contact_wrench`): the force and torque
    the pad applies to the touching object(s), pad frame, so a squeeze gives ``fz > 0`` and a held
    object's weight shows as a tangential force opposing gravity; exact, no noise."""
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
    cop = (fn @ (r_w @ rot[:, :2])) / fn_sum if fn_sum > MIN_FORCE else nan_cop
    others = np.where(pad_first, geoms[hits, 1], geoms[hits, 0])
    bodies: dict[int, float] = {}
    for b, f in zip(model.geom_bodyid[others], fn):
        bodies[int(b)] = bodies.get(int(b), 0.0) + float(f)
    return PadWrench(np.concatenate([force, torque]), cop, bodies)
