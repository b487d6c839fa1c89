"""Evaluation statistics of the paper's protocol (Experiments: Evaluation Protocol, Main Results,
Force Analysis, Contact-Imagination Ablation).

* :func:`wilson_interval` — the descriptive 95 % Wilson score interval of a placement rate
  (paper: 19/20 -> 76.4-99.1 %, 17/20 -> 64.0-94.8 %, 5/10 -> 23.7-76.3 %).
* :func:`paired_sign_test` — the exact two-sided sign test over shared starts on the
  four-level outcome (0 no held grasp, 1 held, 2 lifted, 3 placed).
* :func:`force_reference` — F_ref = mean + 3 s (sample standard deviation) of the pinch peaks
  of the waffle/carton trials the sensor rule scores as placements, pooled across models.
* :func:`grasp_labels` — the sensor-based grasp-quality label (over-/under-grasp/clean).
* :func:`endpoint_error` — the offline terminal-endpoint-error probe (mm) with its no-move
  reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy import stats as _st

from hapticwam.data.tasks import TASKS as _TASK_SPECS

OUTCOME_LEVELS = ("no_held_grasp", "held", "lifted", "placed")   # level 0..3
# which tasks enter F_ref (TaskSpec.force_reference) and whose damage is scored by cracking
# (TaskSpec.damage == "crack"): the task registry, hapticwam.data.tasks
CONTACT_N = 0.5   # pinch peak (N) above which a trial without a `touched` flag counts as contacted


# --- Wilson interval ---------------------------------------------------------------------------

def _check_counts(successes: int, trials: int) -> tuple[int, int]:
    if int(trials) != trials or int(successes) != successes:
        raise ValueError(f"successes and trials must be integers, got {successes!r}/{trials!r}")
    k, n = int(successes), int(trials)
    if n <= 0:
        raise ValueError(f"trials must be positive, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"successes must lie in [0, trials={n}], got {k}")
    return k, n


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion, as FRACTIONS in [0, 1].

    ``wilson_interval(19, 20)`` -> ``(0.764, 0.991)`` (rounded); use
    :func:`wilson_interval_percent` for percentages.  Identical to
    ``scipy.stats.binomtest(k, n).proportion_ci(confidence, method="wilson")``.
    Raises ``ValueError`` for ``trials <= 0`` or ``successes`` outside ``[0, trials]``.
    """
    k, n = _check_counts(successes, trials)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    z = float(_st.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low, high = max(0.0, centre - half), min(1.0, centre + half)
    # the exact endpoints at 0 and n (floating point leaves ~1e-17 residue otherwise)
    return (0.0 if k == 0 else float(low)), (1.0 if k == n else float(high))


def wilson_interval_percent(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """:func:`wilson_interval` in percent (0-100)."""
    lo, hi = wilson_interval(successes, trials, confidence)
    return 100.0 * lo, 100.0 * hi


# --- paired sign test ----------------------------------------------------------------------------

@dataclass(frozen=True)
class SignTestResult:
    n_pos: int        # starts where a's level > b's
    n_neg: int        # starts where a's level < b's
    n_ties: int       # dropped from the test
    p_value: float    # exact two-sided, Binomial(n_pos + n_neg, 0.5); 1.0 when every start ties

    @property
    def n_shared(self) -> int:
        return self.n_pos + self.n_neg + self.n_ties


def _aligned(a, b) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(a, Mapping) != isinstance(b, Mapping):
        raise TypeError("paired_sign_test: give two sequences aligned by start or two {seed: level} mappings, not one of each")
    if isinstance(a, Mapping):
        common = sorted(set(a) & set(b))
        if not common:
            raise ValueError(f"paired_sign_test: the two outcome maps share no seed "
                             f"(a has {sorted(a)[:5]}..., b has {sorted(b)[:5]}...)")
        xa = np.array([a[s] for s in common], dtype=float)
        xb = np.array([b[s] for s in common], dtype=float)
    else:
        xa, xb = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
        if xa.size != xb.size:
            raise ValueError(f"paired_sign_test: sequences aligned by start must have equal length, got {xa.size} and {xb.size}")
        if xa.size == 0:
            raise ValueError("paired_sign_test: no shared starts")
    for name, x in (("a", xa), ("b", xb)):
        bad = ~np.isin(x, np.arange(len(OUTCOME_LEVELS)))
        if bad.any():
            raise ValueError(f"paired_sign_test: {name} holds {x[bad][:3].tolist()}, not outcome levels 0..3")
    return xa, xb


def paired_sign_test(a: Sequence[int] | Mapping[int, int], b: Sequence[int] | Mapping[int, int]) -> SignTestResult:
    """Exact two-sided sign test of model a against model b over shared starts.

    ``a`` and ``b`` are four-level outcomes (0 no held grasp, 1 held, 2 lifted, 3 placed),
    either equal-length sequences aligned by start or ``{seed: level}`` mappings aligned on
    their common seeds.  Ties are dropped; the p-value is the two-sided exact binomial test of
    ``n_pos`` out of ``n_pos + n_neg`` at 0.5 (``scipy.stats.binomtest``).  Five positive
    starts and no negative give p = 0.0625.
    """
    xa, xb = _aligned(a, b)
    n_pos, n_neg = int((xa > xb).sum()), int((xa < xb).sum())
    n_ties = int(xa.size - n_pos - n_neg)
    n = n_pos + n_neg
    p = 1.0 if n == 0 else float(_st.binomtest(n_pos, n, 0.5, alternative="two-sided").pvalue)
    return SignTestResult(n_pos, n_neg, n_ties, min(1.0, p))


# --- force reference and grasp labels -------------------------------------------------------------

def force_reference(pinch_peaks: Sequence[float]) -> float:
    """F_ref = mean + 3 * sample std (ddof = 1) of the given pinch peaks (N).

    Pass the pinch peaks of the waffle/carton trials that the sensor rule scores as placements,
    pooled across all models (egg trials never enter).  Needs at least two finite values.
    """
    x = np.asarray(pinch_peaks, dtype=float).ravel()
    if x.size < 2:
        raise ValueError(f"force_reference needs at least two placement pinch peaks, got {x.size}")
    if not np.all(np.isfinite(x)):
        raise ValueError("force_reference: pinch peaks contain NaN or inf")
    return float(x.mean() + 3.0 * x.std(ddof=1))


def _get(row, key, default=None):
    try:
        v = row[key]
    except (KeyError, IndexError):
        return default
    return default if v is None or (isinstance(v, str) and v == "") else v


def truthy(v) -> bool:
    """A trial field as a bool: a CSV's "True" / "1" / "yes" strings or a bool."""
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "y", "t")
    return bool(v)


def contacted(row: Mapping) -> bool:
    """Did the fingers contact the object?  ``touched`` when the row has it; otherwise
    ``outcome_level >= 1`` (a held grasp implies contact) or ``pinch_peak_n > CONTACT_N``."""
    t = _get(row, "touched")
    if t is not None:
        return truthy(t)
    return int(_get(row, "outcome_level", 0)) >= 1 or float(_get(row, "pinch_peak_n", 0.0)) > CONTACT_N


def grasp_label(row: Mapping, f_ref: float) -> str:
    """Sensor-based grasp-quality label of one trial (paper, Evaluation Protocol).

    Rule, in this order:

    1. ``"over_grasp"`` — waffles/carton: ``pinch_peak_n > f_ref`` (a reference exceedance);
       egg: ``cracked`` (F_ref does not define the egg over-grasp).
    2. ``"under_grasp"`` — the fingers contacted the object (:func:`contacted`) but no held
       lift followed: ``outcome_level < 2``.
    3. ``"clean"`` otherwise (including trials that never touched the object).

    ``row`` needs ``task``, ``outcome_level``, ``pinch_peak_n`` and, for eggs, ``cracked``.
    """
    spec = _TASK_SPECS.get(str(row["task"]))
    level = int(row["outcome_level"])
    if spec is not None and spec.damage == "crack":
        over = truthy(_get(row, "cracked", False))
    else:
        over = float(row["pinch_peak_n"]) > f_ref
    if over:
        return "over_grasp"
    if level < 2 and contacted(row):
        return "under_grasp"
    return "clean"


def grasp_labels(trials: Sequence[Mapping], f_ref: float) -> list[str]:
    """:func:`grasp_label` of every trial row, in order."""
    return [grasp_label(r, f_ref) for r in trials]


# --- terminal endpoint error ----------------------------------------------------------------------

@dataclass(frozen=True)
class EndpointError:
    mean_mm: float                 # mean distance predicted endpoint -> demonstrator endpoint
    no_move_mm: float | None       # same for a policy that stays at its start (None without starts)
    n: int
    errors_mm: np.ndarray          # (N,) per-sample distances


def chunk_endpoint(start: np.ndarray, chunk: np.ndarray) -> np.ndarray:
    """Hand position a predicted action chunk would reach.

    start: (N, 3) end-effector positions at sampling time (m); chunk: (N, T, >=3) actions whose
    first three columns are per-step end-effector position deltas (m), applied cumulatively to
    the executor's target (schema action row).  Returns (N, 3).
    """
    start = np.asarray(start, dtype=float)
    chunk = np.asarray(chunk, dtype=float)
    if start.ndim != 2 or start.shape[1] != 3 or chunk.ndim != 3 or chunk.shape[0] != start.shape[0] or chunk.shape[2] < 3:
        raise ValueError(f"chunk_endpoint: expected start (N, 3) and chunk (N, T, >=3), got {start.shape} and {chunk.shape}")
    return start + chunk[:, :, :3].sum(axis=1)


def endpoint_error(predicted: np.ndarray, demonstrated: np.ndarray, start: np.ndarray | None = None) -> EndpointError:
    """Terminal endpoint error (paper, Contact-Imagination Ablation), in millimetres.

    predicted: (N, 3) hand positions the predicted 1.6 s chunks would reach (m);
    demonstrated: (N, 3) positions the demonstrator actually reached (m);
    start: optional (N, 3) hand positions at sampling time, giving the no-move reference
    (the error of a policy that does not move; 28.2 mm in the paper).
    """
    p = np.asarray(predicted, dtype=float)
    d = np.asarray(demonstrated, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != d.shape or p.shape[0] == 0:
        raise ValueError(f"endpoint_error: expected two equal (N, 3) arrays with N >= 1, got {p.shape} and {d.shape}")
    err = 1000.0 * np.linalg.norm(p - d, axis=1)
    no_move = None
    if start is not None:
        s = np.asarray(start, dtype=float)
        if s.shape != d.shape:
            raise ValueError(f"endpoint_error: start must be {d.shape}, got {s.shape}")
        no_move = float(1000.0 * np.linalg.norm(s - d, axis=1).mean())
    return EndpointError(float(err.mean()), no_move, int(err.size), err)
