"""The README's main job: the pipeline stage by stage on one profile, resumable.

Each finished stage leaves ``OUT/stages/<stage>.json`` (its summary); a rerun skips
finished stages, and the long stages (collection, training) resume internally too.
The job ends by printing where the reports and plots are.
"""
from __future__ import annotations

import json
import os
import resource
import time
from functools import partial
from pathlib import Path

from hapticwam.configs import ExperimentConfig, get_profile, with_recorded_defaults
from hapticwam.fileio import write_json


def _done(out: Path, stage: str, profile: str | None = None) -> dict | None:
    """The stage's summary if it finished; with ``profile``, a stage finished on another profile
    (or by a version that did not record one) is refused with a one-line error."""
    p = out / "stages" / f"{stage}.json"
    if not p.exists():
        return None
    prev = json.loads(p.read_text())
    if profile is not None and prev.get("profile") != profile:
        from hapticwam.errors import WorkbenchError
        raise WorkbenchError(f"{p}: stage {stage} ran with profile {prev.get('profile')!r}, this run uses "
                             f"{profile!r}; use another --out or delete {out / 'stages'}")
    return prev


def _mark(out: Path, stage: str, summary: dict, profile: str | None = None) -> None:
    write_json(out / "stages" / f"{stage}.json", {**summary, **({"profile": profile} if profile else {})},
               indent=1, default=str)


RESOLVED_CONFIG = "resolved_config.json"


def _record_config(out: Path, cfg: ExperimentConfig) -> None:
    """``out/resolved_config.json``: the experiment this job runs; one recorded by an earlier run
    must agree on every setting both record (its stages are reused), else a one-line error naming them."""
    p = out / RESOLVED_CONFIG
    now = json.loads(json.dumps(cfg.to_dict()))
    if p.is_file():
        prev = with_recorded_defaults(json.loads(p.read_text()))
        if prev.get("name") != now["name"]:      # another profile: its finished stages refuse the run (_done)
            if not any((out / "stages").glob("*.json")):
                write_json(p, now, indent=1)
            return
        # settings both record (a field added by a later version is not a difference)
        diff = sorted(f"{s}.{k}" for s in set(prev) & set(now) if isinstance(now[s], dict)
                      and isinstance(prev[s], dict) for k in set(prev[s]) & set(now[s]) if prev[s][k] != now[s][k])
        if diff:
            from hapticwam.errors import WorkbenchError
            raise WorkbenchError(f"{p}: the earlier run used another configuration ({', '.join(diff[:6])} "
                                 f"differ); use another --out or delete {out / 'stages'} and {p}")
        return
    write_json(p, now, indent=1)


def _stage_tour(out: Path, cfg) -> dict:
    from hapticwam.sim.tour import write_tour
    return {"plots": [str(p) for p in write_tour(out / "tour", cfg)]}


def _stage_collect(out: Path, cfg) -> dict:
    from hapticwam.data import schema
    from hapticwam.sim.collect import collect, outcome_table
    m = collect(out / "dataset", list(schema.TASKS), cfg.collect.nominal, cfg.collect.failures,
                cfg.collect.seed, cfg.collect.workers, cfg,
                command=["hapticwam", "quickstart", "--profile", cfg.name])
    table = outcome_table(m)
    (out / "dataset" / "outcomes.md").write_text(table + "\n")
    print(table)
    return {"episodes": len(m["episodes"]), "table": str(out / "dataset" / "outcomes.md")}


def _stage_validate(out: Path, cfg) -> dict:
    from hapticwam.data.validate import validate_dataset
    problems = validate_dataset(out / "dataset")
    if problems:
        raise RuntimeError("dataset validation failed:\n" + "\n".join(problems[:20]))
    return {"problems": 0}


def _stage_pretrain(out: Path, cfg) -> dict:
    from hapticwam.train.pretrain import pretrain
    return pretrain(out / "dataset", out / "backbone", config=cfg, resume=True)


def _stage_locator(out: Path, cfg) -> dict:
    """The object locator, for a profile whose model reads one (``ModelConfig.object_locator``)."""
    if not cfg.model.object_locator:
        return {"skipped": f"profile {cfg.name!r} has no object locator"}
    from hapticwam.train.locator import train_locator
    return train_locator(out / "dataset", out / "locator", cfg.locator)


def _stage_teacher(out: Path, cfg) -> dict:
    from hapticwam.train.teacher import train_teacher
    return train_teacher(out / "dataset", out / "backbone", out / "teacher", config=cfg, resume=True,
                         locator_dir=out / "locator" if cfg.model.object_locator else None)


# The deployed WAMs: each frozen WAM with an action readout fitted on the demonstrations
# (hapticwam.models.readout, beyond the paper: README, session 12), in ``OUT/<wam>_ro``
# (``hapticwam.train.readout.deployed_name(wam, 0)``).


def _readout(out: Path, cfg, wam: str) -> dict:
    from hapticwam.train.readout import deployed_name, train_readout
    return train_readout(out / wam, out / "dataset", out / deployed_name(wam, 0), config=cfg)


ROLLOUT_SEEDS = range(3001, 3003)     # DAgger-style rollouts (not evaluation starts), teacher and student


def _rollouts(out: Path, cfg, policy: str, name: str | None = None, seeds=ROLLOUT_SEEDS) -> dict:
    from hapticwam.data import schema
    from hapticwam.policy.rollout import rollout
    res = {}
    for task in schema.TASKS:
        r = rollout(out / policy, task, list(seeds), out / "rollouts" / (name or policy), config=cfg)
        res[task] = r.get("success_rate") if isinstance(r, dict) else r
    return {"success_rate": res}


def _stage_rollouts(out: Path, cfg) -> dict:
    """The teacher's rollouts (the paper's teacher rollouts in the student's data), by the deployed
    teacher (with its readout); written to ``rollouts/teacher``."""
    from hapticwam.train.readout import deployed_name
    return _rollouts(out, cfg, deployed_name("teacher", 0), "teacher")


def _stage_student_draft(out: Path, cfg) -> dict:
    """The earlier student: distilled on the demonstrations and the teacher's rollouts."""
    from hapticwam.train.distill import distill
    return distill(out / "teacher", out / "dataset", out / "student_draft", rollouts=(out / "rollouts" / "teacher",),
                   config=cfg, resume=True)


def _stage_student_rollouts(out: Path, cfg) -> dict:
    """The earlier student's rollouts (the paper's earlier-student rollouts)."""
    return _rollouts(out, cfg, "student_draft")


# the deployed student's data, as the paper's: demonstrations, teacher and earlier-student rollouts
# (failed ones with zero ground-truth action weight, the frozen teacher supervising every state)
STUDENT_ROLLOUTS = ("teacher", "student_draft")


def _student_data(out: Path) -> tuple[Path, ...]:
    return tuple(out / "rollouts" / r for r in STUDENT_ROLLOUTS)


def _stage_student(out: Path, cfg) -> dict:
    from hapticwam.train.distill import distill
    return distill(out / "teacher", out / "dataset", out / "student",
                   rollouts=_student_data(out), config=cfg, resume=True)


def _stage_action_only(out: Path, cfg) -> dict:
    from hapticwam.train.distill import distill
    return distill(out / "teacher", out / "dataset", out / "action_only",
                   rollouts=_student_data(out), config=cfg, resume=True,
                   action_only=True)


# DAgger on the grip (beyond the paper; README, *Session 18*; ``cfg.dagger``): each round rolls the
# WAM's current readout out on new starts and refits the readout of the frozen WAM on the
# demonstrations and every round's rollouts so far, their grip relabelled by the scripted expert's
# force rule, into ``OUT/<wam>_dag<round>``.  The deployed WAM is the last round's.


def deployed(out: Path, cfg, wam: str) -> Path:
    """The directory of the deployed ``wam`` (teacher, student, action_only): its last DAgger
    round's readout, or with ``dagger.rounds = 0`` the demonstration-fitted one."""
    from hapticwam.train.readout import deployed_name
    return out / deployed_name(wam, cfg.dagger.rounds)


def _seed_feature_cache(src: Path, dst: Path) -> None:
    """Copy the feature caches of an earlier readout of the same WAM (``src/state``) into ``dst``:
    the demonstrations' features and earlier rounds' rollouts are the same windows of the same
    frozen WAM (each cache carries its key, so one that does not match is recomputed)."""
    import shutil
    if not (src / "state").is_dir() or (dst / "config.json").is_file():
        return
    (dst / "state").mkdir(parents=True, exist_ok=True)
    for f in sorted((src / "state").glob("features_*.npz")):
        if not (dst / "state" / f.name).exists():
            shutil.copyfile(f, dst / "state" / f.name)


def _dagger(out: Path, cfg, wam: str) -> dict:
    from hapticwam.train.readout import deployed_name, train_readout
    if not cfg.dagger.rounds:
        return {"skipped": f"dagger.rounds is 0 on profile {cfg.name!r}: the deployed {wam} is {deployed_name(wam, 0)}"}
    import dataclasses
    tcfg = dataclasses.replace(cfg.readout, relabel_rollouts=True)
    current, rolls, rounds = out / deployed_name(wam, 0), [], []
    for r in range(cfg.dagger.rounds):
        name = deployed_name(wam, r + 1)
        seeds = cfg.dagger.seeds(r)
        # the rollouts record the experiment as of their round, so a later run with more rounds resumes them
        placed = _rollouts(out, cfg.replace("dagger", rounds=r + 1), current.name, name, seeds)["success_rate"]
        rolls.append(out / "rollouts" / name)
        dst = out / name
        _seed_feature_cache(current, dst)
        rep = train_readout(out / wam, out / "dataset", dst, tcfg, config=cfg, rollouts=rolls)
        rounds.append({"round": r + 1, "policy": current.name, "seeds": f"{seeds.start}-{seeds.stop - 1}",
                       "rollout_success_rate": placed, "readout": str(dst),
                       "rollout_windows": rep.get("rollout_windows"), "val_readout": rep.get("val_readout")})
        current = dst
    return {"deployed": str(current), "rounds": rounds}


def _stage_dp(out: Path, cfg) -> dict:
    from hapticwam.train.dp import train_dp
    return train_dp(out / "dataset", out / "dp", config=cfg, resume=True)


def ladder_rungs(cfg) -> tuple[str, ...]:
    """The learning ladder's own rungs: replay, BC on state and, as rung 2, BC on the image -- through
    the object locator when the profile's WAMs read one (quick), else end to end (ci)."""
    return ("replay", "bc_state", "bc_locator" if cfg.model.object_locator else "bc_image")


def _stage_ladder_rungs(out: Path, cfg) -> dict:
    """The learning ladder's own rungs (:func:`ladder_rungs`), trained on the dataset."""
    from hapticwam.eval.ladder import prepare_rungs
    return prepare_rungs(out / "dataset", out / "ladder", bc_train=cfg.bc, rungs=ladder_rungs(cfg),
                         locator_dir=out / "locator" if cfg.model.object_locator else None, locator_train=cfg.locator,
                         sim=cfg.sim)


def _eval_models(out: Path, cfg) -> dict[str, str]:
    """What the evaluation compares: the deployed WAMs (with their readouts), Diffusion Policy and
    the ladder's rungs."""
    models = {w: deployed(out, cfg, w) for w in ("teacher", "student", "action_only")}
    models.update({"dp": out / "dp", **{r: out / "ladder" / r for r in ladder_rungs(cfg)}})
    return {k: str(v) for k, v in models.items()}


def _stage_evaluate(out: Path, cfg) -> dict:
    from hapticwam.eval.protocol import evaluate
    # the profile's worker count (quick: 2): starts side by side, the same trial files as one process
    return evaluate(_eval_models(out, cfg), out / "eval", config=cfg, workers=cfg.collect.workers)


def _stage_ladder(out: Path, cfg) -> dict:
    """The ladder table (``ladder/report.md``) from the evaluation's trials (none are re-run)."""
    from hapticwam.eval.ladder import run_ladder
    models = {k: v for k, v in _eval_models(out, cfg).items() if k != "action_only"}
    res = run_ladder(None, out / "ladder", models=models, seeds=dict(cfg.eval.seeds),
                     config=cfg, episode_seconds=None, eval_dir=out / "eval")
    return {"report": res["report"], "pooled": {r["model"]: f"{r['placed']}/{r['n']}" for r in res["table"]
                                                if r["task"] == "pooled"}}


def _stage_ablate(out: Path, cfg) -> dict:
    from hapticwam.eval.ablate import ablate
    return ablate(deployed(out, cfg, "student"), out / "ablation", data_dir=out / "dataset", config=cfg,
                  workers=cfg.collect.workers)


def _stage_report(out: Path, cfg) -> dict:
    from hapticwam.eval.report import render_report
    res = render_report(out / "eval")
    return {"report": str(out / "eval" / "report.md"), **{k: str(v) for k, v in res.items() if k == "paths"}}


STAGES = [
    ("tour", _stage_tour),
    ("collect", _stage_collect),
    ("validate", _stage_validate),
    ("pretrain", _stage_pretrain),
    ("locator", _stage_locator),
    ("teacher", _stage_teacher),
    ("teacher_readout", partial(_readout, wam="teacher")),
    ("rollouts", _stage_rollouts),
    ("student_draft", _stage_student_draft),
    ("student_rollouts", _stage_student_rollouts),
    ("student", _stage_student),
    ("student_readout", partial(_readout, wam="student")),
    ("action_only", _stage_action_only),
    ("action_only_readout", partial(_readout, wam="action_only")),
    ("teacher_dagger", partial(_dagger, wam="teacher")),
    ("student_dagger", partial(_dagger, wam="student")),
    ("action_only_dagger", partial(_dagger, wam="action_only")),
    ("dp", _stage_dp),
    ("ladder_rungs", _stage_ladder_rungs),
    ("evaluate", _stage_evaluate),
    ("ladder", _stage_ladder),
    ("ablate", _stage_ablate),
    ("report", _stage_report),
]


# Stages that only step the simulator (or write files) run torch on one thread; the training and
# the replanning stages (rollouts, evaluate, ablate) use torch's default: on 2 idle cores the
# student's replan takes 203 ms with 2 threads against 262 ms with 1 (4 candidates, 4 Euler steps,
# `python -m hapticwam.bench replan`), three student rollouts 16.2-17.1 s against 21.2-22.2 s,
# teacher updates 1.46/s against 0.90/s.  (An earlier measurement that favoured one thread was
# taken with another job on the second core.)
ONE_THREAD_STAGES = ("tour", "collect", "validate", "report")


def stage_threads(name: str, default: int, env: dict | None = None) -> int:
    """Torch intra-op threads for stage ``name``: the user's ``OMP_NUM_THREADS`` when set, else
    1 for :data:`ONE_THREAD_STAGES` and ``default`` for the rest."""
    env = os.environ if env is None else env
    if env.get("OMP_NUM_THREADS", "").strip():
        return default
    return 1 if name in ONE_THREAD_STAGES else default


def quickstart(out_dir="runs/quickstart", profile: str = "quick", stages: list[str] | None = None,
               config: ExperimentConfig | None = None) -> int:
    """Run the main job's stages on ``config`` (default: the profile ``profile``) in ``out_dir``;
    ``out_dir/resolved_config.json`` records the experiment, and a rerun with another is refused."""
    import torch
    os.environ.setdefault("MUJOCO_GL", "egl")
    cfg = config if config is not None else get_profile(profile)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _record_config(out, cfg)
    t_all = time.time()
    timings, threads = {}, {}
    default_threads = torch.get_num_threads()
    for name, fn in STAGES:
        if stages is not None and name not in stages:
            continue
        prev = _done(out, name, cfg.name)
        if prev is not None:
            print(f"[quickstart] {name}: done earlier (delete {out / 'stages' / (name + '.json')} to redo)")
            continue
        threads[name] = stage_threads(name, default_threads)
        print(f"[quickstart] {name} ...", flush=True)
        torch.set_num_threads(threads[name])
        t0 = time.time()
        try:
            summary = fn(out, cfg)
        finally:
            torch.set_num_threads(default_threads)
        summary = {"seconds": time.time() - t0, "torch_threads": threads[name], **(summary or {})}
        timings[name] = summary["seconds"]
        _mark(out, name, summary, cfg.name)
        print(f"[quickstart] {name}: {summary['seconds']:.0f} s", flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_children_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    every = {name: (_done(out, name) or {}).get("seconds") for name, _ in STAGES}
    every = {k: v for k, v in every.items() if v is not None}
    summary = {"profile": cfg.name, "wall_s_this_run": time.time() - t_all, "stage_s": timings,
               "torch_threads": threads, "stage_s_all_runs": every,
               "stage_s_total": sum(every.values()),
               "peak_rss_mb": peak_mb, "peak_rss_children_mb": peak_children_mb}
    write_json(out / "quickstart.json", summary, indent=1)
    print("\nDone. Outputs:")
    for label, rel in (("rig tour plots", "tour"), ("dataset + outcomes.md", "dataset"),
                       ("backbone report", "backbone/report.json"), ("teacher report", "teacher/report.json"),
                       ("teacher readout", f"{deployed(out, cfg, 'teacher').name}/readout.json"),
                       ("student report", "student/report.json"),
                       ("student readout", f"{deployed(out, cfg, 'student').name}/readout.json"),
                       ("DP report", "dp/report.json"),
                       ("evaluation report", "eval/report.md"), ("evaluation plots", "eval"),
                       ("learning ladder", "ladder/report.md"),
                       ("ablation report", "ablation/report.md"), ("timings and memory", "quickstart.json")):
        p = out / rel
        if p.exists():
            print(f"  {label:<22} {p}")
    return 0
