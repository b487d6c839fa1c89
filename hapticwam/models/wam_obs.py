"""What the world-action model reads: observation dicts -> a batch -> tensors (paper Eqs. (1, obs), (2, obs-student)).

The teacher's observation adds the tactile keys (:data:`TACTILE_KEYS`) to the student's; both
carry the previous executed chunk.  :class:`ObsEncoding` is the encoded observation group that
:class:`~hapticwam.models.wam.HapticWAM` conditions every denoiser call on.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as Fn

from hapticwam.data.tasks import model_tasks, task_index
from hapticwam.models import layout as L

MECH_GRID = (36, 48)              # (H, W) the mechanics encoder E_X expects
GEL_SIZE = L.RGB_SIZE             # gel images are resized to the VAE's 64 x 64 input
TACTILE_KEYS = ("gel", "fields", "fields_prev", "contact_state")
OBS_KEYS = ("rgb", "robot_state", "wrench_hist", "prev_chunk")


def obs_to_batch(observations: list[dict], tasks=None) -> dict:
    """Env observation dicts -> a batch for :meth:`HapticWAM.sample`.

    Each dict needs ``rgb (H, W, 3)``, ``robot_state (16,)``, ``wrench_hist (k, 6)``,
    ``prev_chunk (16, 7)`` and ``task`` (name; its id is its position in ``tasks``, the model's
    ``HapticWAM.tasks``, default every registered task) or ``task_id``; the teacher keys ``gel``,
    ``fields``, ``fields_prev``, ``contact_state`` are kept when every dict has them.
    """
    if not observations:
        raise ValueError("obs_to_batch: empty list of observations")
    for i, o in enumerate(observations):
        missing = [k for k in OBS_KEYS if k not in o]
        if "task" not in o and "task_id" not in o:
            missing.append("task")
        if missing:
            raise ValueError(f"obs_to_batch: observation {i} lacks {missing} (the policy keeps "
                             f"prev_chunk, the last executed 16 x 7 chunk)")
    out = {k: np.stack([np.asarray(o[k]) for o in observations]) for k in OBS_KEYS}
    tasks = model_tasks(tasks)
    out["task_id"] = np.asarray([o["task_id"] if "task_id" in o else task_index(tasks, o["task"], "HapticWAM")
                                 for o in observations], np.int64)
    for k in TACTILE_KEYS + ("object_pos", "rgb_start"):
        if all(k in o for o in observations):
            out[k] = np.stack([np.asarray(o[k]) for o in observations])
    return out


def to_tensors(batch: Mapping, device) -> dict:
    """Numeric numpy arrays / tensors of a batch on ``device``; other values unchanged."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device)
        elif isinstance(v, np.ndarray) and v.dtype.kind in "biuf":
            out[k] = torch.from_numpy(np.ascontiguousarray(v)).to(device)
        else:
            out[k] = v
    return out


def images_to_unit(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 ``(M, H, W, 3)`` -> float ``(M, 3, h, w)`` in [-1, 1] at ``size``."""
    y = x.float().permute(0, 3, 1, 2) / 127.5 - 1.0
    if tuple(y.shape[-2:]) != tuple(size):
        y = Fn.interpolate(y, size=size, mode="bilinear", align_corners=False, antialias=True)
    return y


def resize_fields(fields: torch.Tensor) -> torch.Tensor:
    """``(B, 2, 8, H, W)`` -> ``(B, 2, 8, 36, 48)`` (area when shrinking, bilinear otherwise), NaN -> 0."""
    x = torch.nan_to_num(fields.float())
    if tuple(x.shape[-2:]) == MECH_GRID:
        return x
    B, nf, C = x.shape[:3]
    y = x.flatten(0, 1)
    if x.shape[-2] >= MECH_GRID[0] and x.shape[-1] >= MECH_GRID[1]:
        y = Fn.interpolate(y, size=MECH_GRID, mode="area")
    else:
        y = Fn.interpolate(y, size=MECH_GRID, mode="bilinear", align_corners=False)
    return y.reshape(B, nf, C, *MECH_GRID)


def randn(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """Gaussian noise drawn on the generator's device (a CPU generator gives the same draw whatever
    the model's device), then moved to ``device``."""
    gdev = generator.device if generator is not None else device
    return torch.randn(shape, generator=generator, device=gdev).to(device)


class ObsEncoding(NamedTuple):
    frames: torch.Tensor                 # (B, n_obs, 16, 8, 8) observation group in layout order
    wrench_vec: torch.Tensor             # (B, wrench_dim) pooled E_w
    tactile_change: torch.Tensor | None  # (B, 16) teacher only
    prev_chunk: torch.Tensor             # (B, 16, 7)
    text: torch.Tensor                   # (B, L, text_dim)
    film: torch.Tensor | None = None     # (B, 2 hht_width) state FiLM embedding (state_film)
    state: torch.Tensor | None = None    # (B, S) standardised state vector (FiLM's input; the readout's)

    def repeat(self, k: int) -> "ObsEncoding":
        """Each sample repeated ``k`` times (candidate-major within a sample): B -> B k."""
        return ObsEncoding(*(None if t is None else t.repeat_interleave(k, 0) for t in self))
