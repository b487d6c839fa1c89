"""The paper's experiments on shared starts, with the power to tell models apart (paper, Main Results,
Contact-Imagination Ablation, Force Analysis, Student--Teacher Gap).

    res = run_experiments({"teacher": "runs/t", "student": "runs/s", "action_only": "runs/a", "dp": "runs/dp"},
                          "runs/experiments", data_dir="runs/quickstart/dataset", workers=2)
    hapticwam experiments --out DIR [--model ROLE=DIR ...] [--from RUN] [--seeds 101-150] [--workers 2]

Stages, each resumable (finished trials are reused, another run's refused): ``eval/`` every model on
the same starts (default 101--150 per task, 50 shared starts per cell) with the evaluation's report
(force analysis, grasp labels, diagnostics); ``ablation/`` the student intact / zero contact / zero
ACC on the same starts and the endpoint-error probe; then ``report.md`` laid out like the paper's
tables (main results, comparisons, ablation, probe, force analysis) with its figures beside ours, ``comparisons.csv`` (paired exact sign tests on the four-level
outcome, as the paper's, with the smallest difference each could detect at alpha = 0.05) and
``success.png``.  Roles: ``teacher``, ``student``, ``action_only`` (the open question: a student
distilled without contact supervision, same data and updates) and ``dp``; any subset.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import time
from pathlib import Path
from typing import Mapping, Sequence

from hapticwam.configs import ExperimentConfig
from hapticwam.data.tasks import task_names
from hapticwam.eval.stats import paired_sign_test, wilson_interval_percent
from hapticwam.fileio import write_bytes

ROLES = ("teacher", "student", "action_only", "dp")
# (a, b): is a different from b?  The paper's comparisons, and the question it left open
COMPARISONS = (("student", "teacher"), ("student", "action_only"), ("teacher", "dp"), ("student", "dp"),
               ("action_only", "dp"))
CONDITIONS = ("intact", "zero_contact", "zero_acc")
ALPHA = 0.05
# the paper's figures (Tables rigpairs and imagination, the endpoint probe): placed / trials per task
PAPER = {
    "main": {"teacher": {"waffles": (14, 20), "carton": (12, 20), "egg": (4, 10)},
             "student": {"waffles": (19, 20), "carton": (17, 20), "egg": (5, 10)},
             "dp": {"waffles": (2, 20), "carton": (3, 20), "egg": (4, 10)}},
    "ablation": {"intact": {"waffles": (9, 10), "carton": (7, 10), "egg": (5, 10)},
                 "zero_contact": {"waffles": (1, 10), "carton": (3, 10), "egg": (0, 10)}},
    "probe_mm": {"intact": 22.31, "zero_contact": 28.31, "zero_acc": 22.35, "no_move": 28.2},
    # Table force: pinch force (N) at sensor-defined placements, mean +- sd (samples)
    "force": {"teacher": {"waffles": "16.7 ± 4.7 (13)", "carton": "11.4 ± 1.4 (12)", "egg": "24.9 ± 9.2 (5)"},
              "student": {"waffles": "14.3 ± 3.6 (19)", "carton": "11.8 ± 2.2 (16)", "egg": "18.8 ± 9.1 (6)"},
              "dp": {"waffles": "14.1 (1)", "carton": "10.1 (2)", "egg": "27.1 ± 3.1 (4)"}},
}
ROLE_NAMES = {"teacher": "Teacher", "student": "Student", "action_only": "Action-only student",
              "dp": "Diffusion Policy"}


def detectable_difference(n_discordant: int, alpha: float = ALPHA) -> int | None:
    """The smallest ``|wins - losses|`` that a two-sided exact sign test on ``n_discordant``
    untied starts calls significant at ``alpha`` (None: no split of so few starts can be)."""
    from scipy.stats import binomtest
    n = int(n_discordant)
    if n < 1:
        return None
    for k in range((n + 1) // 2, n + 1):
        if binomtest(k, n, 0.5).pvalue <= alpha:
            return 2 * k - n
    return None


def _levels(rows, model, condition="intact") -> dict:
    return {(r["task"], r["seed"]): r["outcome_level"] for r in rows
            if r["model"] == model and r["condition"] == condition}


def comparison_rows(rows: Sequence[Mapping], pairs, condition_pairs=()) -> list[dict]:
    """One row per compared pair (models on their shared intact starts, or one model's conditions):
    the four-level sign test, placements each, and the power note (:func:`detectable_difference`)."""
    jobs = [(a, b, _levels(rows, a), _levels(rows, b)) for a, b in pairs]
    jobs += [(f"{m}:{c}", f"{m}:{ref}", _levels(rows, m, c), _levels(rows, m, ref)) for m, c, ref in condition_pairs]
    out = []
    for a, b, la, lb in jobs:
        shared = sorted(set(la) & set(lb))
        if not shared:
            continue
        s = paired_sign_test([la[k] for k in shared], [lb[k] for k in shared])
        placed_a, placed_b = sum(la[k] == 3 for k in shared), sum(lb[k] == 3 for k in shared)
        d = detectable_difference(s.n_pos + s.n_neg)
        out.append({"a": a, "b": b, "shared_starts": len(shared), "a_better": s.n_pos, "b_better": s.n_neg,
                    "ties": s.n_ties, "p_value": s.p_value, "placed_a": placed_a, "placed_b": placed_b,
                    "detectable_starts": "" if d is None else d,
                    "detectable_pct": "" if d is None else round(100 * d / len(shared), 1)})
    return out


def _cell(k: int, n: int) -> str:
    if not n:
        return "--"
    lo, hi = wilson_interval_percent(k, n)
    return f"{k}/{n}, {100 * k / n:.0f} % ({lo:.0f}–{hi:.0f} %)"


def _placed(rows, model, task=None, condition="intact") -> tuple[int, int]:
    sel = [r for r in rows if r["model"] == model and r["condition"] == condition and (task is None or r["task"] == task)]
    return sum(bool(r["success"]) for r in sel), len(sel)


def _paper_cell(table: Mapping, key: str, tasks) -> str:
    if key not in table:
        return ""
    k = sum(table[key][t][0] for t in tasks if t in table[key])
    n = sum(table[key][t][1] for t in tasks if t in table[key])
    return f"{k}/{n} ({100 * k / n:.0f} %)" if n else ""


def _p(p: float) -> str:
    return f"{p:.2g}" if p < 0.01 else f"{p:.2f}"


def _conclusion(comp: Sequence[Mapping]) -> str:
    """The open question (student vs action-only student) in plain words."""
    row = next((c for c in comp if c["a"] == "student" and c["b"] == "action_only"), None)
    if row is None:
        return "No action-only student was evaluated, so the open question is not answered here."
    n, sig = row["shared_starts"], row["p_value"] <= ALPHA
    better = "the contact-supervised student" if row["a_better"] > row["b_better"] else "the action-only student"
    if sig:
        return (f"On {n} shared starts {better} does better ({row['a_better']}–{row['b_better']} starts on the "
                f"four-level outcome, p = {_p(row['p_value'])}): contact supervision "
                f"{'helps' if row['a_better'] > row['b_better'] else 'does not help'} at this size.")
    d = row["detectable_pct"]
    return (f"On {n} shared starts the two students are not told apart ({row['a_better']}–{row['b_better']}, "
            f"p = {_p(row['p_value'])}; placed {row['placed_a']} against {row['placed_b']}): with "
            f"{row['a_better'] + row['b_better']} discordant starts the test would have needed a difference of "
            f"{'no split of so few starts' if d == '' else f'{d} percentage points of the starts'} at alpha = {ALPHA}. "
            f"Contact supervision is not shown to help or to hurt here.")


def _force_md(ev: Mapping, roles, tasks) -> list[str]:
    """Force analysis (paper, Table III) from the evaluation's report (``ev``:
    :func:`hapticwam.eval.report.render_report`'s result): pinch force at placements beside the
    paper's, the force reference F_ref and each model's over- / under-grasp shares."""
    f_ref, n_ref = ev["f_ref"], ev["f_ref_samples"]
    force = {(r["model"], r["task"]): r for r in ev["force"]}
    grasp = [g for g in ev["grasp"] if g["condition"] == "intact"]
    md = ["## Force analysis (paper, Table III)", "",
          (f"Pinch force (N) at sensor-defined placements, mean ± sd (samples), ours and the paper's. Force reference "
           f"F_ref = μ + 3s = {f_ref:.1f} N over {n_ref} waffle / carton placements; over-grasp: a waffle / carton "
           f"pinch peak above F_ref or a cracked egg; under-grasp: the fingers touched the object but no held lift "
           f"followed." if math.isfinite(f_ref) else
           "Pinch force (N) at sensor-defined placements, ours and the paper's (F_ref undefined: fewer than two "
           "waffle / carton placements, so no waffle / carton trial is an over-grasp)."), "",
          "| model | " + " | ".join(tasks) + " | over-grasp | under-grasp |", "|---" * (len(tasks) + 3) + "|"]
    for m in roles:
        cells = []
        for t in tasks:
            f = force.get((m, t))
            ours = f"{f['cell']} ({f['samples']})" if f and f.get("samples") else "--"
            cells.append(f"{ours}; paper {PAPER['force'].get(m, {}).get(t, '--')}")
        mine = [g for g in grasp if g["model"] == m]
        n = sum(g["trials"] for g in mine)
        over, under = sum(g["over_grasp"] for g in mine), sum(g["under_grasp"] for g in mine)
        md.append(f"| {ROLE_NAMES[m]} | " + " | ".join(cells)
                  + (f" | {over}/{n} ({100 * over / n:.0f} %) | {under}/{n} ({100 * under / n:.0f} %) |" if n else " | | |"))
    return md + [""]


def render_experiments(out_dir, models: Mapping[str, str], command: str = "") -> dict:
    """``report.md``, ``comparisons.csv`` and ``success.png`` from ``out_dir/eval`` and
    ``out_dir/ablation`` (what :func:`run_experiments` wrote), with the evaluation's own report
    (``eval/report.md``, :func:`hapticwam.eval.report.render_report`) rendered first."""
    from hapticwam.eval.report import read_probe, read_trials, render_report
    out_dir = Path(out_dir)
    ev = render_report(out_dir / "eval")
    rows = read_trials(out_dir / "eval" / "trials.csv")
    abl_path = out_dir / "ablation" / "trials.csv"
    abl = read_trials(abl_path) if abl_path.is_file() else []
    probe = read_probe(out_dir / "ablation" / "probe.json")
    tasks = [t for t in task_names() if any(r["task"] == t for r in rows)]
    roles = [r for r in ROLES if r in models]
    comp = comparison_rows(rows, [p for p in COMPARISONS if p[0] in models and p[1] in models])
    comp += comparison_rows(abl, (), [("student", c, "intact") for c in CONDITIONS[1:]])
    n_per = {t: len({r["seed"] for r in rows if r["task"] == t}) for t in tasks}
    md = ["# The paper's experiments on shared starts", ""]
    if command:
        md += [f"`{command}`", ""]
    plan = out_dir / "eval" / "evaluation.json"
    physics = ((json.loads(plan.read_text()).get("config") or {}).get("sim") or {}).get("physics", "uniform") \
        if plan.is_file() else "uniform"
    md += [f"Hidden physics (`sim.physics`): {physics}"
           + (" -- the grip that touch has to choose (issue 16; `hapticwam study touch --set sim.physics=touch`)."
              if physics == "touch" else " -- each task's independent uniform ranges."), ""]
    md += ["Starts per task: " + ", ".join(f"{t} {n_per[t]}" for t in tasks) + " (the same starts for every model "
           "and condition). Each cell: placed / trials, rate, 95 % Wilson interval. The paper's figures "
           "(20 / 20 / 10 real trials per model) beside ours.", "", "## Main results (paper, Table II)", "",
           "| model | " + " | ".join(tasks) + " | pooled | paper, pooled |", "|---" * (len(tasks) + 3) + "|"]
    for m in roles:
        md.append(f"| {ROLE_NAMES[m]} (`{models[m]}`) | " + " | ".join(_cell(*_placed(rows, m, t)) for t in tasks)
                  + f" | **{_cell(*_placed(rows, m))}** | {_paper_cell(PAPER['main'], m, tasks)} |")
    md += ["", "## Comparisons: paired exact sign tests on the four-level outcome (as the paper's)", "",
           "The power note is the smallest difference, in starts and as a share of the shared starts, between the "
           f"two arms' better-outcome counts that the test on this many discordant starts would call significant "
           f"at alpha = {ALPHA}.", "",
           "| a | b | shared starts | a better / b better / ties | p | placed a / b | smallest detectable difference |",
           "|---|---|---|---|---|---|---|"]
    for c in comp:
        det = "none (too few discordant starts)" if c["detectable_starts"] == "" else \
            f"{c['detectable_starts']} starts ({c['detectable_pct']} %)"
        md.append(f"| {c['a']} | {c['b']} | {c['shared_starts']} | {c['a_better']} / {c['b_better']} / {c['ties']} | "
                  f"{_p(c['p_value'])} | {c['placed_a']} / {c['placed_b']} | {det} |")
    md += ["", "## The open question: contact supervision or not", "", _conclusion(comp), ""]
    if abl:
        md += ["## Contact-imagination ablation of the student (paper, Table IV)", "",
               "| condition | " + " | ".join(tasks) + " | pooled | paper, pooled |", "|---" * (len(tasks) + 3) + "|"]
        for c in CONDITIONS:
            if not any(r["condition"] == c for r in abl):
                continue
            md.append(f"| {c} | " + " | ".join(_cell(*_placed(abl, "student", t, c)) for t in tasks)
                      + f" | **{_cell(*_placed(abl, 'student', None, c))}** | {_paper_cell(PAPER['ablation'], c, tasks)} |")
        md.append("")
    if probe:
        md += ["## Endpoint-error probe (mm; paper: intact 22.31, zero contact 28.31, zero ACC 22.35, no move 28.2)",
               "", "| " + " | ".join(probe) + " |", "|---" * len(probe) + "|",
               "| " + " | ".join(f"{v:.2f}" for v in probe.values()) + " |", ""]
    md += _force_md(ev, roles, tasks)
    md += ["The evaluation's own report, [`eval/report.md`](eval/report.md), has the per-task grasp labels, the "
           "sign tests per task and the closed-loop diagnostics; [`ablation/report.md`](ablation/report.md) the "
           "ablation's.", ""]
    write_bytes(out_dir / "report.md", "\n".join(md).encode())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(comp[0]) if comp else ["a", "b"])
    w.writeheader()
    w.writerows(comp)
    write_bytes(out_dir / "comparisons.csv", buf.getvalue().encode())
    _plot(out_dir / "success.png", rows, roles, tasks)
    return {"report": str(out_dir / "report.md"), "comparisons": comp}


def _plot(path: Path, rows, roles, tasks) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.2))
    width = 0.8 / max(1, len(roles))
    for i, m in enumerate(roles):
        ks = [_placed(rows, m, t) for t in tasks] + [_placed(rows, m)]
        rate = [100 * k / n if n else 0 for k, n in ks]
        ci = [wilson_interval_percent(k, n) if n else (0, 0) for k, n in ks]
        x = [j + (i - (len(roles) - 1) / 2) * width for j in range(len(ks))]
        ax.bar(x, rate, width, label=ROLE_NAMES[m],
               yerr=[[r - lo for r, (lo, _) in zip(rate, ci)], [hi - r for r, (_, hi) in zip(rate, ci)]], capsize=2)
    ax.set_xticks(range(len(tasks) + 1), [*tasks, "pooled"])
    ax.set_ylabel("placed (%), 95 % Wilson")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes(path, buf.getvalue())


def run_experiments(models: Mapping[str, str], out_dir, data_dir=None, seeds: Mapping[str, Sequence[int]] | None = None,
                    config: ExperimentConfig | None = None, workers: int = 2, progress: bool = True,
                    command: str = "") -> dict:
    """Every stage of the module docstring; returns ``{"report", "comparisons", "seconds"}``."""
    from hapticwam.configs import get_profile
    from hapticwam.eval.ablate import ablate
    from hapticwam.eval.protocol import evaluate
    unknown = sorted(set(models) - set(ROLES))
    if unknown or not models:
        raise ValueError(f"experiments: model roles must be some of {ROLES}, got {sorted(models)}")
    config = config or get_profile("quick")
    tasks = tuple(task_names())
    seeds = {t: [int(s) for s in (seeds or {}).get(t, range(101, 151))] for t in tasks}
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    say = print if progress else (lambda *a, **k: None)
    say(f"[experiments] evaluate {', '.join(models)} on {sum(map(len, seeds.values()))} starts ...", flush=True)
    evaluate(dict(models), out_dir / "eval", tasks=tasks, seeds=seeds, config=config, workers=workers,
             progress=progress)
    if "student" in models:
        n = min(len(s) for s in seeds.values())
        say(f"[experiments] ablation of the student on {n} starts per task and the endpoint probe ...", flush=True)
        abl_cfg = config.override([f"eval.ablation_starts={n}"]).replace("eval", seeds={t: tuple(s) for t, s in seeds.items()})
        ablate(models["student"], out_dir / "ablation", data_dir=data_dir, tasks=tasks, progress=progress,
               workers=workers, config=abl_cfg)
    res = render_experiments(out_dir, models, command)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    say(f"[experiments] report -> {res['report']} ({res['seconds']:.0f} s)", flush=True)
    return res


# --- command line ------------------------------------------------------------------------------

def models_from_run(run_dir) -> dict[str, str]:
    """The main job's models (``hapticwam quickstart``): its deployed WAMs (with their readouts,
    after the DAgger rounds its ``resolved_config.json`` records) and its DP."""
    from hapticwam.train.readout import deployed_name
    run_dir = Path(run_dir)
    rc = run_dir / "resolved_config.json"
    rounds = (json.loads(rc.read_text()).get("dagger") or {}).get("rounds", 0) if rc.is_file() else 0
    cand = {w: deployed_name(w, rounds) for w in ("teacher", "student", "action_only")} | {"dp": "dp"}
    return {role: str(run_dir / d) for role, d in cand.items() if (run_dir / d / "config.json").is_file()}


def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam experiments`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    from hapticwam.cliargs import add_config_args, count
    p = sub.add_parser("experiments", help="the paper's experiments on 50 shared starts per task, with sign tests",
                       description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory (resumed when it exists)")
    p.add_argument("--model", action="append", default=[], metavar="ROLE=DIR",
                   help=f"a model by role ({', '.join(ROLES)}); repeat; overrides --from")
    p.add_argument("--from", dest="from_run", default=None, metavar="RUN",
                   help="take the models of a main-job directory (runs/quickstart: its deployed teacher, "
                        "student and action-only student, e.g. teacher_dag1, and dp)")
    p.add_argument("--data", default=None, help="dataset of the endpoint probe (default: RUN/dataset with --from, "
                                                "else the ablation's default)")
    p.add_argument("--seeds", default="101-150", help="start seeds per task, A-B or a comma list (default 101-150)")
    p.add_argument("--workers", type=count(1), default=2, help="trial processes (default 2; the same trials)")
    add_config_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def run(args) -> int:
    from hapticwam.cliargs import resolve_config, seed_range
    from hapticwam.errors import UsageError
    from hapticwam.eval.protocol import check_models
    models = models_from_run(args.from_run) if args.from_run else {}
    for v in args.model:
        role, sep, path = v.partition("=")
        if not sep or role not in ROLES:
            raise UsageError(f"--model {v!r}: expected ROLE=DIR with ROLE one of {ROLES}")
        models[role] = path
    if not models:
        raise UsageError("experiments: give --model ROLE=DIR (repeat) or --from RUN")
    check_models(models)
    config = resolve_config(args)
    if args.from_run:
        rc = Path(args.from_run) / "resolved_config.json"
        if rc.is_file():
            from hapticwam.configs import with_recorded_defaults
            trained = with_recorded_defaults(json.loads(rc.read_text())).get("sim", {}).get("physics", "uniform")
            if trained != config.sim.physics:
                raise UsageError(f"--from {args.from_run}: its models were trained on sim.physics {trained!r} "
                                 f"({rc}), this run evaluates {config.sim.physics!r}; add --set sim.physics={trained}")
    seeds = seed_range(args.seeds)
    data = args.data or (str(Path(args.from_run) / "dataset") if args.from_run else None)
    argv = getattr(args, "argv", None)
    cmd = "hapticwam " + " ".join(argv) if argv else ""
    run_experiments(models, args.out, data_dir=data, seeds={t: seeds for t in task_names()},
                    config=config, workers=args.workers, progress=not args.quiet, command=cmd)
    return 0
