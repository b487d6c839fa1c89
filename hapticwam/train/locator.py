"""Train the object locator (:mod:`hapticwam.models.locator`) on a dataset's scene images.

    report = train_locator("runs/dataset", "runs/locator", LocatorTrainConfig(steps=3000))
    hapticwam train-locator --data runs/dataset --out runs/locator --profile standard

Samples: the scene image (the latest frame strictly before each 10 Hz action tick, exactly what a
policy reads) of every successful nominal episode, labelled with the simulator's object position
at that tick (:func:`hapticwam.data.ticks.tick_samples`); labels are used in training only.
Images are shifted by up to ``crop`` pixels (edge padding) as augmentation.  With
``LocatorTrainConfig.yaw`` the locator learns the object's yaw too (``(cos 2 yaw, sin 2 yaw)``, the
same loss).  Validation: the dataset's ``val`` episodes, the position error in mm (mean, median,
90th percentile), over all ticks and over the ticks before the grasp (the object at rest); with
yaw, the yaw error in degrees (modulo a half turn) of the frames with the object at rest.  The checkpoint (``kind``
``locator``) holds the weights with the label statistics as buffers, the configs and the data
fingerprint; a finished run with the same configs and data is reused, another one refused.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from hapticwam.configs import LocatorTrainConfig
from hapticwam.data import schema
from hapticwam.data.tasks import checkpoint_tasks, model_tasks, task_index
from hapticwam.fileio import write_json
from hapticwam.models.locator import LocatorConfig, ObjectLocator, half_turn_deg, quat_yaw, yaw_of, yaw_target
from hapticwam.train.bc import _augment, data_fingerprint, load_samples
from hapticwam.checkpoint import (CheckpointError, load_checkpoint, read_checkpoint_config,
                                        save_checkpoint)
from hapticwam.train.schedule import head_schedule

KIND = "locator"
START_SEED_BASE = 300_000               # start frames' seeds: never a demonstration's or evaluation's


def _task_ids(tasks, names) -> np.ndarray:
    """Task names -> positions in the locator's ``names`` (its one-hot)."""
    return np.asarray([task_index(names, t, "locator") for t in tasks], np.int64)


FRAME_KEYS = ("rgb", "task", "object_pos", "object_quat", "robot_state", "contact_state", "t")


def _rendered_frames(n_per_task: int, sim, progress: bool, what: str, frame) -> dict[str, np.ndarray]:
    """``frame(env, task_index, i) -> obs`` for ``n_per_task`` frames of every task, stacked."""
    from hapticwam.configs import get_profile
    from hapticwam.sim.env import make_env
    parts = {k: [] for k in FRAME_KEYS}
    for ti, task in enumerate(schema.TASKS):
        env = make_env(task, sim or get_profile("quick").sim)
        env.privileged_obs = True
        try:
            for i in tqdm(range(n_per_task), desc=f"{what} frames {task}", disable=not progress):
                obs = frame(env, ti, i)
                for k in FRAME_KEYS:
                    parts[k].append(np.asarray(obs[k]))
        finally:
            env.close()
    out = {k: np.stack(v) for k, v in parts.items()}
    out["t"] = np.zeros(len(out["t"]))            # each frame its own episode start
    return out


def start_frames(n_per_task: int, sim=None, progress: bool = False) -> dict[str, np.ndarray]:
    """Rendered first frames of ``n_per_task`` fresh starts per task: ``{"rgb", "task", "object_pos",
    "robot_state", "contact_state", "t"}`` like :func:`hapticwam.train.bc.load_samples`."""
    return _rendered_frames(n_per_task, sim, progress, "start",
                            lambda env, ti, i: env.reset(seed=START_SEED_BASE + 10_000 * ti + i)[0])


NEAR_SEED_BASE = 400_000                 # near frames' seeds (never a demonstration's or evaluation's)
NEAR_XY_M = 0.06                         # the TCP within this of the start range's centre in x and y
NEAR_Z_M = (0.03, 0.15)                  # and at this height (the pads' tips 18 mm below it)


def near_frames(n_per_task: int, sim=None, progress: bool = False, seed: int = 0) -> dict[str, np.ndarray]:
    """Rendered frames of ``n_per_task`` fresh starts per task with the arm posed near the object
    (:meth:`hapticwam.sim.env.HapticEnv.pose_arm`): TCP uniform within ``NEAR_XY_M`` of the start
    range's centre in x and y (the objects start within 3 cm of it) and ``NEAR_Z_M`` high, yaw
    within ±0.5 rad, aperture 30–85 mm, all drawn independently of where the object is, so the
    arm's pose carries no information about the label.  Keys as :func:`start_frames`."""
    from hapticwam.sim.scene import START_CENTER
    rng = np.random.default_rng([seed, 4049])

    def frame(env, ti, i):
        env.reset(seed=NEAR_SEED_BASE + 10_000 * ti + i)
        xy = np.asarray(START_CENTER[:2], np.float64) + rng.uniform(-NEAR_XY_M, NEAR_XY_M, 2)
        pos = np.array([xy[0], xy[1], rng.uniform(*NEAR_Z_M)])
        return env.pose_arm(pos, rng.uniform(-0.5, 0.5), rng.uniform(0.030, 0.085))

    return _rendered_frames(n_per_task, sim, progress, "near", frame)


def at_rest(samples: dict, tol_m: float = 0.005) -> np.ndarray:
    """``(N,)`` bool: no pad in contact yet and the object within ``tol_m`` of its position at the
    episode's first tick (episodes are told apart by ``t`` restarting)."""
    t = np.asarray(samples["t"], np.float64)
    first = np.flatnonzero(np.r_[True, np.diff(t) < 0])
    idx = np.repeat(first, np.diff(np.r_[first, len(t)]))
    pos = np.asarray(samples["object_pos"], np.float64)
    fz = np.nan_to_num(np.asarray(samples["contact_state"], np.float64))[:, :, schema.CONTACT_STATE.index("fz")]
    touched = np.zeros(len(t), bool)                 # per episode: once touched, no longer at rest
    for a, b in zip(first, np.r_[first[1:], len(t)]):
        touched[a:b] = np.maximum.accumulate(np.abs(fz[a:b]).max(1) > 0.05)
    return (~touched) & (np.linalg.norm(pos - pos[idx], axis=1) < tol_m)


@torch.no_grad()
def validate_locator(loc: ObjectLocator, va: dict, batch: int = 512) -> dict:
    """Position errors (mm) of ``loc`` on samples ``va`` (keys rgb, task, object_pos, contact_state)."""
    tid = torch.as_tensor(_task_ids(va["task"], loc.tasks))
    img = torch.as_tensor(va["rgb"])
    with_yaw = bool(getattr(getattr(loc, "cfg", None), "yaw", False))
    if with_yaw:                          # one pass: the standardised position, then the yaw outputs
        raw = np.concatenate([loc.outputs(img[i:i + batch], tid[i:i + batch]).numpy()
                              for i in range(0, len(img), batch)])
        pred = raw[:, :3] * loc.pos_std.numpy() + loc.pos_mean.numpy()
    else:
        pred = np.concatenate([loc(img[i:i + batch], tid[i:i + batch]).numpy() for i in range(0, len(img), batch)])
    err = 1e3 * np.linalg.norm(pred - va["object_pos"], axis=1)
    # "before the grasp": no pad in contact yet (tactile normal force of both pads ~0)
    fz = np.nan_to_num(np.asarray(va["contact_state"], np.float64))[:, :, schema.CONTACT_STATE.index("fz")]
    no_contact = np.abs(fz).max(1) < 0.05
    out = {"val_samples": int(len(err)), "val_err_mm_mean": float(err.mean()),
           "val_err_mm_median": float(np.median(err)), "val_err_mm_p90": float(np.percentile(err, 90))}
    if no_contact.any():
        out.update({"val_err_mm_before_grasp_mean": float(err[no_contact].mean()),
                    "val_err_mm_before_grasp_p90": float(np.percentile(err[no_contact], 90))})
    if with_yaw and "object_quat" in va and "t" in va:
        rest = at_rest(va)
        truth = quat_yaw(va["object_quat"])
        yerr = half_turn_deg(yaw_of(raw[:, 3:]) - truth)[rest]
        zero = half_turn_deg(truth)[rest]
        if len(yerr):
            out.update({"val_yaw_err_deg_mean": float(yerr.mean()), "val_yaw_err_deg_p90": float(np.percentile(yerr, 90)),
                        "val_yaw_err_deg_zero_yaw": float(zero.mean())})   # against answering no turn
        for task in sorted(set(va["task"][rest])):
            sel = va["task"][rest] == task
            out[f"val_yaw_err_deg_{task}"] = float(yerr[sel].mean())
    spread = va["object_pos"] - va["object_pos"].mean(0)
    out["val_label_spread_mm"] = float(1e3 * np.linalg.norm(spread, axis=1).mean())
    # from afar (TCP > 10 cm from the object, object at rest): against the mean start position,
    # which a locator that only follows the gripper cannot beat
    if "robot_state" in va and "t" in va:
        rest = at_rest(va)
        far = rest & (np.linalg.norm(np.asarray(va["robot_state"])[:, :3] - va["object_pos"], axis=1) > 0.10)
        if far.any():
            base = 1e3 * np.linalg.norm(va["object_pos"][far] - va["object_pos"][rest].mean(0), axis=1)
            out.update({"val_err_mm_far": float(err[far].mean()), "val_err_mm_far_mean_position": float(base.mean()),
                        "val_far_samples": int(far.sum())})
    return out


def train_locator(data_dir, out_dir, tcfg: LocatorTrainConfig | None = None, mcfg: LocatorConfig | None = None,
                  progress: bool = True) -> dict:
    """Train the locator; returns its report (also ``out_dir/report.json``)."""
    tcfg = tcfg or LocatorTrainConfig()
    mcfg = mcfg or LocatorConfig(yaw=tcfg.yaw)
    if mcfg.yaw != tcfg.yaw:
        raise ValueError(f"train_locator: LocatorConfig.yaw={mcfg.yaw} but LocatorTrainConfig.yaw={tcfg.yaw}")
    out_dir = Path(out_dir)
    run = {"train": dataclasses.asdict(tcfg), "model": mcfg.to_dict(), "data": str(data_dir),
           "data_fingerprint": data_fingerprint(data_dir), "tasks": list(model_tasks())}
    if (out_dir / "config.json").is_file():
        doc = read_checkpoint_config(out_dir, KIND)
        same = {k: doc["config"].get(k) for k in ("train", "model", "data_fingerprint")}
        if same == {k: json.loads(json.dumps(run[k])) for k in same}:
            return json.loads((out_dir / "report.json").read_text())
        raise CheckpointError(f"{out_dir}: holds a locator run with another config or dataset; "
                              f"use another --out or delete it")
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)
    t0 = time.perf_counter()
    tr = load_samples(data_dir, "train", True, tcfg.max_episodes)
    keys = FRAME_KEYS
    rendered = []
    if tcfg.start_frames:
        rendered.append(start_frames(tcfg.start_frames, progress=progress))
    if tcfg.near_frames:
        rendered.append(near_frames(tcfg.near_frames, progress=progress, seed=tcfg.seed))
    if rendered:
        parts = ([tr] if tcfg.dataset_frames else []) + rendered
        tr = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    elif not tcfg.dataset_frames:
        raise ValueError("LocatorTrainConfig: dataset_frames=False needs start_frames > 0 or near_frames > 0")
    try:
        va = load_samples(data_dir, "val", True, tcfg.max_episodes)
    except ValueError:
        va = None
    if tcfg.at_rest_only:
        keep = at_rest(tr)
        tr = {k: v[keep] for k, v in tr.items()}
    y = np.asarray(tr["object_pos"], np.float32)
    if not len(y):
        raise ValueError(f"{Path(data_dir) / 'manifest.json'}: no training frames with the object at rest")
    if not np.isfinite(y).all():
        raise ValueError(f"{Path(data_dir) / 'manifest.json'}: some training episodes lack object poses")
    loc = ObjectLocator(mcfg, run["tasks"])
    loc.pos_mean.copy_(torch.as_tensor(y.mean(0)))
    loc.pos_std.copy_(torch.as_tensor(np.maximum(y.std(0), 1e-3)))
    Y = (torch.as_tensor(y) - loc.pos_mean) / loc.pos_std
    if mcfg.yaw:
        q = np.asarray(tr["object_quat"], np.float32)
        if not np.isfinite(q).all():
            raise ValueError(f"{Path(data_dir) / 'manifest.json'}: some training frames lack object orientations")
        Y = torch.cat([Y, torch.as_tensor(yaw_target(q))], 1)
    img = torch.as_tensor(tr["rgb"])                                           # (N, H, W, 3) uint8
    tid = torch.as_tensor(_task_ids(tr["task"], loc.tasks))
    opt = torch.optim.AdamW(loc.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = head_schedule(opt, tcfg.steps)
    losses = []
    bar = tqdm(range(tcfg.steps), desc="train locator", disable=not progress)
    loc.train()
    for step in bar:
        idx = torch.as_tensor(rng.integers(0, len(Y), tcfg.batch_size))
        im = _augment(img[idx], tcfg.crop, rng)                                # (B, 3, H, W) float
        loss = torch.nn.functional.smooth_l1_loss(loc.outputs(im, tid[idx]), Y[idx], beta=0.1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loc.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    loc.eval()
    report = {"kind": KIND, "steps": tcfg.steps, "train_samples": int(len(Y)),
              "train_loss_first": float(np.mean(losses[:50])), "train_loss_last": float(np.mean(losses[-50:])),
              "seconds": round(time.perf_counter() - t0, 1)}
    if va is not None:
        report.update(validate_locator(loc, va))
    save_checkpoint(out_dir, loc, KIND, run, {}, extra={"report": report})
    write_json(out_dir / "report.json", report, indent=1)
    return report


def load_locator(ckpt_dir) -> ObjectLocator:
    """A ``locator`` checkpoint directory -> the frozen :class:`ObjectLocator` (eval mode)."""
    state, config, _, _ = load_checkpoint(ckpt_dir, expected_kind=KIND)
    loc = ObjectLocator(LocatorConfig(**config["model"]), checkpoint_tasks(config))
    loc.load_state_dict(state, strict=True)
    return loc.eval().requires_grad_(False)
