"""Demonstration collection: the scripted expert on the rig, written as a dataset.

:func:`collect` plans the episodes (:func:`plan_episodes`), runs them on spawned worker processes
and writes them through :class:`hapticwam.data.manifest.DatasetWriter`: resumable, and the same
manifest for any number of workers.  :func:`record_episode` records one episode of any source.
"""
from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from hapticwam.configs import ExperimentConfig, SimConfig
from hapticwam.data import schema
from hapticwam.data.manifest import DatasetWriter, write_episode

# nominal demonstration i of a run with base seed S starts from seed 1000 + S + i, deliberate failure
# j from 5000 + S + j: never the evaluation starts 101-120
NOMINAL_SEED0 = 1000
FAILURE_SEED0 = 5000
REPLACE_SEED_STEP = 20000   # a start whose simulation diverges is replaced by seed + k * this
MAX_REPLACEMENTS = 3


@dataclass(frozen=True)
class EpisodeJob:
    name: str
    task: str
    seed: int
    kind: str
    failure_mode: str | None


def plan_episodes(tasks, nominal: int, failures: int, seed: int = 0) -> list[EpisodeJob]:
    """The episodes of a collection: per task ``nominal`` demonstrations and ``failures`` failures."""
    jobs = []
    for task in tasks:
        if task not in schema.TASKS:
            raise ValueError(f"--task: unknown task {task!r}; expected one of {schema.TASKS} or 'all'")
        for i in range(nominal):
            s = NOMINAL_SEED0 + seed + i
            jobs.append(EpisodeJob(f"{task}_nominal_{s:05d}", task, s, "nominal", None))
        for j in range(failures):
            s = FAILURE_SEED0 + seed + j
            fm = schema.FAILURE_MODES[j % 2]                     # alternating over- and under-grasp
            jobs.append(EpisodeJob(f"{task}_failure_{s:05d}", task, s, "failure", fm))
    return jobs


def record_episode(env, seed: int, kind: str = "nominal", failure_mode: str | None = None,
                   source: str = "expert", policy_fn=None, image_fn=None,
                   fixed_squeeze_m: float | None = None) -> tuple[dict, dict]:
    """Run one episode on a ``record=True`` env; returns (arrays, meta) in the dataset format.

    With ``policy_fn`` (obs -> action row or None to stop) a learned policy drives the rig
    instead of the scripted expert (rollouts, DAgger-style aggregation).  ``image_fn`` (the
    policy's ``image_keys``): images are drawn only for the observations it asks them for
    (:attr:`HapticEnv.image_demand`); the recording then has no scene video and blank gel images.

    Named outcomes in the meta (the same for expert, rollout and evaluation episodes):
    ``sim_unstable`` (always; when true ``sim_unstable_time`` says when the physics diverged: the
    env stopped there, at the last finite state) and, only when the protective stop fired,
    ``outcome["protective_stop"] = True`` with ``outcome["stop_time"]`` (s) and
    ``outcome["stop_reason"]`` (e.g. ``"force 212.3 N > 150 N"``); an episode where neither happened
    carries none of the optional keys, so its meta is what it was before the stop existed.

    ``fixed_squeeze_m`` (the scripted expert only): it closes to the object's visible width minus this
    squeeze instead of on force (:class:`~hapticwam.sim.expert.ScriptedExpert`; ``CollectConfig.fixed_squeeze_mm``),
    recorded in the meta's ``expert`` entry.
    """
    from hapticwam.sim.expert import run_expert_episode
    extra = {}
    if policy_fn is None:
        outcome, _, expert = run_expert_episode(env, seed, kind, failure_mode, fixed_squeeze=fixed_squeeze_m)
        extra["expert"] = {"force_target_n": float(expert.f_target), "open_aperture_m": expert.open_aperture}
        if fixed_squeeze_m is not None:
            extra["expert"]["fixed_squeeze_m"] = float(fixed_squeeze_m)
    else:
        env.image_demand = image_fn
        try:
            obs, _ = env.reset(seed=seed)
            while env.time < env.cfg.episode_seconds - 1e-9:
                a = policy_fn(obs)
                if a is None:
                    break
                obs, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    break
        finally:
            env.image_demand = None
        outcome = env.outcome()
    arrays = env.episode_arrays()
    te = np.asarray(env.tracking_errors)
    meta = {
        "schema_version": schema.SCHEMA_VERSION,
        "task": env.task,
        "seed": int(seed),
        "kind": kind,
        "failure_mode": failure_mode,
        "text": schema.TASK_TEXT[env.task],
        "rates": dict(schema.RATES),
        "tactile_grid": [int(x) for x in env.cfg.tactile_grid],
        "rgb_size": [int(x) for x in env.cfg.rgb_size],
        "duration": float(env.time),
        "outcome": {**{k: (bool(v) if isinstance(v, (bool, np.bool_)) else v)
                       for k, v in outcome.to_dict().items()}, **env.safety_outcome()},
        "hidden": env.hidden.to_dict(),
        "streams_present": sorted({k.split("/")[0] for k in arrays}),
        "source": source,
        "tracking_error_mm": {"mean": float(te.mean() * 1000), "max": float(te.max() * 1000)},
        "sim_unstable": bool(env.unstable),
        **({"sim_unstable_time": float(env.unstable_time)} if env.unstable_time is not None else {}),
        **extra,
    }
    return arrays, meta


_ENVS: dict = {}


def _run_job(args) -> dict:
    out_dir, job, sim_cfg, squeeze_mm = args
    # CollectConfig.fixed_squeeze_mm: the nominal demonstrations of that task grip at a fixed aperture
    squeeze_m = 1e-3 * float(squeeze_mm[job.task]) if job.kind == "nominal" and job.task in squeeze_mm else None
    from hapticwam.sim.env import make_env
    env = _ENVS.get(job.task)
    if env is None:
        env = _ENVS[job.task] = make_env(job.task, SimConfig(**sim_cfg), record=True)
    # a start whose simulation diverges (rare: contact blow-ups) or where the protective stop fired
    # is no demonstration: it is replaced, deterministically, by seed + k * REPLACE_SEED_STEP (the
    # meta records replaces_seed); each worker keeps one environment per task and writes its
    # episode file atomically
    for k in range(MAX_REPLACEMENTS + 1):
        seed = job.seed + k * REPLACE_SEED_STEP
        arrays, meta = record_episode(env, seed, job.kind, job.failure_mode, fixed_squeeze_m=squeeze_m)
        if not (meta["sim_unstable"] or meta["outcome"].get("protective_stop")):
            break
    else:
        raise RuntimeError(f"collect: episode {job.name}: the simulation diverged or the protective stop fired "
                           f"on {MAX_REPLACEMENTS + 1} starts")
    if k:
        meta["replaces_seed"] = job.seed
    return write_episode(out_dir, job.name, arrays, meta)


def collect(out_dir, tasks, nominal: int, failures: int, seed: int = 0, workers: int = 1,
            cfg: ExperimentConfig | None = None, command=("hapticwam", "collect"),
            progress: bool = True) -> dict:
    """Collect (or resume) a dataset in ``out_dir``; returns the final manifest.

    Episodes already in the manifest (with their files) are skipped, never rewritten; Ctrl-C
    cancels the queued episodes and registers every finished one.  The parent writes the manifest
    in a fixed order (:func:`hapticwam.data.manifest.entry_order`), so ``workers`` changes nothing."""
    from hapticwam.configs import get_profile
    cfg = cfg or get_profile("quick")
    sim_cfg = asdict(cfg.sim)
    squeeze_mm = dict(cfg.collect.fixed_squeeze_mm)
    writer = DatasetWriter(out_dir, cfg.to_dict(), command, profile=cfg.name)
    jobs = [j for j in plan_episodes(tasks, nominal, failures, seed) if not writer.has(j.name)]
    bar = tqdm(total=len(jobs), desc=f"collect -> {Path(out_dir).name}", unit="ep", disable=not progress)
    if workers <= 1:
        for job in jobs:
            writer.register(_run_job((str(out_dir), job, sim_cfg, squeeze_mm)))
            bar.update(1)
    else:
        pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
        futs = [pool.submit(_run_job, (str(out_dir), job, sim_cfg, squeeze_mm)) for job in jobs]
        try:
            for f in as_completed(futs):
                writer.register(f.result())
                bar.update(1)
        except BaseException:
            # Ctrl-C (or a failed episode): queued episodes never start; those already running
            # finish (or die with their own SIGINT, their temporary file removed) and every one that
            # finished is registered, so the directory holds only complete, registered episodes
            pool.shutdown(wait=True, cancel_futures=True)
            _register_finished(writer, futs)
            bar.close()
            raise
        pool.shutdown(wait=True)
    bar.close()
    return writer.finalize(cfg.collect.val_fraction)


def _register_finished(writer: DatasetWriter, futs) -> None:
    for f in futs:
        if f.done() and not f.cancelled() and f.exception() is None:
            entry = f.result()
            if not writer.has(entry["name"], entry["checksum"]):
                writer.register(entry)


def outcome_table(manifest: dict) -> str:
    """Per task and kind: episodes and outcome counts (Markdown)."""
    rows = {}
    for e in manifest["episodes"]:
        key = (e["task"], e["kind"] if e["kind"] == "nominal" else e["failure_mode"])
        r = rows.setdefault(key, {"n": 0, "placed": 0, "labels": {}})
        r["n"] += 1
        r["placed"] += int(bool(e["outcome"]["success"]))
        lab = e["outcome"]["grasp_label"]
        r["labels"][lab] = r["labels"].get(lab, 0) + 1
    lines = ["| task | kind | episodes | placed | grasp labels |", "|---|---|---|---|---|"]
    for (task, kind), r in sorted(rows.items()):
        lines.append(f"| {task} | {kind} | {r['n']} | {r['placed']} | {json.dumps(r['labels'])} |")
    return "\n".join(lines)
