"""The simulated rig.  Importing it registers every task with Gymnasium (``GYM_IDS``:
``HapticWAM/Waffles-v0``, ``HapticWAM/Carton-v0``, ``HapticWAM/Egg-v0``; the environment module
itself is imported only by ``gymnasium.make``)."""
import gymnasium as _gymnasium

from hapticwam.data.schema import TASKS as _TASKS

GYM_IDS = {task: f"HapticWAM/{task.capitalize()}-v0" for task in _TASKS}

for _task, _id in GYM_IDS.items():
    if _id not in _gymnasium.registry:
        _gymnasium.register(id=_id, entry_point="hapticwam.sim.env:HapticEnv", kwargs={"task": _task})
