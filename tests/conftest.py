"""Project-wide test settings: one torch thread (tiny models are faster and results
reproducible with one thread on a shared 2-core machine) and a headless MuJoCo GL."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass
