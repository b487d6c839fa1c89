"""Render the paper's evaluation tables and plots from recorded closed-loop trials.

``render_report(eval_dir)`` reads ``eval_dir/trials.csv`` (one row per trial) and, when present,
``eval_dir/probe.json`` (the offline terminal-endpoint-error probe, ``{condition: mm,
"no_move": mm}``), and writes into ``out_dir`` (default ``eval_dir``), each file atomically:

    report.md        the tables below, in Markdown
    success.csv      Table rigpairs: placements per model and task, pooled, per-task mean, Wilson CI
    force.csv        Table force: pinch peak at sensor-defined placements, mean, sd, samples
    grasp.csv        over-/under-grasp, reference exceedances, egg cracks per model and task
    sign_tests.csv   paired exact sign tests between every pair of models per task
    ablation.csv     Table imagination: intact vs zero contact (vs zero ACC) on shared starts
    probe.csv        the endpoint-error probe (only with probe.json)
    success.png, force.png, ablation.png (only with ablation trials; :mod:`hapticwam.eval.report_figures`)
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
from pathlib import Path

import numpy as np

from hapticwam.errors import WorkbenchError
from hapticwam.data.tasks import force_reference_tasks, task_names
from hapticwam.eval.stats import force_reference, grasp_label, paired_sign_test, wilson_interval_percent
from hapticwam.fileio import write_bytes

# trials.csv: outcome_level 0 no held grasp, 1 held, 2 lifted, 3 placed; grasp_label as recorded by
# the simulator; replan_ms_median may be empty.  Optional: condition ("intact" when absent;
# "zero_contact", "zero_acc" for the ablation), touched (fingers contacted the object),
# sensor_placed (the sensor rule's placement verdict; outcome_level == 3 when absent).
REQUIRED_COLUMNS = ("model", "task", "seed", "outcome_level", "success", "pinch_peak_n", "grasp_label",
                    "cracked", "replan_ms_median")
OPTIONAL_COLUMNS = ("condition", "touched", "sensor_placed", "phase", "input_flags", "expert_dist_mm")
PHASE_ORDER = ("none", "approached", "touched", "grasped", "lifted", "placed")
INTACT = "intact"
MODEL_ORDER = ("teacher", "student", "action_only", "dp")          # Table rigpairs row order
SIGN_ORDER = ("student", "teacher", "action_only", "dp")           # sign tests: ours first
MODEL_NAMES = {"teacher": "Teacher (Ours)", "student": "Student (Ours)", "action_only": "Action-only student",
               "dp": "Diffusion Policy"}
CONDITION_NAMES = {"intact": "Intact student", "zero_contact": "Zero contact", "zero_acc": "Zero ACC input"}
PI05_NOTE = ("π0.5 is not evaluated: its weights cannot be downloaded offline and the workbench does not "
             "train a stand-in, so the paper's π0.5 rows have no counterpart here.")


class TrialsError(WorkbenchError):
    """A trials.csv that cannot be read; the message names the file, the column and the line."""


# --- reading / writing ---------------------------------------------------------------------------

def _parse_bool(v: str, path, col, line) -> bool:
    s = v.strip().lower()
    if s in ("1", "true", "yes", "t", "y"):
        return True
    if s in ("0", "false", "no", "f", "n"):
        return False
    raise TrialsError(f"{path}: column {col!r}, line {line}: {v!r} is not a boolean")


def _parse_num(v: str, path, col, line, kind=float, allow_empty=False):
    if allow_empty and v.strip() in ("", "nan", "NaN"):
        return float("nan")
    try:
        x = kind(float(v)) if kind is int else float(v)
        if kind is int and float(v) != x:
            raise ValueError
    except (ValueError, OverflowError):
        raise TrialsError(f"{path}: column {col!r}, line {line}: {v!r} is not a{'n integer' if kind is int else ' number'}")
    if kind is float and not math.isfinite(x):
        raise TrialsError(f"{path}: column {col!r}, line {line}: {v!r} is not finite")
    return x


def read_trials(path: str | Path) -> list[dict]:
    """Read and validate a trials.csv; returns typed row dicts (condition filled with "intact")."""
    path = Path(path)
    if not path.is_file():
        raise TrialsError(f"{path}: no such file (expected the evaluation's trials table)")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise TrialsError(f"{path}: missing required column {missing[0]!r}"
                              + (f" (and {missing[1:]})" if len(missing) > 1 else "") + f"; header is {header}")
        raw = list(reader)
    if not raw:
        raise TrialsError(f"{path}: no trial rows")
    rows, seen = [], {}
    for line, r in enumerate(raw, start=2):
        row = dict(model=r["model"].strip(), task=r["task"].strip(),
                   seed=_parse_num(r["seed"], path, "seed", line, int),
                   condition=(r.get("condition") or INTACT).strip() or INTACT,
                   outcome_level=_parse_num(r["outcome_level"], path, "outcome_level", line, int),
                   success=_parse_bool(r["success"], path, "success", line),
                   pinch_peak_n=_parse_num(r["pinch_peak_n"], path, "pinch_peak_n", line),
                   grasp_label=r["grasp_label"].strip(),
                   cracked=_parse_bool(r["cracked"], path, "cracked", line),
                   replan_ms_median=_parse_num(r["replan_ms_median"], path, "replan_ms_median", line, allow_empty=True))
        for col in ("model", "task"):
            if not row[col]:
                raise TrialsError(f"{path}: column {col!r}, line {line}: empty")
        if not 0 <= row["outcome_level"] <= 3:
            raise TrialsError(f"{path}: column 'outcome_level', line {line}: {row['outcome_level']} is not in 0..3")
        if row["pinch_peak_n"] < 0:
            raise TrialsError(f"{path}: column 'pinch_peak_n', line {line}: negative force {row['pinch_peak_n']}")
        for col in ("touched", "sensor_placed"):
            if col in header and (r.get(col) or "").strip():
                row[col] = _parse_bool(r[col], path, col, line)
        if (r.get("phase") or "").strip():
            row["phase"] = r["phase"].strip()
            if row["phase"] not in PHASE_ORDER:
                raise TrialsError(f"{path}: column 'phase', line {line}: {row['phase']!r} is not one of {PHASE_ORDER}")
        if (r.get("input_flags") or "").strip():
            row["input_flags"] = _parse_num(r["input_flags"], path, "input_flags", line, int)
        if (r.get("expert_dist_mm") or "").strip():
            row["expert_dist_mm"] = _parse_num(r["expert_dist_mm"], path, "expert_dist_mm", line)
        key = (row["model"], row["task"], row["seed"], row["condition"])
        if key in seen:
            raise TrialsError(f"{path}: line {line} repeats model/task/seed/condition {key} of line {seen[key]}")
        seen[key] = line
        rows.append(row)
    return rows




def _csv_text(rows: list[dict], columns: list[str] | None = None) -> str:
    columns = columns or (list(rows[0]) if rows else [])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def write_trials_csv(rows: list[dict], path: str | Path) -> Path:
    """Write trial rows as a trials.csv (required columns first), atomically."""
    path = Path(path)
    extra = [c for c in OPTIONAL_COLUMNS if any(c in r for r in rows)]
    write_bytes(path, _csv_text(rows, list(REQUIRED_COLUMNS) + extra).encode())
    return path


# --- tables ----------------------------------------------------------------------------------------

def _ordered(values, order) -> list[str]:
    values = set(values)
    return [v for v in order if v in values] + sorted(values - set(order))


def _pct(k: int, n: int) -> str:
    r = 100.0 * k / n
    return f"{r:.0f}%" if abs(r - round(r)) < 1e-9 else f"{r:.1f}%"


def _cell(k: int, n: int) -> str:
    return f"{_pct(k, n)} ({k}/{n})"


def _ci(k: int, n: int) -> str:
    lo, hi = wilson_interval_percent(k, n)
    return f"{lo:.1f}–{hi:.1f}"


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else ("1.0" if p >= 1.0 else f"{p:.3g}")


def _name(model: str) -> str:
    return MODEL_NAMES.get(model, model)


def success_table(rows: list[dict]) -> list[dict]:
    """Intact trials: placements per (model, task), then "pooled" and "per_task_mean" rows."""
    intact = [r for r in rows if r["condition"] == INTACT]
    out = []
    for m in _ordered({r["model"] for r in intact}, MODEL_ORDER):
        rates = []
        mine = [r for r in intact if r["model"] == m]
        for t in _ordered({r["task"] for r in mine}, task_names()) + ["pooled"]:
            sel = mine if t == "pooled" else [r for r in mine if r["task"] == t]
            k, n = sum(r["success"] for r in sel), len(sel)
            lo, hi = wilson_interval_percent(k, n)
            out.append(dict(model=m, task=t, successes=k, trials=n, rate_pct=round(100 * k / n, 3),
                            wilson_low_pct=round(lo, 3), wilson_high_pct=round(hi, 3), cell=_cell(k, n),
                            wilson=_ci(k, n)))
            if t != "pooled":
                rates.append(100 * k / n)
        mean = float(np.mean(rates))
        out.append(dict(model=m, task="per_task_mean", successes="", trials="", rate_pct=round(mean, 3),
                        wilson_low_pct="", wilson_high_pct="", cell=f"{mean:.1f}%", wilson=""))
    return out


def sensor_placed(r: dict) -> bool:
    """The sensor rule's placement verdict: the ``sensor_placed`` column, else ``outcome_level == 3``."""
    return bool(r.get("sensor_placed", r["outcome_level"] == 3))


def placement_peaks(rows: list[dict]) -> list[float]:
    """Pinch peaks of the intact waffle/carton trials the sensor rule scores as placements."""
    ref_tasks = force_reference_tasks()
    return [r["pinch_peak_n"] for r in rows
            if r["condition"] == INTACT and r["task"] in ref_tasks and sensor_placed(r)]


def force_table(rows: list[dict]) -> list[dict]:
    """Pinch force at sensor-defined placements (intact trials), per (model, task)."""
    intact = [r for r in rows if r["condition"] == INTACT]
    out = []
    for m in _ordered({r["model"] for r in intact}, MODEL_ORDER):
        for t in _ordered({r["task"] for r in intact}, task_names()):
            f = np.array([r["pinch_peak_n"] for r in intact if r["model"] == m and r["task"] == t and sensor_placed(r)])
            mean = float(f.mean()) if f.size else float("nan")
            sd = float(f.std(ddof=1)) if f.size >= 2 else float("nan")
            # the paper keeps only the mean for one- and two-sample summaries
            cell = "---" if f.size == 0 else (f"{mean:.1f}" if f.size <= 2 else f"{mean:.1f} ± {sd:.1f}")
            out.append(dict(model=m, task=t, samples=int(f.size), mean_n=round(mean, 3), sd_n=round(sd, 3), cell=cell))
    return out


def grasp_table(rows: list[dict], f_ref: float) -> list[dict]:
    """Sensor-rule grasp labels (stats.grasp_label) per (model, task, condition)."""
    out = []
    conds = _ordered({r["condition"] for r in rows}, (INTACT, "zero_contact", "zero_acc"))
    for c in conds:
        for m in _ordered({r["model"] for r in rows if r["condition"] == c}, MODEL_ORDER):
            for t in _ordered({r["task"] for r in rows if r["condition"] == c and r["model"] == m}, task_names()):
                sel = [r for r in rows if r["condition"] == c and r["model"] == m and r["task"] == t]
                labels = [grasp_label(r, f_ref) for r in sel]
                out.append(dict(condition=c, model=m, task=t, trials=len(sel),
                                over_grasp=labels.count("over_grasp"), under_grasp=labels.count("under_grasp"),
                                clean=labels.count("clean"),
                                exceedances=sum(r["pinch_peak_n"] > f_ref for r in sel),
                                cracked=sum(r["cracked"] for r in sel),
                                recorded_over_grasp=sum(r["grasp_label"] == "over_grasp" for r in sel),
                                recorded_under_grasp=sum(r["grasp_label"] == "under_grasp" for r in sel)))
    return out


def sign_test_table(rows: list[dict]) -> list[dict]:
    """Paired exact sign tests on the outcome level between every pair of models, per task."""
    intact = [r for r in rows if r["condition"] == INTACT]
    out = []
    for t in _ordered({r["task"] for r in intact}, task_names()):
        levels = {}
        for r in intact:
            if r["task"] == t:
                levels.setdefault(r["model"], {})[r["seed"]] = r["outcome_level"]
        for a, b in itertools.combinations(_ordered(levels, SIGN_ORDER), 2):
            if not set(levels[a]) & set(levels[b]):
                continue
            s = paired_sign_test(levels[a], levels[b])
            out.append(dict(task=t, model_a=a, model_b=b, n_shared=s.n_shared, n_pos=s.n_pos, n_neg=s.n_neg,
                            n_ties=s.n_ties, p_value=s.p_value))
    return out


def ablation_table(rows: list[dict]) -> list[dict]:
    """Each model with non-intact conditions: every condition on the starts shared by all of them."""
    out = []
    for m in _ordered({r["model"] for r in rows if r["condition"] != INTACT}, MODEL_ORDER):
        mine = [r for r in rows if r["model"] == m]
        conds = _ordered({r["condition"] for r in mine}, (INTACT, "zero_contact", "zero_acc"))
        per_task = {}
        for t in _ordered({r["task"] for r in mine}, task_names()):
            by_c = {c: {r["seed"]: r for r in mine if r["task"] == t and r["condition"] == c} for c in conds}
            by_c = {c: v for c, v in by_c.items() if v}
            if INTACT not in by_c or len(by_c) < 2:
                continue
            shared = sorted(set.intersection(*(set(v) for v in by_c.values())))
            if shared:
                per_task[t] = {c: [v[s] for s in shared] for c, v in by_c.items()}
        for t in list(per_task) + ["all"]:
            for c in conds:
                sel = per_task.get(t, {}).get(c) if t != "all" else \
                    [r for tt in per_task for r in per_task[tt].get(c, [])]
                if not sel:
                    continue
                k, n = sum(r["success"] for r in sel), len(sel)
                row = dict(model=m, task=t, condition=c, successes=k, trials=n, rate_pct=round(100 * k / n, 3),
                           cell=_cell(k, n), p_vs_intact="")
                if c != INTACT:
                    ref = per_task[t][INTACT] if t != "all" else [r for tt in per_task for r in per_task[tt][INTACT]
                                                                   if c in per_task[tt]]
                    row["p_vs_intact"] = paired_sign_test([r["outcome_level"] for r in ref],
                                                          [r["outcome_level"] for r in sel]).p_value
                out.append(row)
    return out


def read_probe(path: Path) -> dict[str, float] | None:
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        return {str(k): float(v) for k, v in d.items()}
    except (ValueError, TypeError, AttributeError) as e:
        raise TrialsError(f"{path}: expected a JSON object {{condition: millimetres}}: {e}")


# --- markdown ---------------------------------------------------------------------------------------

def _md_table(header: list[str], body: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in body]
    return "\n".join(lines)


def _diagnostics_md(intact: list[dict], models: list[str]) -> list[str]:
    """Closed-loop diagnostics per model (trials recorded with them): how far trials got, the
    distance from the expert's path and the input monitor's flags."""
    have = [r for r in intact if "phase" in r]
    if not have:
        return []
    body = []
    for m in models:
        sel = [r for r in have if r["model"] == m]
        if not sel:
            continue
        reach = [sum(PHASE_ORDER.index(r["phase"]) >= PHASE_ORDER.index(p) for r in sel) for p in PHASE_ORDER[1:5]]
        d = [r["expert_dist_mm"] for r in sel if "expert_dist_mm" in r]
        flagged = sum(r.get("input_flags", 0) > 0 for r in sel)
        body.append([_name(m)] + [f"{100 * k / len(sel):.0f}%" for k in reach]
                    + [f"{np.mean(d):.0f}" if d else "---", f"{flagged}/{len(sel)}"])
    return ["## Closed-loop diagnostics", "",
            "Share of trials that got at least as far as each phase; mean distance (mm) of the TCP from the "
            "scripted expert's path from the same start; trials in which some model input lay beyond 5 sigma "
            "of its training scale (the input monitor).", "",
            _md_table(["Model", "Approached", "Touched", "Grasped", "Lifted", "Expert dist (mm)",
                       "Input-flagged trials"], body), ""]


def _markdown(rows, succ, force, grasp, signs, abl, probe, f_ref, n_ref, eval_dir) -> str:
    models = _ordered({r["model"] for r in succ}, MODEL_ORDER)
    tasks = _ordered({r["task"] for r in succ} - {"pooled", "per_task_mean"}, task_names())
    ref_tasks = force_reference_tasks()
    S = {(r["model"], r["task"]): r for r in succ}
    intact = [r for r in rows if r["condition"] == INTACT]
    md = [f"# HapticWAM evaluation report", "",
          f"Trials: `trials.csv` (beside this report) — {len(intact)} intact trials, "
          f"{len(rows) - len(intact)} ablation trials, models {', '.join(_name(m) for m in models)}.", "",
          "## Placement success (the paper's pick-and-place success table)", "",
          "Success = final verdict *placed* (outcome level 3); the rate is not redefined by a force threshold.", "",
          _md_table(["Model"] + [t.capitalize() for t in tasks] + ["Pooled", "Per-task mean"],
                    [[_name(m)] + [S[(m, t)]["cell"] if (m, t) in S else "---" for t in tasks]
                     + [S[(m, "pooled")]["cell"], S[(m, "per_task_mean")]["cell"]] for m in models]), "",
          "Descriptive 95% Wilson intervals (%):", "",
          _md_table(["Model"] + [t.capitalize() for t in tasks] + ["Pooled"],
                    [[_name(m)] + [S[(m, t)]["wilson"] if (m, t) in S else "---" for t in tasks + ["pooled"]]
                     for m in models]), ""]
    replan = {m: [r["replan_ms_median"] for r in intact if r["model"] == m and math.isfinite(r["replan_ms_median"])]
              for m in models}
    if any(replan.values()):
        md += ["Median replan time (ms, median over trials of the per-trial median): "
               + ", ".join(f"{_name(m)} {np.median(v):.1f}" for m, v in replan.items() if v) + ".", ""]
    md += _diagnostics_md(intact, models)

    md += ["## Paired sign tests", "",
           "Exact two-sided sign tests over shared starts on the four-level outcome (0 no held grasp, 1 held, "
           "2 lifted, 3 placed); ties dropped.", "",
           _md_table(["Task", "A vs B", "Shared", "A > B", "A < B", "Ties", "p"],
                     [[s["task"], f"{_name(s['model_a'])} vs {_name(s['model_b'])}", s["n_shared"], s["n_pos"],
                       s["n_neg"], s["n_ties"], _p(s["p_value"])] for s in signs]), ""]

    F = {(r["model"], r["task"]): r for r in force}
    has_sensor = any("sensor_placed" in r for r in intact)
    md += ["## Pinch force (the paper's force-analysis table)", "",
           "Pinch peak (N) at sensor-defined placements, mean ± sample sd (mean only for one or two samples).", "",
           _md_table(["Model"] + [f"{t.capitalize()} {h}" for t in tasks for h in ("force (N)", "samples")],
                     [[_name(m)] + [x for t in tasks for x in (F[(m, t)]["cell"], F[(m, t)]["samples"])]
                      for m in models]), "",
           (f"Force reference F_ref = μ + 3s = **{f_ref:.1f} N** over the {n_ref} waffle/carton trials the sensor "
            "rule scores as placements, pooled across models (eggs never enter; their over-grasp is a crack)."
            if math.isfinite(f_ref) else
            f"Force reference F_ref: not defined — it needs at least two waffle/carton placements and there are "
            f"{n_ref}; no waffle/carton trial is labelled an over-grasp."), ""]
    wc = [r for r in intact if r["task"] in ref_tasks]
    if has_sensor and wc:
        agree = sum(r["sensor_placed"] == r["success"] for r in wc)
        md += [f"The sensor rule agrees with the success verdict on {agree} of {len(wc)} waffle/carton trials.", ""]
    G = {(r["model"], r["task"]): r for r in grasp if r["condition"] == INTACT}
    md += ["Grasp quality (sensor rule): over-grasp = pinch peak > F_ref (waffles/carton) or a cracked shell "
           "(egg); under-grasp = contact without a held lift (level < 2); exceedances count every peak above "
           "F_ref (descriptive on eggs).", "",
           _md_table(["Model"] + [f"{t.capitalize()} {h}" for t in tasks for h in ("over", "under")]
                     + ["Exceedances (W/C)", "Egg exceedances", "Egg cracks"],
                     [[_name(m)] + [G[(m, t)][k] if (m, t) in G else 0 for t in tasks
                                    for k in ("over_grasp", "under_grasp")]
                      + [sum(G[(m, t)]["exceedances"] for t in tasks if (m, t) in G and t in ref_tasks),
                         sum(G[(m, t)]["exceedances"] for t in tasks if (m, t) in G and t not in ref_tasks),
                         sum(G[(m, t)]["cracked"] for t in tasks if (m, t) in G)] for m in models]), ""]

    md += ["## Contact-imagination ablation (the paper's contact-imagination table)", ""]
    if abl:
        conds = list(dict.fromkeys(r["condition"] for r in abl))
        A = {(r["model"], r["task"], r["condition"]): r for r in abl}
        for m in dict.fromkeys(r["model"] for r in abl):
            ts = list(dict.fromkeys(r["task"] for r in abl if r["model"] == m))
            md += [f"{_name(m)}, same checkpoint, on the starts shared by every condition "
                   "(p: paired sign test against intact).", "",
                   _md_table(["Task"] + [CONDITION_NAMES.get(c, c) for c in conds]
                             + [f"p ({CONDITION_NAMES.get(c, c)})" for c in conds if c != INTACT],
                             [["All tasks" if t == "all" else t.capitalize()]
                              + [A[(m, t, c)]["cell"] if (m, t, c) in A else "---" for c in conds]
                              + [_p(A[(m, t, c)]["p_vs_intact"]) if (m, t, c) in A else "---"
                                 for c in conds if c != INTACT] for t in ts]), ""]
            for c in conds:
                if c != INTACT and (m, "all", c) in A:
                    d = A[(m, "all", c)]["rate_pct"] - A[(m, "all", INTACT)]["rate_pct"]
                    delta = f"{d:+.1f}".replace("-", "−")
                    md += [f"{CONDITION_NAMES.get(c, c)}: {delta} percentage points over "
                           f"{A[(m, 'all', c)]['trials']} shared starts.", ""]
    else:
        md += ["No ablation trials (rows with a `condition` other than `intact`) in this evaluation.", ""]
    if probe:
        md += ["Offline terminal-endpoint-error probe (mm; last 1.5 s before the demonstrator first closes):", "",
               _md_table(["Condition", "Endpoint error (mm)"],
                         [[CONDITION_NAMES.get(k, "No move (reference)" if k == "no_move" else k), f"{v:.2f}"]
                          for k, v in probe.items()]), ""]
    md += ["## Models not evaluated", "", PI05_NOTE, ""]
    return "\n".join(md)


# --- entry points -----------------------------------------------------------------------------------

def render_report(eval_dir: str | Path, out_dir: str | Path | None = None) -> dict:
    """Render report.md, the CSV tables and the PNG plots; returns paths and headline numbers."""
    from hapticwam.eval.report_figures import write_figures
    eval_dir = Path(eval_dir)
    out = Path(out_dir) if out_dir is not None else eval_dir
    out.mkdir(parents=True, exist_ok=True)
    rows = read_trials(eval_dir / "trials.csv")
    probe = read_probe(eval_dir / "probe.json")
    peaks = placement_peaks(rows)
    # F_ref needs two placements; without them no waffle/carton trial is labelled an over-grasp
    f_ref = force_reference(peaks) if len(peaks) >= 2 else float("nan")
    succ, force, grasp = success_table(rows), force_table(rows), grasp_table(rows, f_ref)
    signs, abl = sign_test_table(rows), ablation_table(rows)
    files = {}
    for name, table in (("success", succ), ("force", force), ("grasp", grasp), ("sign_tests", signs),
                        ("ablation", abl)):
        files[f"{name}_csv"] = out / f"{name}.csv"
        write_bytes(files[f"{name}_csv"], _csv_text(table).encode())
    if probe:
        files["probe_csv"] = out / "probe.csv"
        write_bytes(files["probe_csv"],
                            _csv_text([dict(condition=k, endpoint_error_mm=v) for k, v in probe.items()]).encode())
    files.update(write_figures(rows, succ, f_ref, abl, probe, out))
    files["report_md"] = out / "report.md"
    write_bytes(files["report_md"],
                        _markdown(rows, succ, force, grasp, signs, abl, probe, f_ref, len(peaks), eval_dir).encode())
    return dict(report=files["report_md"], files=files, f_ref=f_ref, f_ref_samples=len(peaks),
                success=succ, force=force, grasp=grasp, sign_tests=signs, ablation=abl, probe=probe)


def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam report DIR [--out OUT]`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    p = sub.add_parser("report", help="render the paper's tables and plots from recorded trials",
                       description="render the evaluation report of DIR/trials.csv")
    p.add_argument("dir", help="evaluation directory holding trials.csv (and optionally probe.json)")
    p.add_argument("--out", default=None, help="output directory (default: DIR)")
    return p


def run(args) -> int:
    res = render_report(args.dir, args.out)       # a TrialsError: one line from the hapticwam command
    fref = f"F_ref {res['f_ref']:.1f} N" if math.isfinite(res["f_ref"]) else "F_ref undefined"
    print(f"report: {res['report']} ({fref} over {res['f_ref_samples']} placements; {len(res['files'])} files)")
    return 0
