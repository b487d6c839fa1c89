"""``bench eval``: closed-loop evaluation throughput -- trials per minute, the rig's real-time factor,
render and replan times -- at one and at several worker processes, from one run.

Each arm (student, dp) is evaluated alone by :func:`hapticwam.eval.protocol.evaluate` (its own
directory, the same starts), at ``--workers`` 1 and then at each further count, the arms
alternated so a slow phase of a shared machine does not fall on one setting only.  ``--student``
defaults to the shipped student; ``--dp`` to an untrained Diffusion Policy of the ``tiny`` size
(its replans cost what a trained one's do; its outcomes mean nothing).  ``targets`` are the
throughput issue's goals, reported, never asserted.  ``--quick``: two starts, 3 s episodes (a
smoke run for CI).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TARGETS = {"sim_realtime_factor": 30.0, "speedup": 1.7, "student_replan_ms_median": 100.0}
TIMING_COLUMNS = ("wall_s", "replan_ms_median")


def add_parser(sub, parents) -> argparse.ArgumentParser:
    p = sub.add_parser("eval", parents=parents, help="closed-loop trials per minute at 1 and N workers",
                       description=__doc__.splitlines()[0])
    p.add_argument("--student", default=None, help="student checkpoint (default: the shipped one)")
    p.add_argument("--dp", default=None, help="Diffusion Policy checkpoint (default: an untrained tiny one)")
    p.add_argument("--task", default="carton")
    p.add_argument("--seeds", default="101-130",
                   help="starts (default 101-130: a one-step replan's trial takes about a second, and fewer starts "
                        "do not amortise a worker's start-up)")
    p.add_argument("--episode-seconds", type=float, default=14.0)
    p.add_argument("--workers", default="1,2", help="worker counts, comma list starting with 1 (default 1,2)")
    p.add_argument("--out", default=None, help="keep the evaluation directories here (default: a temp dir)")
    p.add_argument("--quick", action="store_true", help="two starts, 3 s episodes (smoke run)")
    return p


def _untrained_dp(out_dir: Path) -> Path:
    import torch

    from hapticwam.models.diffusion_policy import DiffusionPolicy, DPNormalizer, dp_config
    from hapticwam.checkpoint import save_checkpoint
    torch.manual_seed(0)
    stats = {"action": {"min": [-0.004] * 3 + [-0.02] * 3 + [0.04], "max": [0.004] * 3 + [0.02] * 3 + [0.08]},
             "robot_state": {"min": [-1.0] * 16, "max": [1.0] * 16}, "wrench": {"min": [-5.0] * 6, "max": [5.0] * 6}}
    dp = DiffusionPolicy(dp_config("tiny"), DPNormalizer(stats)).eval()
    save_checkpoint(out_dir, dp, "dp", dp.checkpoint_config(), dp.normalizers())
    return out_dir


def render_ms(task: str, n: int = 50) -> float:
    """Median milliseconds of one 64 x 64 scene-camera render over ``n`` (after 3 untimed)."""
    from hapticwam.sim.env import CAMERA_NAME, make_env
    env = make_env(task)
    try:
        env.reset(seed=101)
        times = []
        for _ in range(n + 3):
            t0 = time.perf_counter()
            env.renderer.update_scene(env.data, camera=CAMERA_NAME)
            env.renderer.render()
            times.append(1e3 * (time.perf_counter() - t0))
        return float(statistics.median(times[3:]))
    finally:
        env.close()


def rig_realtime_factor(task: str, seeds, episode_s: float, record: bool) -> float:
    """Simulated / wall seconds of the expert's rows replayed on the rig, drawing no image.

    The rows of each start are computed before the clock starts; the rig runs physics,
    controller, wrench, tactile at 8 Hz and the task monitor.  ``record=True``: streams kept in
    memory, no scene video -- what an evaluation trial costs before any model runs.
    """
    import dataclasses

    from hapticwam.configs import SimConfig
    from hapticwam.sim.collect import record_episode
    from hapticwam.sim.env import make_env
    from hapticwam.sim.expert import ExpertTraces
    sim = SimConfig(episode_seconds=episode_s)
    traces = ExpertTraces(dataclasses.replace(sim, render=False))
    rows = {s: traces.get(task, s)["actions"] for s in seeds}
    env = make_env(task, sim, record=record)
    sim_s = wall = 0.0
    try:
        for s in seeds:
            it = iter(rows[s])
            t0 = time.perf_counter()
            if record:
                _, meta = record_episode(env, s, source="eval", policy_fn=lambda o: next(it, None),
                                         image_fn=lambda: ())
                sim_s += meta["duration"]
            else:
                env.image_demand = lambda: ()
                env.reset(seed=s)
                for a in it:
                    _, _, term, trunc, _ = env.step(a)
                    if term or trunc:
                        break
                env.image_demand = None
                sim_s += env.time
            wall += time.perf_counter() - t0
    finally:
        env.close()
    return round(sim_s / wall, 2)


def _untimed_rows(csv_path) -> list[dict]:
    import csv
    with open(csv_path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(fh)]


def run(args) -> dict:
    """The bench's result dict.

    ``trials_per_min``: ``{arm: {workers: trials / wall minute}}``, the wall time of the whole
    ``evaluate`` call (process start-up and model loading included); ``speedup``: ``{arm:
    trials_per_min at the largest worker count / at 1}``; ``identical_across_workers``: every
    trials.csv row, less its wall times, equal for every count; ``sim_realtime_factor`` /
    ``sim_realtime_factor_recorded``: :func:`rig_realtime_factor`; ``eval_realtime_factor``:
    ``{arm: simulated / wall seconds of its trials}`` (workers 1); ``replan_ms_median``: ``{arm:
    median over its trials of the per-trial median replan}``; ``render_ms``; the run's settings.
    """
    import torch

    from hapticwam.cliargs import seed_range
    from hapticwam.configs import get_profile
    from hapticwam.eval.protocol import evaluate
    try:
        workers = [int(w) for w in str(args.workers).split(",")]
    except ValueError:
        raise SystemExit(f"bench eval: --workers {args.workers!r}: expected a comma list of integers, e.g. 1,2")
    if not workers or workers[0] != 1 or any(w < 1 for w in workers) or len(set(workers)) != len(workers):
        raise SystemExit(f"bench eval: --workers {args.workers!r}: distinct counts >= 1, starting with 1")
    seeds = seed_range("101-102" if args.quick else args.seeds)
    episode_s = 3.0 if args.quick else float(args.episode_seconds)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_eval_"))
    root.mkdir(parents=True, exist_ok=True)
    student = args.student or str(Path(__file__).resolve().parents[2] / "data_samples" / "checkpoints" / "student")
    arms = {"student": student, "dp": args.dp or str(_untrained_dp(root / "ckpt_dp"))}
    rig = rig_realtime_factor(args.task, seeds, episode_s, record=False)
    rig_rec = rig_realtime_factor(args.task, seeds, episode_s, record=True)
    config = get_profile("quick").replace("eval", episode_seconds=episode_s)
    tpm, rtf, replan, rows = {a: {} for a in arms}, {}, {}, {a: {} for a in arms}
    for w in workers:
        for arm, ckpt in arms.items():
            out = root / f"{arm}_w{w}"
            t0 = time.perf_counter()
            res = evaluate({arm: ckpt}, out, tasks=[args.task], seeds={args.task: seeds}, profile="quick",
                           progress=False, config=config, workers=w)
            wall = time.perf_counter() - t0
            if res["skipped"]:
                raise SystemExit(f"bench eval: {out} already held trials; give a fresh --out")
            tpm[arm][w] = round(60.0 * res["ran"] / wall, 2)
            rows[arm][w] = _untimed_rows(res["trials_csv"])
            if w == 1:
                sim_s = sum(float(r["duration"]) for r in res["rows"])
                rtf[arm] = round(sim_s / sum(float(r["wall_s"]) for r in res["rows"]), 2)
                ms = [float(r["replan_ms_median"]) for r in res["rows"] if r.get("replan_ms_median") is not None]
                replan[arm] = round(statistics.median(ms), 2) if ms else None
    top = max(workers)
    speedup = {a: round(tpm[a][top] / tpm[a][1], 3) for a in arms}
    identical = all(rows[a][w] == rows[a][1] for a in arms for w in workers)
    result = {"trials_per_min": {a: {str(w): v for w, v in d.items()} for a, d in tpm.items()},
              "speedup": speedup, "identical_across_workers": identical,
              "sim_realtime_factor": rig, "sim_realtime_factor_recorded": rig_rec, "eval_realtime_factor": rtf,
              "render_ms": round(render_ms(args.task), 3), "replan_ms_median": replan,
              "workers": workers, "seeds": seeds, "task": args.task, "episode_seconds": episode_s,
              "student": student, "dp": arms["dp"], "out": str(root), "threads": torch.get_num_threads(),
              "cpu_count": os.cpu_count(), "quick": bool(args.quick), "targets": TARGETS}
    result["meets_targets"] = {
        "sim_realtime_factor": result["sim_realtime_factor"] >= TARGETS["sim_realtime_factor"],
        "speedup": min(speedup["student"], speedup["dp"]) >= TARGETS["speedup"] if top > 1 else None,
        "student_replan_ms_median": (replan["student"] is not None
                                     and replan["student"] <= TARGETS["student_replan_ms_median"])}
    return result
