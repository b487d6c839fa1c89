"""Behaviour-cloning heads of the learning ladder (rungs 1 and 2): observation -> action chunk.

    feats = obs_features(batch, privileged=True)        # (B, F) float32, numpy
    net = BCNet(BCConfig(privileged=True), norm)         # norm: BCNorm fitted on training data
    chunk = net.predict(feats, rgb=None)                 # (B, 16, 7) env action rows

Rung 1 (``privileged=True``) sees low-dimensional state: the robot state (TCP position, tool
rotation, aperture), the commanded TCP target, the last commanded aperture, each pad's
tactile contact state (normal force, area, slip, mask fraction), the arm-side wrench, the task
and what the scripted expert knows that no camera or sensor shows: the *object pose* and
the hidden physics' holding and crushing forces (privileged).  Rung 2 (``privileged=False``, ``image=True``) replaces the
object pose by a small CNN over the 64 x 64 scene image: the same head, so a drop from rung 1
to rung 2 is what perception costs.

Actions are targets relative to the current command (:func:`chunk_to_target`), every input
and output standardised with a floored standard deviation (:class:`BCNorm`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch
import torch.nn as nn

from hapticwam.configs import LOCATOR_FRAMES
from hapticwam.data import schema
from hapticwam.data.tasks import model_tasks, task_index
from hapticwam.models.locator import FEATURE_DIM as LOCATOR_DIM
from hapticwam.models.locator import YAW_DIM, LocatorConfig, ObjectLocator, soft_argmax_keypoints

CHUNK = 16
_CS = {k: i for i, k in enumerate(schema.CONTACT_STATE)}
PAD_COLS = [_CS["fz"], _CS["area"], _CS["slip"], _CS["mask_frac"]]
# (name, width, std floor in the feature's unit)
STATE_FEATURES = (("tcp_pos", 3, 1e-3), ("tcp_rot6d", 6, 1e-2), ("aperture", 1, 1e-3),
                  ("target_minus_tcp", 3, 1e-3), ("aperture_cmd", 1, 1e-3),
                  ("pad_fz_area_slip_mask", 2 * len(PAD_COLS), 0.1), ("wrench", 6, 0.1))
# then the task one-hot ("task", one column per task of the net's ``tasks``, floor 1.0): feature_layout
OBJECT_FEATURES = (("object_pos", 3, 1e-3), ("object_minus_tcp", 3, 1e-3), ("object_xaxis_xy", 2, 1e-2))
HIDDEN_FEATURES = (("log_min_grip_crush_n", 2, 0.05),)
PRIVILEGED_FEATURES = OBJECT_FEATURES + HIDDEN_FEATURES
# BCConfig.touch_history: what the pads felt since they closed on the object (:class:`PinchHistory`)
TOUCH_HISTORY_FEATURES = (("pinch_on", 1, 0.1), ("pinch_indent", 1, 1e-4), ("pinch_log_stiffness", 1, 0.1))
TARGET_FLOORS = (1e-3,) * 3 + (1e-2,) * 3 + (1e-3,)     # m, rad, m per action column
APERTURE_CMD = 3 + 6 + 1 + 3                            # feature column of the commanded aperture
TASK_COL = sum(w for _, w, _ in STATE_FEATURES)   # first task one-hot column


def _with_forces(privileged: bool, hidden_forces: bool | None) -> bool:
    return bool(privileged if hidden_forces is None else hidden_forces)


class PinchHistory:
    """What the pads have felt since they closed on the object, from the observations alone: one
    :meth:`update` per action tick with the measured aperture (``robot_state[9]``) and the pads'
    normal forces.  The pinch starts at the first tick with both pads above ``contact_n`` (its
    aperture ``a0`` kept) and ends when neither pad is; its features are ``(on, indent, log
    stiffness)``: 1, how far the pads have closed since (``a0 - a``, m) and ``log(mean pad force /
    indent)`` (N/m, the indent floored at ``min_indent_m``); zeros outside a pinch.  On the touch
    physics a soft object gives way about 30 times as far as a stiff one at the same force
    (README, *Session 16*); what squeeze it needs follows its stiffness there."""

    def __init__(self, contact_n: float = 0.3, min_indent_m: float = 1e-5):
        self.contact_n, self.min_indent_m = float(contact_n), float(min_indent_m)
        self.reset()

    def reset(self) -> None:
        self._a0: float | None = None

    def update(self, aperture: float, fz) -> np.ndarray:
        fz = np.nan_to_num(np.asarray(fz, np.float64).reshape(-1))
        if fz.min() > self.contact_n:
            if self._a0 is None:
                self._a0 = float(aperture)
        elif fz.max() <= self.contact_n:
            self._a0 = None
        if self._a0 is None:
            return np.zeros(3, np.float32)
        indent = self._a0 - float(aperture)
        stiff = np.log(max(float(fz.mean()), 1e-3) / max(indent, self.min_indent_m))
        return np.asarray([1.0, indent, stiff], np.float32)

    def update_state(self, robot_state, contact_state) -> np.ndarray:
        """:meth:`update` from one tick's ``robot_state`` (16,) and ``contact_state`` (2, 11)."""
        cs = np.asarray(contact_state).reshape(schema.N_FINGERS, -1)
        return self.update(float(np.asarray(robot_state).reshape(-1)[9]), cs[:, _CS["fz"]])


def pinch_history(robot_state: np.ndarray, contact_state: np.ndarray) -> np.ndarray:
    """(T, 3) :class:`PinchHistory` features of one episode's action ticks in time order
    (``robot_state`` (T, 16), ``contact_state`` (T, 2, 11)): what a deployed policy computes tick by tick."""
    h = PinchHistory()
    rows = [h.update_state(r, c) for r, c in zip(robot_state, contact_state)]
    return np.stack(rows) if rows else np.zeros((0, 3), np.float32)


def feature_layout(privileged: bool, hidden_forces: bool | None = None,
                   tasks=None, touch_history: bool = False) -> tuple[tuple[str, int, float], ...]:
    """The feature columns: the state and the one-hot of ``tasks`` (default: every registered task),
    then the object pose (``privileged``), then the hidden holding / crushing forces
    (``hidden_forces``; None: with the object pose), then the pinch history (``touch_history``)."""
    return (STATE_FEATURES + (("task", len(model_tasks(tasks)), 1.0),) + (OBJECT_FEATURES if privileged else ())
            + (HIDDEN_FEATURES if _with_forces(privileged, hidden_forces) else ())
            + (TOUCH_HISTORY_FEATURES if touch_history else ()))


def _quat_xaxis(q: np.ndarray) -> np.ndarray:
    """(B, 4) wxyz -> (B, 2): x, y of the body's x axis in the world."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], axis=1)


def obs_features(b: Mapping, privileged: bool, hidden_forces: bool | None = None, tasks=None,
                 touch_history: bool = False) -> np.ndarray:
    """(B, F) float32 features from a batch of observations (keys of
    :func:`hapticwam.data.ticks.tick_samples` or env observations stacked; ``task`` as names
    or ``task_id`` ints, positions in ``tasks``, the net's task names; default every registered task;
    ``touch_history``: ``pinch_history`` (B, 3), :func:`pinch_history`'s features)."""
    tasks = model_tasks(tasks)
    rs = np.asarray(b["robot_state"], np.float32)
    B = rs.shape[0]
    tcp = rs[:, :3]
    cs = np.nan_to_num(np.asarray(b["contact_state"], np.float32)).reshape(B, schema.N_FINGERS, -1)
    if "task_id" in b:
        tid = np.asarray(b["task_id"], np.int64).reshape(B)
    else:
        tid = np.asarray([task_index(tasks, t, "BC features") for t in b["task"]], np.int64)
    parts = [tcp, rs[:, 3:9], rs[:, 9:10], np.asarray(b["ee_target"], np.float32) - tcp,
             np.asarray(b["prev_action"], np.float32)[:, 6:7], cs[:, :, PAD_COLS].reshape(B, -1),
             np.asarray(b["wrench"], np.float32), np.eye(len(tasks), dtype=np.float32)[tid]]
    if privileged:
        op = np.asarray(b["object_pos"], np.float32)
        parts += [op, op - tcp, _quat_xaxis(np.asarray(b["object_quat"], np.float32))]
    if _with_forces(privileged, hidden_forces):
        hid = np.stack([np.asarray(b["min_grip_n"], np.float32).reshape(B), np.asarray(b["crush_n"], np.float32).reshape(B)], 1)
        parts.append(np.log(np.maximum(hid, 1e-3)))
    if touch_history:
        if "pinch_history" not in b:
            raise ValueError("obs_features: touch_history needs the 'pinch_history' features (pinch_history())")
        parts.append(np.asarray(b["pinch_history"], np.float32).reshape(B, 3))
    return np.concatenate(parts, axis=1).astype(np.float32)


# Action representation (UMI-like, not relative to the last action): the chunk's TCP positions and
# summed rotation vectors *relative to the current commanded target* (the cumulative sums of the
# env's delta rows) and the aperture relative to the current commanded aperture (closing on force is
# then "a little more" or "stop", not an absolute width to regress to a tenth of a millimetre).
# :func:`chunk_to_target` / :func:`target_to_chunk` convert exactly.  Every input and output
# dimension is standardised with a *floored* standard deviation (:class:`BCNorm`): a dimension that
# is constant in the demonstrations stays near zero instead of turning a 1e-4 deviation into 100
# sigma.
def target_to_chunk(target: np.ndarray, aperture_cmd: np.ndarray | float = 0.0) -> np.ndarray:
    """(B, 16, 7) targets -> env delta rows (first differences of columns 0..5; the aperture
    plus the current commanded aperture ``aperture_cmd`` (B,))."""
    out = target.copy()
    out[..., 1:, :6] = target[..., 1:, :6] - target[..., :-1, :6]
    out[..., 6] = target[..., 6] + np.asarray(aperture_cmd, np.float32).reshape(-1, 1)
    return out


def chunk_to_target(chunk: np.ndarray, aperture_cmd: np.ndarray | float = 0.0) -> np.ndarray:
    """(B, 16, 7) env delta rows -> targets relative to the current commanded pose and aperture."""
    out = chunk.copy()
    out[..., :6] = np.cumsum(chunk[..., :6], axis=-2)
    out[..., 6] = chunk[..., 6] - np.asarray(aperture_cmd, np.float32).reshape(-1, 1)
    return out


@dataclass(frozen=True)
class BCNorm:
    """Standardisation with floored scales: ``(x - mean) / max(std, floor)`` for the features
    ``(F,)`` and the targets ``(16, 7)``."""
    feat_mean: tuple[float, ...]
    feat_std: tuple[float, ...]
    target_mean: tuple[tuple[float, ...], ...]
    target_std: tuple[tuple[float, ...], ...]

    @staticmethod
    def fit(feats: np.ndarray, targets: np.ndarray, privileged: bool, hidden_forces: bool | None = None,
            tasks=None, touch_history: bool = False) -> "BCNorm":
        floors = np.concatenate([np.full(w, f) for _, w, f in feature_layout(privileged, hidden_forces, tasks,
                                                                             touch_history)])
        if floors.shape[0] != feats.shape[1]:
            raise ValueError(f"BCNorm.fit: {feats.shape[1]} features, layout has {floors.shape[0]}")
        fs = np.maximum(feats.std(0), floors)
        ts = np.maximum(targets.std(0), np.asarray(TARGET_FLOORS)[None])
        return BCNorm(tuple(map(float, feats.mean(0))), tuple(map(float, fs)),
                      tuple(tuple(map(float, r)) for r in targets.mean(0)),
                      tuple(tuple(map(float, r)) for r in ts))

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_dict(d: Mapping) -> "BCNorm":
        return BCNorm(tuple(d["feat_mean"]), tuple(d["feat_std"]),
                      tuple(map(tuple, d["target_mean"])), tuple(map(tuple, d["target_std"])))


@dataclass(frozen=True)
class BCConfig:
    privileged: bool = True         # rung 1: object pose in the features
    # the hidden holding / crushing forces the expert closes on (privileged physics): None follows
    # ``privileged``; set apart, it tells what the pose costs from what the force knowledge costs
    hidden_forces: bool | None = None
    image: bool = False             # rung 2: a CNN over the scene image
    locator: bool = False           # rung 2b: the pretrained object locator's estimate from the image
    # which image the locator reads: "current" (the replan's frame) or "start" (the episode's first
    # frame, the object at rest and unoccluded; ModelConfig.locator_frame)
    locator_frame: str = "current"
    # the locator's estimate of the object's yaw too (a LocatorConfig(yaw=True) locator; README,
    # *Session 22*): without it rung 2 grips every object at the demonstrations' mean turn
    locator_yaw: bool = False
    hidden: int = 512
    layers: int = 3
    image_dim: int = 128
    crop: int = 4                   # training: random shift of the image by up to this many pixels
    n_execute: int = 16             # deployment: rows executed before the next replan (of 16; measured best)
    relative_aperture: bool = True  # aperture targets relative to the commanded aperture (else absolute)
    # deployment: a chunk whose aperture stays within this of the commanded one holds it exactly
    # (0: off).  With relative targets a hold predicted at -0.05 mm per replan integrates into a
    # squeeze over a 5 s transport; the Robotiq 2F-85 itself resolves 85 mm / 255 = 0.33 mm.
    aperture_deadband_m: float = 0.0
    # deployment: replan at the step after the gripper detects an object while closing
    # (hapticwam.policy.base.GripContactTrigger), whatever is left of the chunk
    contact_replan: bool = False
    # the pads' pinch so far (:class:`PinchHistory`: closed how far at what force, i.e. the object's
    # stiffness) as three more features; beyond the paper (README, *Session 21*)
    touch_history: bool = False

    @property
    def uses_hidden_forces(self) -> bool:
        return _with_forces(self.privileged, self.hidden_forces)

    def __post_init__(self):
        if self.hidden_forces is not None and not isinstance(self.hidden_forces, bool):
            raise ValueError(f"BCConfig.hidden_forces must be None, True or False, got {self.hidden_forces!r}")
        if self.locator and self.crop:
            raise ValueError(f"BCConfig.crop must be 0 with the locator (a shifted image moves its estimate "
                             f"while the demonstrated action stays), got {self.crop}")
        if self.locator_frame not in LOCATOR_FRAMES:
            raise ValueError(f"BCConfig.locator_frame must be one of {LOCATOR_FRAMES}, got {self.locator_frame!r}")
        if self.locator_frame == "start" and (self.image or not self.locator):
            raise ValueError("BCConfig.locator_frame='start' needs locator=True and image=False (the rung "
                             "then reads only the episode's first frame)")
        if not (self.privileged or self.image or self.locator):
            raise ValueError("BCConfig: a rung needs the object pose (privileged), the image or the locator")
        if self.locator_yaw and not self.locator:
            raise ValueError("BCConfig.locator_yaw needs locator=True (the yaw is the locator's estimate)")
        if self.hidden < 1 or self.layers < 1:
            raise ValueError(f"BCConfig.hidden and layers must be >= 1, got {self.hidden}, {self.layers}")


class ImageEncoder(nn.Module):
    """(B, 3, 64, 64) uint8-range -> (B, image_dim): two stride-2 convs to 16 x 16, then spatial
    soft-argmax keypoints (x, y and peak of each of ``keypoints`` maps), as robomimic's visual BC."""

    def __init__(self, out_dim: int = 128, keypoints: int = 32):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, 16, 5, 2, 2), nn.GELU(), nn.Conv2d(16, 32, 3, 2, 1), nn.GELU(),
            nn.Conv2d(32, 32, 3, 1, 1), nn.GELU(), nn.Conv2d(32, keypoints, 3, 1, 1))
        self.proj = nn.Sequential(nn.Linear(2 * keypoints + keypoints, out_dim), nn.GELU())

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.proj(soft_argmax_keypoints(self.conv(rgb / 127.5 - 1.0)))   # maps (B, K, 16, 16)


class BCNet(nn.Module):
    """Features (+ image) -> normalised targets (B, 16, 7); ``tasks``: the task names of the
    features' one-hot (default every registered task; the checkpoint stores them)."""

    def __init__(self, cfg: BCConfig, norm: BCNorm, tasks=None):
        super().__init__()
        self.cfg = cfg
        self.tasks = model_tasks(tasks)
        n_feat = len(norm.feat_mean)
        self.register_buffer("feat_mean", torch.tensor(norm.feat_mean, dtype=torch.float32))
        self.register_buffer("feat_std", torch.tensor(norm.feat_std, dtype=torch.float32))
        self.register_buffer("target_mean", torch.tensor(norm.target_mean, dtype=torch.float32))
        self.register_buffer("target_std", torch.tensor(norm.target_std, dtype=torch.float32))
        self.image = ImageEncoder(cfg.image_dim) if cfg.image else None
        # frozen, pretrained apart (hapticwam.train.locator); weights from set_locator or the checkpoint
        self.locator = (ObjectLocator(LocatorConfig(yaw=cfg.locator_yaw), tasks=self.tasks).requires_grad_(False)
                        if cfg.locator else None)
        d = (n_feat + (cfg.image_dim if cfg.image else 0) + (LOCATOR_DIM if cfg.locator else 0)
             + (YAW_DIM if cfg.locator_yaw else 0))
        mods = []
        for _ in range(cfg.layers):
            mods += [nn.Linear(d, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.GELU()]
            d = cfg.hidden
        mods.append(nn.Linear(d, CHUNK * schema.ACTION_DIM))
        self.mlp = nn.Sequential(*mods)

    def normalize_features(self, feats: torch.Tensor) -> torch.Tensor:
        return (feats - self.feat_mean) / self.feat_std

    def set_locator(self, locator: ObjectLocator) -> None:
        """Load a trained :class:`ObjectLocator`'s weights (frozen); the rung must read one."""
        if self.locator is None:
            raise ValueError("BCNet.set_locator: this rung has no object locator (BCConfig.locator)")
        if locator.tasks != self.tasks:
            raise ValueError(f"BCNet.set_locator: the locator's tasks {locator.tasks} != the rung's {self.tasks}")
        if locator.cfg != self.locator.cfg:
            raise ValueError(f"BCNet.set_locator: BCConfig.locator_yaw={self.cfg.locator_yaw} needs a locator trained "
                             f"with yaw={self.cfg.locator_yaw} (hapticwam train-locator --set locator.yaw=...), "
                             f"got {locator.cfg}")
        self.locator.load_state_dict(locator.state_dict(), strict=True)
        self.locator.eval().requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.locator is not None:
            self.locator.eval()
        return self

    def forward(self, feats: torch.Tensor, rgb: torch.Tensor | None = None) -> torch.Tensor:
        """feats (B, F) raw; rgb (B, 3, H, W) float 0..255 or None -> (B, 16, 7) normalised targets."""
        x = self.normalize_features(feats).clamp(-10.0, 10.0)
        if self.image is not None:
            if rgb is None:
                raise ValueError("BCNet: this rung needs the scene image (rgb)")
            x = torch.cat([x, self.image(rgb)], 1)
        if self.locator is not None:
            if rgb is None:
                raise ValueError("BCNet: this rung needs the scene image (rgb) for its locator")
            task_id = feats[:, TASK_COL:TASK_COL + len(self.tasks)].argmax(1)
            with torch.no_grad():
                x = torch.cat([x, self.locator.features(rgb, task_id, feats[:, :3], self.cfg.locator_yaw)], 1)
        return self.mlp(x).view(-1, CHUNK, schema.ACTION_DIM)

    def loss(self, feats, rgb, targets, weight: torch.Tensor | None = None) -> torch.Tensor:
        """L1 on standardised targets (as ACT); ``weight`` (B, 16, 7): each element's loss weight,
        the mean then over the weighted ones (a relabelled rollout's grip rows alone)."""
        err = (self(feats, rgb) - (targets - self.target_mean) / self.target_std).abs()
        if weight is None:
            return err.mean()
        return (err * weight).sum() / weight.sum().clamp(min=1.0)

    @torch.no_grad()
    def predict(self, feats: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray:
        """(B, F) features and (B, H, W, 3) uint8 images -> (B, 16, 7) env delta rows."""
        f = torch.as_tensor(feats, dtype=torch.float32)
        im = None if rgb is None else torch.as_tensor(np.asarray(rgb)).permute(0, 3, 1, 2).float()
        y = self(f, im) * self.target_std + self.target_mean
        return target_to_chunk(y.numpy().astype(np.float32), self.aperture_reference(feats))

    def aperture_reference(self, feats: np.ndarray) -> np.ndarray:
        """(B,) what the aperture targets are relative to: the commanded aperture, or 0 (absolute)."""
        return feats[:, APERTURE_CMD] if self.cfg.relative_aperture else np.zeros(len(feats), np.float32)
