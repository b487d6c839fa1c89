"""The deployed replan loop (paper, Training and Inference; :mod:`hapticwam.policy.replan`) and the
closed-loop evaluation's counts (paper, Experiments; :mod:`hapticwam.eval.protocol`)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping

from hapticwam.configs.checks import bools, finite_numbers, positive_ints, strict_from_dict
from hapticwam.data import schema
from hapticwam.data.tasks import eval_seeds

# --- the deployed replan loop (hapticwam.policy.replan) -------------------------------------------

CHUNK = 16                                   # rows per sampled chunk
VETO_SOURCES = ("event", "acc", "max")
# the replan settings a checkpoint saved before the policy section recorded in its model config
# (ModelConfig dropped them; hapticwam.models.wam drops them on load)
LEGACY_MODEL_KEYS = ("n_candidates", "flow_steps")


def _pcheck(cond: bool, field: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"PolicyConfig.{field} {msg}")


@dataclass(frozen=True)
class PolicyConfig:
    """Replan-loop settings of the deployed HapticWAM teacher / student (paper, Training and Inference).

    One replan (:class:`hapticwam.policy.replan.HapticWAMPolicy`) does, in order:

    1. **Sample** ``n_candidates`` chunks ``(16, 7)`` in one batched ``HapticWAM.sample`` call with
       ``flow_steps`` Euler steps; ACC gets the package imagined at the previous replan (None at the
       first replan: the model self-generates it).
    2. **Screen** each candidate by its predicted contact and its descent (penalties, below); a
       candidate whose total penalty exceeds ``screen_reject`` is rejected (if every candidate is,
       none is: the least penalised wins).
    3. **Select** the surviving candidate with the highest score
       ``-(continuity_weight * d_cont + penalty_contact + penalty_descent)``, ``d_cont`` the distance
       of its first ``continuity_steps`` rows to the remainder of the previous plan (at the first
       replan: to the candidates' element-wise median, i.e. the most typical candidate).
    4. **Closing veto** on the chosen chunk.
    5. **Playback length** from the chosen candidate's predicted uncertainty.

    Screening penalties (what and why)
    ----------------------------------
    The contact package and the gripper command come out of the same joint sample, so a candidate
    whose imagined contact contradicts its own gripper command is an incoherent sample -- the
    failure that matters for grasping (closing on air, letting go of a held object):

    * ``penalty_contact = contact_weight * [close_cm * (1 - p_contact) + open_cm * p_held]``: closing
      (``close_cm``: how far, in cm, the chunk's smallest aperture lies below the current commanded
      aperture) while the event head predicts no contact at +1 s, or opening (``open_cm``) while it
      predicts the object still held (``p_held = p(hold) + p(slip)`` at +1 s).  ``p_contact`` is
      ``1 - p(none)`` of the candidate's event head at the first contact step (+1 s).
    * ``penalty_descent = descent_weight * max(0, descent_floor_z - min z) / 1 cm``: the
      end-effector polyline (current TCP + cumulative ``dpos``) descending below the height at which
      the fingertips reach the table (TCP at the pad centre, pads 36 mm long, so 18 mm; the default
      floor leaves 4 mm for pressing before penalising).

    Closing veto
    ------------
    A candidate *closes* when its smallest aperture lies more than ``veto_close_mm`` below the
    current commanded aperture.  It is *vetoed* when it closes while its contact probability is below
    ``veto_threshold``; ``veto_source`` picks that probability: ``"event"`` (``p_contact`` above, per
    candidate), ``"acc"`` (the ACC anticipatory gate g, shared by the candidates) or ``"max"`` (the
    larger of the two).  The executed chunk of a vetoed choice has its aperture rows held at the
    current aperture (``max(row, current)``: it may open, not close); its pose rows are unchanged.
    ``veto=False`` switches the veto off (flags are still recorded).

    Grip consensus (beyond the paper)
    ---------------------------------
    ``grip_consensus=True`` executes the chosen chunk's pose rows with the element-wise median of the
    surviving candidates' aperture rows.  The demonstrator's squeeze depends on hidden mass and
    friction that no observation shows before the lift, so each candidate's aperture is a draw from
    the demonstrators' spread of grips; their median is the more central grip (applied before the veto).

    Contact replan (beyond the paper)
    ---------------------------------
    ``contact_replan=True`` replans at the step after the gripper detects an object while closing
    (:class:`hapticwam.policy.base.GripContactTrigger`: the measured aperture stalls above the
    command -- proprioception, no touch sensing), whatever is left of the plan: the chunk that squeezes
    is then planned from an observation in contact, not from one before it.

    Replanning a WAM with an action readout (beyond the paper)
    ----------------------------------------------------------
    A WAM with an action readout (:mod:`hapticwam.models.readout`) reads its chunk at the first Euler
    pass, and its candidates differ only through the DiT's hidden states, so it replans with
    ``readout_candidates`` chunks of ``readout_flow_steps`` Euler steps instead of ``n_candidates`` /
    ``flow_steps`` (None: those).  Measured on the shipped pair (README, *Session 12* and *Session 15*):
    one candidate and one step place as many of the ladder's 60 starts as four and four, at a ninth of
    the replan time.  :meth:`sampling` gives the pair a model replans with.

    Pose smoothing (beyond the paper)
    ---------------------------------
    ``pose_smoothing=lam > 0`` executes the chosen chunk with its cumulative pose targets smoothed
    (:mod:`hapticwam.policy.smoothing`: an anchored Whittaker smoother, third differences): sampled
    rows jitter about 1.7 mm from row to row where the demonstrator holds still, and the TCP then
    wanders while the pads close.  The aperture rows are left as sampled.  Measured (README, *Session 11*):
    the TCP closes half as fast but higher, and the shipped pair places less; off by default.

    Uncertainty-dependent playback
    ------------------------------
    ``s`` = mean predicted log σ of the chosen candidate over the 3 contact steps and 7 groups.
    Rows executed before the next replan::

        n = n_execute                                   if s <= sigma_low
        n = min_execute                                 if s >= sigma_high
        n = round(n_execute - (s - sigma_low) / (sigma_high - sigma_low) * (n_execute - min_execute))

    ``sigma_low = 0`` is the uncertainty head's output at initialisation (σ = 1, a residual the size
    of the packed scale), so an untrained head plays the nominal 8 rows.

    Ablations (paper, Contact-Imagination Ablation): ``zero_contact`` clamps the generated contact
    frames to the zero package during sampling; ``zero_acc`` zeros only ACC's previous-package input.
    Both go straight to ``HapticWAM.sample``.
    """
    n_candidates: int = 4              # chunks per replan, one batched sample() call
    flow_steps: int = 10               # Euler steps of the sampler
    readout_candidates: int | None = 1  # a WAM with an action readout: chunks per replan (None: n_candidates)
    readout_flow_steps: int | None = 1  # and its Euler steps (None: flow_steps)
    n_execute: int = 8                 # rows executed per replan at nominal confidence
    min_execute: int = 4               # rows executed per replan when uncertain
    sigma_low: float = 0.0             # mean log σ at or below which n_execute rows are played
    sigma_high: float = 0.75           # mean log σ at or above which min_execute rows are played
    grip_consensus: bool = False       # aperture rows: the median over the surviving candidates
    contact_replan: bool = False       # replan at the step after the gripper detects an object
    pose_smoothing: float = 0.0        # Whittaker smoothing (lam) of the chosen chunk's pose rows; 0: off
    veto: bool = True                  # apply the contact-probability closing veto
    veto_threshold: float = 0.5        # contact probability below which closing is vetoed
    veto_close_mm: float = 5.0         # aperture decrease over the chunk that counts as closing
    veto_source: str = "event"         # "event" (1 - p(none) at +1 s), "acc" (ACC gate) or "max"
    # beyond the paper: mm above the task object's grip width (TaskSpec.grip_width, fixed per task)
    # down to which a chunk may narrow without counting as closing, so the approach's pre-shaping
    # (the expert narrows to width + 20-30 mm) passes the veto while a closing onto the object still
    # needs contact; a vetoed chunk is held at max(row, min(current, floor)); None: off
    veto_floor_mm: float | None = None
    contact_weight: float = 1.0        # penalty per cm of gripper motion contradicting the package
    descent_weight: float = 1.0        # penalty per cm of descent below descent_floor_z
    descent_floor_z: float = 0.014     # m: lowest planned TCP height before the descent penalty
    screen_reject: float = 2.0         # total penalty above which a candidate is rejected
    continuity_weight: float = 1.0     # weight of d_cont in the score
    continuity_steps: int = 4          # leading rows compared with the previous plan's remainder
    continuity_pos_m: float = 0.01     # d_cont units: 1 cm of cumulative position,
    continuity_rot_rad: float = 0.1    # 0.1 rad of cumulative rotation,
    continuity_grip_m: float = 0.01    # 1 cm of aperture
    zero_contact: bool = False         # ablation: zero contact package during sampling
    zero_acc: bool = False             # ablation: zero ACC previous-package input
    seed: int = 0                      # sampling noise seed (reset(seed) overrides it)
    compile: bool = False              # compiled DiT kernels for the K-candidate sample (tens of
                                       # seconds to build; hapticwam.models.compiled)

    def __post_init__(self):
        positive_ints(self, "n_candidates", "flow_steps", "n_execute")
        for name in ("readout_candidates", "readout_flow_steps"):
            v = getattr(self, name)
            _pcheck(v is None or (isinstance(v, int) and not isinstance(v, bool) and v >= 1), name,
                    f"must be None or an integer >= 1, got {v!r}")
        _pcheck(self.n_execute <= CHUNK, "n_execute", f"must be an integer in [1, {CHUNK}], got {self.n_execute!r}")
        _pcheck(isinstance(self.min_execute, int) and 1 <= self.min_execute <= self.n_execute, "min_execute",
                f"must be an integer in [1, n_execute={self.n_execute}], got {self.min_execute!r}")
        finite_numbers(self, "sigma_low", "sigma_high", "veto_threshold", "veto_close_mm", "contact_weight",
                       "descent_weight", "descent_floor_z", "screen_reject", "continuity_weight",
                       "continuity_pos_m", "continuity_rot_rad", "continuity_grip_m", "pose_smoothing")
        _pcheck(self.sigma_high > self.sigma_low, "sigma_high",
                f"must be > sigma_low={self.sigma_low}, got {self.sigma_high}")
        _pcheck(0.0 <= self.veto_threshold <= 1.0, "veto_threshold", f"must be in [0, 1], got {self.veto_threshold}")
        _pcheck(self.veto_close_mm >= 0.0, "veto_close_mm", f"must be >= 0, got {self.veto_close_mm}")
        _pcheck(self.veto_floor_mm is None or (isinstance(self.veto_floor_mm, (int, float))
                                                and 0.0 <= self.veto_floor_mm < 80.0),
                "veto_floor_mm", f"must be None or mm in [0, 80), got {self.veto_floor_mm!r}")
        _pcheck(self.veto_source in VETO_SOURCES, "veto_source",
                f"must be one of {VETO_SOURCES}, got {self.veto_source!r}")
        for name in ("contact_weight", "descent_weight", "continuity_weight", "pose_smoothing"):
            _pcheck(getattr(self, name) >= 0.0, name, f"must be >= 0, got {getattr(self, name)}")
        _pcheck(self.screen_reject > 0.0, "screen_reject", f"must be > 0, got {self.screen_reject}")
        positive_ints(self, "continuity_steps")
        _pcheck(self.continuity_steps <= CHUNK, "continuity_steps",
                f"must be an integer in [1, {CHUNK}], got {self.continuity_steps!r}")
        for name in ("continuity_pos_m", "continuity_rot_rad", "continuity_grip_m"):
            _pcheck(getattr(self, name) > 0.0, name, f"must be > 0, got {getattr(self, name)}")
        bools(self, "grip_consensus", "contact_replan", "veto", "zero_contact", "zero_acc", "compile")
        _pcheck(isinstance(self.seed, int) and not isinstance(self.seed, bool), "seed",
                f"must be an integer, got {self.seed!r}")

    def playback_length(self, mean_log_sigma: float) -> int:
        """Rows to execute before the next replan for a mean predicted log σ (class docstring)."""
        s = float(mean_log_sigma)
        if not math.isfinite(s) or s >= self.sigma_high:
            return self.min_execute
        if s <= self.sigma_low:
            return self.n_execute
        frac = (s - self.sigma_low) / (self.sigma_high - self.sigma_low)
        return int(round(self.n_execute - frac * (self.n_execute - self.min_execute)))

    def sampling(self, has_readout: bool) -> tuple[int, int]:
        """``(candidates, Euler steps)`` a replan of a model with / without an action readout uses."""
        if has_readout:
            return (self.readout_candidates or self.n_candidates, self.readout_flow_steps or self.flow_steps)
        return self.n_candidates, self.flow_steps

    def with_sampling(self, n_candidates: int | None = None, flow_steps: int | None = None) -> "PolicyConfig":
        """A copy that replans with ``n_candidates`` / ``flow_steps`` (those given) whether or not the
        model has an action readout (both the plain and the ``readout_*`` fields set)."""
        changes = {}
        if n_candidates is not None:
            changes.update(n_candidates=n_candidates, readout_candidates=n_candidates)
        if flow_steps is not None:
            changes.update(flow_steps=flow_steps, readout_flow_steps=flow_steps)
        return self.replace(**changes)

    def replace(self, **changes) -> "PolicyConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> "PolicyConfig":
        return strict_from_dict(PolicyConfig, d)

    @staticmethod
    def from_checkpoint(config: Mapping) -> "PolicyConfig":
        """The replan settings a teacher / student checkpoint's ``config`` records: its experiment's
        ``policy`` section; a checkpoint saved before that section existed recorded only
        ``n_candidates`` / ``flow_steps``, in its model config (the shipped ones: 4 and 4)."""
        policy = (config.get("experiment") or {}).get("policy")
        if policy is not None:
            return PolicyConfig.from_dict(policy)
        legacy = {k: config.get("model", {})[k] for k in LEGACY_MODEL_KEYS if k in config.get("model", {})}
        return PolicyConfig(**legacy)


# --- closed-loop evaluation (hapticwam.eval.protocol, ablate, ladder) ----------------------------

@dataclass(frozen=True)
class EvalConfig:
    """What a profile changes in the evaluation: counts and sizes only (one code path).  The
    replan settings of the evaluated HapticWAM models are the experiment's ``policy`` section."""
    # starts per task; default: the paper's (the task registry's TaskSpec.eval_seeds["paper"])
    seeds: Mapping[str, tuple[int, ...]] = field(default_factory=lambda: eval_seeds("paper"))
    episode_seconds: float | None = None   # episode cap; None: the profile's SimConfig (14 s)
    ablation_starts: int = 10              # ablation: the first N starts per task (paper: ten)
    probe_episodes: int | None = None      # probe: at most N validation episodes (None: all)
    probe_window_s: float = 1.5            # probe: anchors in the last 1.5 s before the first close
    probe_spacing_s: float = 0.1           # probe: one anchor every 0.1 s
    close_step_mm: float = 3.0             # probe: a close is an aperture command step down > 3 mm

    def __post_init__(self):
        for task, seeds in self.seeds.items():
            if task not in schema.TASKS:
                raise ValueError(f"EvalConfig.seeds: unknown task {task!r}; expected one of {schema.TASKS}")
            if not seeds:
                raise ValueError(f"EvalConfig.seeds[{task!r}]: no seeds")
        if self.episode_seconds is not None and not self.episode_seconds > 1.0:
            raise ValueError(f"EvalConfig.episode_seconds must be > 1 s, got {self.episode_seconds}")
        positive_ints(self, "ablation_starts")
        if not (self.probe_window_s > 0 and self.probe_spacing_s > 0 and self.close_step_mm > 0):
            raise ValueError("EvalConfig.probe_window_s, probe_spacing_s and close_step_mm must be > 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["seeds"] = {k: list(v) for k, v in self.seeds.items()}
        return d
