"""UR3 kinematics from its Denavit-Hartenberg parameters, and the arm's MJCF.

No UR3 model ships offline in any package, so the arm is generated here from the
standard DH table (Universal Robots' published values) with primitive geoms and the
UR3e link masses.  Each DH frame ``i-1`` is the frame of MuJoCo body ``link{i}``; its
hinge turns about that body's local z axis, and the next body is offset by the fixed
part of the DH transform ``Tz(d_i) Tx(a_i) Rx(alpha_i)``.  The MuJoCo forward kinematics
therefore equals the DH model exactly (tested to 1 mm at random configurations).
"""
from __future__ import annotations

import numpy as np

# Standard DH (UR3): d, a, alpha per joint (m, m, rad)
DH_D = np.array([0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819])
DH_A = np.array([0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
LINK_MASS = np.array([1.98, 3.4445, 1.437, 0.871, 0.805, 0.261])  # UR3e, kg
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 7))
# a comfortable elbow-up configuration with the tool pointing down
HOME_Q = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
JOINT_TORQUE_LIMIT = np.array([56.0, 56.0, 28.0, 12.0, 12.0, 12.0])  # UR3 rated torques (N m)


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha), a 4x4 homogeneous matrix."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def dh_forward(q: np.ndarray) -> np.ndarray:
    """Flange pose (4x4, base frame) of the DH model at joint angles ``q`` (6,)."""
    T = np.eye(4)
    for i in range(6):
        T = T @ dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i])
    return T


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z)."""
    import mujoco
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return q


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(v).ravel())


def _link_geoms(i: int) -> str:
    """Visual capsules for link ``i`` (1-based), drawn in the body's own (DH i-1) frame."""
    d, a, alpha = DH_D[i - 1], DH_A[i - 1], DH_ALPHA[i - 1]
    grey, blue = "0.70 0.72 0.75 1", "0.25 0.45 0.75 1"
    r = 0.045 if i <= 3 else 0.035
    parts = [f'<geom type="cylinder" size="{r:.3f} {0.055 if i <= 3 else 0.045:.3f}" rgba="{blue}" '
             f'contype="0" conaffinity="0" group="1"/>']  # joint housing along the hinge axis
    if abs(d) > 1e-9:
        parts.append(f'<geom type="capsule" fromto="0 0 0 0 0 {d:.6f}" size="{r * 0.8:.3f}" rgba="{grey}" '
                     f'contype="0" conaffinity="0" group="1"/>')
    if abs(a) > 1e-9:
        parts.append(f'<geom type="capsule" fromto="0 0 {d:.6f} {a:.6f} 0 {d:.6f}" size="{r * 0.75:.3f}" '
                     f'rgba="{grey}" contype="0" conaffinity="0" group="1"/>')
    return "\n".join(parts)


def _link_inertial(i: int) -> str:
    d, a = DH_D[i - 1], DH_A[i - 1]
    m = LINK_MASS[i - 1]
    com = np.array([a / 2.0, 0.0, d / 2.0])
    L = max(abs(a), abs(d), 0.06)
    r = 0.04
    I_long = 0.5 * m * r * r
    I_tr = m * (3 * r * r + L * L) / 12.0
    inertia = (I_tr, I_tr, I_long) if abs(d) >= abs(a) else (I_long, I_tr, I_tr)
    return f'<inertial pos="{_fmt(com)}" mass="{m:.4f}" diaginertia="{_fmt(inertia)}"/>'


def arm_xml(tool_xml: str = "", base_pos=(0.0, 0.0, 0.0)) -> str:
    """The UR3 body tree as an MJCF ``<body>`` fragment; ``tool_xml`` goes on the flange.

    Bodies: ``base``, ``link1`` .. ``link6`` (link i rotates with joint i), ``flange``
    (the DH frame 6).  Joints ``joint1`` .. ``joint6`` with gravity compensation routed
    through the actuators (``actuatorgravcomp``) so the measured actuator effort includes
    it, as a UR controller's motor currents do.
    """
    xml = [f'<body name="base" pos="{_fmt(base_pos)}">',
           '<geom type="cylinder" size="0.064 0.045" pos="0 0 0.045" rgba="0.25 0.45 0.75 1" '
           'contype="0" conaffinity="0" group="1"/>',
           '<body name="link1" gravcomp="1">']
    closers = ["</body>", "</body>"]
    for i in range(1, 7):
        xml.append(_link_inertial(i))
        xml.append(f'<joint name="joint{i}" type="hinge" axis="0 0 1" range="-6.2832 6.2832" '
                   f'damping="{1.0 if i <= 3 else 0.3}" armature="{0.05 if i <= 3 else 0.02}" '
                   f'actuatorgravcomp="true"/>')
        xml.append(_link_geoms(i))
        T = dh_transform(0.0, DH_D[i - 1], DH_A[i - 1], DH_ALPHA[i - 1])
        name = f"link{i + 1}" if i < 6 else "flange"
        grav = ' gravcomp="1"' if i < 6 else ' gravcomp="1"'
        xml.append(f'<body name="{name}" pos="{_fmt(T[:3, 3])}" quat="{_fmt(_rot_to_quat(T[:3, :3]))}"{grav}>')
        closers.append("</body>")
    xml.append('<site name="flange" size="0.005" rgba="1 0 0 1" group="5"/>')
    xml.append(tool_xml)
    xml.extend(closers)
    return "\n".join(xml)
