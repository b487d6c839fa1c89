"""Contact-imagination ablation (paper, Contact-Imagination Ablation) and the endpoint-error probe.

    res = ablate("runs/student", "runs/ablation", data_dir="runs/quickstart/dataset", profile="quick")
    hapticwam ablate --student runs/student --out runs/ablation

One student checkpoint under three conditions: ``intact``, ``zero_contact`` (a zero contact
package during sampling) and ``zero_acc`` (only ACC's previous-package input zeroed).  Closed
loop, on the first ``EvalConfig.ablation_starts`` starts per task (paper: ten) through
:func:`hapticwam.eval.protocol.evaluate`: does imagined contact change what the policy does?
Offline (:func:`endpoint_probe`), on validation episodes: does it still aim where the
demonstrator went just before closing?  Writes ``out_dir/trials.csv``, ``out_dir/probe.json``
(``{condition: mm, "no_move": mm}``, what the report reads), ``out_dir/probe_details.json``
(per episode and anchor) and the report (:func:`hapticwam.eval.report.render_report`).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from hapticwam.data import schema
from hapticwam.data.tasks import get_task
from hapticwam.configs import EvalConfig, ExperimentConfig, PolicyConfig
from hapticwam.eval.protocol import evaluate
from hapticwam.eval.trials import CONDITIONS, write_json_atomic

PROBE_JSON = "probe.json"
PROBE_DETAILS_JSON = "probe_details.json"
REPO_ROOT = Path(__file__).resolve().parents[2]
SAMPLE_DATASET = REPO_ROOT / "data_samples" / "dataset"
QUICK_DATASET = Path("runs") / "quickstart" / "dataset"


# --- probe geometry ----------------------------------------------------------------------------

def first_close_time(ep, close_step_mm: float = 3.0) -> float | None:
    """Time (s) of the first action row whose aperture command is more than ``close_step_mm``
    below the previous row's; None if the demonstrator never closes.  (The scripted expert's
    pre-grasp opening adjustments move well under 1 mm per row, its close 4 mm or more.)"""
    t = ep.arrays["action/t"]
    ap = ep.arrays["action/value"][:, schema.ACTION_DIM - 1].astype(np.float64)
    steps = np.flatnonzero(np.diff(ap) < -close_step_mm / 1000.0)
    return None if len(steps) == 0 else float(t[steps[0] + 1])


def probe_anchors(t_close: float, window_s: float = 1.5, spacing_s: float = 0.1) -> np.ndarray:
    """Anchors ``t_close - window_s, ..., t_close - spacing_s`` (>= 0), increasing."""
    n = int(round(window_s / spacing_s))
    a = t_close - spacing_s * np.arange(n, 0, -1)
    return np.round(a[a >= -1e-9], 9)


def tcp_at(ep, t) -> np.ndarray:
    """Recorded TCP position(s) at time(s) ``t`` (latest robot tick <= t, clipped to the recording)."""
    from hapticwam.data.events import tick_at
    rt = ep.arrays["robot/t"]
    i = np.clip(tick_at(rt, t), 0, len(rt) - 1)
    return ep.arrays["robot/ee_pos"][i].astype(np.float64)


def anchor_seed(policy_seed: int, episode_index: int, anchor_index: int) -> int:
    """Sampling-noise seed of one probe replan (shared by the conditions)."""
    return int(policy_seed) * 1_000_003 + 1000 * int(episode_index) + int(anchor_index)


def chunk_seconds(window_cfg) -> float:
    """Seconds a chunk spans: 16 rows at 10 Hz = 1.6 s."""
    return window_cfg.n_actions / window_cfg.action_hz


def probe_observation(ep, anchor: float, window_cfg) -> dict:
    """The policy observation of episode ``ep`` at ``anchor`` (what the env would give: current RGB
    frame, robot state, wrench history, the teacher keys, which a student drops; plus the
    demonstrator's previous 16 executed rows as ``prev_chunk``)."""
    from hapticwam.data.windows import make_window
    w = make_window(ep, float(anchor), window_cfg)
    obs = {"rgb": w["rgb"][0], "robot_state": w["robot_state"], "wrench_hist": w["wrench_hist"],
           "prev_chunk": w["prev_chunk"], "prev_action": w["prev_chunk"][-1].copy(), "t": float(anchor),
           "task": ep.meta["task"]}
    if ep.has("tactile"):
        obs.update({k: w[k] for k in ("gel", "fields", "fields_prev", "contact_state")})
    return obs


def no_move_errors_mm(ep, anchors: np.ndarray, window_cfg) -> np.ndarray:
    """Per anchor: distance (mm) from the TCP at the anchor to the TCP 1.6 s later."""
    now = tcp_at(ep, anchors)
    fut = tcp_at(ep, np.asarray(anchors) + chunk_seconds(window_cfg))
    return 1000.0 * np.linalg.norm(fut - now, axis=-1)


# --- the probe ---------------------------------------------------------------------------------

def default_data_dir(profile: str = "quick") -> Path:
    """The quick pipeline's dataset (``runs/quickstart/dataset``) for the quick / paper profiles when it
    exists, else the shipped ``data_samples/dataset``."""
    if profile != "ci" and (QUICK_DATASET / "manifest.json").is_file():
        return QUICK_DATASET
    return SAMPLE_DATASET


def _policies(student, conditions, policy: PolicyConfig):
    from hapticwam.eval.trials import load_eval_policies
    if not isinstance(student, (str, Path)):
        from hapticwam.policy.replan import HapticWAMPolicy
        if not isinstance(student, HapticWAMPolicy):
            raise TypeError(f"endpoint_probe: expected a checkpoint directory or a HapticWAMPolicy, got {type(student)}")
        return {c: HapticWAMPolicy(student.model, student.cfg.replace(zero_contact=c == "zero_contact",
                                                                       zero_acc=c == "zero_acc"), ckpt=student.ckpt)
                for c in conditions}
    arms = load_eval_policies("student", student, conditions, policy)
    if set(arms) != set(conditions):
        raise ValueError(f"{student}: the probe needs a teacher or student checkpoint (a HapticWAM policy)")
    return {c: a.policy for c, a in arms.items()}


def endpoint_probe(student, data_dir, profile: str = "quick", conditions: Sequence[str] = CONDITIONS,
                   cfg: EvalConfig | None = None, episodes: Sequence[str] | None = None,
                   progress: bool = True, config: ExperimentConfig | None = None) -> dict:
    """The offline terminal-endpoint-error probe on ``data_dir``'s validation split.

    Per episode, anchors every ``probe_spacing_s`` (0.1 s) in the ``probe_window_s`` (1.5 s)
    before the demonstrator's first close (:func:`first_close_time`; an episode without one is
    skipped and listed).  At each anchor the observation is built from the episode
    (:func:`probe_observation`) and each condition's policy is sampled as at deployment
    (:meth:`HapticWAMPolicy.predict_action_chunk`: candidates, screening, continuity selection,
    closing veto).  Error = distance of the chunk's endpoint from the demonstrator's; reported:
    its mean (mm) over all anchors per condition, and the *no-move* reference (the distance from
    the current to the future demonstrator position).

    ``student``: a checkpoint directory (or a ready :class:`HapticWAMPolicy`, whose config is kept
    apart from the condition switches); ``episodes``: explicit episode files instead of the
    validation split.  Returns ``{"means": {condition: mm, "no_move": mm}, "n_anchors",
    "n_episodes", "episodes": [...], "skipped": [...], "seconds"}``.
    """
    from tqdm.auto import tqdm

    from hapticwam.configs import get_profile
    from hapticwam.data.episode import load_episode
    from hapticwam.data.manifest import episode_paths
    exp = config if config is not None else get_profile(profile)
    cfg = cfg if cfg is not None else exp.eval
    window_cfg = exp.window
    conditions = list(conditions)
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise ValueError(f"endpoint_probe: conditions must be values of {CONDITIONS}, got {conditions}")
    paths = list(episodes) if episodes is not None else episode_paths(data_dir, split="val")
    if cfg.probe_episodes is not None and episodes is None:
        paths = paths[:cfg.probe_episodes]
    if not paths:
        raise ValueError(f"endpoint_probe: {data_dir} has no validation episodes")
    policies = _policies(student, conditions, exp.policy)
    t0 = time.perf_counter()
    per_ep, skipped = [], []
    errs = {c: [] for c in conditions}
    no_move = []
    bar = tqdm(paths, desc="endpoint probe", unit="ep", disable=not progress)
    for j, path in enumerate(bar):
        ep = load_episode(path)
        t_close = first_close_time(ep, cfg.close_step_mm)
        anchors = None if t_close is None else probe_anchors(t_close, cfg.probe_window_s, cfg.probe_spacing_s)
        if anchors is None or len(anchors) == 0:
            skipped.append({"episode": ep.name, "reason": "no close" if t_close is None else "close at t = 0"})
            continue
        nm = no_move_errors_mm(ep, anchors, window_cfg)
        now = tcp_at(ep, anchors)
        fut = tcp_at(ep, anchors + chunk_seconds(window_cfg))
        ep_err = {c: [] for c in conditions}
        for k, a in enumerate(anchors):
            obs = probe_observation(ep, a, window_cfg)
            for c in conditions:
                pol = policies[c]
                # each anchor an independent replan, as a deployment's first (ACC gets the
                # self-generated package, continuity compares with the candidates' median), its
                # sampling noise seeded per (episode, anchor) and shared by the conditions
                pol.reset(seed=anchor_seed(pol.cfg.seed, j, k))
                chunk = pol.predict_action_chunk(obs)
                # endpoint = current TCP + the summed dpos of the 16 rows; the demonstrator's: its
                # recorded TCP 1.6 s after the anchor (the last sample if the recording ends earlier)
                end = np.asarray(obs["robot_state"], np.float64)[:3] + chunk[:, :3].astype(np.float64).sum(0)
                ep_err[c].append(1000.0 * float(np.linalg.norm(end - fut[k])))
        for c in conditions:
            errs[c].extend(ep_err[c])
        no_move.extend(nm.tolist())
        per_ep.append({"episode": ep.name, "index": j, "path": str(path), "task": ep.meta["task"], "t_close": t_close,
                       "anchors": anchors.tolist(), "tcp_now": now.tolist(), "tcp_future": fut.tolist(),
                       "errors_mm": ep_err, "no_move_mm": nm.tolist(),
                       "means": {**{c: float(np.mean(v)) for c, v in ep_err.items()}, "no_move": float(nm.mean())}})
    bar.close()
    if not no_move:
        raise ValueError(f"endpoint_probe: no validation episode of {data_dir} has a demonstrator close "
                         f"(skipped: {skipped})")
    means = {**{c: float(np.mean(errs[c])) for c in conditions}, "no_move": float(np.mean(no_move))}
    return {"means": means, "n_anchors": len(no_move), "n_episodes": len(per_ep), "episodes": per_ep,
            "skipped": skipped, "data_dir": str(data_dir), "conditions": conditions,
            "seconds": time.perf_counter() - t0}


# --- the ablation ------------------------------------------------------------------------------

def ablate(student_dir, out_dir, data_dir=None, profile: str = "quick", tasks: Sequence[str] = schema.TASKS,
           starts: int | None = None, closed_loop: bool = True, progress: bool = True,
           cfg: EvalConfig | None = None, workers: int = 1, config: ExperimentConfig | None = None) -> dict:
    """Closed-loop intact / zero-contact / zero-ACC trials and the endpoint probe of one student.

    ``workers``: evaluation processes for the closed-loop trials (the trials do not depend on it).
    ``starts``: starts per task (default ``EvalConfig.ablation_starts``: the first ten of the
    protocol's seeds on the paper profile); ``data_dir``: the probe's dataset (default
    :func:`default_data_dir`).  Writes ``out_dir/trials.csv``, ``out_dir/trials/``,
    ``out_dir/probe.json``, ``out_dir/probe_details.json`` and the report; returns
    ``{"evaluation", "probe", "report"}``.
    """
    from hapticwam.configs import get_profile
    from hapticwam.eval.report import render_report
    exp = config if config is not None else get_profile(profile)
    if cfg is not None:
        exp = exp.replace(eval=cfg)
    cfg = exp.eval
    n = int(starts if starts is not None else cfg.ablation_starts)
    if n < 1:
        raise ValueError(f"ablate: starts must be >= 1, got {n}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data_dir = Path(data_dir) if data_dir is not None else default_data_dir(exp.name)
    evaluation = None
    if closed_loop:
        seeds = {t: list(cfg.seeds.get(t, get_task(t).seeds("paper")))[:n] for t in tasks}
        evaluation = evaluate({"student": student_dir}, out_dir, tasks=tasks, seeds=seeds,
                              conditions=CONDITIONS, progress=progress, workers=workers, config=exp)
    probe = endpoint_probe(student_dir, data_dir, progress=progress, config=exp)
    write_json_atomic(out_dir / PROBE_JSON, probe["means"])
    write_json_atomic(out_dir / PROBE_DETAILS_JSON, {**probe, "student": str(student_dir), "profile": exp.name,
                                                     "eval_config": cfg.to_dict(), "config": exp.to_dict()})
    report = render_report(out_dir) if (out_dir / "trials.csv").is_file() else None
    return {"evaluation": evaluation, "probe": probe, "report": report}


# --- command line ------------------------------------------------------------------------------

def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam ablate`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    from hapticwam.cliargs import add_config_args, count
    p = sub.add_parser("ablate", help="contact-imagination ablation and endpoint-error probe",
                       description=__doc__.splitlines()[0])
    p.add_argument("--student", required=True, help="student checkpoint directory")
    p.add_argument("--out", required=True, help="ablation directory (resumed when it exists)")
    p.add_argument("--data", default=None, help="dataset for the endpoint probe (default: the quick pipeline's "
                                                "dataset if present, else data_samples/dataset)")
    add_config_args(p)
    p.add_argument("--tasks", nargs="+", default=None, help=f"tasks (default all: {' '.join(schema.TASKS)})")
    p.add_argument("--starts", type=count(1), default=None, help="starts per task (default: the profile's; paper 10)")
    p.add_argument("--probe-only", action="store_true", help="only the offline probe, no closed-loop trials")
    p.add_argument("--workers", type=count(1), default=1, help="closed-loop trial processes (default 1; same trials)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def run(args) -> int:
    from hapticwam.cliargs import resolve_config, task_list
    config = resolve_config(args)
    tasks = task_list(args.tasks, "--tasks")
    # a bad checkpoint or dataset raises a WorkbenchError (one line from the hapticwam command);
    # anything else is a bug and keeps its traceback
    res = ablate(args.student, args.out, data_dir=args.data, tasks=tasks, starts=args.starts,
                 closed_loop=not args.probe_only, progress=not args.quiet, workers=args.workers, config=config)
    ev = res["evaluation"]
    if ev is not None:
        for c in CONDITIONS:
            sel = [r for r in ev["rows"] if r["condition"] == c]
            print(f"{c:>12}: {sum(r['success'] for r in sel)}/{len(sel)} placed")
    pr = res["probe"]
    print("endpoint error (mm, {} anchors on {} episodes): ".format(pr["n_anchors"], pr["n_episodes"])
          + ", ".join(f"{k} {v:.2f}" for k, v in pr["means"].items()))
    if res["report"] is not None:
        print(f"report -> {res['report']['report']}")
    return 0
