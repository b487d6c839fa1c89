"""Action readout: a small head that reads a frozen HapticWAM's action chunk (beyond the paper).

    ro = ActionReadout(ReadoutConfig(), state_dim, hidden_dim, touch_dim)   # fitted by train.readout
    model.attach_readout(ro)             # HapticWAM.sample then reads every candidate's actions here
    rows = ro(state, task_id, pooled, gate, p_evt, touch)   # (B, 16, 7) "target" rows (touch: optional)

Why: on two CPU cores a WAM sees about 30 k training windows where a BC head sees 250 k-1 M, and
its chunk, decoded from the frozen DiT's output layer, stays coarse (the first-frame teacher's x0
at tau = 1 is 17.5 mm from the expert's rows on 792 validation windows; an MLP on the same model's
state encoding and task reads them to 5.3 mm).  The readout is that MLP, trained after the WAM on
its frozen features (:mod:`hapticwam.train.readout`), as the paper's contact heads read the contact frames.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping

import torch
from torch import nn

from hapticwam.data import schema
from hapticwam.data.tasks import checkpoint_tasks, model_tasks

CHUNK = 16
TARGET_FLOORS = (1e-3,) * 3 + (1e-2,) * 3 + (1e-3,)   # m, rad, m per action column
FEATURE_FLOOR = 1e-2                                   # floor on the standardised inputs' scales
N_EVENTS = 5


@dataclass(frozen=True)
class ReadoutConfig:
    hidden_pcs: int = 8       # principal components of the pooled hidden states (0: state alone)
    width: int = 512
    layers: int = 3
    touch: bool = False       # + ACC's contact-package summary (and a teacher's measured contact state)

    def __post_init__(self):
        if self.hidden_pcs < 0 or self.width < 1 or self.layers < 1:
            raise ValueError(f"ReadoutConfig: hidden_pcs >= 0, width >= 1 and layers >= 1 required, got {self}")


class ActionReadout(nn.Module):
    """The head; ``state_dim``: the WAM's state vector width, ``hidden_dim``: frames x width of
    the pooled hidden states.  Normalisation and the principal axes are buffers (set by
    :meth:`fit_normalisation`), so a checkpoint carries everything inference needs.

    * inputs: the WAM's standardised state vector (the input of its state FiLM), the task, ACC's gate
      and event distribution, and ``hidden_pcs`` principal components of the DiT's last hidden states
      pooled per frame at the first Euler pass (tau = 1) -- observation, video, contact and action
      frames, so what the teacher feels and what the model imagines can enter the chunk;
    * with ``ReadoutConfig.touch`` also touch, as numbers: the summary of the contact package ACC reads
      (:func:`~hapticwam.models.acc.package_summary`, 35 numbers: imagined event bands, forces, CoP, slip,
      wrenches) for every WAM, and for a teacher the measured contact state of both pads (2 x 11) -- the
      imagined touch of the paper's student and the felt touch of its teacher in the action path; the
      ``zero_contact`` / ``zero_acc`` ablations reach the imagined part;
    * output: the chunk in the ``"target"`` representation (:func:`~hapticwam.models.contact_codec.encode_action_rows`),
      standardised with floored scales (1 mm, 0.01 rad, 1 mm), trained by L1 as the BC rungs are.

    Video and contact are still sampled by rectified flow; each candidate's readout sees its own
    first-pass hidden states, and zeroing the imagined contact (``zero_contact``) changes them.
    """

    def __init__(self, cfg: ReadoutConfig, state_dim: int, hidden_dim: int, touch_dim: int = 0, tasks=None):
        super().__init__()
        self.cfg, self.state_dim, self.hidden_dim = cfg, int(state_dim), int(hidden_dim)
        self.tasks = model_tasks(tasks)     # the task one-hot's names, in order (its WAM's)
        self.touch_dim = int(touch_dim) if cfg.touch else 0
        k = cfg.hidden_pcs
        self.in_dim = self.state_dim + len(self.tasks) + 1 + N_EVENTS + k + self.touch_dim
        self.register_buffer("pc_mean", torch.zeros(self.hidden_dim))
        self.register_buffer("pc_axes", torch.zeros(self.hidden_dim, k))
        self.register_buffer("feat_mean", torch.zeros(self.in_dim))
        self.register_buffer("feat_std", torch.ones(self.in_dim))
        self.register_buffer("target_mean", torch.zeros(CHUNK * schema.ACTION_DIM))
        self.register_buffer("target_std", torch.ones(CHUNK * schema.ACTION_DIM))
        layers, d = [], self.in_dim
        for _ in range(cfg.layers):
            layers += [nn.Linear(d, cfg.width), nn.GELU()]
            d = cfg.width
        layers.append(nn.Linear(d, CHUNK * schema.ACTION_DIM))
        self.net = nn.Sequential(*layers)

    def config_dict(self) -> dict:
        return {"cfg": dataclasses.asdict(self.cfg), "state_dim": self.state_dim, "hidden_dim": self.hidden_dim,
                "touch_dim": self.touch_dim, "tasks": list(self.tasks)}

    @staticmethod
    def from_config(d: Mapping) -> "ActionReadout":
        return ActionReadout(ReadoutConfig(**d["cfg"]), int(d["state_dim"]), int(d["hidden_dim"]),
                             int(d.get("touch_dim", 0)), checkpoint_tasks(d))

    def raw_features(self, state: torch.Tensor, task_id: torch.Tensor, pooled: torch.Tensor,
                     gate: torch.Tensor, p_evt: torch.Tensor, touch: torch.Tensor | None = None) -> torch.Tensor:
        """Unstandardised inputs ``(B, in_dim)``; ``pooled (B, F, W)``, ``gate (B,)`` or ``(B, 1)``,
        ``touch (B, touch_dim)`` (:func:`touch_inputs`; read only when the config has ``touch``)."""
        B = state.shape[0]
        if state.shape[1] != self.state_dim or pooled.flatten(1).shape[1] != self.hidden_dim:
            raise ValueError(f"ActionReadout: expected state (B, {self.state_dim}) and pooled hidden states of "
                             f"{self.hidden_dim} numbers, got {tuple(state.shape)} and {tuple(pooled.shape)}")
        task = torch.nn.functional.one_hot(task_id.long().reshape(B), len(self.tasks)).to(state)
        pcs = (pooled.flatten(1).float() - self.pc_mean) @ self.pc_axes
        parts = [state.float(), task, gate.reshape(B, 1).float(), p_evt.reshape(B, -1).float(), pcs]
        if self.touch_dim:
            if touch is None or touch.shape != (B, self.touch_dim):
                raise ValueError(f"ActionReadout: expected touch inputs (B, {self.touch_dim}), "
                                 f"got {None if touch is None else tuple(touch.shape)}")
            parts.append(touch.float())
        return torch.cat(parts, 1)

    @torch.no_grad()
    def fit_normalisation(self, pooled: torch.Tensor, feats_fn, targets: torch.Tensor) -> None:
        """Principal axes of ``pooled (N, hidden_dim)``, then the input statistics of
        ``feats_fn()`` (the raw features with those axes) and the targets' floored scales."""
        x = pooled.float()
        self.pc_mean.copy_(x.mean(0))
        if self.cfg.hidden_pcs:
            _, _, v = torch.linalg.svd(x - self.pc_mean, full_matrices=False)
            self.pc_axes.copy_(v[: self.cfg.hidden_pcs].T)
        f = feats_fn()
        self.feat_mean.copy_(f.mean(0))
        self.feat_std.copy_(f.std(0).clamp(min=FEATURE_FLOOR))
        y = targets.reshape(targets.shape[0], -1).float()
        floors = torch.tensor(TARGET_FLOORS).repeat(CHUNK)
        self.target_mean.copy_(y.mean(0))
        self.target_std.copy_(torch.maximum(y.std(0), floors))

    def standardised(self, raw: torch.Tensor) -> torch.Tensor:
        return (raw - self.feat_mean) / self.feat_std

    def predict_standardised(self, z: torch.Tensor) -> torch.Tensor:
        """Standardised inputs -> standardised targets ``(B, 112)`` (the training loss's space)."""
        return self.net(z)

    def rows(self, z: torch.Tensor) -> torch.Tensor:
        """Standardised inputs ``(B, in_dim)`` -> ``(B, 16, 7)`` chunk in the ``"target"``
        representation (physical units)."""
        return (self.net(z) * self.target_std + self.target_mean).reshape(-1, CHUNK, schema.ACTION_DIM)

    def forward(self, state, task_id, pooled, gate, p_evt, touch=None) -> torch.Tensor:
        """-> ``(B, 16, 7)`` chunk in the ``"target"`` representation (physical units)."""
        return self.rows(self.standardised(self.raw_features(state, task_id, pooled, gate, p_evt, touch)))


def touch_inputs(summary: torch.Tensor, contact_state: torch.Tensor | None) -> torch.Tensor:
    """The readout's touch inputs ``(B, touch_dim)``: ACC's package summary ``(B, 35)`` and, for a
    teacher, the measured contact state ``(B, 2, 11)`` of both pads (None for a student)."""
    parts = [summary.float()]
    if contact_state is not None:
        parts.append(torch.nan_to_num(contact_state.float().flatten(1), nan=0.0))   # no contact: NaN CoP
    return torch.cat(parts, 1)
