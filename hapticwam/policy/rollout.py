"""Closed-loop rollouts of a teacher / student policy, recorded as a dataset (DAgger-style data).

    summary = rollout("runs/student", "waffles", range(101, 111), "runs/rollouts", profile="quick")
    hapticwam rollout --policy runs/student --task waffles --seeds 101-110 --out runs/rollouts

Each seed runs the policy on the shared executor through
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
import dataclasses
import json
import warnings
import sys
import time
from pathlib import Path
from typing import Iterable

from tqdm.auto import tqdm

from hapticwam.configs import ExperimentConfig, SimConfig, get_profile
from hapticwam.data import schema
from hapticwam.data.episode import EpisodeError
from hapticwam.data.manifest import DatasetWriter
from hapticwam.policy.config import PolicyConfig
from hapticwam.policy.replan import HapticWAMPolicy, load_policy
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
            command=("hapticwam", "rollout")) -> dict:
    """Roll the policy out on ``seeds`` of ``task`` into the dataset ``out_dir`` (resumable).

    ``policy_dir``: a teacher / student checkpoint directory (or a ready
    :class:`HapticWAMPolicy`); ``cfg``: its replan settings (default: the model's candidates and
    flow steps); ``profile``: the experiment profile whose ``SimConfig`` runs the rig (``sim``
    overrides it, e.g. a shorter episode cap).  Returns ``{"out_dir", "task", "profile",
    "policy", "episodes": [per-seed rows], "n", "successes", "success_rate"}``.
    """
    from hapticwam.sim.collect import record_episode
    from hapticwam.sim.env import make_env
    if task not in schema.TASKS:
        raise ValueError(f"rollout: unknown task {task!r}; expected one of {schema.TASKS}")
    seeds = [int(s) for s in seeds]
    if isinstance(policy_dir, HapticWAMPolicy):
        policy = policy_dir
        if cfg is not None:
            policy.cfg = cfg
    else:
        policy = load_policy(policy_dir, cfg)
    exp: ExperimentConfig = get_profile(profile)
    if sim is not None:
        exp = exp.replace(sim=sim)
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
            t0 = time.perf_counter()
            policy.reset(seed=policy.cfg.seed * 1_000_003 + seed)
            arrays, meta = record_episode(env, seed, kind="nominal", source="rollout",
                                          policy_fn=policy.select_action)
            meta["policy"] = info
            write_json(rpath, {"episode": name, "task": task, "seed": seed, "policy": info,
                               "outcome": meta["outcome"],
                               "records": [r.to_dict() for r in policy.records]}, allow_nan=False)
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

def parse_seeds(value: str) -> list[int]:
    """``"101-120"`` or ``"101,105,107"`` -> seeds."""
    try:
        if "-" in value:
            a, b = value.split("-", 1)
            seeds = list(range(int(a), int(b) + 1))
        else:
            seeds = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--seeds {value!r}: expected A-B or a comma-separated list of integers") from None
    if not seeds:
        raise ValueError(f"--seeds {value!r}: no seeds")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hapticwam rollout", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="teacher or student checkpoint directory")
    p.add_argument("--task", required=True, help=f"one of {schema.TASKS}, a comma list, or 'all'")
    p.add_argument("--seeds", required=True, help="start seeds, A-B or a comma list (e.g. 101-120)")
    p.add_argument("--out", required=True, help="output dataset directory (resumed when it exists)")
    p.add_argument("--profile", default="quick", help="experiment profile for the rig (default quick)")
    p.add_argument("--candidates", type=int, default=None, help="candidate chunks per replan (default: model's)")
    p.add_argument("--flow-steps", type=int, default=None, help="Euler steps per replan (default: model's)")
    p.add_argument("--zero-contact", action="store_true", help="ablation: zero contact package during sampling")
    p.add_argument("--zero-acc", action="store_true", help="ablation: zero ACC previous-package input")
    p.add_argument("--no-veto", action="store_true", help="disable the contact-probability closing veto")
    p.add_argument("--seed", type=int, default=0, help="sampling-noise seed (default 0)")
    p.add_argument("--episode-seconds", type=float, default=None, help="override the profile's episode cap")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tasks = list(schema.TASKS) if args.task == "all" else [t.strip() for t in args.task.split(",") if t.strip()]
    bad = [t for t in tasks if t not in schema.TASKS]
    if bad:
        raise SystemExit(f"hapticwam rollout: --task {args.task!r}: unknown task(s) {bad}; expected {schema.TASKS}")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise SystemExit(f"hapticwam rollout: {e}")
    policy = load_policy(args.policy)
    base = policy.cfg
    policy.cfg = base.replace(n_candidates=args.candidates or base.n_candidates,
                              flow_steps=args.flow_steps or base.flow_steps, zero_contact=args.zero_contact,
                              zero_acc=args.zero_acc, veto=not args.no_veto, seed=args.seed)
    sim = None
    if args.episode_seconds is not None:
        sim = dataclasses.replace(get_profile(args.profile).sim, episode_seconds=args.episode_seconds)
    cmd = ["hapticwam", "rollout", *(argv if argv is not None else sys.argv[1:])]
    for task in tasks:
        res = rollout(policy, task, seeds, args.out, profile=args.profile, sim=sim, progress=not args.quiet,
                      command=cmd)
        print(f"{task}: {res['successes']}/{res['n']} placed ({policy.kind}, {args.policy}) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
