"""The replan loop of a deployed HapticWAM teacher or student (paper, Training and Inference).

    policy = load_policy("runs/student")            # or HapticWAMPolicy(model, PolicyConfig())
    policy.reset(seed=0)
    action = policy.select_action(env_obs)          # (7,) per 10 Hz step; replans when due
    chunk = policy.predict_action_chunk(env_obs)    # (16, 7): one replan, made the current plan

One replan samples ``n_candidates`` chunks in a single batched ``HapticWAM.sample`` call, screens
them by predicted contact and descent, selects by continuity with the remainder of the previous
plan, applies the contact-probability closing veto and picks the playback length from the
predicted uncertainty (rules and their reasons: :class:`hapticwam.configs.PolicyConfig`).
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from hapticwam.models.wam import TACTILE_KEYS, HapticWAM, load_wam
from hapticwam.models.wam_obs import obs_to_batch
from hapticwam.policy.base import GripContactTrigger, PolicyBase
from hapticwam.data import schema
from hapticwam.data.tasks import get_task
from hapticwam.configs import CHUNK, PolicyConfig
from hapticwam.policy.smoothing import smooth_pose_rows

ACTION_DIM = 7
APERTURE = 6                      # action column of the absolute gripper aperture (m)
STATE_APERTURE = 9                # robot_state index of the measured aperture
EV_NONE, EV_ONSET, EV_HOLD, EV_SLIP, EV_RELEASE = range(5)


# --- records ------------------------------------------------------------------------------------

def _jsonable(x):
    """numpy / torch / nested containers -> JSON types; NaN and ±inf become None (strict JSON)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _array(v, dtype=np.float32) -> np.ndarray:
    """JSON list (None for NaN) -> array."""
    a = np.asarray(v, dtype=object)
    if dtype is bool or np.dtype(dtype).kind in "biu":
        return np.asarray(v, dtype=dtype)
    return np.where(a == None, np.nan, a).astype(dtype)   # noqa: E711  (element-wise None test)


@dataclass
class ReplanRecord:
    """What one replan saw, considered and chose (K candidates; shapes per field)."""
    index: int                       # replan number since reset()
    t: float                         # observation time (s)
    wall_ms: float                   # wall-clock time of the replan
    first: bool                      # prev_package was None: the model self-generated it
    ee_pos: np.ndarray               # (3,) TCP position of the observation
    aperture: float                  # current commanded aperture (m): last executed row
    actions: np.ndarray              # (K, 16, 7) candidates as sampled
    polylines: np.ndarray            # (K, 16, 3) ee_pos + cumulative dpos per candidate
    event_probs: np.ndarray          # (K, 3, 5) event head at +1, +2, +3 s
    log_sigma_mean: np.ndarray       # (K,) mean predicted log σ
    p_contact: np.ndarray            # (K,) 1 - p(none) at +1 s
    penalty_contact: np.ndarray      # (K,) screening: gripper command vs predicted contact
    penalty_descent: np.ndarray      # (K,) screening: descent below the floor
    continuity: np.ndarray           # (K,) d_cont to the previous plan's remainder
    scores: np.ndarray               # (K,) -(w d_cont + penalties)
    rejected: np.ndarray             # (K,) bool: screened out
    vetoed: np.ndarray               # (K,) bool: closes while contact is unlikely
    gate: float                      # ACC anticipatory gate g
    p_evt: np.ndarray                # (5,) ACC event distribution
    chosen: int                      # index of the selected candidate
    veto_applied: bool               # the chosen chunk's aperture rows were held
    playback: int                    # rows executed before the next replan
    chunk: np.ndarray                # (16, 7) the plan as executed (after the veto)
    package: dict = field(default_factory=dict)   # chosen candidate's unpacked package (numpy)
    contact_replan: bool = False     # replanned early: the gripper detected an object (contact_replan)

    def to_dict(self) -> dict:
        """Strict-JSON dict (NaN -> None), e.g. for the viewer and reports."""
        return _jsonable({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @staticmethod
    def from_dict(d: Mapping) -> "ReplanRecord":
        """Inverse of :meth:`to_dict` (None -> NaN in float arrays)."""
        kw = dict(d)
        ints = {"index", "chosen", "playback"}
        scalars = {"t", "wall_ms", "aperture", "gate"}
        bools = {"first", "veto_applied", "contact_replan"}
        for f in dataclasses.fields(ReplanRecord):
            if f.name not in kw and f.default is not dataclasses.MISSING:
                continue                                   # a record written before the field existed
            v = kw[f.name]
            if f.name in ints:
                kw[f.name] = int(v)
            elif f.name in scalars:
                kw[f.name] = float("nan") if v is None else float(v)
            elif f.name in bools:
                kw[f.name] = bool(v)
            elif f.name in ("rejected", "vetoed"):
                kw[f.name] = np.asarray(v, dtype=bool)
            elif f.name == "package":
                kw[f.name] = {k: (np.asarray(x, np.int64) if k == "c_event" else _array(x)) for k, x in v.items()}
            else:
                kw[f.name] = _array(v)
        return ReplanRecord(**kw)


# --- the policy -----------------------------------------------------------------------------------

class HapticWAMPolicy(PolicyBase):
    """Replanning policy around a :class:`HapticWAM` teacher or student (module docstring).

    One class for both: the model knows whether it is a student, which then never reads the
    tactile keys of an observation (they are dropped before batching).  An observation is an
    environment observation dict (``hapticwam.sim.env``: ``rgb``, ``robot_state``, ``wrench_hist``,
    ``t``, ``task`` and, for the teacher, ``gel``, ``fields``, ``fields_prev``, ``contact_state``).
    Every replan leaves a :class:`ReplanRecord` in ``records``.  ``cfg.compile`` runs the
    K-candidate sample on compiled DiT kernels (:mod:`hapticwam.models.compiled`, built here).
    """

    def __init__(self, model: HapticWAM, cfg: PolicyConfig | None = None, ckpt: str | None = None):
        self.model = model.eval()
        self.cfg = cfg or PolicyConfig()
        self.kind = "student" if model.student else "teacher"
        # the ladder's WAM-on-state variant reads the simulator's object position (env.privileged_obs)
        self.needs_privileged = bool(getattr(model.cfg, "privileged_object", False))
        self.ckpt = ckpt
        self.compiled = None                          # CompiledBackbone when cfg.compile
        if self.cfg.compile:
            from hapticwam.models.compiled import CompiledBackbone
            self.compiled = CompiledBackbone(self.model, batch=self.n_candidates)
        self.reset()

    @property
    def n_candidates(self) -> int:
        """Chunks per replan (:meth:`PolicyConfig.sampling`: fewer for a WAM with an action readout)."""
        return self.cfg.sampling(self.model.readout is not None)[0]

    @property
    def flow_steps(self) -> int:
        """Euler steps per replan (:meth:`PolicyConfig.sampling`)."""
        return self.cfg.sampling(self.model.readout is not None)[1]

    def describe(self) -> dict:
        """``{"kind", "ckpt", "config"}`` (what rollouts record in their meta)."""
        return {"kind": self.kind, "ckpt": self.ckpt, "config": self.cfg.to_dict(),
                "sampling": {"n_candidates": self.n_candidates, "flow_steps": self.flow_steps}}

    def reset(self, seed: int | None = None) -> None:
        """Forget the plan, the previous package, the action history and the records; reseed the
        sampling noise (``seed``, else ``cfg.seed``).  Call on every ``env.reset``."""
        super().reset(seed)
        self.records: list[ReplanRecord] = []
        self._plan: np.ndarray | None = None          # (16, 7) current plan
        self._executed = 0                            # rows of the plan already returned
        self._playback = 0                            # rows to return before the next replan
        self._prev_package: torch.Tensor | None = None   # (1, 3, 16, 8, 8)
        self._history: deque | None = None            # last 16 executed rows
        self._rgb_start: np.ndarray | None = None     # the episode's first scene image (locator_frame="start")
        self._contact = GripContactTrigger()          # PolicyConfig.contact_replan
        self._replan_now = False
        self._generator = torch.Generator().manual_seed(int(self.cfg.seed if seed is None else seed))

    # --- LeRobot contract ------------------------------------------------------------------
    def image_keys(self) -> tuple[str, ...]:
        """Images the next call reads: the scene image (and the teacher's gel images) at a replan."""
        if self._replans_next():
            return ("rgb",) if self.model.student else ("rgb", "gel")
        return ()

    def _replans_next(self) -> bool:
        return self._plan is None or self._executed >= self._playback or self._replan_now

    def select_action(self, obs: Mapping) -> np.ndarray:
        """The next action row ``(7,)`` float32; replans when the playback length is used up."""
        if self._replans_next():
            self.predict_action_chunk(obs)
        row = self._plan[self._executed].copy()
        self._executed += 1
        self._history.append(row.copy())
        if self.cfg.contact_replan and self._contact.update(obs):
            self._replan_now = True                   # the next step replans, in contact
        return row

    def predict_action_chunk(self, obs: Mapping) -> np.ndarray:
        """One replan -> the chosen chunk ``(16, 7)`` (after the veto), made the current plan.

        The chosen candidate's packed contact package becomes the next replan's ``prev_package``
        (ACC input); at the first replan it is None and the model self-generates one.
        """
        t0 = time.perf_counter()
        cfg, K = self.cfg, self.n_candidates
        obs = {k: v for k, v in obs.items() if not (self.model.student and k in TACTILE_KEYS)}
        prev_chunk = self._prev_chunk(obs)                                     # (16, 7)
        obs["prev_chunk"] = prev_chunk
        if self._rgb_start is None:
            self._rgb_start = np.asarray(obs["rgb"]).copy()
        obs["rgb_start"] = self._rgb_start
        first = self._prev_package is None
        out = self.model.sample(obs_to_batch([obs], self.model.tasks), n_candidates=K, n_steps=self.flow_steps,
                                prev_package=self._prev_package, zero_contact=cfg.zero_contact,
                                zero_acc=cfg.zero_acc, generator=self._generator, backbone=self.compiled)
        actions = out.actions[0].float().cpu().numpy().astype(np.float32)      # (K, 16, 7)
        event_probs = out.event_probs[0].float().cpu().numpy()                 # (K, 3, 5)
        log_sigma = out.log_sigma[0].float().cpu().numpy()                     # (K, 3, 7)
        gate = float(out.gate[0])
        ee = np.asarray(obs["robot_state"], np.float32)[:3]
        ap_now = float(prev_chunk[-1, APERTURE])
        polylines = ee[None, None] + np.cumsum(actions[..., :3], axis=1)       # (K, 16, 3)

        # screening: gripper command vs predicted contact at +1 s, descent below the floor
        p_contact = 1.0 - event_probs[:, 0, EV_NONE]                           # (K,)
        p_held = event_probs[:, 0, EV_HOLD] + event_probs[:, 0, EV_SLIP]
        close_m = np.maximum(ap_now - actions[:, :, APERTURE].min(1), 0.0)     # (K,)
        open_m = np.maximum(actions[:, :, APERTURE].max(1) - ap_now, 0.0)
        pen_contact = cfg.contact_weight * 100.0 * (close_m * (1.0 - p_contact) + open_m * p_held)
        pen_descent = cfg.descent_weight * 100.0 * np.maximum(cfg.descent_floor_z - polylines[:, :, 2].min(1), 0.0)
        penalty = pen_contact + pen_descent
        rejected = penalty > cfg.screen_reject

        # selection by continuity with the remainder of the previous plan
        continuity = self._continuity(actions)
        scores = -(cfg.continuity_weight * continuity + penalty)
        if rejected.all():                                                     # the least penalised wins
            pool = np.flatnonzero(penalty == penalty.min())
        else:
            pool = np.flatnonzero(~rejected)
        chosen = int(pool[np.argmax(scores[pool])])

        # contact-probability closing veto
        p_veto = {"event": p_contact, "acc": np.full(K, gate),
                  "max": np.maximum(p_contact, gate)}[cfg.veto_source]
        hold = ap_now                              # a vetoed chunk's aperture rows stay at or above this
        closes = close_m * 1000.0 > cfg.veto_close_mm
        if cfg.veto_floor_mm is not None:          # narrowing above the object's width is pre-shaping
            hold = min(ap_now, get_task(obs["task"]).grip_width + cfg.veto_floor_mm / 1000.0)
            closes &= actions[:, :, APERTURE].min(1) < hold
        vetoed = closes & (p_veto < cfg.veto_threshold)
        chunk = actions[chosen].copy()
        if cfg.grip_consensus:                     # the aperture rows: the surviving candidates' median
            chunk[:, APERTURE] = np.median(actions[pool, :, APERTURE], axis=0)
        if cfg.pose_smoothing > 0.0:               # the pose rows without their row-to-row jitter
            chunk = smooth_pose_rows(chunk, cfg.pose_smoothing)
        veto_applied = bool(cfg.veto and vetoed[chosen])
        if veto_applied:
            chunk[:, APERTURE] = np.maximum(chunk[:, APERTURE], hold)
        # the gripper's command range: the executor clips there, and the rows this policy records as
        # executed (its next previous chunk) must be the ones executed -- an unclipped aperture row
        # relative to the last command would otherwise wind up below the pads replan after replan
        chunk[:, APERTURE] = np.clip(chunk[:, APERTURE], 0.0, schema.GRIPPER_MAX)

        # uncertainty-dependent playback; the chosen package feeds the next replan's ACC
        ls_mean = log_sigma.reshape(K, -1).mean(1)                             # (K,)
        playback = cfg.playback_length(float(ls_mean[chosen]))
        self._prev_package = out.contact_frames[:, chosen].detach().clone()    # (1, 3, 16, 8, 8)
        package = {k: v[0, chosen].detach().float().cpu().numpy() if v.is_floating_point()
                   else v[0, chosen].detach().cpu().numpy() for k, v in out.package.items()}
        contact = bool(self._replan_now and self._plan is not None and self._executed < self._playback)
        self._plan, self._executed, self._playback, self._replan_now = chunk, 0, playback, False
        rec = ReplanRecord(
            index=len(self.records), t=float(obs.get("t", float("nan"))), wall_ms=0.0, first=first,
            ee_pos=ee.copy(), aperture=ap_now, actions=actions, polylines=polylines.astype(np.float32),
            event_probs=event_probs, log_sigma_mean=ls_mean, p_contact=p_contact,
            penalty_contact=pen_contact, penalty_descent=pen_descent, continuity=continuity,
            scores=scores, rejected=rejected, vetoed=vetoed, gate=gate,
            p_evt=out.p_evt[0].float().cpu().numpy(), chosen=chosen, veto_applied=veto_applied,
            playback=playback, chunk=chunk.copy(), package=package, contact_replan=contact)
        rec.wall_ms = 1e3 * (time.perf_counter() - t0)
        self.records.append(rec)
        self.replan_ms.append(rec.wall_ms)
        self._monitor(obs, out.readout_inputs)
        return chunk.copy()

    # --- helpers -----------------------------------------------------------------------------
    def _monitor(self, obs: Mapping, readout_inputs=None) -> None:
        """Model inputs in the units the tokenizer standardises them to (HHTNorm); with an
        action readout, also its standardised inputs (every candidate's)."""
        n = self.model.hht_norm
        z = {"robot_state": (np.asarray(obs["robot_state"], np.float64) - n.robot_offset) / n.robot_scale,
             "prev_chunk": (np.asarray(obs["prev_chunk"], np.float64) - n.action_offset) / n.action_scale,
             "wrench_hist": np.asarray(obs["wrench_hist"], np.float64) / n.wrench_scale}
        if not self.model.student and "contact_state" in obs:
            z["contact_state"] = np.nan_to_num(np.asarray(obs["contact_state"], np.float64)) / n.state_scale
        if readout_inputs is not None:
            z["readout_inputs"] = readout_inputs.float().cpu().numpy()
        self.monitor.check(z)

    def _prev_chunk(self, obs: Mapping) -> np.ndarray:
        """The last 16 executed rows ``(16, 7)``, as in training windows; before the first row: zero
        deltas and the current commanded aperture (``prev_action[6]``, else the measured
        ``robot_state[9]``).  An observation that carries its own ``prev_chunk`` (e.g. a training
        window) uses that instead."""
        if "prev_chunk" in obs:
            pc = np.asarray(obs["prev_chunk"], np.float32)
            if pc.shape != (CHUNK, ACTION_DIM):
                raise ValueError(f"HapticWAMPolicy: obs['prev_chunk'] must be ({CHUNK}, {ACTION_DIM}), got {pc.shape}")
            return pc
        if self._history is None:
            if "prev_action" in obs:
                ap = float(np.asarray(obs["prev_action"]).reshape(-1)[APERTURE])
            else:
                ap = float(np.asarray(obs["robot_state"]).reshape(-1)[STATE_APERTURE])
            row = np.zeros(ACTION_DIM, np.float32)
            row[APERTURE] = ap
            self._history = deque([row.copy() for _ in range(CHUNK)], maxlen=CHUNK)
        return np.stack(self._history).astype(np.float32)

    def _continuity(self, actions: np.ndarray) -> np.ndarray:
        """``d_cont (K,)``: mean over the first m rows of the cumulative-position, cumulative-rotation
        (summed rotation vectors) and aperture differences to the previous plan's remainder, in
        the config's units; the reference is the candidates' median when there is no remainder."""
        cfg = self.cfg
        if self._plan is not None and self._executed < CHUNK:
            ref = self._plan[self._executed:]
        else:
            ref = np.median(actions, axis=0)
        m = min(cfg.continuity_steps, len(ref))
        a, r = actions[:, :m], ref[None, :m]
        dp = np.linalg.norm(np.cumsum(a[..., :3], 1) - np.cumsum(r[..., :3], 1), axis=-1) / cfg.continuity_pos_m
        dr = np.linalg.norm(np.cumsum(a[..., 3:6], 1) - np.cumsum(r[..., 3:6], 1), axis=-1) / cfg.continuity_rot_rad
        dg = np.abs(a[..., APERTURE] - r[..., APERTURE]) / cfg.continuity_grip_m
        return (dp + dr + dg).mean(1).astype(np.float32)


def load_policy(ckpt_dir: str | Path, cfg: PolicyConfig | None = None, expected_kind: str | None = None,
                device: str | torch.device = "cpu") -> HapticWAMPolicy:
    """A teacher or student checkpoint directory -> its :class:`HapticWAMPolicy` (``cfg`` default:
    the replan settings the checkpoint records, :meth:`PolicyConfig.from_checkpoint`)."""
    kinds = expected_kind if expected_kind is not None else ("teacher", "student")
    model = load_wam(ckpt_dir, expected_kind=kinds).to(device)
    return HapticWAMPolicy(model, cfg or checkpoint_policy(ckpt_dir), ckpt=str(ckpt_dir))


def checkpoint_policy(ckpt_dir: str | Path) -> PolicyConfig:
    """The replan settings a teacher / student checkpoint records (its experiment's ``policy``
    section; :meth:`PolicyConfig.from_checkpoint`): what it was trained to be deployed with."""
    from hapticwam.checkpoint import read_checkpoint_config
    return PolicyConfig.from_checkpoint(read_checkpoint_config(ckpt_dir, ("teacher", "student"))["config"])
