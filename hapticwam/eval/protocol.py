"""Closed-loop evaluation protocol (paper, Evaluation Protocol): shared starts, alternated order.

    res = evaluate({"teacher": "runs/teacher", "student": "runs/student", "dp": "runs/dp"}, "runs/eval")
    hapticwam evaluate --model teacher=runs/teacher --model student=runs/student --out runs/eval

Every model runs on the same starts per task (the task registry's, paper: seeds 101-120 for
waffles and carton, 101-110 for eggs), so models are compared start by start; the launch order
alternates so no model always runs first.  This module plans the starts, runs them in one or N
processes and resumes an interrupted evaluation; one trial (the arm, the shared executor, the
trial files) is :mod:`hapticwam.eval.trials`.  Writes ``out_dir/trials.csv``
(:data:`hapticwam.eval.trials.TRIAL_COLUMNS`) and ``out_dir/evaluation.json`` (the plan, incl. every start's launch order).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from hapticwam.configs import EvalConfig, ExperimentConfig, PolicyConfig
from hapticwam.data import schema
from hapticwam.data.tasks import ORIGINAL_TASKS, eval_seeds, get_task
from hapticwam.eval.trials import (CONDITIONS, HAPTICWAM_KINDS, TRIALS_DIR,
                                   checkpoint_kind, load_eval_policies, read_summaries, run_trial, trial_finished,
                                   trial_stem, write_json_atomic, write_trials_csv)

PLAN_JSON = "evaluation.json"
EXPERT_DIR = "expert"          # the scripted expert's trace per start (diagnostics: distance from its path)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

PAPER_SEEDS = eval_seeds("paper")   # the paper's starts per task, from the task registry (TaskSpec.eval_seeds)


# --- configuration ----------------------------------------------------------------------------

# EvalConfig (counts and sizes) and the evaluated models' replan settings (PolicyConfig) are the
# experiment's ``eval`` and ``policy`` sections (hapticwam.configs), their values per profile there.

# PolicyConfig fields an evaluation sets itself (the conditions) or that do not change the outcome
EVAL_SET_POLICY_FIELDS = ("zero_contact", "zero_acc", "seed", "compile")


# --- small helpers ----------------------------------------------------------------------------

def launch_order(arms: Sequence, start_index: int) -> list:
    """The arms in launch order at start ``start_index``: as given on even, reversed on odd starts
    (seeds 102, 104, ... by default), so no arm always runs first; each trial records its position
    (``order``, 0 = launched first at that start)."""
    arms = list(arms)
    return arms[::-1] if start_index % 2 else arms


def _check_model_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name) or "__" in name:
        raise ValueError(f"model name {name!r} must match {_NAME.pattern} without '__' (it names the trial files)")


def _resolve_seeds(tasks, seeds, cfg: EvalConfig) -> dict[str, list[int]]:
    """``{task: start seeds}``: ``seeds[task]`` if given, else the ``eval`` section's, else the
    task registry's paper starts."""
    if seeds is not None and not isinstance(seeds, Mapping):
        raise ValueError(f"evaluate: seeds must map each task to its start seeds ({{'carton': [101, 102]}}), "
                         f"got {type(seeds).__name__} {seeds!r:.60}")
    out = {}
    for t in tasks:
        if seeds is not None and t in seeds:
            s = [int(x) for x in seeds[t]]
        elif t in cfg.seeds:
            s = [int(x) for x in cfg.seeds[t]]
        else:
            s = list(get_task(t).seeds("paper"))
        if not s or len(set(s)) != len(s):
            raise ValueError(f"evaluate: seeds for {t!r} must be non-empty and distinct, got {s}")
        out[t] = s
    return out


def evaluate(models: Mapping[str, str | os.PathLike], out_dir, tasks: Sequence[str] = ORIGINAL_TASKS,
             seeds: Mapping[str, Sequence[int]] | None = None, profile: str = "quick",
             conditions: Sequence[str] = ("intact",), progress: bool = True,
             cfg: EvalConfig | None = None, device: str = "cpu", diagnostics: bool = True,
             workers: int = 1, video: bool = False, config: ExperimentConfig | None = None) -> dict:
    """Evaluate ``models`` (``{name: checkpoint dir}``) closed-loop on shared starts (module docstring).

    ``config``: the experiment (default: the profile ``profile``) whose ``sim`` runs the rig,
    ``eval`` section picks the starts and cap (``cfg`` replaces that section) and ``policy``
    section replans the HapticWAM models; ``seeds``: ``{task: [seed, ...]}`` overriding the
    profile's starts per task;
    ``conditions``: ablation conditions of :data:`CONDITIONS` applied to every HapticWAM model;
    ``workers``: processes running starts side by side (each start's arms, in their launch order,
    on one worker; the trial files but their wall times do not depend on it: every trial resets its
    rig and its policy from the start's seed; for speed, use N = cores); ``video``: record the scene
    camera and gel images at their full rates in every trial file (default: images drawn only for
    the observations a policy reads, the same images, and no scene video in the trial files).
    Resumable: a finished trial is never re-run (its summary is read back); one recorded with
    another checkpoint, cap or replanning settings under the same name is an error.
    Returns ``{"out_dir", "trials_csv", "rows", "ran", "skipped", "orders", "seconds_per_trial",
    "workers", "wall_s"}`` (``orders[task][seed]`` the launch order, as ``"model/condition"`` strings).
    """
    from tqdm.auto import tqdm

    from hapticwam.configs import get_profile
    exp = config if config is not None else get_profile(profile)
    if cfg is not None:
        exp = exp.replace(eval=cfg)
    if not models:
        raise ValueError("evaluate: no models given")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"evaluate: workers must be an integer >= 1, got {workers!r}")
    for name in models:
        _check_model_name(name)
    tasks = list(tasks)
    bad = [t for t in tasks if t not in schema.TASKS]
    if bad or not tasks:
        raise ValueError(f"evaluate: unknown task(s) {bad or tasks}; expected some of {schema.TASKS}")
    conditions = list(conditions)
    badc = [c for c in conditions if c not in CONDITIONS]
    if badc or not conditions or len(set(conditions)) != len(conditions):
        raise ValueError(f"evaluate: conditions must be distinct values of {CONDITIONS}, got {conditions}")
    cfg = exp.eval
    sim = exp.sim if cfg.episode_seconds is None else dataclasses.replace(exp.sim, episode_seconds=cfg.episode_seconds)
    seeds_by_task = _resolve_seeds(tasks, seeds, cfg)
    out_dir = Path(out_dir)
    (out_dir / TRIALS_DIR).mkdir(parents=True, exist_ok=True)

    kinds = {name: checkpoint_kind(ckpt) for name, ckpt in models.items()}
    for name, ckpt in models.items():
        if kinds[name] == "replay":
            from hapticwam.policy.replay import replay_sim
            replayed = replay_sim(ckpt).physics
            if replayed != sim.physics:
                raise ValueError(f"model {name!r} ({ckpt}): a replay of the expert on sim.physics "
                                 f"{replayed!r}, this evaluation runs {sim.physics!r}; "
                                 f"write it again with hapticwam.policy.replay.write_replay_checkpoint(DIR, sim)")
    arms = [(m, c) for m in models for c in conditions if kinds[m] in HAPTICWAM_KINDS or c == "intact"]
    orders = {t: {s: [f"{m}/{c}" for m, c in launch_order(arms, i)] for i, s in enumerate(seeds_by_task[t])}
              for t in tasks}
    write_json_atomic(out_dir / PLAN_JSON, {
        "models": {m: str(p) for m, p in models.items()}, "kinds": kinds, "tasks": tasks,
        "seeds": seeds_by_task, "conditions": conditions, "profile": exp.name, "eval_config": cfg.to_dict(),
        "config": exp.to_dict(),
        "episode_seconds": sim.episode_seconds, "orders": orders,
        "order_rule": "arms (model, condition) in the given order on even start indices, reversed on odd ones"})

    # one unit per start: the arms still to run there, in their launch order
    rows, skipped, units = [], 0, []
    for task in tasks:
        for i, seed in enumerate(seeds_by_task[task]):
            todo = []
            for pos, (m, c) in enumerate(launch_order(arms, i)):
                stem = trial_stem(m, c, task, seed)
                if trial_finished(out_dir, stem):
                    s = json.loads((out_dir / TRIALS_DIR / f"{stem}.json").read_text())
                    _check_same_trial(s, stem, models[m], sim.episode_seconds, exp.policy, sim.physics)
                    rows.append(s)
                    skipped += 1
                else:
                    todo.append((m, c, pos))
            if todo:
                units.append((task, int(seed), todo))
    job = _EvalJob({m: str(p) for m, p in models.items()}, tuple(conditions), exp.policy, sim, str(out_dir),
                   diagnostics, device, bool(video))
    total = skipped + sum(len(u[2]) for u in units)
    bar = tqdm(total=total, initial=skipped, desc=f"evaluate -> {out_dir.name}", unit="trial",
               disable=not progress)
    wall, t0 = [], time.perf_counter()

    def _done(summaries: list[dict]) -> None:
        write_trials_csv(out_dir)          # rewritten from every summary after each start: readable mid-run
        rows.extend(summaries)
        wall.extend(s["wall_s"] for s in summaries)
        bar.update(len(summaries))
        bar.set_postfix(placed=sum(r["success"] for r in rows), of=len(rows))

    n_workers = min(workers, len(units)) or 1
    try:
        if n_workers == 1:
            import torch
            threads = torch.get_num_threads()
            torch.set_num_threads(TRIAL_THREADS)
            try:
                for unit in units:
                    _done(_run_unit(job, unit))
            finally:
                torch.set_num_threads(threads)
                _close_worker_state()
        else:
            from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
            from concurrent.futures.process import BrokenProcessPool
            from multiprocessing import get_context
            with ProcessPoolExecutor(n_workers, mp_context=get_context("spawn"), initializer=_init_worker,
                                     initargs=(TRIAL_THREADS,)) as pool:
                futs = {pool.submit(_run_unit, job, unit) for unit in units}
                try:
                    while futs:
                        finished, futs = wait(futs, return_when=FIRST_EXCEPTION)
                        for f in finished:
                            _done(f.result())
                except BrokenProcessPool as e:
                    for f in futs:
                        f.cancel()
                    raise RuntimeError(
                        f"evaluate: a worker process died ({e}); workers are spawned, so a script that calls "
                        f"evaluate / run_ladder / ablate with workers > 1 must do so under "
                        f"`if __name__ == '__main__':` (finished trials are kept: rerun to resume)") from e
                except BaseException:
                    for f in futs:
                        f.cancel()
                    raise
    finally:
        bar.close()
    csv_path = write_trials_csv(out_dir)
    rows = read_summaries(out_dir)      # every trial of this evaluation, in read_summaries' order
    rows = [r for r in rows if r["model"] in models and r["task"] in tasks and r["condition"] in conditions
            and int(r["seed"]) in seeds_by_task[r["task"]]]
    return {"out_dir": str(out_dir), "trials_csv": str(csv_path), "rows": rows, "ran": len(wall), "skipped": skipped,
            "orders": orders, "seconds_per_trial": float(np.mean(wall)) if wall else float("nan"),
            "workers": n_workers, "wall_s": round(time.perf_counter() - t0, 3)}


@dataclass(frozen=True)
class _EvalJob:
    """What a worker needs to run any start of one evaluation (picklable)."""
    models: Mapping[str, str]
    conditions: tuple
    policy: PolicyConfig
    sim: object
    out_dir: str
    diagnostics: bool
    device: str
    video: bool = False


# torch threads of every trial, in process or in a worker: torch's CPU kernels may round
# differently at another thread count (Diffusion Policy's convolutions do, by ~1e-7 m in the TCP path)
TRIAL_THREADS = 1
_WORKER: dict = {}     # per process: {"policies": {(out_dir, name): arms}, "envs": {task: env}, "experts": ...}


def _init_worker(threads: int) -> None:
    import torch
    torch.set_num_threads(int(threads))


def _close_worker_state() -> None:
    for env in _WORKER.pop("envs", {}).values():
        env.close()
    experts = _WORKER.pop("experts", None)
    if experts is not None:
        experts[1].close()
    _WORKER.pop("policies", None)


def _run_unit(job: _EvalJob, unit) -> list[dict]:
    """Run one start's pending arms (``unit = (task, seed, [(model, condition, launch position)])``)."""
    task, seed, todo = unit
    policies = _WORKER.setdefault("policies", {})
    envs = _WORKER.setdefault("envs", {})
    experts = None
    if job.diagnostics:
        from hapticwam.eval.diagnostics import ExpertReferences
        key = (job.out_dir, job.sim)
        if _WORKER.get("experts", (None,))[0] != key:
            if "experts" in _WORKER:
                _WORKER["experts"][1].close()
            _WORKER["experts"] = (key, ExpertReferences(Path(job.out_dir) / EXPERT_DIR, job.sim))
        experts = _WORKER["experts"][1]
    out = []
    for m, c, pos in todo:
        pkey = (job.out_dir, m, job.models[m], job.conditions, repr(job.policy), job.device)
        if pkey not in policies:
            policies[pkey] = load_eval_policies(m, job.models[m], job.conditions, job.policy, job.device)
        ekey = (task, job.sim)
        if ekey not in envs:
            from hapticwam.sim.env import make_env
            envs[ekey] = make_env(task, job.sim, record=True)
        out.append(run_trial(envs[ekey], policies[pkey][c], task, seed, pos, job.out_dir, experts, job.video))
    return out


def _check_same_trial(summary: dict, stem: str, ckpt, episode_seconds: float,
                      policy: PolicyConfig | None = None, physics: str = "uniform") -> None:
    """A finished trial is reused only if it ran the same checkpoint, cap, hidden physics
    (``SimConfig.physics``; a trial recorded before it existed ran ``"uniform"``) and (for a HapticWAM
    model) the same replanning settings that the policy section asks for."""
    if summary.get("physics", "uniform") != physics:
        raise ValueError(f"trial {stem!r} in this output directory ran with sim.physics "
                         f"{summary.get('physics', 'uniform')!r}, this evaluation asks for {physics!r}; "
                         f"use another --out")
    same_ckpt = Path(summary.get("ckpt", "")).resolve() == Path(ckpt).resolve()
    same_cap = abs(float(summary.get("episode_seconds", episode_seconds)) - float(episode_seconds)) < 1e-9
    if not (same_ckpt and same_cap):
        raise ValueError(f"trial {stem!r} in this output directory was recorded with checkpoint "
                         f"{summary.get('ckpt')!r} and a {summary.get('episode_seconds')} s cap, not {str(ckpt)!r} "
                         f"and {episode_seconds} s; use another --out or another model name")
    recorded = (summary.get("policy") or {}).get("config") or {}
    if summary.get("kind") in HAPTICWAM_KINDS and recorded:
        want = (policy or PolicyConfig()).to_dict()
        # set per condition or not in the outcome; n_candidates / flow_steps: as before session 14
        skip = (*EVAL_SET_POLICY_FIELDS, "n_candidates", "flow_steps")
        diff = sorted(k for k in recorded if k in want and k not in skip and recorded[k] != want[k])
        if diff:
            raise ValueError(f"trial {stem!r} in this output directory ran with policy settings "
                             f"{ {k: recorded[k] for k in diff} }, this evaluation asks for "
                             f"{ {k: want[k] for k in diff} }; use another --out or another model name")


# --- command line -----------------------------------------------------------------------------

def _parse_models(values: Sequence[str]) -> dict[str, str]:
    out = {}
    for v in values:
        if "=" not in v:
            raise ValueError(f"--model {v!r}: expected NAME=DIR")
        name, path = v.split("=", 1)
        name = name.strip()
        _check_model_name(name)
        if name in out:
            raise ValueError(f"--model {v!r}: model name {name!r} given twice")
        out[name] = path
    return out


def check_models(models: Mapping[str, str]) -> None:
    """Every ``--model NAME=DIR`` is a checkpoint of a kind that can be evaluated (a
    :class:`CheckpointError` naming the directory before any trial runs)."""
    from hapticwam.checkpoint import read_checkpoint_config
    from hapticwam.policy.base import LOADERS
    for path in models.values():
        read_checkpoint_config(path, expected_kind=tuple(LOADERS))


def models_arg(values: Sequence[str]) -> dict[str, str]:
    """``--model NAME=DIR ...`` -> ``{name: dir}``, every one checked (a one-line error otherwise)."""
    from hapticwam.errors import UsageError
    try:
        models = _parse_models(values)
    except ValueError as e:
        raise UsageError(str(e)) from None
    check_models(models)
    return models


def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam evaluate`` (see :mod:`hapticwam.cliargs` for the registration pattern)."""
    from hapticwam.cliargs import add_config_args, count
    p = sub.add_parser("evaluate", help="closed-loop evaluation on shared starts (trials.csv)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", required=True, metavar="NAME=DIR",
                   help="a model to evaluate: its name in the tables and its checkpoint directory (repeat)")
    p.add_argument("--tasks", nargs="+", default=None, help=f"tasks (default all: {' '.join(schema.TASKS)})")
    p.add_argument("--seeds", default=None, help="start seeds for every task, A-B or a comma list "
                                                  "(default: the profile's, e.g. 101-120 / 101-110 for eggs)")
    add_config_args(p)
    p.add_argument("--conditions", nargs="+", default=["intact"], choices=CONDITIONS,
                   help="ablation conditions applied to the HapticWAM models (default intact)")
    p.add_argument("--episode-seconds", type=float, default=None,
                   help="override the profile's episode cap (--set eval.episode_seconds=S)")
    p.add_argument("--out", required=True, help="evaluation directory (resumed when it exists)")
    p.add_argument("--no-report", action="store_true", help="do not render the report afterwards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=count(1), default=1,
                   help="processes running starts side by side (default 1; the trial files do not depend on it)")
    p.add_argument("--video", action="store_true",
                   help="record the scene camera (15 Hz) and gel images (8 Hz) in every trial file")
    p.add_argument("--policy", action="append", default=[], metavar="FIELD=VALUE",
                   help="a replanning setting for the HapticWAM models, e.g. n_execute=4 "
                        "(--set policy.FIELD=VALUE; repeat)")
    return p


def run(args) -> int:
    from hapticwam.cliargs import resolve_config, seed_range, task_list
    args.overrides = [*args.overrides, *(f"policy.{v}" for v in args.policy),
                      *([] if args.episode_seconds is None else [f"eval.episode_seconds={args.episode_seconds}"])]
    config = resolve_config(args)
    models = models_arg(args.model)
    tasks = task_list(args.tasks, "--tasks")
    seeds = None if args.seeds is None else {t: seed_range(args.seeds) for t in tasks}
    res = evaluate(models, args.out, tasks=tasks, seeds=seeds, conditions=args.conditions,
                   progress=not args.quiet, config=config, workers=args.workers, video=args.video)
    rows = res["rows"]
    for m in models:
        for c in args.conditions:
            for t in tasks:
                sel = [r for r in rows if r["model"] == m and r["condition"] == c and r["task"] == t]
                if sel:
                    print(f"{m:>12} {c:>12} {t:>8}: {sum(r['success'] for r in sel)}/{len(sel)} placed")
    print(f"{res['ran']} trials run, {res['skipped']} already done -> {res['trials_csv']}")
    if not args.no_report:
        from hapticwam.eval.report import render_report
        print(f"report -> {render_report(args.out)['report']}")
    return 0
