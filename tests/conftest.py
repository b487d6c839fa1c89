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
