"""A deterministic evaluation fixture that reproduces the paper's reported counts.

:func:`paper_trials` builds a ``trials.csv``-shaped table (list of row dicts) for the three
models the workbench evaluates — ``teacher``, ``student``, ``dp`` (Diffusion Policy); π0.5
cannot be run offline and is not invented here.  Per-start outcome levels are chosen so that
the report, from these rows alone, reproduces the paper's tables, force analysis and sign tests
(the numbers: :func:`paper_trials`), which checks the report's statistics against known answers
(``tests/eval/test_report.py``, notebook 08).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hapticwam.eval.stats import force_reference, grasp_label

MODELS = ("teacher", "student", "dp")
SEEDS = {"waffles": tuple(range(101, 121)), "carton": tuple(range(101, 121)), "egg": tuple(range(101, 111))}
PAPER_PROBE = {"intact": 22.31, "zero_contact": 28.31, "zero_acc": 22.35, "no_move": 28.2}

# Per-start outcome level (index i is seed 101 + i): 0 no held grasp, 1 held, 2 lifted, 3 placed.
_LEVELS = {
    ("student", "waffles"): [3, 3, 3, 2] + [3] * 16,
    ("teacher", "waffles"): [3, 1, 3, 2, 3, 3, 0, 3, 3, 1, 3, 3, 0, 3, 3, 1, 3, 3, 3, 3],
    ("dp", "waffles"):      [3, 1, 0, 0, 1, 2, 0, 1, 0, 1, 3, 1, 2, 0, 1, 1, 0, 1, 2, 1],
    ("student", "carton"):  [3, 3, 0, 3, 3, 1, 3, 3, 2, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 3],
    ("teacher", "carton"):  [2, 3, 3, 3, 0, 1, 3, 3, 2, 3, 3, 2, 3, 0, 3, 3, 2, 3, 3, 0],
    ("dp", "carton"):       [0, 3, 0, 2, 0, 0, 1, 3, 0, 2, 0, 0, 2, 0, 0, 3, 0, 2, 0, 0],
    ("student", "egg"):     [3, 3, 3, 3, 3, 2, 2, 1, 0, 2],
    ("teacher", "egg"):     [3, 3, 3, 2, 1, 3, 2, 1, 0, 2],
    ("dp", "egg"):          [3, 3, 2, 2, 0, 3, 3, 0, 0, 2],
}
# starts (indices) that touched the object although the outcome stayed below "lifted" at level 0
_TOUCHED_AT_ZERO = {("teacher", "waffles"): {6, 12}, ("dp", "waffles"): {2}, ("student", "carton"): {2},
                    ("dp", "egg"): {7}}
# sensor-rule placement verdicts that differ from the success verdict (index -> sensor_placed)
_SENSOR_FLIP = {("teacher", "waffles"): {17: False}, ("dp", "waffles"): {10: False},
                ("student", "carton"): {14: False}, ("dp", "carton"): {15: False},
                ("student", "egg"): {5: True}, ("teacher", "egg"): {3: True}}
_CRACKED = {("dp", "egg"): {2, 3}}
_EXCEED = {("teacher", "waffles"): {3: 3.5, 17: 6.1}}   # index -> newtons above F_ref
# Table force: (mean, sd) of the pinch peak at sensor-defined placements
_FORCE = {
    ("teacher", "waffles"): (16.7, 4.7), ("teacher", "carton"): (11.4, 1.4), ("teacher", "egg"): (24.9, 9.2),
    ("student", "waffles"): (14.3, 3.6), ("student", "carton"): (11.8, 2.2), ("student", "egg"): (18.8, 9.1),
    ("dp", "waffles"): (14.1, 0.0), ("dp", "carton"): (10.1, 1.1), ("dp", "egg"): (27.1, 3.1),
}
_REPLAN_MS = {"teacher": 82.0, "student": 64.0, "dp": 41.0}
# contact-imagination ablation on the student's first ten starts per task
_ABLATION = {
    "zero_contact": {"waffles": [2, 1, 0, 1, 3, 2, 1, 0, 1, 2], "carton": [1, 3, 2, 0, 1, 3, 1, 2, 3, 1],
                     "egg": [1, 0, 2, 1, 1, 0, 2, 1, 0, 1]},
    "zero_acc": {"waffles": [3, 3, 3, 2, 3, 3, 1, 3, 3, 3], "carton": [3, 3, 0, 3, 3, 1, 3, 3, 2, 3],
                 "egg": [3, 3, 3, 3, 2, 2, 2, 1, 0, 2]},
}


def _exact_samples(mean: float, sd: float, n: int, key: int) -> np.ndarray:
    """n values with exactly this sample mean and sd (ddof=1), evenly spread, deterministically shuffled.

    An even spread (uniform quantiles) keeps the largest placement within ~1.6 sd of its mean,
    so no placement crosses the pooled F_ref (a normal-quantile spread would put the teacher's
    largest waffle placement above it).
    """
    if n == 1:
        return np.array([mean])
    z = (np.arange(n) + 0.5) / n
    z = (z - z.mean()) / z.std(ddof=1)
    return mean + sd * np.random.default_rng(key).permutation(z)


def _ramp(i: int, lo: float, hi: float) -> float:
    """A deterministic value in [lo, hi] varying with the start index."""
    return lo + (hi - lo) * ((i * 7919) % 97) / 96.0


def paper_trials(zero_acc: bool = False) -> list[dict]:
    """The fixture trials table: one dict per trial with the ``trials.csv`` columns

    model, task, seed, condition, outcome_level, success, sensor_placed, touched, pinch_peak_n,
    grasp_label, cracked, replan_ms_median.

    From these rows alone the report reproduces:

    * Table rigpairs: teacher 14/20, 12/20, 4/10; student 19/20, 17/20, 5/10; DP 2/20, 3/20, 4/10.
    * Table force: sensor-defined placement counts and pinch-force mean ± sd per model and task
      (teacher 16.7±4.7 (13), 11.4±1.4 (12), 24.9±9.2 (5); student 14.3±3.6 (19), 11.8±2.2 (16),
      18.8±9.1 (6); DP 14.1 (1), 10.1 (2), 27.1±3.1 (4)).
    * Force analysis: two reference exceedances (teacher, waffles), none for the student;
      under-grasps teacher 5/1/2, student 0/2/1, DP 10/1/1; two egg cracks for DP.
    * Sign tests, student vs teacher: p = 0.0625, 0.125, 1.0; student vs DP: p < 0.001 on waffles
      and carton, p = 0.6875 on eggs.
    * Table imagination: intact student on the first ten starts 9/10, 7/10, 5/10; zero contact
      1/10, 3/10, 0/10 (condition ``"zero_contact"``).
    * The endpoint-error probe (:data:`PAPER_PROBE`): intact 22.31 mm, zero contact 28.31 mm,
      zero ACC 22.35 mm, no move 28.2 mm.

    The paper reports no closed-loop zero-ACC trials; ``zero_acc=True`` adds an *illustrative*
    ``"zero_acc"`` condition (8/10, 7/10, 4/10) that exercises that table column and is not a
    paper result.
    """
    rows: list[dict] = []
    for mi, model in enumerate(MODELS):
        for ti, task in enumerate(SEEDS):
            key = (model, task)
            levels = _LEVELS[key]
            success = [lv == 3 for lv in levels]
            flips = _SENSOR_FLIP.get(key, {})
            sensor = [flips.get(i, s) for i, s in enumerate(success)]
            placed_idx = [i for i, s in enumerate(sensor) if s and i not in _EXCEED.get(key, {})]
            mean, sd = _FORCE[key]
            forces = dict(zip(placed_idx, _exact_samples(mean, sd, len(placed_idx), 10 * mi + ti)))
            for i, (seed, lv) in enumerate(zip(SEEDS[task], levels)):
                touched = lv >= 1 or i in _TOUCHED_AT_ZERO.get(key, set())
                cracked = i in _CRACKED.get(key, set())
                if i in forces:
                    f = float(forces[i])
                elif cracked:
                    f = _ramp(i, 36.0, 42.0)
                elif not touched:
                    f = 0.0
                elif lv < 2:
                    f = _ramp(i, 2.5, 7.0)                      # contact without a held lift
                else:
                    f = _ramp(i, 0.7, 1.0) * mean if mean else 12.0
                rows.append(dict(model=model, task=task, seed=seed, condition="intact", outcome_level=lv,
                                 success=bool(success[i]), sensor_placed=bool(sensor[i]), touched=bool(touched),
                                 pinch_peak_n=round(f, 3), cracked=cracked,
                                 replan_ms_median=round(_REPLAN_MS[model] + _ramp(i + ti, -3.0, 3.0), 2)))
    conditions = ["zero_contact"] + (["zero_acc"] if zero_acc else [])
    for ci, cond in enumerate(conditions):
        for ti, task in enumerate(SEEDS):
            mean = _FORCE[("student", task)][0]
            for i, lv in enumerate(_ABLATION[cond][task]):
                touched = lv >= 1 or i % 3 == 0
                f = _ramp(i + 5 * ci, 0.8, 1.15) * mean if lv >= 2 else (_ramp(i, 2.5, 7.0) if touched else 0.0)
                rows.append(dict(model="student", task=task, seed=SEEDS[task][i], condition=cond, outcome_level=lv,
                                 success=lv == 3, sensor_placed=lv == 3, touched=bool(touched),
                                 pinch_peak_n=round(f, 3), cracked=False,
                                 replan_ms_median=round(_REPLAN_MS["student"] + _ramp(i + ti, -3.0, 3.0), 2)))

    f_ref = fixture_force_reference(rows)
    for r in rows:
        idx = r["seed"] - 101
        extra = _EXCEED.get((r["model"], r["task"]), {})
        if r["condition"] == "intact" and idx in extra:
            r["pinch_peak_n"] = round(f_ref + extra[idx], 3)
        r["grasp_label"] = grasp_label(r, f_ref)
    return rows


def fixture_force_reference(rows: list[dict]) -> float:
    """F_ref, Eq. (30, force-reference), over the intact waffle/carton sensor-rule placements of ``rows``.

    Computed from the fixture's own placements (three models, 63 samples), so it differs from the
    paper's 24.8 N (four models, 73 samples).
    """
    peaks = [r["pinch_peak_n"] for r in rows if r["condition"] == "intact" and r["task"] in ("waffles", "carton")
             and r["sensor_placed"]]
    return force_reference(peaks)


def write_fixture(eval_dir: str | Path, zero_acc: bool = False, probe: bool = True) -> Path:
    """Write the fixture as ``eval_dir/trials.csv`` (and ``probe.json``); returns ``eval_dir``."""
    from hapticwam.eval.report import write_trials_csv
    from hapticwam.fileio import write_bytes
    eval_dir = Path(eval_dir)
    eval_dir.mkdir(parents=True, exist_ok=True)
    write_trials_csv(paper_trials(zero_acc=zero_acc), eval_dir / "trials.csv")
    if probe:
        write_bytes(eval_dir / "probe.json", (json.dumps(PAPER_PROBE, indent=1) + "\n").encode())
    return eval_dir
