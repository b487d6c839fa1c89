"""The learning ladder: from the simplest learner that must succeed up to the full model, every
rung a policy evaluated by the same closed-loop protocol, so a failure is located, not guessed.

    res = run_ladder("runs/dataset", "runs/ladder", models={"teacher": "...", "student": "..."})
    hapticwam ladder --data runs/dataset --out runs/ladder [--model dp=DIR ...] [--seeds 101-120]

Rungs (:data:`RUNGS`, what each tells beside it): 0 the expert's rows replayed open-loop, 1
behaviour cloning on privileged state, 2 the same on the scene image or the object locator's
estimate, 3 Diffusion Policy, 4 the teacher, 5 the student.  Rungs 0-2 are written / trained here
(:mod:`hapticwam.train.bc`), 3-5 are given checkpoints; all run through
:func:`hapticwam.eval.protocol.evaluate` on the same starts.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from tqdm.auto import tqdm

from hapticwam.data import schema
from hapticwam.eval.diagnostics import PHASES, tracking_slope
from hapticwam.fileio import write_json, write_text

# what a rung's success tells:
#   0 replay      the expert's own rows replayed open-loop from its start: executor and success monitor are sound
#   1 bc_state    cloning from privileged low-dimensional state (object pose, robot state, tactile contact
#                 state, wrench): data, action representation, executor are learnable at this size
#   2 bc_image    the same head on the scene image and proprioception, no object pose: perception learned
#                 end to end from the demonstrations
#   2 bc_locator  the same head on proprioception and the object locator's estimate from the episode's first
#                 scene image (hapticwam.models.locator, pretrained apart; BCConfig.locator_frame="start":
#                 the object at rest, unoccluded)
#   1, 2 bc_pose, bc_locator_forces: SPLIT_RUNGS below; 2 bc_locator_touch, bc_locator_cr: TOUCH_RUNGS below;
#   2 bc_locator_yaw: YAW_RUNGS below
#   3 dp, 4 teacher, 5 student: given checkpoints
RUNGS = (("replay", 0, "open-loop replay of the expert's rows"), ("bc_state", 1, "BC on privileged state"),
         ("bc_pose", 1, "BC on state + object pose, without the hidden forces"),
         ("bc_image", 2, "BC on image + proprioception"),
         ("bc_locator", 2, "BC on proprioception + object locator (image)"),
         ("bc_locator_forces", 2, "BC on proprioception + object locator + the hidden forces"),
         ("bc_locator_touch", 2,
          "BC on proprioception + object locator + the pads' pinch history, replanning at contact"),
         ("bc_locator_cr", 2, "BC on proprioception + object locator, replanning at contact"),
         ("bc_locator_yaw", 2, "BC on proprioception + object locator with its yaw estimate"),
         ("dp", 3, "Diffusion Policy"),
         ("teacher", 4, "HapticWAM teacher"), ("student", 5, "HapticWAM student"))
RUNG_OF = {name: (i, desc) for name, i, desc in RUNGS}
# a BC rung after DAgger on the grip (:func:`dagger_rung`): ``<rung>_dag<rounds>``, the rung it refits
DAGGER_SUFFIX = re.compile(r"_dag(\d+)$")


def rung_of(name: str) -> tuple[int | None, str]:
    """``(rung number, what it is)`` of a ladder row's model name (a ``_dag<k>`` refit keeps its rung)."""
    m = DAGGER_SUFFIX.search(name)
    base = name[:m.start()] if m else name
    i, desc = RUNG_OF.get(base, (None, ""))
    return i, f"{desc}, DAgger on the grip ({m.group(1)} rounds)" if m and i is not None else desc
LADDER_SEEDS = tuple(range(101, 121))
COLUMNS = ("rung", "model", "task", "n", "placed", "success_rate", "ci_low", "ci_high", "expert_placed",
           *(f"reached_{p}" for p in PHASES[1:]), "expert_dist_mm", "grasp_err_mm", "tracking",
           "input_flags", "flagged_trials")


DEFAULT_RUNGS = ("replay", "bc_state", "bc_image", "bc_locator")
# optional: rung 1 without, rung 2 with the hidden holding / crushing forces (BCConfig.hidden_forces),
# which split what the object pose costs from what the expert's force knowledge costs
SPLIT_RUNGS = ("bc_pose", "bc_locator_forces")
# optional: rung 2 replanning when the gripper meets the object, with and without what the pads felt
# since (BCConfig.touch_history: how far the object gave way at what force; README, *Session 21*)
TOUCH_RUNGS = ("bc_locator_touch", "bc_locator_cr")
# optional: rung 2 reading the locator's estimate of the object's yaw too (BCConfig.locator_yaw, a
# LocatorConfig(yaw=True) locator; README, *Session 22*): rung 2 alone grips at the mean turn
YAW_RUNGS = ("bc_locator_yaw",)


def prepare_rungs(data_dir, out_dir, bc_train=None, progress: bool = True,
                  rungs: Sequence[str] = DEFAULT_RUNGS, locator_dir=None, locator_train=None,
                  sim=None) -> dict[str, str]:
    """Write / train the ladder's own rungs in ``out_dir``; ``{name: checkpoint dir}``.

    ``sim``: the rig the rungs are evaluated on (default ``SimConfig()``); the replay rung replays the
    expert of that rig (its hidden physics), so its checkpoint is rewritten when it names another.

    ``bc_locator`` reads ``locator_dir`` (a trained object locator) or, without one, a locator
    trained here in ``out_dir/locator`` (``locator_train``: its :class:`LocatorTrainConfig`);
    ``locator_dir`` may also be a list of two, one locator without yaw and one with (``bc_locator_yaw``),
    each rung reading the one of its kind."""
    from hapticwam.models.bc import BCConfig
    from hapticwam.policy.replay import write_replay_checkpoint
    from hapticwam.train.bc import BCTrainConfig, train_bc
    out_dir = Path(out_dir)
    ckpts = {}
    if "replay" in rungs:
        from hapticwam.policy.replay import replay_sim
        if not (out_dir / "replay" / "config.json").is_file() or replay_sim(out_dir / "replay") != replay_sim(sim):
            write_replay_checkpoint(out_dir / "replay", sim)           # stateless: nothing is lost
        ckpts["replay"] = str(out_dir / "replay")
    tcfg = bc_train or BCTrainConfig()
    for name, mcfg in (("bc_state", BCConfig(privileged=True)), ("bc_image", BCConfig(privileged=False, image=True)),
                       ("bc_pose", BCConfig(privileged=True, hidden_forces=False))):
        if name in rungs:
            train_bc(data_dir, out_dir / name, tcfg, mcfg, progress=progress)
            ckpts[name] = str(out_dir / name)
    locator_rungs = [n for n in ("bc_locator", "bc_locator_forces", *TOUCH_RUNGS, *YAW_RUNGS) if n in rungs]
    if locator_rungs:
        from hapticwam.train.locator import LocatorTrainConfig, train_locator
        yaw = [n in YAW_RUNGS for n in locator_rungs]
        if locator_dir is not None:
            from hapticwam.checkpoint import read_checkpoint_config
            given = [locator_dir] if isinstance(locator_dir, (str, Path)) else list(locator_dir)
            dirs = {}
            for d in given:
                has_yaw = bool(read_checkpoint_config(d, "locator")["config"]["model"].get("yaw", False))
                if has_yaw in dirs:
                    raise ValueError(f"--locator: {dirs[has_yaw]} and {d} are both locators "
                                     f"{'with' if has_yaw else 'without'} yaw; give at most one of each")
                dirs[has_yaw] = d
            missing = [n for n, y in zip(locator_rungs, yaw) if y not in dirs]
            if missing:
                has_yaw, d = next(iter(dirs.items()))
                raise ValueError(f"{d}: a locator {'with' if has_yaw else 'without'} yaw for rungs "
                                 f"{', '.join(missing)}: "
                                 f"{' '.join(YAW_RUNGS)} needs a yaw locator (train-locator --set locator.yaw=true), "
                                 f"the other locator rungs one without (--locator may be given twice, one of each)")
        else:
            ltcfg = locator_train or LocatorTrainConfig()
            dirs = {False: out_dir / "locator", True: out_dir / "locator_yaw"}
            for y in sorted(set(yaw)):
                train_locator(data_dir, dirs[y], dataclasses.replace(ltcfg, yaw=y), progress=progress)
        # no image shift: a shifted image moves the locator's estimate by centimetres while the
        # demonstrated action stays, which teaches the head to ignore the estimate; the first frame:
        # the locator errs by ~2 mm there and by ~20 mm once the gripper is within 4 cm of the object
        for name, y in zip(locator_rungs, yaw):
            train_bc(data_dir, out_dir / name, tcfg,
                     BCConfig(privileged=False, locator=True, crop=0, locator_frame="start",
                              hidden_forces=name == "bc_locator_forces", contact_replan=name in TOUCH_RUNGS,
                              touch_history=name == "bc_locator_touch", locator_yaw=y),
                     progress=progress, locator_dir=dirs[y])
            ckpts[name] = str(out_dir / name)
    return ckpts


def ladder_table(rows: list[dict], experts: Mapping | None = None) -> list[dict]:
    """Per (rung, task) and pooled rows of :data:`COLUMNS` from trial summaries."""
    from hapticwam.eval.stats import wilson_interval
    out = []
    models = sorted({r["model"] for r in rows}, key=lambda m: (99 if rung_of(m)[0] is None else rung_of(m)[0], m))
    for m in models:
        for task in [*(t for t in schema.TASKS if any(r["task"] == t for r in rows)), "pooled"]:
            sel = [r for r in rows if r["model"] == m and (task == "pooled" or r["task"] == task)
                   and r.get("condition", "intact") == "intact"]
            if not sel:
                continue
            k, n = sum(bool(r["success"]) for r in sel), len(sel)
            lo, hi = wilson_interval(k, n)
            reach = {p: 0 for p in PHASES[1:]}
            for r in sel:
                ph = r.get("phase") or "none"
                for p in PHASES[1:PHASES.index(ph) + 1] if ph in PHASES else ():
                    reach[p] += 1
            d = [r["expert_dist_mm"] for r in sel if r.get("expert_dist_mm") is not None]
            ga = [r["grasp"] for r in sel if isinstance(r.get("grasp"), dict)]
            slope = tracking_slope(np.array([g["tcp"][:2] for g in ga]).reshape(-1, 2),
                                   np.array([g["object"][:2] for g in ga]).reshape(-1, 2))
            ex = None
            if experts is not None:
                ex = sum(bool(experts.get((r["task"], int(r["seed"])), False)) for r in sel)
            out.append({"rung": rung_of(m)[0], "model": m, "task": task, "n": n, "placed": k,
                        "success_rate": k / n, "ci_low": lo, "ci_high": hi, "expert_placed": ex,
                        **{f"reached_{p}": reach[p] / n for p in reach},
                        "expert_dist_mm": float(np.mean(d)) if d else None,
                        "grasp_err_mm": float(np.mean([g["err_xy_mm"] for g in ga])) if ga else None,
                        "tracking": slope,
                        "input_flags": int(sum(int(r.get("input_flags") or 0) for r in sel)),
                        "flagged_trials": int(sum(int(r.get("input_flags") or 0) > 0 for r in sel))})
    return out


def _num(v, spec: str) -> str:
    return "" if v is None else format(v, spec)


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_ladder_report(table: list[dict], out_dir, eval_dir) -> dict:
    out_dir = Path(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in table:
        w.writerow({k: _fmt(r.get(k)) for k in COLUMNS})
    csv_path = write_text(out_dir / "ladder.csv", buf.getvalue())
    png = _plot(table, out_dir / "ladder.png")
    lines = ["# Learning ladder", "",
             "Every rung on the same closed-loop protocol and shared starts (placement success, 95 % Wilson "
             "interval). *Reached* columns: share of trials that got at least that far. *Expert dist*: mean "
             "distance (mm) of the TCP from the scripted expert's path from the same start. *Input flags*: "
             "replans at which some model input lay beyond 5 sigma of its training scale. *Grasp err*: mean "
             "distance (mm, in the plane) of the TCP from the object's start when the gripper first closes; "
             "*tracking*: slope of those grasp points on the objects' start positions (1: the policy follows "
             "the object; 0: it closes at one spot whatever the start).", "",
             "| rung | model | task | placed | 95 % CI | expert placed | approached | touched | grasped | lifted | "
             "expert dist (mm) | grasp err (mm) | tracking | input flags (trials) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        ex = "" if r["expert_placed"] is None else f"{r['expert_placed']}/{r['n']}"
        dist = "" if r["expert_dist_mm"] is None else f"{r['expert_dist_mm']:.0f}"
        lines.append(f"| {_fmt(r['rung'])} | {r['model']} | {r['task']} | {r['placed']}/{r['n']} "
                     f"({100 * r['success_rate']:.0f} %) | {100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f} % | {ex} | "
                     + " | ".join(f"{100 * r[f'reached_{p}']:.0f} %" for p in ("approached", "touched", "grasped", "lifted"))
                     + f" | {dist} | {_num(r.get('grasp_err_mm'), '.0f')} | {_num(r.get('tracking'), '.2f')}"
                     + f" | {r['input_flags']} ({r['flagged_trials']}) |")
    lines += ["", f"![ladder](ladder.png)", "", f"Trials, records and diagnostics: `{eval_dir}`; table: `ladder.csv`.", ""]
    md = write_text(out_dir / "report.md", "\n".join(lines))
    return {"report": str(md), "csv": str(csv_path), "plot": str(png) if png else None}


def _plot(table: list[dict], path: Path):
    # a Figure of its own on the Agg canvas: no pyplot state, and the caller's backend (a notebook's inline
    # backend) is left alone
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    models = list(dict.fromkeys(r["model"] for r in table))
    tasks = list(dict.fromkeys(r["task"] for r in table))
    if not models:
        return None
    fig = Figure(figsize=(1.6 + 1.3 * len(models), 3.4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    wdt = 0.8 / len(tasks)
    for j, t in enumerate(tasks):
        ys, lo, hi = [], [], []
        for m in models:
            r = next((r for r in table if r["model"] == m and r["task"] == t), None)
            ys.append(100 * r["success_rate"] if r else 0.0)
            lo.append(100 * (r["success_rate"] - r["ci_low"]) if r else 0.0)
            hi.append(100 * (r["ci_high"] - r["success_rate"]) if r else 0.0)
        x = np.arange(len(models)) + (j - (len(tasks) - 1) / 2) * wdt
        ax.bar(x, ys, wdt, yerr=[lo, hi], capsize=2, label=t, color="k" if t == "pooled" else None,
               alpha=0.85 if t == "pooled" else 0.7)
    ax.set_xticks(np.arange(len(models)))
    ax.set_xticklabels([f"{_fmt(rung_of(m)[0]) or '?'}: {m}" for m in models], fontsize=8)
    ax.set_ylabel("placed (%)")
    ax.set_ylim(0, 120)
    ax.set_yticks(range(0, 101, 20))
    ax.set_title("Learning ladder: closed-loop placement on shared starts")
    ax.legend(fontsize=7, ncol=len(tasks), loc="upper center", frameon=False)
    fig.tight_layout()
    from hapticwam.fileio import atomic_write
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    return path


ENDING_COLOURS = ("tab:green", "tab:red", "gold", "tab:blue", "0.55", "0.85")     # in the order of ENDINGS


def plot_trial_endings(groups: Sequence[tuple[str, Sequence[Mapping]]], tasks: Sequence[str] = schema.TASKS,
                       starts_per_task: int = 20):
    """How the trials of each group ended, per task: one stacked bar a group (``groups``: ``(label,
    trial rows)``; :func:`hapticwam.eval.diagnostics.trial_ending` of every row of that task).
    Returns a Matplotlib ``Figure`` on its own Agg canvas (no pyplot state)."""
    from collections import Counter

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hapticwam.eval.diagnostics import ENDINGS, trial_ending
    fig = Figure(figsize=(4.3 * len(tasks), 0.45 * len(groups) + 0.75))
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, len(tasks), sharey=True))
    for ax, task in zip(axes, tasks):
        for j, (_, rows) in enumerate(groups):
            c = Counter(trial_ending(r) for r in rows if r["task"] == task)
            left = 0
            for e, col in zip(ENDINGS, ENDING_COLOURS):
                ax.barh(j, c[e], left=left, color=col, label=e if (ax is axes[0] and j == 0) else None)
                left += c[e]
        ax.set_yticks(range(len(groups)), [g[0] for g in groups], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlim(0, starts_per_task)
        ax.set_xticks(range(0, starts_per_task + 1, max(1, starts_per_task // 4)))
        ax.set_title(task)
        ax.set_xlabel(f"trials (of {starts_per_task})")
    fig.legend(loc="lower center", ncol=len(ENDINGS), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    return fig


# the rungs DAgger on the grip refits (:func:`dagger_rung`): rung 2, whose grip cannot read the
# hidden forces the expert closes on
DAGGER_RUNGS = ("bc_image", "bc_locator", *TOUCH_RUNGS, *YAW_RUNGS)


def _rollout_task(ckpt: str, task: str, seeds: list[int], out: str, config) -> tuple[str, int, int]:
    """One task's rollouts of a DAgger round (a worker's job: one torch thread)."""
    import torch
    from hapticwam.policy.rollout import rollout
    torch.set_num_threads(1)
    r = rollout(ckpt, task, seeds, out, config=config, progress=False)
    return task, int(r["successes"]), int(r["n"])


def dagger_rung(data_dir, out_dir, name: str, config, bc_train=None, locator_dir=None,
                tasks: Sequence[str] = schema.TASKS, workers: int = 1, progress: bool = True) -> dict:
    """DAgger on the grip for the trained BC rung ``out_dir/name`` (beyond the paper, as the main job's
    WAMs': README, *Session 18*).  Round ``r`` (from 0) rolls the current rung out on
    ``config.dagger.seeds(r)`` of every task (one dataset per task, ``out_dir/rollouts/<name>_dag<r+1>/
    <task>``; ``workers`` tasks side by side, the same files as one) and refits the rung on the
    demonstrations and every round's rollouts so far, each rollout's grip relabelled by the expert's
    force rule (:func:`hapticwam.train.bc.train_bc` with ``relabel_grip``), into ``out_dir/<name>_dag<r+1>``.
    The rollouts run to the evaluation's episode cap (``config.eval.episode_seconds``) and record the
    experiment as of their round, so a run with more rounds resumes the earlier ones.  Returns
    ``{"deployed": dir of the last round, "rounds": [...]}`` (also ``out_dir/<name>_dagger.json``)."""
    from hapticwam.checkpoint import read_checkpoint_config
    from hapticwam.models.bc import BCConfig
    from hapticwam.train.bc import train_bc
    out_dir = Path(out_dir)
    doc = read_checkpoint_config(out_dir / name, ("bc_state", "bc_image", "bc_locator"))["config"]
    mcfg = BCConfig(**doc["model"])
    if mcfg.locator and locator_dir is None:
        locator_dir = doc["locator"]["dir"]
    exp = config
    if exp.eval.episode_seconds is not None:
        exp = exp.replace("sim", episode_seconds=exp.eval.episode_seconds)
    current, rolls, rounds = out_dir / name, [], []
    for r in range(exp.dagger.rounds):
        dst = f"{name}_dag{r + 1}"
        seeds = list(exp.dagger.seeds(r))
        rcfg = exp.replace("dagger", rounds=r + 1)
        jobs = [(str(current), t, seeds, str(out_dir / "rollouts" / dst / t), rcfg) for t in tasks]
        bar = tqdm(total=len(jobs), desc=f"DAgger {dst}: rollouts", unit="task", disable=not progress)
        placed = {}
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor
            from multiprocessing import get_context
            with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn")) as pool:
                for task, k, n in pool.map(_rollout_task, *zip(*jobs)):
                    placed[task] = f"{k}/{n}"
                    bar.update()
        else:
            for job in jobs:
                task, k, n = _rollout_task(*job)
                placed[task] = f"{k}/{n}"
                bar.update()
        bar.close()
        rolls += [out_dir / "rollouts" / dst / t for t in tasks]
        rep = train_bc(data_dir, out_dir / dst, bc_train, mcfg, progress=progress, locator_dir=locator_dir,
                       rollouts=rolls, relabel_grip=True)
        rounds.append({"round": r + 1, "policy": current.name, "seeds": f"{seeds[0]}-{seeds[-1]}",
                       "rollouts_placed": placed, "rung": str(out_dir / dst),
                       "rollout_samples": rep.get("rollout_samples"), "val_pos_err_mm": rep.get("val_pos_err_mm"),
                       "val_aperture_err_mm": rep.get("val_aperture_err_mm")})
        current = out_dir / dst
    res = {"rung": name, "deployed": str(current), "rounds": rounds}
    write_json(out_dir / f"{name}_dagger.json", res, indent=1)
    return res


def run_ladder(data_dir, out_dir, models: Mapping[str, str] | None = None, tasks: Sequence[str] = schema.TASKS,
               seeds: Sequence[int] | Mapping[str, Sequence[int]] = LADDER_SEEDS, profile: str = "quick",
               episode_seconds: float | None = 14.0, bc_train=None,
               rungs: Sequence[str] = DEFAULT_RUNGS, progress: bool = True,
               eval_dir=None, locator_dir=None, locator_train=None, workers: int = 1,
               config=None, dagger_rounds: int = 0) -> dict:
    """Train the cheap rungs, evaluate every rung on the shared starts, write the table (module docstring).

    BC rungs and the locator (unless one is given) are reused when already trained with the same
    config and data; the evaluation (``eval_dir``: trial files, diagnostics) resumes.  Then
    ``out_dir/report.md``, ``ladder.csv`` and ``ladder.png`` give per rung and task: placed / n
    with Wilson intervals, the share of trials reaching each phase, the mean distance from the
    expert's path and the input monitor's flags.

    ``data_dir`` None: no rungs are trained here, only ``models`` are evaluated; ``seeds``: one
    list for every task or ``{task: seeds}``; ``eval_dir`` (default ``out_dir/eval``): where the
    trials go -- the main job passes its evaluation directory, so rungs 3-5 are not run twice;
    ``workers``: evaluation processes (:func:`hapticwam.eval.protocol.evaluate`); ``config``: the
    experiment (default: the profile ``profile``; ``episode_seconds`` replaces its ``eval`` cap; its
    ``bc`` section trains the BC rungs unless ``bc_train`` is given).  ``dagger_rounds``: rounds of
    DAgger on the grip (:func:`dagger_rung`, the experiment's ``dagger`` section's starts) for each
    rung-2 rung trained here (:data:`DAGGER_RUNGS`), evaluated beside it as ``<rung>_dag<rounds>``.
    """
    from hapticwam.configs import get_profile
    from hapticwam.eval.protocol import evaluate
    exp = config if config is not None else get_profile(profile)
    if episode_seconds is not None:
        exp = exp.replace("eval", episode_seconds=episode_seconds)
    out_dir = Path(out_dir)
    ckpts = (prepare_rungs(data_dir, out_dir, bc_train or exp.bc, progress, rungs, locator_dir, locator_train,
                           sim=exp.sim) if data_dir is not None else {})
    if dagger_rounds:
        if data_dir is None:
            raise ValueError("run_ladder: dagger_rounds refits the BC rungs trained here: give data_dir")
        dexp = exp.replace("dagger", rounds=int(dagger_rounds))
        for name in [n for n in DAGGER_RUNGS if n in ckpts]:
            res = dagger_rung(data_dir, out_dir, name, dexp, bc_train or exp.bc, tasks=tasks, workers=workers,
                              progress=progress)
            ckpts[f"{name}_dag{int(dagger_rounds)}"] = res["deployed"]
    ckpts.update(models or {})
    if not ckpts:
        raise ValueError("run_ladder: no rungs to evaluate")
    cfg = exp.eval
    eval_dir = out_dir / "eval" if eval_dir is None else Path(eval_dir)
    per_task = {t: list(seeds[t]) for t in tasks} if isinstance(seeds, Mapping) else {t: list(seeds) for t in tasks}
    res = evaluate(ckpts, eval_dir, tasks=list(tasks), seeds=per_task, progress=progress, workers=workers,
                   config=exp)
    from hapticwam.eval.diagnostics import ExpertReferences
    from hapticwam.eval.protocol import EXPERT_DIR
    sim = exp.sim
    if cfg.episode_seconds is not None:
        sim = dataclasses.replace(sim, episode_seconds=cfg.episode_seconds)
    refs = ExpertReferences(eval_dir / EXPERT_DIR, sim)
    experts = {(t, s): refs.cached_success(t, s) for t in per_task for s in per_task[t]}
    rows = [r for r in res["rows"] if r["model"] in ckpts]
    table = ladder_table(rows, experts)
    paths = write_ladder_report(table, out_dir, eval_dir)
    write_json(out_dir / "ladder.json", {"rungs": ckpts, "tasks": list(tasks), "seeds": per_task,
                                          "profile": exp.name, "table": table, **paths,
                                          "config": exp.to_dict()}, indent=1)
    return {"table": table, "rungs": ckpts, "eval": res, **paths}


def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam ladder`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    from hapticwam.cliargs import add_config_args, count
    p = sub.add_parser("ladder", help="the learning ladder: replay, BC rungs and the models on shared starts",
                       description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="demonstration dataset the BC rungs are trained on")
    p.add_argument("--out", required=True, help="ladder directory (resumed when it exists)")
    p.add_argument("--model", action="append", default=[], metavar="NAME=DIR",
                   help="a further rung: dp=DIR, teacher=DIR, student=DIR (repeat)")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--seeds", default="101-120", help="shared starts per task (default 101-120)")
    add_config_args(p)
    p.add_argument("--episode-seconds", type=float, default=14.0, help="episode cap (default 14 s)")
    p.add_argument("--bc-steps", type=count(1), default=None,
                   help="updates per BC rung (default: the profile's bc.steps, quick 4000)")
    p.add_argument("--rungs", nargs="+", default=list(DEFAULT_RUNGS),
                   choices=list(DEFAULT_RUNGS + SPLIT_RUNGS + TOUCH_RUNGS + YAW_RUNGS),
                   help=f"the ladder's own rungs to train and evaluate (default {' '.join(DEFAULT_RUNGS)}; "
                        f"{' and '.join(SPLIT_RUNGS)} split rung 1 -> 2 into the object pose and the hidden forces; "
                        f"{' and '.join(TOUCH_RUNGS)} replan rung 2 at contact, with and without the pads' "
                        f"pinch history; {' '.join(YAW_RUNGS)} reads the locator's yaw estimate too)")
    p.add_argument("--locator", action="append", default=None,
                   help="trained object locator for bc_locator (default: train one in OUT/locator); give it twice, "
                        "one without yaw and one with, for bc_locator and bc_locator_yaw together")
    p.add_argument("--workers", type=count(1), default=1, help="evaluation processes (default 1; same trials)")
    p.add_argument("--dagger-rounds", type=count(0), default=0,
                   help=f"rounds of DAgger on the grip for rung 2 ({', '.join(DAGGER_RUNGS)}), evaluated beside "
                        "it as <rung>_dag<N>; each rolls the rung out on --set dagger.seeds_per_task starts per "
                        "task (default 20, from dagger.first_seed 6001) and refits it with their grip relabelled")
    p.add_argument("--quiet", action="store_true")
    return p


def run(args) -> int:
    from hapticwam.cliargs import resolve_config, seed_range, task_list
    from hapticwam.eval.protocol import models_arg
    config = resolve_config(args)
    models = models_arg(args.model)
    tasks = task_list(args.tasks, "--tasks")
    seeds = seed_range(args.seeds)
    bc = config.bc if args.bc_steps is None else dataclasses.replace(config.bc, steps=args.bc_steps)
    res = run_ladder(args.data, args.out, models, tasks, seeds, episode_seconds=args.episode_seconds, bc_train=bc,
                     rungs=args.rungs, progress=not args.quiet, locator_dir=args.locator, workers=args.workers,
                     config=config, dagger_rounds=args.dagger_rounds)
    for r in res["table"]:
        if r["task"] == "pooled":
            print(f"rung {_fmt(r['rung']):>2} {r['model']:>10}: {r['placed']}/{r['n']} placed "
                  f"({100 * r['success_rate']:.0f} %)")
    print(f"report -> {res['report']}")
    return 0
