"""One closed-loop trial (paper, Evaluation Protocol): the evaluated arm, its run, its files.

Every model runs through :func:`hapticwam.sim.collect.record_episode` with ``source="eval"``: the
same rig, safety guard (tactile force cutoff), gripper timing and episode cap; only the model's
own policy config differs.  Per trial, in ``out_dir/trials/`` (``<stem> = <model>__<condition>__<task>__<seed>``):

    <stem>.npz            the recorded episode (hapticwam.data.episode.save_episode; the viewer
                          replays it), meta extended with "policy" and "eval"
    <stem>.records.json   {"trial", "policy", "outcome", "n_replans", "replan_ms", "diagnostics",
                           "records": [ReplanRecord.to_dict()]}
                          (Diffusion Policy: no replan records, only its replan latencies)
    <stem>.json           the trial summary (the trials.csv row plus provenance); written last, so
                          a trial counts as finished only when all three files exist
"""
from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from hapticwam.configs import PolicyConfig
from hapticwam.data import schema
from hapticwam.fileio import write_json, write_text

CONDITIONS = ("intact", "zero_contact", "zero_acc")
HAPTICWAM_KINDS = ("teacher", "student")
TRIALS_DIR = "trials"
TRIALS_CSV = "trials.csv"
TRIAL_COLUMNS = ("model", "condition", "task", "seed", "order", "outcome_level", "success", "pinch_peak_n",
                 "grasp_label", "cracked", "touched", "replan_ms_median", "replans", "duration", "kind", "wall_s",
                 "sim_unstable", "phase", "input_flags", "expert_dist_mm", "grasp_err_mm", "protective_stop")


# --- small helpers ----------------------------------------------------------------------------

def trial_stem(model: str, condition: str, task: str, seed: int) -> str:
    return f"{model}__{condition}__{task}__{int(seed)}"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def write_json_atomic(path: Path, obj) -> None:
    write_json(path, _jsonable(obj), indent=1, allow_nan=False)


def checkpoint_kind(ckpt_dir) -> str:
    """The ``kind`` of a checkpoint directory (reads only its config.json)."""
    from hapticwam.checkpoint import read_checkpoint_config
    return read_checkpoint_config(ckpt_dir)["kind"]


def _median(xs) -> float:
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return float(np.median(xs)) if xs else float("nan")


# --- policies ---------------------------------------------------------------------------------

class EvalPolicy:
    """One evaluated arm: a policy of :mod:`hapticwam.policy.base`'s interface plus its name and
    condition; the harness never branches on the policy's kind."""

    def __init__(self, name: str, condition: str, ckpt: str, kind: str, policy, describe: dict):
        self.name, self.condition, self.ckpt, self.kind = name, condition, ckpt, kind
        self.policy, self.describe = policy, describe

    def reset(self, seed: int) -> None:
        """Reset for start ``seed``; a HapticWAM policy seeds its sampling noise from its config
        seed and the start (``PolicyConfig.seed * 1_000_003 + seed``), every other one gets the start;
        so the arms of one start share their noise draws where their samplers agree in shape."""
        cfg_seed = getattr(getattr(self.policy, "cfg", None), "seed", None)
        self.policy.reset(seed=int(seed) if cfg_seed is None else cfg_seed * 1_000_003 + int(seed))

    def act(self, obs) -> np.ndarray:
        return np.asarray(self.policy.select_action(obs), np.float32)

    def image_keys(self) -> tuple[str, ...]:
        fn = getattr(self.policy, "image_keys", None)      # a policy without it reads both, always
        return ("rgb", "gel") if fn is None else tuple(fn())

    def records(self) -> list[dict]:
        return self.policy.record_dicts()

    def replan_ms(self) -> list[float]:
        return [float(x) for x in self.policy.replan_ms]

    @property
    def needs_privileged(self) -> bool:
        return bool(getattr(self.policy, "needs_privileged", False))

    def monitor_summary(self) -> dict:
        return self.policy.monitor.summary()


def load_eval_policies(name: str, ckpt_dir, conditions: Sequence[str], policy: PolicyConfig,
                       device: str = "cpu") -> dict[str, EvalPolicy]:
    """``{condition: EvalPolicy}`` for one checkpoint, whatever its kind
    (:func:`hapticwam.policy.base.load_any_policy`).

    A teacher / student is loaded once and shared by the conditions (each a
    :class:`~hapticwam.policy.replan.HapticWAMPolicy` running ``policy``, the experiment's policy
    section, with the condition's ``zero_contact`` / ``zero_acc``); every other kind (``dp``, the
    ladder's ``bc_state`` / ``bc_image`` / ``replay``) has no contact package and gets only ``"intact"``.
    """
    kind = checkpoint_kind(ckpt_dir)
    ckpt = str(ckpt_dir)
    if kind not in HAPTICWAM_KINDS:
        from hapticwam.policy.base import LOADERS, load_any_policy
        if kind not in LOADERS:
            from hapticwam.checkpoint import CheckpointError
            raise CheckpointError(f"{ckpt_dir}: a {kind!r} checkpoint cannot be evaluated; expected one of "
                                  f"{tuple(LOADERS)}")
        if "intact" not in conditions:
            return {}
        pol = load_any_policy(ckpt_dir)
        return {"intact": EvalPolicy(name, "intact", ckpt, kind, pol, pol.describe())}
    from hapticwam.models.wam import load_wam
    from hapticwam.policy.replan import HapticWAMPolicy
    model = load_wam(ckpt_dir, expected_kind=kind).to(device)
    out = {}
    for c in conditions:
        pcfg = policy.replace(zero_contact=c == "zero_contact", zero_acc=c == "zero_acc")
        pol = HapticWAMPolicy(model, pcfg, ckpt=ckpt)
        out[c] = EvalPolicy(name, c, ckpt, kind, pol, pol.describe())
    return out


# --- trials -----------------------------------------------------------------------------------

def _row(summary: dict) -> dict:
    return {k: summary.get(k) for k in TRIAL_COLUMNS}


def read_summaries(out_dir) -> list[dict]:
    """Every finished trial summary in ``out_dir/trials`` (sorted by model, condition, task, seed)."""
    d = Path(out_dir) / TRIALS_DIR
    rows = []
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        if p.name.endswith(".records.json") or p.name.startswith("."):
            continue
        stem = p.name[:-len(".json")]
        if not ((d / f"{stem}.npz").is_file() and (d / f"{stem}.records.json").is_file()):
            continue
        rows.append(json.loads(p.read_text()))
    task_rank = {t: i for i, t in enumerate(schema.TASKS)}
    cond_rank = {c: i for i, c in enumerate(CONDITIONS)}
    rows.sort(key=lambda r: (r["model"], cond_rank.get(r["condition"], 99), r["condition"],
                             task_rank.get(r["task"], 99), int(r["seed"])))
    return rows


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(round(v, 6))
    return v


def write_trials_csv(out_dir) -> Path:
    """Rewrite ``out_dir/trials.csv`` atomically from the trial summaries; returns its path."""
    rows = read_summaries(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(TRIAL_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_value(v) for k, v in _row(r).items()})
    path = Path(out_dir) / TRIALS_CSV
    write_text(path, buf.getvalue())
    return path


def trial_finished(out_dir, stem: str) -> bool:
    d = Path(out_dir) / TRIALS_DIR
    return all((d / f"{stem}{ext}").is_file() for ext in (".npz", ".records.json", ".json"))


def run_trial(env, arm: EvalPolicy, task: str, seed: int, order: int, out_dir, experts=None,
              video: bool = False) -> dict:
    """Run one start with one arm on ``env`` (a ``record=True`` rig of ``task``); write its files.

    Diagnostics (:mod:`hapticwam.eval.diagnostics`): the phase reached, the policy's input monitor
    (inputs beyond 5 sigma of training) and, with ``experts`` (the scripted expert's trace per
    start), the TCP's distance from the expert's path.  ``video``: record the scene camera at
    15 Hz and the gel images at 8 Hz; without it images are drawn only for the observations the
    policy reads them from (its ``image_keys``: the same images, one render per replan) and the
    episode file has no scene video."""
    from hapticwam.data.episode import EpisodeError, save_episode, validate_episode
    from hapticwam.sim.collect import record_episode
    stem = trial_stem(arm.name, arm.condition, task, seed)
    d = Path(out_dir) / TRIALS_DIR
    t0 = time.perf_counter()
    arm.reset(seed)
    env.privileged_obs = arm.needs_privileged
    try:
        arrays, meta = record_episode(env, seed, kind="nominal", source="eval", policy_fn=arm.act,
                                      image_fn=None if video else arm.image_keys)
    finally:
        env.privileged_obs = False
    wall = time.perf_counter() - t0
    from hapticwam.eval.diagnostics import expert_path_distance, grasp_attempt, phase_reached
    diag = {"phase": phase_reached(arrays, meta["outcome"]), "inputs": arm.monitor_summary(),
            "grasp": grasp_attempt(arrays)}
    if experts is not None:
        diag["expert_path"] = expert_path_distance(arrays, experts.get(task, seed))
    meta["policy"] = arm.describe
    meta["eval"] = {"model": arm.name, "condition": arm.condition, "order": int(order), "trial": stem}
    # shared starts are never replaced: a start whose simulation diverged (MuJoCo's instability
    # warning; collection would swap such a start) stays a trial of the arm, scored as the rig left
    # it and flagged sim_unstable; its episode file is kept even if it breaks the physical bounds
    # (episode_error says which)
    try:
        validate_episode(arrays, meta, source=str(d / f"{stem}.npz"))
        episode_error = None
    except EpisodeError as e:
        episode_error = str(e)
    save_episode(d / f"{stem}.npz", arrays, meta)
    records = arm.records()
    ms = arm.replan_ms()
    n_replans = len(ms)
    write_json_atomic(d / f"{stem}.records.json",
                      {"trial": stem, "policy": arm.describe, "outcome": meta["outcome"], "n_replans": n_replans,
                       "replan_ms": ms, "diagnostics": diag, "records": records})
    o = meta["outcome"]
    summary = {"model": arm.name, "condition": arm.condition, "task": task, "seed": int(seed), "order": int(order),
               "outcome_level": int(o["level"]), "success": bool(o["success"]),
               "pinch_peak_n": float(o["pinch_peak_n"]), "grasp_label": o["grasp_label"],
               "cracked": bool(o["cracked"]), "touched": bool(o.get("touched", False)),
               "replan_ms_median": _median(ms), "replans": n_replans, "duration": float(meta["duration"]),
               "kind": arm.kind, "wall_s": round(wall, 3), "sim_unstable": bool(meta.get("sim_unstable", False)),
               "phase": diag["phase"]["phase"], "input_flags": diag["inputs"]["n_flags"],
               "expert_dist_mm": diag.get("expert_path", {}).get("mean_mm"),
               "grasp_err_mm": (diag["grasp"] or {}).get("err_xy_mm"), "grasp": diag["grasp"],
               "protective_stop": bool(o.get("protective_stop", False)),
               "episode_error": episode_error, "ckpt": arm.ckpt,
               "episode_seconds": float(env.cfg.episode_seconds), "physics": env.cfg.physics,
               "outcome": o, "policy": arm.describe}
    write_json_atomic(d / f"{stem}.json", summary)
    return summary

