"""The rig's MJCF: UR3 + Robotiq 2F-85-like gripper + two tactile pads + table + task
objects + static scene camera.

``build_scene(task, cfg)`` returns a compiled :class:`Scene` (model + the ids the
executor, sensors and task logic need).  Hidden per-seed physics (mass, friction,
compliance) is written into the compiled model in place by
:func:`hapticwam.sim.tasks.apply_hidden_physics`, so one model serves every seed.

Gripper: two fingers on slide joints (each 0 .. 42.5 mm from the centre line, so the
aperture = pad-to-pad distance is 0 .. 85 mm), kept symmetric by an equality
constraint, driven by one position actuator on the fixed tendon ``aperture`` = sum of
the two slides, with ``forcerange`` as the force limit: the actuator force is the
pinch force each pad applies.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from hapticwam.configs import SimConfig
from hapticwam.data import schema
from hapticwam.data.tasks import get_task
from hapticwam.sim import fingertip, ur3

BASE_YAW = np.pi           # the base is turned so that the arm works over +x
TCP_OFFSET = 0.13          # flange -> point between the pad centres, along the tool z axis (m)
GRIPPER_KP = 1000.0        # N per m of aperture error
FINGER_TRAVEL = schema.GRIPPER_MAX / 2.0
CAMERA_NAME = "scene"

# the object and container geometry of each task: its TaskSpec (hapticwam.data.tasks)
TARGET_CENTER = np.array([0.30, 0.14])
START_CENTER = np.array([0.30, -0.14])


@dataclass
class Scene:
    task: str
    model: mujoco.MjModel
    arm_joint_ids: np.ndarray          # (6,) joint ids
    arm_qpos: np.ndarray               # (6,) qpos addresses
    arm_dof: np.ndarray                # (6,) dof addresses
    finger_qpos: np.ndarray            # (2,) qpos addresses of the finger slides
    finger_dof: np.ndarray
    arm_actuators: np.ndarray          # (6,) actuator ids
    gripper_actuator: int
    tcp_site: int
    flange_site: int
    object_body: int
    object_geom: int
    object_qpos: int                   # qpos address of the object's free joint
    object_dof: int
    pad_geoms: np.ndarray              # (2,) collision pad geoms, left then right
    pad_sites: np.ndarray              # (2,) pad face sites
    target: dict = field(default_factory=dict)   # container geometry for placement checks
    names: dict = field(default_factory=dict)


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(v, dtype=float).ravel())


def _quat_from_cols(cols) -> np.ndarray:
    R = np.array(cols, dtype=float).T  # columns are the child axes in parent coordinates
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return q


# pad frames in the finger frame: x along the finger (tool z), z toward the other finger
LEFT_PAD_QUAT = _quat_from_cols([(0, 0, 1), (-1, 0, 0), (0, -1, 0)])
RIGHT_PAD_QUAT = _quat_from_cols([(0, 0, 1), (1, 0, 0), (0, 1, 0)])


def gripper_xml(force_limit: float) -> str:
    """Gripper bodies on the flange (tool z = approach direction, fingers move along y)."""
    del force_limit  # the force range lives on the actuator
    dark, alu = "0.15 0.15 0.17 1", "0.55 0.56 0.60 1"
    fingers = []
    for side, sign, quat in (("left", 1, LEFT_PAD_QUAT), ("right", -1, RIGHT_PAD_QUAT)):
        fingers.append(f'''
      <body name="{side}_finger" pos="0 0 0.09" gravcomp="1">
        <inertial pos="0 {sign * 0.01:.3f} 0.02" mass="0.06" diaginertia="2e-5 2e-5 1e-5"/>
        <joint name="{side}_slide" type="slide" axis="0 {sign} 0" range="0 {FINGER_TRAVEL:.4f}"
               damping="2" armature="0.01"/>
        <geom name="{side}_finger_link" type="box" size="0.0135 0.004 0.028" pos="0 {sign * 0.009:.4f} 0.012"
              rgba="{alu}" contype="0" conaffinity="0" group="1"/>
        <body name="{side}_pad_mount" pos="0 0 {TCP_OFFSET - 0.09:.4f}" quat="{_fmt(quat)}"/>
      </body>''')
    return f'''
    <body name="gripper" gravcomp="1">
      <inertial pos="0 0 0.045" mass="0.70" diaginertia="8e-4 8e-4 5e-4"/>
      <geom name="gripper_coupling" type="cylinder" size="0.032 0.008" pos="0 0 0.008" rgba="{dark}"
            contype="0" conaffinity="0" group="1"/>
      <geom name="gripper_housing" type="box" size="0.03 0.05 0.035" pos="0 0 0.05" rgba="{dark}"
            contype="0" conaffinity="0" group="1"/>
      <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="0 1 0 1" group="5"/>
      {"".join(fingers)}
    </body>'''


def _object_xml(task: str) -> str:
    o = get_task(task).object
    return f'''
    <body name="object" pos="{START_CENTER[0]} {START_CENTER[1]} {o.size[2] + 0.001:.4f}">
      <freejoint name="object_free"/>
      <geom name="object_geom" type="{o.type}" size="{_fmt(o.size)}" rgba="{_fmt(o.rgba)}"
            mass="0.2" priority="1" condim="{o.condim}" friction="0.6 0.005 {o.rolling}" solref="0.004 1"/>
    </body>'''


def _target_xml(task: str) -> tuple[str, dict]:
    cx, cy = TARGET_CENTER
    c = get_task(task).container
    (hx, hy), t, h = c.half, c.wall, c.height
    color = _fmt(c.rgba)
    walls = [
        (0, 0, t / 2, hx, hy, t / 2),  # floor
        (hx + t / 2, 0, h / 2, t / 2, hy + t, h / 2),
        (-hx - t / 2, 0, h / 2, t / 2, hy + t, h / 2),
        (0, hy + t / 2, h / 2, hx, t / 2, h / 2),
        (0, -hy - t / 2, h / 2, hx, t / 2, h / 2),
    ]
    geoms = "\n".join(
        f'<geom name="target_{i}" type="box" pos="{x:.4f} {y:.4f} {z:.4f}" size="{sx:.4f} {sy:.4f} {sz:.4f}" '
        f'rgba="{color}" friction="0.8 0.005 0.0001"/>' for i, (x, y, z, sx, sy, sz) in enumerate(walls))
    info = dict(center=np.array([cx, cy]), half=np.array([hx, hy]), floor_z=t, wall_top=h)
    return f'<body name="target" pos="{cx} {cy} 0">{geoms}</body>', info


def scene_xml(task: str, cfg: SimConfig) -> tuple[str, dict]:
    get_task(task)   # an unknown task fails here, naming the registered ones
    target, info = _target_xml(task)
    rh, rw = cfg.rgb_size
    base_quat = _fmt([np.cos(BASE_YAW / 2), 0, 0, np.sin(BASE_YAW / 2)])
    arm = ur3.arm_xml(tool_xml=gripper_xml(cfg.gripper_force_limit_n))
    arm = arm.replace('<body name="base" pos="0 0 0">', f'<body name="base" pos="0 0 0" quat="{base_quat}">', 1)
    xml = f'''
<mujoco model="hapticwam_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{schema.PHYSICS_DT}" integrator="implicit" cone="elliptic" impratio="3"/>
  <visual>
    <global offwidth="{max(rw, 640)}" offheight="{max(rh, 480)}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <geom solref="0.004 1"/>
  </default>
  <worldbody>
    <light name="top" pos="0.3 0 1.2" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="0.5 0.45 0.02" pos="0.25 0 -0.02" rgba="0.78 0.78 0.80 1"
          friction="0.8 0.005 0.0001"/>
    <camera name="{CAMERA_NAME}" pos="0.92 0.0 0.62" xyaxes="0 1 0 -0.62 0 0.78" fovy="48"/>
    {arm}
    {target}
    {_object_xml(task)}
  </worldbody>
  <tendon>
    <fixed name="aperture"><joint joint="left_slide" coef="1"/><joint joint="right_slide" coef="1"/></fixed>
  </tendon>
  <equality>
    <joint joint1="left_slide" joint2="right_slide" polycoef="0 1 0 0 0" solref="0.004 1"/>
  </equality>
  <actuator>
    {"".join(f'<position name="a_joint{i}" joint="joint{i}" kp="{kp}" kv="{kv}" forcerange="{-lim} {lim}"/>'
             for i, kp, kv, lim in zip(range(1, 7), (3000, 3000, 1500, 500, 500, 300),
                                        (120, 120, 60, 15, 15, 8), ur3.JOINT_TORQUE_LIMIT * 3))}
    <position name="gripper" tendon="aperture" kp="{GRIPPER_KP}" kv="20" ctrlrange="0 {schema.GRIPPER_MAX}"
              forcerange="{-cfg.gripper_force_limit_n} {cfg.gripper_force_limit_n}"/>
  </actuator>
  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>
</mujoco>'''
    return xml, info


def build_scene(task: str, cfg: SimConfig | None = None) -> Scene:
    cfg = cfg or SimConfig()
    xml, info = scene_xml(task, cfg)
    spec = mujoco.MjSpec.from_string(xml)
    for side in ("left", "right"):
        fingertip.add_tactile_pad(spec, spec.body(f"{side}_pad_mount"), side, pos=(0.0, 0.0, 0.0),
                                  quat=(1.0, 0.0, 0.0, 0.0), grid=tuple(cfg.tactile_grid))
    model = spec.compile()
    return _wrap(task, model, info)


def _wrap(task: str, model: mujoco.MjModel, info: dict) -> Scene:
    def jid(n):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)

    def aid(n):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)

    arm_j = np.array([jid(n) for n in ur3.JOINT_NAMES])
    fingers = np.array([jid("left_slide"), jid("right_slide")])
    obj_j = jid("object_free")
    return Scene(
        task=task,
        model=model,
        arm_joint_ids=arm_j,
        arm_qpos=model.jnt_qposadr[arm_j].copy(),
        arm_dof=model.jnt_dofadr[arm_j].copy(),
        finger_qpos=model.jnt_qposadr[fingers].copy(),
        finger_dof=model.jnt_dofadr[fingers].copy(),
        arm_actuators=np.array([aid(f"a_joint{i}") for i in range(1, 7)]),
        gripper_actuator=aid("gripper"),
        tcp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        flange_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange"),
        object_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object"),
        object_geom=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "object_geom"),
        object_qpos=int(model.jnt_qposadr[obj_j]),
        object_dof=int(model.jnt_dofadr[obj_j]),
        pad_geoms=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{s}_pad") for s in ("left", "right")]),
        pad_sites=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{s}_face") for s in ("left", "right")]),
        target=info,
        names=dict(camera=CAMERA_NAME),
    )
