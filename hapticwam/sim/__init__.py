"""The simulated rig.  Every registered task has a Gymnasium id ``HapticWAM/<Task>-v0``
(:func:`gym_id`): importing this package registers the tasks known by then with Gymnasium, and a task
registered later (:func:`hapticwam.data.tasks.register_task`) is registered on demand by
:func:`gym_id`, :func:`gym_ids` (also ``GYM_IDS``, read on access) and :func:`gym_make`.  The
environment module itself is imported only by ``gymnasium.make``."""
import gymnasium as _gymnasium

from hapticwam.data import tasks as _tasks

_ENTRY_POINT = "hapticwam.sim.env:HapticEnv"


def gym_id(task: str) -> str:
    """The Gymnasium id of registered task ``task`` (``"egg"`` -> ``"HapticWAM/Egg-v0"``), registered
    with Gymnasium on first use."""
    _tasks.get_task(task)                       # a one-line ValueError naming the known tasks
    env_id = f"HapticWAM/{task.capitalize()}-v0"
    if env_id not in _gymnasium.registry:
        _gymnasium.register(id=env_id, entry_point=_ENTRY_POINT, kwargs={"task": task})
    return env_id


def gym_ids() -> dict[str, str]:
    """``{task: Gymnasium id}`` of every task registered now, each registered with Gymnasium."""
    return {task: gym_id(task) for task in _tasks.task_names()}


def gym_make(task: str, **kwargs):
    """``gymnasium.make`` of ``task``'s rig (its id registered on demand); ``kwargs`` go to
    ``gymnasium.make`` and on to :class:`~hapticwam.sim.env.HapticEnv` (``cfg``, ``record``, ...)."""
    return _gymnasium.make(gym_id(task), **kwargs)


def __getattr__(name: str):
    if name == "GYM_IDS":
        return gym_ids()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


gym_ids()
