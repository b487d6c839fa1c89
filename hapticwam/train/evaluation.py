"""Offline validation of a world-action model (teacher or student) on held-out windows.

:func:`evaluate_teacher` answers "does learning work?" with numbers and baselines:

* every loss term of ``model.forward`` on validation windows (fixed noise per batch, so two
  evaluations of the same weights agree exactly);
* event readout: accuracy and macro-F1 of ψ_e's argmax on a sampled package (``n_steps`` Euler
  steps, the profile's ``TrainConfig.offline_flow_steps``; one candidate) against the true events
  ``c_event`` of windows with tactile data, and the same two numbers for the majority-class
  baseline (the most frequent event among the evaluated labels, so the baseline is as strong as it can be);
* action error in physical units: MSE of the sampled chunk and of the one-step x̂0 estimate
  (one Euler step from τ = 1, the network's conditional-mean prediction) against the
  ground-truth chunk, over windows with ``action_weight > 0``, against the repeat-last-action
  baseline (the last row of ``prev_chunk`` repeated 16 times); also per part RMSE
  (position mm, rotation deg, gripper mm).

Windows are the first ``n_batches * batch_size`` of an even spread over the sampler (indices
``linspace(0, len - 1)``), so every validation episode is visited and the set is fixed.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from hapticwam.configs import TrainConfig
from hapticwam.data import schema
from hapticwam.data.windows import collate

EVENT_KEYS = ("event_accuracy", "event_macro_f1", "event_majority_accuracy", "event_majority_macro_f1")


def evaluation_indices(n_windows: int, n: int) -> np.ndarray:
    """``min(n, n_windows)`` window indices spread evenly over ``[0, n_windows)``, sorted."""
    if n_windows < 1:
        raise ValueError("evaluation needs at least one validation window")
    n = min(int(n), n_windows)
    return np.unique(np.linspace(0, n_windows - 1, n).round().astype(np.int64))


def evaluation_batches(sampler, n_batches: int, batch_size: int = 8) -> list[dict]:
    """The fixed validation batches (collated numpy windows) of :func:`evaluate_teacher`."""
    idx = evaluation_indices(len(sampler), n_batches * batch_size)
    return [collate([sampler[int(i)] for i in idx[b:b + batch_size]]) for b in range(0, len(idx), batch_size)]


def macro_f1(pred: np.ndarray, true: np.ndarray, n_classes: int = schema.N_EVENTS) -> float:
    """Unweighted mean F1 over the classes that occur in ``true`` or ``pred``."""
    scores = []
    for c in range(n_classes):
        tp = int(((pred == c) & (true == c)).sum())
        fp = int(((pred == c) & (true != c)).sum())
        fn = int(((pred != c) & (true == c)).sum())
        if tp + fp + fn == 0:
            continue
        scores.append(2 * tp / (2 * tp + fp + fn))
    return float(np.mean(scores)) if scores else float("nan")


def _action_parts(err: np.ndarray) -> dict:
    """Per-part RMSE of action errors ``(M, 16, 7)`` in readable units."""
    rms = lambda x: float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")   # noqa: E731
    return {"rmse_pos_mm": 1e3 * rms(err[..., :3]), "rmse_rot_deg": math.degrees(rms(err[..., 3:6])),
            "rmse_grip_mm": 1e3 * rms(err[..., 6])}


@torch.no_grad()
def evaluate_teacher(model, sampler, n_batches: int, batch_size: int = 8, n_steps: int | None = None,
                     seed: int = 0) -> dict[str, float]:
    """Validation metrics of a :class:`~hapticwam.models.wam.HapticWAM` (see the module docstring).

    ``sampler`` is a :class:`~hapticwam.data.windows.WindowSampler` or a list of collated
    batches (from :func:`evaluation_batches`).  Returns a flat ``{name: float}``.
    """
    batches = sampler if isinstance(sampler, list) else evaluation_batches(sampler, n_batches, batch_size)
    n_steps = n_steps or TrainConfig().offline_flow_steps
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    ev_pred, ev_true = [], []
    act = {"sampled": [], "x0": [], "repeat_last": []}
    for i, b in enumerate(batches):
        _, m = model(b, generator=torch.Generator().manual_seed(seed + i))
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + v
        out = model.sample(b, n_candidates=1, n_steps=n_steps, generator=torch.Generator().manual_seed(seed + i))
        one = model.sample(b, n_candidates=1, n_steps=1, generator=torch.Generator().manual_seed(seed + i))
        tact = np.asarray(b["has_tactile"]) > 0
        ev_pred.append(out.event_probs[:, 0].argmax(-1).cpu().numpy()[tact])        # (b, 3)
        ev_true.append(np.asarray(b["c_event"])[tact])
        ok = np.asarray(b["action_weight"]) > 0
        gt = np.asarray(b["actions"], np.float64)[ok]                                # (b, 16, 7)
        act["sampled"].append(out.actions[:, 0].double().cpu().numpy()[ok] - gt)
        act["x0"].append(one.actions[:, 0].double().cpu().numpy()[ok] - gt)
        last = np.asarray(b["prev_chunk"], np.float64)[ok][:, -1:]                   # (b, 1, 7)
        act["repeat_last"].append(np.broadcast_to(last, gt.shape) - gt)
    model.train(was_training)
    res = {k: v / len(batches) for k, v in sums.items()}
    pred, true = np.concatenate(ev_pred).reshape(-1), np.concatenate(ev_true).reshape(-1)
    if true.size:
        major = int(np.bincount(true, minlength=schema.N_EVENTS).argmax())
        res.update(event_accuracy=float((pred == true).mean()), event_macro_f1=macro_f1(pred, true),
                   event_majority_accuracy=float((true == major).mean()),
                   event_majority_macro_f1=macro_f1(np.full_like(true, major), true),
                   event_majority_class=float(major), event_labels=float(true.size))
    else:
        res.update({k: float("nan") for k in EVENT_KEYS}, event_labels=0.0)
    for name, errs in act.items():
        err = np.concatenate(errs)
        res[f"action_mse_{name}"] = float(np.mean(err ** 2)) if err.size else float("nan")
        res.update({f"action_{k}_{name}": v for k, v in _action_parts(err).items()})
    res["action_windows"] = float(sum(len(e) for e in act["sampled"]))
    return res


def window_samplers(exp, data_dir, rollouts=(), seed: int = 0):
    """Training windows over the train split of ``data_dir`` plus every episode of each rollout
    dataset, validation windows over its val split, and a description of both (teacher and HID)."""
    from hapticwam.data.episode import read_meta
    from hapticwam.data.manifest import DatasetError, episode_paths, manifest_fingerprint
    from hapticwam.data.windows import MIN_MARGIN_S, WindowSampler, action_weight, horizon
    train = list(episode_paths(data_dir, split="train"))
    # a rollout that ended before one window fits (a protective stop in its first seconds) has no
    # window to give; it is left out and named in the description (a demonstration is never skipped)
    need, short = horizon(exp.window) + MIN_MARGIN_S, []
    for r in rollouts:
        for p in episode_paths(r):
            (short if float(read_meta(p).get("duration", need)) < need else train).append(p)
    val = episode_paths(data_dir, split="val")
    if not train:
        raise DatasetError(f"{data_dir}: no training episodes (split 'train')")
    if not val:
        raise DatasetError(f"{data_dir}: no validation episodes (split 'val'); collect with val_fraction > 0")
    tr, va = WindowSampler(train, exp.window, seed=seed), WindowSampler(val, exp.window, seed=seed + 1)
    info = {"data_dir": str(data_dir), "rollouts": [str(r) for r in rollouts],
            "manifests": [manifest_fingerprint(d) for d in (data_dir, *rollouts)],   # a resume checks them
            "train_episodes": len(train),
            "train_episodes_zero_action_weight": sum(action_weight(read_meta(p)) == 0.0 for p in train),
            "val_episodes": len(val), "train_windows": len(tr), "val_windows": len(va),
            "rollout_episodes_too_short": [Path(p).stem for p in short]}
    return tr, va, info


def baseline_comparisons(final: dict) -> dict:
    """The learning-works check: the event readout vs the majority class and the action chunk
    vs repeating the last executed action (teacher and student reports)."""
    nan = float("nan")
    acc, f1 = final.get("event_accuracy", nan), final.get("event_macro_f1", nan)
    out = {
        "event_accuracy_beats_majority": bool(acc > final.get("event_majority_accuracy", nan)),
        "event_macro_f1_beats_majority": bool(f1 > final.get("event_majority_macro_f1", nan)),
        "action_sampled_beats_repeat_last": bool(final["action_mse_sampled"] < final["action_mse_repeat_last"]),
        "action_x0_beats_repeat_last": bool(final["action_mse_x0"] < final["action_mse_repeat_last"]),
    }
    out["beats_event_baseline"] = out["event_accuracy_beats_majority"] and out["event_macro_f1_beats_majority"]
    out["beats_action_baseline"] = out["action_sampled_beats_repeat_last"] or out["action_x0_beats_repeat_last"]
    out["learning_works"] = out["beats_event_baseline"] and out["beats_action_baseline"]
    return out
