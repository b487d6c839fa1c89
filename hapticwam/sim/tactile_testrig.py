"""A two-finger squeeze rig for checking the tactile pads in isolation.

World z up, gravity on.  Two fingers on slide joints along world y face each other across a
free object centred at ``(0, 0, RIG_HEIGHT)``; each carries a tactile pad (``left``,
``right``) built by :func:`hapticwam.sim.fingertip.add_tactile_pad`.  Each finger is driven by
a position actuator whose target lies past the object and whose ``forcerange`` is
``+-force``: once the pads touch, the actuator saturates and squeezes with exactly
``force`` N.  Physics: 2 ms step, elliptic cones, ``impratio`` 10, condim 4,
``solref 0.004 1`` on pads and object.

Pad frames: both pads have x = world +z (up) and z = their face normal (left: +y,
right: -y), so the left pad's y is world +x and the right pad's y is world -x.  An
``object_offset`` ``(dx, dy)`` in the *left* pad's frame moves the object by
``dx`` along world z and ``dy`` along world x.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hapticwam.sim.fingertip import add_tactile_pad, disable_sensors

RIG_HEIGHT = 0.2            # m, object centre height
OBJECT_HALF_WIDTH = 0.01    # m, half extent of every object along the squeeze axis (world y)
_INITIAL_GAP = 0.0005       # m, gap between each pad face and the object at t = 0
_FINGER_MASS = 0.05         # kg

# pad frame in world axes, as quaternions (w, x, y, z): columns x_p, y_p, z_p
_LEFT_ROT = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])    # x_p=+z, y_p=+x, z_p=+y
_RIGHT_ROT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x_p=+z, y_p=-x, z_p=-y


def _mat2quat(mat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


@dataclass
class SqueezeRig:
    model: mujoco.MjModel
    data: mujoco.MjData
    grid: tuple[int, int]
    force: float
    object_body: int          # body id of the squeezed object
    object_geom: int
    actuators: tuple[int, int]

    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n)

    def object_pos(self) -> np.ndarray:
        return self.data.xpos[self.object_body].copy()


def make_squeeze_rig(grid: tuple[int, int] = (48, 36), object: str = "box", force: float = 10.0,
                     object_offset=(0.0, 0.0), object_mass: float = 0.1, support: bool = False,
                     friction=(1.0, 0.02, 0.001), sensors_disabled: bool = True,
                     condim: int = 4, driven: bool = False) -> SqueezeRig:
    """Build and initialise the rig (ctrl set to close; call ``rig.step`` to squeeze).

    ``object`` is ``"box"`` (16 x 20 x 16 mm), ``"ellipsoid"`` (semi-axes 12, 10, 15 mm) or
    ``"cylinder"`` (radius 10 mm, axis along world x, i.e. along the pads' y, 20 mm long).
    ``support=True`` adds a static table under the object.  ``driven=True`` replaces the
    object's free joint by a slide joint along the pads' x (world z) with a velocity
    actuator ``object_drive`` (ctrl in m/s, up to 100 N): a controlled tangential slide.  ``sensors_disabled`` sets
    ``mjDSBL_SENSOR`` (evaluate with :func:`hapticwam.sim.fingertip.evaluate_sensors`).
    """
    if object not in ("box", "ellipsoid", "cylinder"):
        raise ValueError(f"make_squeeze_rig: object must be box, ellipsoid or cylinder, got {object!r}")
    if force <= 0:
        raise ValueError(f"make_squeeze_rig: force must be > 0, got {force}")
    spec = mujoco.MjSpec()
    spec.modelname = "tactile_squeeze_rig"
    spec.option.timestep = 0.002
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = [0.0, 0.0, -9.81]

    dx, dy = float(object_offset[0]), float(object_offset[1])
    centre = np.array([dy, 0.0, RIG_HEIGHT + dx])
    obj = spec.worldbody.add_body(name="object", pos=centre)
    if driven:
        obj.add_joint(name="object_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0])
    else:
        obj.add_freejoint(name="object_free")
    common = dict(name="object_geom", mass=object_mass, condim=condim, friction=list(friction),
                  solref=[0.004, 1.0], rgba=[0.8, 0.6, 0.3, 1.0])
    w = OBJECT_HALF_WIDTH
    if object == "box":
        obj.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.008, w, 0.008], **common)
        bottom = 0.008
    elif object == "ellipsoid":
        obj.add_geom(type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[0.012, w, 0.015], **common)
        bottom = 0.015
    else:
        obj.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[w, 0.01],
                     quat=[np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0], **common)
        bottom = w
    if support:
        spec.worldbody.add_geom(name="support", type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[0.03, 0.008, 0.005],
                                pos=[dy, 0.0, RIG_HEIGHT + dx - bottom - 0.005],
                                friction=list(friction), solref=[0.004, 1.0])

    for side, rot, sgn in (("left", _LEFT_ROT, -1.0), ("right", _RIGHT_ROT, 1.0)):
        finger = spec.worldbody.add_body(name=f"{side}_finger",
                                         pos=[0.0, sgn * (w + _INITIAL_GAP), RIG_HEIGHT])
        finger.add_joint(name=f"{side}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE,
                         axis=[0.0, -sgn, 0.0], range=[-0.02, 0.03], armature=0.01)
        finger.add_geom(name=f"{side}_finger_geom", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[0.015, 0.004, 0.025], pos=[0.0, sgn * 0.008, 0.0],
                        contype=0, conaffinity=0, mass=_FINGER_MASS, rgba=[0.5, 0.5, 0.55, 1.0])
        add_tactile_pad(spec, finger, side, pos=[0.0, 0.0, 0.0], quat=_mat2quat(rot), grid=grid,
                        friction=friction, condim=condim)
        act = spec.add_actuator(name=f"{side}_act", target=f"{side}_slide",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=1.0e4, kv=100.0)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-force, force]
        act.ctrlrange = [-0.02, 0.03]

    if driven:
        drive = spec.add_actuator(name="object_drive", target="object_slide",
                                  trntype=mujoco.mjtTrn.mjTRN_JOINT)
        drive.set_to_velocity(kv=5000.0)
        drive.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        drive.forcerange = [-100.0, 100.0]
        drive.ctrlrange = [-1.0, 1.0]
    model = spec.compile()
    if sensors_disabled:
        disable_sensors(model)
    data = mujoco.MjData(model)
    acts = (model.actuator("left_act").id, model.actuator("right_act").id)
    data.ctrl[list(acts)] = 0.02   # target 20 mm past the object: saturates at +force
    mujoco.mj_forward(model, data)
    return SqueezeRig(model, data, tuple(grid), float(force), model.body("object").id,
                      model.geom("object_geom").id, acts)
