"""Closed-loop rollouts of a policy, recorded as a dataset (DAgger-style data).

    summary = rollout("runs/student", "waffles", range(101, 111), "runs/rollouts", config=get_profile("quick"))
    hapticwam rollout --policy runs/student --task waffles --seeds 101-110 --out runs/rollouts [--set policy.veto=false]

Each seed runs the policy (any kind :func:`hapticwam.policy.base.load_any_policy` loads: a
teacher / student, Diffusion Policy, a ladder rung) on the shared executor through
:func:`hapticwam.sim.collect.record_episode` (``kind="nominal"``, ``source="rollout"``) and is
written by :class:`hapticwam.data.manifest.DatasetWriter` as ``out_dir/episodes/<name>.npz``
with ``meta["policy"] = {"kind", "ckpt", "config"}``; the data layer gives failed rollouts zero
ground-truth action weight, so the directory can be mixed into training as it is.  Every
episode's replan records go to ``out_dir/records/<name>.json``
(``{"episode", "task", "seed", "policy", "outcome", "records": [ReplanRecord.to_dict(), ...]}``).

Episode names are ``<task>_rollout_<kind>_<seed:05d>``.  A rerun resumes: an episode whose file
and records already exist is skipped (its outcome is read back).  The manifest is finalised with
every rollout in the training split: validation stays with the expert demonstrations.
"""
from __future__ import annotations

import argparse
import json
import warnings
import time
from pathlib import Path
from typing import Iterable

from tqdm.auto import tqdm

from hapticwam.configs import ExperimentConfig, PolicyConfig, SimConfig, get_profile
from hapticwam.data import schema
from hapticwam.data.episode import EpisodeError
from hapticwam.data.manifest import DatasetWriter
from hapticwam.policy.base import PolicyBase, load_any_policy
from hapticwam.fileio import write_json

RECORDS_DIR = "records"


def episode_name(task: str, kind: str, seed: int) -> str:
    return f"{task}_rollout_{kind}_{int(seed):05d}"


def records_path(out_dir, name: str) -> Path:
    return Path(out_dir) / RECORDS_DIR / f"{name}.json"




def _summary_row(name: str, seed: int, outcome: dict, replans: int, skipped: bool, seconds: float) -> dict:
    return {"name": name, "seed": int(seed), "success": bool(outcome.get("success", False)),
            "level": outcome.get("level"), "grasp_label": outcome.get("grasp_label"),
            "pinch_peak_n": outcome.get("pinch_peak_n"), "outcome": outcome, "replans": int(replans),
            "skipped": skipped, "seconds": float(seconds)}


def rollout(policy_dir, task: str, seeds: Iterable[int], out_dir, profile: str = "quick",
            cfg: PolicyConfig | None = None, sim: SimConfig | None = None, progress: bool = True,
            command=("hapticwam", "rollout"), config: ExperimentConfig | None = None) -> dict:
    """Roll the policy out on ``seeds`` of ``task`` into the dataset ``out_dir`` (resumable).

    ``policy_dir``: a policy checkpoint directory of any kind (or a ready policy, e.g. a
    :class:`~hapticwam.policy.replan.HapticWAMPolicy`, which keeps its own replan settings unless
    ``cfg`` is given); ``config``:
    the experiment (default: the profile ``profile``) whose ``sim`` runs the rig (``sim`` replaces
    it, e.g. a shorter episode cap) and whose ``policy`` section replans (``cfg`` replaces it); the
    dataset's manifest records the resolved experiment.  Returns ``{"out_dir", "task", "profile",
    "policy", "episodes": [per-seed rows], "n", "successes", "success_rate"}``.
    """
    from hapticwam.sim.collect import record_episode
    from hapticwam.sim.env import make_env
    if task not in schema.TASKS:
        raise ValueError(f"rollout: unknown task {task!r}; expected one of {schema.TASKS}")
    seeds = [int(s) for s in seeds]
    exp: ExperimentConfig = config if config is not None else get_profile(profile)
    if sim is not None:
        exp = exp.replace(sim=sim)
    if cfg is not None:
        exp = exp.replace(policy=cfg)
    if isinstance(policy_dir, PolicyBase):
        policy = policy_dir
        if cfg is not None and hasattr(policy, "cfg"):
            policy.cfg = cfg
    else:
        policy = load_any_policy(policy_dir, cfg=exp.policy)
    # the sampling seed of a policy with one (the WAMs' PolicyConfig.seed), as the evaluation's trials
    cfg_seed = getattr(getattr(policy, "cfg", None), "seed", None)
    info = policy.describe()
    writer = DatasetWriter(out_dir, {**exp.to_dict(), "policy": info}, command, profile=exp.name)
    env = None
    rows = []
    bar = tqdm(seeds, desc=f"rollout {info['kind']} {task}", unit="ep", disable=not progress)
    try:
        for seed in bar:
            name = episode_name(task, info["kind"], seed)
            rpath = records_path(out_dir, name)
            if writer.has(name) and rpath.is_file():
                entry = next(e for e in writer.entries if e["name"] == name)
                n_rec = len(json.loads(rpath.read_text())["records"])
                rows.append(_summary_row(name, seed, entry["outcome"], n_rec, True, 0.0))
                continue
            if env is None:
                env = make_env(task, exp.sim, record=True)
                env.privileged_obs = bool(getattr(policy, "needs_privileged", False))
            t0 = time.perf_counter()
            policy.reset(seed=seed if cfg_seed is None else cfg_seed * 1_000_003 + seed)
            arrays, meta = record_episode(env, seed, kind="nominal", source="rollout",
                                          policy_fn=policy.select_action)
            meta["policy"] = info
            write_json(rpath, {"episode": name, "task": task, "seed": seed, "policy": info,
                               "outcome": meta["outcome"],
                               "records": policy.record_dicts()}, allow_nan=False)
            try:
                writer.add(name, arrays, meta)
            except EpisodeError as err:
                # a rollout that left the physical envelope (a diverging policy) is not training
                # data; it is reported, not written, and the remaining seeds still run
                warnings.warn(f"rollout {name}: not recorded: {err}")
                rows.append({**_summary_row(name, seed, meta["outcome"], len(policy.records), False,
                                            time.perf_counter() - t0), "recorded": False, "error": str(err)})
                continue
            rows.append(_summary_row(name, seed, meta["outcome"], len(policy.records), False,
                                     time.perf_counter() - t0))
            bar.set_postfix(success=sum(r["success"] for r in rows), of=len(rows))
    finally:
        bar.close()
        if env is not None:
            env.close()
    writer.finalize(0.0)
    n_ok = sum(r["success"] for r in rows)
    return {"out_dir": str(out_dir), "task": task, "profile": exp.name, "policy": info, "episodes": rows,
            "n": len(rows), "successes": n_ok, "success_rate": n_ok / len(rows) if rows else float("nan")}


# --- command line ------------------------------------------------------------------------------

def add_parser(sub) -> argparse.ArgumentParser:
    """``hapticwam rollout`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    from hapticwam.cliargs import add_config_args, count
    p = sub.add_parser("rollout", help="run a policy on the rig and record the rollouts as a dataset",
                       description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="policy checkpoint directory (teacher, student, dp or a ladder rung)")
    p.add_argument("--task", required=True, help=f"one of {schema.TASKS}, a comma list, or 'all'")
    p.add_argument("--seeds", default="101-110", help="start seeds, A-B or a comma list (default 101-110)")
    p.add_argument("--out", required=True, help="output dataset directory (resumed when it exists)")
    add_config_args(p)
    p.add_argument("--candidates", type=count(1), default=None,
                   help="candidate chunks per replan, with or without an action readout (--set "
                        "policy.n_candidates=N --set policy.readout_candidates=N; default: the profile's)")
    p.add_argument("--flow-steps", type=count(1), default=None,
                   help="Euler steps per replan, with or without an action readout (--set policy.flow_steps=N "
                        "--set policy.readout_flow_steps=N; default: the profile's)")
    p.add_argument("--zero-contact", action="store_true", help="ablation: zero contact package during sampling")
    p.add_argument("--zero-acc", action="store_true", help="ablation: zero ACC previous-package input")
    p.add_argument("--no-veto", action="store_true", help="disable the contact-probability closing veto")
    p.add_argument("--seed", type=int, default=None, help="sampling-noise seed (--set policy.seed=S; default 0)")
    p.add_argument("--episode-seconds", type=float, default=None,
                   help="override the profile's episode cap (--set sim.episode_seconds=S)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def run(args) -> int:
    from hapticwam.cliargs import resolve_config, seed_range, task_list
    flags = {"n_candidates": args.candidates, "flow_steps": args.flow_steps,
             "readout_candidates": args.candidates, "readout_flow_steps": args.flow_steps, "seed": args.seed,
             "zero_contact": True if args.zero_contact else None, "zero_acc": True if args.zero_acc else None,
             "veto": False if args.no_veto else None}
    args.overrides = [*args.overrides, *(f"policy.{k}={json.dumps(v)}" for k, v in flags.items() if v is not None),
                      *([] if args.episode_seconds is None else [f"sim.episode_seconds={args.episode_seconds}"])]
    config = resolve_config(args)
    tasks = task_list(args.task)
    seeds = seed_range(args.seeds)
    policy = load_any_policy(args.policy, cfg=config.policy)
    cmd = ["hapticwam", "rollout", *args.argv] if hasattr(args, "argv") else ["hapticwam", "rollout"]
    for task in tasks:
        res = rollout(policy, task, seeds, args.out, progress=not args.quiet, command=cmd, config=config)
        print(f"{task}: {res['successes']}/{res['n']} placed ({policy.kind}, {args.policy}) -> {args.out}")
    return 0
