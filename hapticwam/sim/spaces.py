"""The Gymnasium spaces of the rig (:class:`hapticwam.sim.env.HapticEnv`): the 10 Hz action row
and the observation dict, every key's shape, dtype and meaning stated where its space is made."""
from __future__ import annotations

import numpy as np
from gymnasium import spaces as gym_spaces

from hapticwam.configs import SimConfig
from hapticwam.data import schema

WRENCH_HISTORY = 32        # controller ticks of arm-side wrench in ``wrench_hist``


def env_spaces(cfg: SimConfig, privileged: bool = False) -> tuple[gym_spaces.Box, gym_spaces.Dict]:
    """``(action_space, observation_space)`` of a rig built with ``cfg``; ``privileged`` adds the
    keys of ``env.privileged_obs = True`` (the ladder's state-based rung)."""
    inf = np.inf
    gw, gh = cfg.tactile_grid
    h, w = cfg.rgb_size
    # one 10 Hz action row: [dpos (3) m, drotvec (3) rad, aperture (m)]
    act = gym_spaces.Box(low=np.array([-0.05] * 3 + [-0.5] * 3 + [0.0], np.float32),
                         high=np.array([0.05] * 3 + [0.5] * 3 + [schema.GRIPPER_MAX], np.float32), dtype=np.float32)
    obs = gym_spaces.Dict({
        # student keys
        "rgb": gym_spaces.Box(0, 255, (h, w, 3), np.uint8),
        "robot_state": gym_spaces.Box(-inf, inf, (schema.ROBOT_STATE_DIM,), np.float32),
        "wrench_hist": gym_spaces.Box(-inf, inf, (WRENCH_HISTORY, 6), np.float32),
        "prev_action": gym_spaces.Box(-inf, inf, (schema.ACTION_DIM,), np.float32),
        # the commanded TCP position the next action's delta is added to
        "ee_target": gym_spaces.Box(-inf, inf, (3,), np.float32),
        # teacher extras: gel images, the mechanical fields of this and the previous tactile tick
        "gel": gym_spaces.Box(0, 255, (2, gh, gw, 3), np.uint8),
        "fields": gym_spaces.Box(-inf, inf, (2, schema.N_MECH, gh, gw), np.float32),
        "fields_prev": gym_spaces.Box(-inf, inf, (2, schema.N_MECH, gh, gw), np.float32),
        # the CoP (schema.COP_COLUMNS) is 0 where undefined (no contact) and cop_defined says where it
        # is defined; the recorded tactile/state keeps NaN there instead
        "contact_state": gym_spaces.Box(-inf, inf, (2, schema.N_CONTACT_STATE), np.float32),
        "cop_defined": gym_spaces.MultiBinary(2),
        "t": gym_spaces.Box(0.0, inf, (), np.float64),                 # seconds (a float64 scalar)
        "task": gym_spaces.Text(max_length=max(map(len, schema.TASKS)), min_length=1),
        # privileged extras: the object's pose and the hidden physics' min_grip_n and crush_n (N)
        **({"object_pos": gym_spaces.Box(-inf, inf, (3,), np.float32),
            "object_quat": gym_spaces.Box(-1.0, 1.0, (4,), np.float32),
            "min_grip_n": gym_spaces.Box(0.0, inf, (), np.float32),
            "crush_n": gym_spaces.Box(0.0, inf, (), np.float32)} if privileged else {}),
    })
    return act, obs
