"""Tasks: hidden per-seed physics, start poses and outcome scoring.

Each seed draws physics that the scene image does not show: object mass, friction,
contact compliance (MuJoCo ``solref`` time constant of the object's contacts: a larger
value is a softer object that sinks further into the pads) and the force at which the
object is crushed (waffles, carton) or cracks (egg).  The crush force is drawn as a
multiple (``crush_ratio``) of the pinch force the object needs not to slip,
``m g / (2 mu)``: every seed has a feasible force window, but where that window lies
varies several-fold from seed to seed.  The right grip therefore depends on touch: too
little force and the object slips out during the lift, too much and it is damaged.

Under ``SimConfig.physics="touch"`` (issue 16) a seed's physics comes from the task's
:class:`~hapticwam.data.tasks.TouchRanges` instead: a minimum grip spread log-uniformly over
several-fold, a crush window of about twice it, and stiffness and friction that move with it, so
that a grip chosen from the image alone fits only a slice of the seeds while the fingertips feel
which slice (indentation per newton).  The start pose of a seed is the same under both.

Outcome levels (paper, Evaluation Protocol): 0 no held grasp, 1 held, 2 lifted,
3 placed.  A damaged object never counts as placed (its level is capped at 2).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from hapticwam.data.tasks import HIDDEN_KEYS, PHYSICS, get_task
from hapticwam.sim.scene import START_CENTER, Scene
from hapticwam.sim.fingertip import FACE_COS

# hidden physics ranges per task (uniform in [lo, hi]), damage mode and object: its TaskSpec
START_JITTER = 0.03     # m, uniform in x and y
START_YAW = 0.35        # rad, uniform in [-START_YAW, START_YAW]
CONTACT_N = 0.5         # normal force for "a pad touches the object"
TOUCH_COUPLING_SD = 0.1   # sd of the per-quantity noise on the touch variant's latent (in units of u)
LIFT_M = 0.03           # object rise for "lifted"
HOLD_S = 0.25           # both pads in contact this long for "held"
G = 9.81


@dataclass(frozen=True)
class HiddenPhysics:
    mass: float
    friction: float
    softness: float
    crush_n: float

    @property
    def min_grip_n(self) -> float:
        """Static pinch force needed to hold the object against gravity with two pads."""
        return self.mass * G / (2.0 * self.friction)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["min_grip_n"] = self.min_grip_n
        return d


@dataclass(frozen=True)
class StartPose:
    x: float
    y: float
    yaw: float


def sample_task(task: str, seed: int, physics: str = "uniform") -> tuple[HiddenPhysics, StartPose]:
    """Hidden physics and start pose for ``seed`` (deterministic); ``physics`` is one of
    :data:`~hapticwam.data.tasks.PHYSICS` (``SimConfig.physics``).  The start pose does not depend on it."""
    spec = get_task(task)
    if physics not in PHYSICS:
        raise ValueError(f"physics: expected one of {PHYSICS}, got {physics!r}")
    rng = np.random.default_rng([spec.seed_key, int(seed), 7919])
    d = {k: float(rng.uniform(*spec.hidden_ranges[k])) for k in HIDDEN_KEYS}
    ratio = d.pop("crush_ratio")
    hp = HiddenPhysics(**d, crush_n=d["mass"] * G / (2.0 * d["friction"]) * ratio)
    xy = START_CENTER + rng.uniform(-START_JITTER, START_JITTER, size=2)
    pose = StartPose(float(xy[0]), float(xy[1]), float(rng.uniform(-START_YAW, START_YAW)))
    if physics == "touch":
        hp = sample_touch_physics(task, seed)
    return hp, pose


def sample_touch_physics(task: str, seed: int) -> HiddenPhysics:
    """The hidden physics of ``seed`` under the task's :class:`~hapticwam.data.tasks.TouchRanges`
    (a ``ValueError`` naming the task when it has none)."""
    spec = get_task(task)
    tr = spec.touch
    if tr is None:
        raise ValueError(f"task {task!r} has no touch physics (TaskSpec.touch is None); use physics='uniform'")
    rng = np.random.default_rng([spec.seed_key, int(seed), 7919, 16])
    u = float(rng.uniform())
    v_mu, v_soft = np.clip(u + rng.normal(0.0, TOUCH_COUPLING_SD, size=2), 0.0, 1.0)

    def geo(lo_hi, x):     # log-interpolate: lo at x = 0, hi at x = 1
        lo, hi = lo_hi
        return float(lo * (hi / lo) ** x)

    grip = geo(tr.grip, u)
    friction = geo(tr.friction[::-1], v_mu)          # the firm-grip end is slippery
    softness = geo(tr.softness[::-1], v_soft)        # ... and stiff
    ratio = float(rng.uniform(*tr.crush_ratio))
    return HiddenPhysics(mass=2.0 * friction * grip / G, friction=friction, softness=softness,
                         crush_n=grip * ratio)


def apply_hidden_physics(scene: Scene, hp: HiddenPhysics) -> None:
    """Write ``hp`` into the compiled model in place (mass, inertia, friction, compliance)."""
    m = scene.model
    b, g = scene.object_body, scene.object_geom
    if not hasattr(scene, "_nominal"):
        scene._nominal = (float(m.body_mass[b]), m.body_inertia[b].copy())
    mass0, inertia0 = scene._nominal
    m.body_mass[b] = hp.mass
    m.body_inertia[b] = inertia0 * (hp.mass / mass0)
    o = get_task(scene.task).object
    m.geom_friction[g] = [hp.friction, 0.005, o.rolling]
    m.geom_solref[g] = [hp.softness, 1.0]
    m.geom_rgba[g] = o.rgba   # undo a previous episode's damage tint


def place_object(scene: Scene, data: mujoco.MjData, pose: StartPose) -> None:
    z = get_task(scene.task).object.size[2] + 0.0005
    adr = scene.object_qpos
    data.qpos[adr:adr + 3] = [pose.x, pose.y, z]
    data.qpos[adr + 3:adr + 7] = [np.cos(pose.yaw / 2), 0.0, 0.0, np.sin(pose.yaw / 2)]
    data.qvel[scene.object_dof:scene.object_dof + 6] = 0.0


def pad_object_forces(scene: Scene, data: mujoco.MjData, face_only: bool = True) -> np.ndarray:
    """Normal force (N) between each pad and the object, (2,), from ``mj_contactForce``.

    ``face_only`` (default): only contacts on a pad's sensing face count
    (:func:`hapticwam.sim.fingertip.on_sensing_face`, the rule of the tactile sensor).  A fingertip
    end or the back of a pad pushed into the object is not a grip: counted, two fingertips
    pressed into a box read 130-320 N and scored it "held".  ``face_only=False`` counts every
    pad-object contact (is the object touched / free at all).
    """
    face, every = pad_object_contact_forces(scene, data)
    return face if face_only else every


def pad_object_contact_forces(scene: Scene, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """``(face, every)``: :func:`pad_object_forces` with and without ``face_only``, in one pass."""
    f0, f1, e0, e1 = _pad_object_forces(scene, data)
    return np.array([f0, f1]), np.array([e0, e1])


def _pad_object_forces(scene: Scene, data: mujoco.MjData) -> tuple[float, float, float, float]:
    """:func:`pad_object_contact_forces` as four floats (face left, face right, every left, every
    right), on plain Python numbers: the task monitor calls it on every 125 Hz tick, for a handful of
    contacts, where each NumPy call costs more than the arithmetic.  The sensing-face rule is
    :func:`hapticwam.sim.fingertip.on_sensing_face`'s: the contact normal, oriented out of the pad,
    within ``FACE_CONE_DEG`` of the pad's face normal."""
    n = data.ncon
    if n == 0:
        return 0.0, 0.0, 0.0, 0.0
    con = data.contact
    og = scene.object_geom
    geoms = con.geom.tolist()
    hits = [i for i, (g1, g2) in enumerate(geoms) if g1 == og or g2 == og]
    if not hits:
        return 0.0, 0.0, 0.0, 0.0
    normals = con.frame[hits, :3].tolist()
    out = [0.0, 0.0, 0.0, 0.0]
    f6 = np.zeros(6)
    for k in range(2):
        pad = int(scene.pad_geoms[k])
        xmat = data.site_xmat[scene.pad_sites[k]]
        zx, zy, zz = float(xmat[2]), float(xmat[5]), float(xmat[8])          # face normal: pad +z
        for i, (nx, ny, nz) in zip(hits, normals):
            g1, g2 = geoms[i]
            if g1 != pad and g2 != pad:
                continue
            # the contact normal points from geom1 to geom2: out of the pad when the pad is geom1
            c = nx * zx + ny * zy + nz * zz
            on_face = (c if g1 == pad else -c) >= FACE_COS
            mujoco.mj_contactForce(scene.model, data, i, f6)
            fn = float(f6[0])
            out[2 + k] += fn
            if on_face:
                out[k] += fn
    return out[0], out[1], out[2], out[3]


@dataclass
class Outcome:
    level: int = 0
    success: bool = False
    pinch_peak_n: float = 0.0
    grasp_label: str = "clean"
    damaged: bool = False
    cracked: bool = False
    touched: bool = False
    held_s: float = 0.0
    lifted: bool = False
    placed: bool = False
    damage_time: float = float("nan")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["damage_time"] = None if not np.isfinite(self.damage_time) else float(self.damage_time)
        return d


@dataclass
class TaskMonitor:
    """Tracks contact, lift and damage during an episode and scores its outcome."""
    scene: Scene
    hidden: HiddenPhysics
    z0: float = 0.0
    out: Outcome = field(default_factory=Outcome)

    def reset(self, data: mujoco.MjData) -> None:
        self.z0 = float(data.xpos[self.scene.object_body][2])
        self.out = Outcome()
        self.gripping = False

    def tick(self, data: mujoco.MjData, t: float, dt: float) -> np.ndarray:
        """Controller-rate update; returns the privileged per-pad normal forces (2,)."""
        f0, f1, e0, e1 = _pad_object_forces(self.scene, data)
        o = self.out
        if max(e0, e1) > CONTACT_N:
            o.touched = True
        both = min(f0, f1) > CONTACT_N
        self.gripping = both
        o.held_s = o.held_s + dt if both else 0.0 if not o.lifted else o.held_s
        # crushing needs a squeeze between both pads (a pinch, mean of the two normal forces)
        pinch = (f0 + f1) / 2 if both else 0.0
        if pinch > self.hidden.crush_n and not o.damaged:
            o.damaged, o.damage_time = True, t
            o.cracked = get_task(self.scene.task).damage == "crack"
            # a damaged object shows it: darker (crushed) or with a crack-grey tint
            self.scene.model.geom_rgba[self.scene.object_geom, :3] *= np.array([0.55, 0.45, 0.45])
        z = float(data.xpos[self.scene.object_body][2])
        if both and o.held_s >= HOLD_S and z - self.z0 > LIFT_M:
            o.lifted = True
        return np.array([f0, f1])

    def tactile_tick(self, state: np.ndarray) -> None:
        """Sensor-based pinch peak: mean over fingers of the resultant force norm (N), counted
        only while both fingertips measure a normal force above ``CONTACT_N`` -- a pinch needs
        two fingers; one pad's face pressed onto the table or the bin is not a pinch of the
        object (the sensor reads face contacts only, so fingertip ends pushed into a box read
        nothing at all), and only while the object is between the pads (both sensing faces touch
        it, privileged): two pads closed on each other read a squeeze of tens of newtons."""
        state = np.nan_to_num(np.asarray(state, dtype=np.float64))
        if state[:, 2].min() <= CONTACT_N or not self.gripping:
            return
        pinch = float(np.linalg.norm(state[:, :3], axis=1).mean())
        self.out.pinch_peak_n = max(self.out.pinch_peak_n, pinch)

    def finish(self, data: mujoco.MjData) -> Outcome:
        s, o = self.scene, self.out
        pos = data.xpos[s.object_body]
        vel = np.linalg.norm(data.qvel[s.object_dof:s.object_dof + 3])
        tgt = s.target
        inside = bool(np.all(np.abs(pos[:2] - tgt["center"]) < tgt["half"] - 0.005))
        low = bool(pos[2] < tgt["wall_top"] + get_task(s.task).object.size[2] + 0.01)
        free = bool(pad_object_forces(s, data, face_only=False).max() < CONTACT_N)
        o.placed = inside and low and free and vel < 0.05
        held = o.held_s >= HOLD_S or o.lifted
        level = 3 if (o.placed and (o.lifted or held)) else 2 if o.lifted else 1 if held else 0
        if o.damaged:
            level = min(level, 2)
        o.level = int(level)
        o.success = o.level == 3
        if o.damaged:
            o.grasp_label = "over_grasp"
        elif o.touched and not o.lifted:
            o.grasp_label = "under_grasp"
        else:
            o.grasp_label = "clean"
        return o
