"""Project-wide test settings: one torch thread (tiny models are faster and results
reproducible with one thread on a shared 2-core machine) and a headless MuJoCo GL."""
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    torch = None


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Every test starts on one thread, whatever an earlier test set (a bench run's ``--threads``)."""
    if torch is not None:
        torch.set_num_threads(1)
    yield
    if torch is not None:
        torch.set_num_threads(1)


@pytest.fixture
def block_task():
    """The toy fourth task (a 44 x 44 x 40 mm wooden block into the box): one registry entry,
    its scene asset being the object geometry and the container; register it with
    ``hapticwam.data.tasks.registered(block_task)``."""
    from hapticwam.data.tasks import BOX, ObjectGeom, TaskSpec
    return TaskSpec(
        "block", "pick the block and place it into the box", seed_key=3,
        object=ObjectGeom("box", (0.022, 0.022, 0.02), (0.55, 0.35, 0.75, 1.0)),
        container=BOX,
        hidden_ranges=dict(mass=(0.15, 0.30), friction=(0.30, 0.60), softness=(0.004, 0.010),
                           crush_ratio=(2.4, 3.4)),
        eval_seeds=dict(ci=(101,), paper=(101, 102)))
