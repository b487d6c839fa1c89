"""The episode data contract: stream names, rates, channel orders, shapes and dtypes.

Everything that crosses from the simulator (``hapticwam.sim``) to the models
(``hapticwam.models``) goes through arrays described here.  One episode is one
``.npz`` file whose array keys are ``"<stream>/<field>"``; each stream has its own
timestamp array ``"<stream>/t"`` (seconds from episode start, float64) at its native
rate.  Episode metadata (task, seed, kind, outcome, hidden physics, ...) is a JSON
string stored under the key ``"meta"``.

Frames and conventions
----------------------
* World/base frame: z up, the robot base at the origin.  Lengths in metres, forces in
  newtons, torques in newton-metres, angles in radians.
* Pad frame (per fingertip): x along the pad's 36 mm length, y along its 27 mm width,
  z the pad normal pointing *into* the grasped object.  Grid fields are stored
  ``[..., H, W]`` with ``H`` rows along the pad's y axis (27 mm) and ``W`` columns along
  x (36 mm): the default grid is ``W x H = 48 x 36``, the full grid ``384 x 288``.
* Finger index 0 is the left finger, 1 the right finger.
"""
from __future__ import annotations

SCHEMA_VERSION = 1

# Native stream rates (Hz).  Physics runs at 1 kHz (1 ms step) and is not stored.
PHYSICS_DT = 0.001
RATES = {
    "robot": 125.0,     # controller ticks (UR servo rate)
    "wrench": 125.0,    # arm-side wrench estimate, one per controller tick
    "object": 125.0,    # privileged object pose (labels / evaluation only)
    "action": 10.0,     # policy actions
    "rgb": 15.0,        # static scene camera
    "tactile": 8.0,     # DM-Tac-like fingertips (capped at 8 Hz as on the real sensor)
}

# TASKS (task names, registration order) and TASK_TEXT (name -> instruction) are views of the
# task registry, hapticwam.data.tasks: see __getattr__ at the bottom of this module.
KINDS = ("nominal", "failure")
FAILURE_MODES = ("over_grasp", "under_grasp")

# --- tactile ---------------------------------------------------------------------
N_FINGERS = 2
MECH_CHANNELS = (
    "deform_x", "deform_y",   # in-plane gel deformation (mm)
    "depth",                  # indentation depth (mm)
    "shear_x", "shear_y",     # tangential gel shear: sliding displacement since the last tick (mm)
    "force_x", "force_y", "force_z",  # distributed force per taxel (N), uncalibrated
)
N_MECH = len(MECH_CHANNELS)  # 8
CONTACT_STATE = (
    "fx", "fy", "fz", "tx", "ty", "tz",  # resultant wrench in the pad frame (calibrated)
    "area",                              # contact area (m^2)
    "cop_x", "cop_y",                    # centre of pressure in the pad frame (m), NaN when no contact
    "slip",                              # slip score in [0, 1]
    "mask_frac",                         # fraction of taxels in contact, [0, 1]
)
N_CONTACT_STATE = len(CONTACT_STATE)  # 11
COP_COLUMNS = (7, 8)  # the only columns of tactile/state allowed to be NaN
PAD_SIZE = (0.036, 0.027)   # metres, (length x, width y)
TACTILE_GRIDS = {"default": (48, 36), "full": (384, 288)}  # (W, H)

# --- robot / action --------------------------------------------------------------
N_JOINTS = 6
# action row: ee position delta (3, m), ee rotation delta as a rotation vector (3, rad),
# absolute gripper aperture (1, m); deltas are applied to the executor's pose target.
ACTION_DIM = 7
GRIPPER_MAX = 0.085
# robot/state row used by the models: ee position (3), ee rotation as the first two
# columns of its rotation matrix (6), gripper aperture (1), joint positions (6)
ROBOT_STATE_DIM = 16
WRENCH_DIM = 6

EVENTS = ("none", "onset", "hold", "slip", "release")
N_EVENTS = len(EVENTS)


def stream_spec(tactile_grid: tuple[int, int] = (48, 36),
                rgb_size: tuple[int, int] = (64, 64)) -> dict[str, tuple[tuple, str]]:
    """Per-sample shape (without the leading time axis) and dtype of every array.

    ``tactile_grid`` is ``(W, H)``; ``rgb_size`` is ``(H, W)``.
    """
    gw, gh = tactile_grid
    rh, rw = rgb_size
    return {
        "robot/q": ((N_JOINTS,), "float32"),
        "robot/qd": ((N_JOINTS,), "float32"),
        "robot/ee_pos": ((3,), "float32"),
        "robot/ee_quat": ((4,), "float32"),        # w, x, y, z
        "robot/gripper": ((1,), "float32"),        # measured aperture (m)
        "robot/state": ((ROBOT_STATE_DIM,), "float32"),
        "robot/target_pos": ((3,), "float32"),     # executor pose target (m)
        "wrench/est": ((WRENCH_DIM,), "float32"),  # arm-side estimate, base frame
        "object/pos": ((3,), "float32"),
        "object/quat": ((4,), "float32"),
        "action/value": ((ACTION_DIM,), "float32"),
        "rgb/frames": ((rh, rw, 3), "uint8"),
        "tactile/gel": ((N_FINGERS, gh, gw, 3), "uint8"),
        "tactile/fields": ((N_FINGERS, N_MECH, gh, gw), "float16"),
        "tactile/state": ((N_FINGERS, N_CONTACT_STATE), "float32"),
    }


def __getattr__(name: str):
    """``TASKS`` and ``TASK_TEXT``, read from the task registry (:mod:`hapticwam.data.tasks`) on
    every access, so that a task registered later appears in both."""
    if name in ("TASKS", "TASK_TEXT"):
        from hapticwam.data import tasks
        return tasks.task_names() if name == "TASKS" else tasks.task_text()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
