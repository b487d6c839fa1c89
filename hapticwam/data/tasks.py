"""The task registry: every task-specific value, one :class:`TaskSpec` entry per task.

    from hapticwam.data.tasks import get_task, register_task, registered, task_names
    spec = get_task("egg")          # spec.text, spec.object.size, spec.hidden_ranges["mass"], ...
    with registered(TaskSpec("block", ...)):   # a fourth task, for the length of the block
        collect(out, ["block"], 1, 0)

Every module reads its per-task values here -- the scene (object and container geometry), the
hidden physics and damage rule (``sim.tasks``), the synthetic episodes, the evaluation seeds,
the force-reference membership and table order (``eval``) -- and ``schema.TASKS`` /
``schema.TASK_TEXT`` are views of it, so adding a task is one :func:`register_task` call whose
spec carries its scene asset (the object and container geometry).  Registration order is the
order of ``schema.TASKS`` (``--task all``, tables); a task's random draws are seeded by its
``seed_key``, not its position, and checkpoints store task names, so reordering changes neither.
This module sits at the bottom layer (it imports nothing of the package).
"""
from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator, Mapping

HIDDEN_KEYS = ("mass", "friction", "softness", "crush_ratio")   # drawn in this order per seed
# how a seed's hidden physics is drawn (``SimConfig.physics``): "uniform", each of HIDDEN_KEYS uniform
# and independent (the tasks as they were until session 16); "touch", the task's TouchRanges
PHYSICS = ("uniform", "touch")
DAMAGE_MODES = ("crush", "crack")    # crack: the damage is scored by ``cracked``, not by F_ref
OBJECT_TYPES = ("box", "ellipsoid", "cylinder", "capsule", "sphere")
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class ObjectGeom:
    """The grasped object (one MuJoCo geom), fixed per task: per-seed variation is hidden physics and pose.

    ``size``: MuJoCo half sizes / radii (m); ``size[1]`` is half the width the gripper closes on and
    ``size[2]`` the height of the object's centre resting on the table.  ``rolling``: rolling friction
    (with ``condim=6`` it brings a released round object to rest)."""
    type: str
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    condim: int = 3
    rolling: float = 0.0001

    def __post_init__(self):
        if self.type not in OBJECT_TYPES:
            raise ValueError(f"ObjectGeom.type: expected one of {OBJECT_TYPES}, got {self.type!r}")
        object.__setattr__(self, "size", tuple(float(x) for x in self.size))
        object.__setattr__(self, "rgba", tuple(float(x) for x in self.rgba))
        if len(self.size) != 3 or min(self.size) <= 0:
            raise ValueError(f"ObjectGeom.size: expected three positive half sizes (m), got {self.size}")
        if len(self.rgba) != 4:
            raise ValueError(f"ObjectGeom.rgba: expected 4 values, got {self.rgba}")


@dataclass(frozen=True)
class Container:
    """The open box (or shallow tray) the object is placed into: inner half sizes ``half`` (x, y),
    ``wall`` thickness and wall ``height`` (m); a placement is scored inside ``half``, below the wall top."""
    half: tuple[float, float]
    wall: float
    height: float
    rgba: tuple[float, float, float, float]

    def __post_init__(self):
        object.__setattr__(self, "half", tuple(float(x) for x in self.half))
        object.__setattr__(self, "rgba", tuple(float(x) for x in self.rgba))
        if len(self.half) != 2 or min(self.half) <= 0 or not (self.wall > 0 and self.height > 0):
            raise ValueError(f"Container: expected two positive half sizes, wall > 0 and height > 0, got {self}")


@dataclass(frozen=True)
class TouchRanges:
    """A task's hidden physics under ``SimConfig.physics="touch"``: a grip that touch has to choose.

    One latent ``u`` ~ U(0, 1) per seed sets the minimum grip force ``m g / (2 mu)`` log-uniformly in
    ``grip`` (N): a fixed grip fits only a slice of the seeds, light and grippy objects crush under the
    force a heavy and slippery one needs.  ``u`` (plus a little independent noise per quantity) also
    moves ``friction`` from ``friction[1]`` (u = 0) to ``friction[0]`` (u = 1) and the contact
    ``softness`` (solref time constant, s) from ``softness[1]`` (soft) to ``softness[0]`` (stiff): the
    objects that need a firm grip are the stiff ones, which a fingertip feels (indentation per newton)
    and the scene camera does not show.  The mass follows, ``2 mu F_min / g``; the crush or crack force
    is ``crush_ratio`` (uniform) times the minimum grip: a window narrower than ``grip``'s spread."""
    grip: tuple[float, float]
    friction: tuple[float, float]
    softness: tuple[float, float]
    crush_ratio: tuple[float, float]

    def __post_init__(self):
        for k in ("grip", "friction", "softness", "crush_ratio"):
            v = tuple(float(x) for x in getattr(self, k))
            if len(v) != 2 or not 0 < v[0] <= v[1]:
                raise ValueError(f"TouchRanges.{k}: expected (lo, hi) with 0 < lo <= hi, got {getattr(self, k)}")
            object.__setattr__(self, k, v)
        if self.crush_ratio[0] <= 1.0:
            raise ValueError(f"TouchRanges.crush_ratio: expected lo > 1 (a feasible grip window), got {self.crush_ratio}")


BOX = Container(half=(0.085, 0.07), wall=0.005, height=0.05, rgba=(0.62, 0.45, 0.28, 1.0))
TRAY = Container(half=(0.06, 0.06), wall=0.004, height=0.012, rgba=(0.35, 0.55, 0.35, 1.0))


@dataclass(frozen=True)
class TaskSpec:
    """One task: everything a module needs to know about it.

    * ``text``: the instruction the models embed; ``seed_key``: seeds the task's random draws
      (hidden physics, start pose, synthetic episodes) -- unique, and fixed once data exists.
    * ``object`` / ``container``: the scene asset; ``hidden_ranges``: uniform ``(lo, hi)`` per
      :data:`HIDDEN_KEYS` (mass kg, friction, contact softness = solref time constant s, crush force
      as a multiple of the minimum grip).
    * ``damage``: ``"crush"`` (scored over-grasp by the pinch peak above F_ref) or ``"crack"``
      (scored by the ``cracked`` flag); ``force_reference``: the task's placements enter F_ref.
    * ``eval_seeds``: the evaluation starts per profile (``"paper"`` required: the default).
    * ``synthetic``: the fake episodes' object (width, mass, friction, stiffness, crush, patch,
      colour; :mod:`hapticwam.data.synthetic`); ``None`` derives them from the object and ranges.
    * ``touch``: the hidden physics under ``SimConfig.physics="touch"`` (:class:`TouchRanges`);
      ``None``: the task has no such variant.
    """
    name: str
    text: str
    seed_key: int
    object: ObjectGeom
    container: Container
    hidden_ranges: Mapping[str, tuple[float, float]]
    eval_seeds: Mapping[str, tuple[int, ...]]
    damage: str = "crush"
    force_reference: bool = False
    synthetic: Mapping[str, object] | None = field(default=None, compare=False)
    touch: TouchRanges | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ValueError(f"TaskSpec.name: expected a lower-case identifier, got {self.name!r}")
        if not (isinstance(self.text, str) and self.text.strip()):
            raise ValueError(f"TaskSpec({self.name!r}).text: expected a non-empty instruction")
        if isinstance(self.seed_key, bool) or not isinstance(self.seed_key, int) or self.seed_key < 0:
            raise ValueError(f"TaskSpec({self.name!r}).seed_key: expected an int >= 0, got {self.seed_key!r}")
        if set(self.hidden_ranges) != set(HIDDEN_KEYS):
            raise ValueError(f"TaskSpec({self.name!r}).hidden_ranges: expected keys {HIDDEN_KEYS}, "
                             f"got {tuple(self.hidden_ranges)}")
        ranges = {k: (float(self.hidden_ranges[k][0]), float(self.hidden_ranges[k][1])) for k in HIDDEN_KEYS}
        bad = [k for k, (lo, hi) in ranges.items() if not 0 < lo <= hi]
        if bad:
            raise ValueError(f"TaskSpec({self.name!r}).hidden_ranges{bad}: expected 0 < lo <= hi")
        object.__setattr__(self, "hidden_ranges", ranges)
        seeds = {str(p): tuple(int(s) for s in v) for p, v in self.eval_seeds.items()}
        if "paper" not in seeds or any(not v or len(set(v)) != len(v) for v in seeds.values()):
            raise ValueError(f"TaskSpec({self.name!r}).eval_seeds: expected distinct seeds per profile, "
                             f"'paper' included, got {self.eval_seeds!r:.80}")
        object.__setattr__(self, "eval_seeds", seeds)
        if self.touch is not None and not isinstance(self.touch, TouchRanges):
            raise ValueError(f"TaskSpec({self.name!r}).touch: expected a TouchRanges or None, got {type(self.touch).__name__}")
        if self.damage not in DAMAGE_MODES:
            raise ValueError(f"TaskSpec({self.name!r}).damage: expected one of {DAMAGE_MODES}, got {self.damage!r}")

    @property
    def grip_width(self) -> float:
        """The width (m) the gripper closes on: ``2 * object.size[1]``."""
        return 2.0 * float(self.object.size[1])

    def seeds(self, profile: str) -> tuple[int, ...]:
        """Evaluation starts of ``profile`` (the paper's where the task names none for it)."""
        return self.eval_seeds.get(profile, self.eval_seeds["paper"])


# --- the registry -----------------------------------------------------------------------------

TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, replace: bool = False) -> TaskSpec:
    """Add ``spec`` to the registry (after the tasks already there); ``replace`` swaps an entry of
    the same name in place.  Names and ``seed_key`` values must be unique."""
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task: expected a TaskSpec, got {type(spec).__name__}")
    if spec.name in TASKS and not replace:
        raise ValueError(f"register_task: task {spec.name!r} is already registered")
    clash = [t.name for t in TASKS.values() if t.seed_key == spec.seed_key and t.name != spec.name]
    if clash:
        raise ValueError(f"register_task({spec.name!r}): seed_key {spec.seed_key} is already task {clash[0]!r}'s")
    TASKS[spec.name] = spec
    return spec


def unregister_task(name: str) -> TaskSpec:
    """Remove task ``name`` from the registry and return its spec."""
    get_task(name)
    return TASKS.pop(name)


@contextmanager
def registered(spec: TaskSpec) -> Iterator[TaskSpec]:
    """``spec`` registered for the length of a ``with`` block (tests, one-off studies)."""
    register_task(spec)
    try:
        yield spec
    finally:
        TASKS.pop(spec.name, None)


def get_task(name: str) -> TaskSpec:
    """The spec of task ``name``; a one-line ``ValueError`` naming the known tasks otherwise."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; expected one of {task_names()}") from None


def task_names() -> tuple[str, ...]:
    """Registered task names, in registration order (``schema.TASKS``)."""
    return tuple(TASKS)


def task_text() -> dict[str, str]:
    """Instruction text per task (``schema.TASK_TEXT``)."""
    return {n: t.text for n, t in TASKS.items()}


def force_reference_tasks() -> tuple[str, ...]:
    """Tasks whose sensor-rule placements enter the force reference F_ref."""
    return tuple(n for n, t in TASKS.items() if t.force_reference)


def eval_seeds(profile: str = "paper") -> dict[str, tuple[int, ...]]:
    """Evaluation starts of ``profile`` for every registered task."""
    return {n: t.seeds(profile) for n, t in TASKS.items()}


# --- the paper's three tasks --------------------------------------------------------------------

_R = lambda a, b: tuple(range(a, b + 1))   # noqa: E731  inclusive seed range

register_task(TaskSpec(
    "waffles", "pick the waffles and place them into the box", seed_key=0,
    object=ObjectGeom("box", (0.045, 0.0275, 0.0175), (0.86, 0.64, 0.30, 1.0)),
    container=BOX,
    hidden_ranges=dict(mass=(0.15, 0.40), friction=(0.15, 0.70), softness=(0.004, 0.020), crush_ratio=(2.4, 3.4)),
    eval_seeds=dict(ci=(101, 102), quick=_R(101, 110), standard=_R(101, 120), paper=_R(101, 120)),
    damage="crush", force_reference=True,
    touch=TouchRanges(grip=(1.5, 12.0), friction=(0.25, 0.7), softness=(0.004, 0.025), crush_ratio=(1.9, 2.3)),
    synthetic=dict(width=0.050, mass=0.15, friction=0.6, stiffness=800.0, crush=25.0,
                   patch=(0.008, 0.006), colour=(225, 175, 85))))
register_task(TaskSpec(
    "carton", "pick the carton and place it into the box", seed_key=1,
    object=ObjectGeom("box", (0.025, 0.025, 0.05), (0.92, 0.92, 0.88, 1.0)),
    container=BOX,
    hidden_ranges=dict(mass=(0.20, 0.45), friction=(0.15, 0.60), softness=(0.004, 0.012), crush_ratio=(2.4, 3.4)),
    eval_seeds=dict(ci=(101, 102), quick=_R(101, 110), standard=_R(101, 120), paper=_R(101, 120)),
    damage="crush", force_reference=True,
    touch=TouchRanges(grip=(1.5, 12.0), friction=(0.25, 0.6), softness=(0.004, 0.025), crush_ratio=(1.9, 2.3)),
    synthetic=dict(width=0.060, mass=0.25, friction=0.5, stiffness=3000.0, crush=40.0,
                   patch=(0.010, 0.004), colour=(200, 205, 225))))
# the egg lies on its side, slightly flattened (z) so that it does not roll like a cylinder;
# rolling resistance (condim 6) brings a released egg to rest on the tray
register_task(TaskSpec(
    "egg", "pick the egg and place it on the tray", seed_key=2,
    object=ObjectGeom("ellipsoid", (0.028, 0.022, 0.0195), (0.95, 0.86, 0.72, 1.0), condim=6, rolling=0.003),
    container=TRAY,
    hidden_ranges=dict(mass=(0.05, 0.07), friction=(0.10, 0.35), softness=(0.004, 0.006), crush_ratio=(2.4, 3.4)),
    eval_seeds=dict(ci=(101, 102), quick=_R(101, 105), standard=_R(101, 120), paper=_R(101, 110)),
    damage="crack", force_reference=False,
    touch=TouchRanges(grip=(0.6, 4.0), friction=(0.15, 0.35), softness=(0.004, 0.010), crush_ratio=(1.9, 2.3)),
    synthetic=dict(width=0.044, mass=0.06, friction=0.4, stiffness=20000.0, crush=30.0,
                   patch=(0.003, 0.003), colour=(245, 235, 210))))

ORIGINAL_TASKS = ("waffles", "carton", "egg")   # what a checkpoint without a ``tasks`` list was trained on


# --- task ids in models -------------------------------------------------------------------------

def model_tasks(tasks=None) -> tuple[str, ...]:
    """The ordered task names a new model is conditioned on: ``tasks``, or every registered task.
    A model's task one-hot / embedding index is the position in this tuple, which its checkpoint
    config stores by name (``"tasks"``), so registering or reordering tasks never changes it."""
    names = tuple(str(t) for t in (task_names() if tasks is None else tasks))
    if not names or len(set(names)) != len(names):
        raise ValueError(f"model tasks: expected distinct task names, got {names}")
    return names


def checkpoint_tasks(config) -> tuple[str, ...]:
    """The ``tasks`` a checkpoint's model was trained with, from its config dict; a config without
    the list (saved before checkpoints named their tasks) means :data:`ORIGINAL_TASKS`."""
    names = config.get("tasks") if config else None
    return model_tasks(names) if names else ORIGINAL_TASKS


def task_index(tasks, name, where: str = "model") -> int:
    """Position of task ``name`` in a model's ``tasks`` (its task id); a one-line ``ValueError``
    naming the task and the model's tasks otherwise."""
    try:
        return tasks.index(str(name))
    except ValueError:
        raise ValueError(f"{where}: task {name!r} is not one of the tasks it was trained with {tuple(tasks)}") from None
