"""Train the ladder's behaviour-cloning rungs (:mod:`hapticwam.models.bc`) on a dataset.

    report = train_bc("runs/dataset", "runs/ladder/bc_state", BCTrainConfig(), BCConfig(privileged=True))
    hapticwam ladder --data runs/dataset --out runs/ladder        # trains both rungs, then evaluates

Samples: every action tick of every successful nominal training episode
(:func:`hapticwam.data.ticks.tick_samples`), so a 12 s demonstration gives ~120 samples.
Validation: the dataset's ``val`` episodes, L1 on standardised targets and the chunk's
position error in mm.  The checkpoint (``kind`` ``bc_state``, ``bc_image`` or ``bc_locator``) holds the
weights, the floored normaliser (inside the weights as buffers and in ``normalizers.json``),
the configs and a fingerprint of the data; a finished run with the same configs and data is
reused, a different one in the same directory is refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from hapticwam.configs import BCTrainConfig
from hapticwam.data.episode import load_episode
from hapticwam.data.tasks import model_tasks
from hapticwam.fileio import write_json
from hapticwam.data.manifest import read_manifest
from hapticwam.data.ticks import action_chunks, tick_samples
from hapticwam.models.bc import BCConfig, BCNet, BCNorm, chunk_to_target, obs_features, pinch_history
from hapticwam.checkpoint import CheckpointError, read_checkpoint_config, save_checkpoint
from hapticwam.errors import WorkbenchError
from hapticwam.train.relabel import demonstrator_squeeze, paced_chunks, relabelled_rows
from hapticwam.train.schedule import head_schedule

KINDS = ("bc_state", "bc_image", "bc_locator")


def bc_kind(cfg: BCConfig) -> str:
    return "bc_locator" if cfg.locator else "bc_image" if cfg.image else "bc_state"


def _episodes(data_dir, split: str, limit: int | None, failed_too: bool = False) -> list[dict]:
    """The split's nominal episodes, the successful ones only unless ``failed_too``."""
    m = read_manifest(data_dir)
    ents = [e for e in m["episodes"] if e.get("split") == split and e["kind"] == "nominal"
            and (failed_too or e.get("outcome", {}).get("success", False))]
    return ents[:limit] if limit else ents


def load_samples(data_dir, split: str, image: bool, limit: int | None = None,
                 start_frame: bool = False, relabel: bool = False, pinch: bool = False,
                 pace: bool = False, squeeze: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Every action tick of the split's successful nominal episodes, concatenated; with
    ``start_frame`` the ``rgb`` key holds each episode's first frame (``BCConfig.locator_frame``).
    ``relabel`` (DAgger on the grip, :mod:`hapticwam.train.relabel`): every nominal episode, failed
    ones too, its chunks' apertures relabelled by the expert's rule, and a ``"weight"`` (T, 16, 7)
    per target element (1 on a successful episode; on a failed one only on relabelled apertures);
    with ``pace`` too the chunks' closing pace (:func:`hapticwam.train.relabel.paced_chunks`); ``squeeze``:
    per task a fixed-grip demonstrator's rule instead (:func:`hapticwam.train.relabel.demonstrator_squeeze`).
    ``pinch`` (``BCConfig.touch_history``): a ``"pinch_history"`` (T, 3), each episode's
    :func:`hapticwam.models.bc.pinch_history` from its own start."""
    root = Path(data_dir).resolve()
    parts = []
    for e in _episodes(data_dir, split, limit, failed_too=relabel):
        ep = load_episode(root / e["file"])
        s = tick_samples(ep, with_rgb=image)
        if "rgb_start" in s:                      # keep one image per tick: the one the rung reads
            start = s.pop("rgb_start")
            if start_frame:
                s["rgb"] = start
        if relabel:                               # the inputs stay what the policy saw and did
            labels, row_weight = relabelled_rows(ep, squeeze)
            s["actions"] = action_chunks(labels, s["actions"].shape[1])
            T, N = s["actions"].shape[:2]               # past the end: the last row's weight
            s["weight"] = row_weight[np.minimum(np.arange(T)[:, None] + np.arange(N)[None], T - 1)]
            if pace:
                s["actions"], s["weight"] = paced_chunks(ep, s["actions"], s["weight"])
        s["task"] = np.asarray([ep.meta["task"]] * len(s["t"]))
        if pinch:
            s["pinch_history"] = pinch_history(s["robot_state"], s["contact_state"])
        parts.append(s)
    if not parts:
        raise ValueError(f"{Path(data_dir) / 'manifest.json'}: no {'' if relabel else 'successful '}nominal "
                         f"{split!r} episodes to clone")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def concat_samples(a: dict, b: dict, target: str = "actions") -> dict:
    """Two sample (or readout feature) sets in one; a set without ``"weight"`` weighs every element
    of its ``target`` array 1."""
    out = {k: np.concatenate([a[k], b[k]]) for k in a if k in b and k != "weight"}
    if "weight" in a or "weight" in b:
        out["weight"] = np.concatenate([d.get("weight", np.ones(d[target].shape, np.float32)) for d in (a, b)])
    return out


def data_fingerprint(data_dir) -> str:
    m = read_manifest(data_dir)
    h = hashlib.sha256()
    for e in m["episodes"]:
        h.update(f"{e['name']}:{e.get('checksum')}:{e.get('split')};".encode())
    return h.hexdigest()[:16]


def train_bc(data_dir, out_dir, tcfg: BCTrainConfig | None = None, mcfg: BCConfig | None = None,
             progress: bool = True, locator_dir=None, rollouts=(), relabel_grip: bool = False) -> dict:
    """Train one rung; returns its report (also ``out_dir/report.json``).  ``locator_dir``: the
    trained object locator a ``BCConfig(locator=True)`` rung reads (``hapticwam train-locator``).

    ``rollouts``: datasets written by ``hapticwam rollout`` (of this rung, for DAgger) whose
    successful episodes join the training samples with their executed rows; with ``relabel_grip``
    every rollout episode joins, failed ones too, its grip relabelled by the scripted expert's
    force rule, or the demonstrations' own fixed grip where ``data_dir`` was collected with
    ``CollectConfig.fixed_squeeze_mm`` (:mod:`hapticwam.train.relabel`, beyond the paper; a failed rollout's other rows
    carry no loss weight); with ``tcfg.relabel_pace`` too the closing pace of its chunks
    (:func:`hapticwam.train.relabel.paced_chunks`).  The normaliser and the validation stay the
    demonstrations'."""
    tcfg, mcfg = tcfg or BCTrainConfig(), mcfg or BCConfig()
    if mcfg.locator and locator_dir is None:
        raise ValueError("train_bc: a BCConfig(locator=True) rung needs locator_dir (a trained object locator)")
    if relabel_grip and not rollouts:
        raise ValueError("train_bc: relabel_grip relabels rollout datasets: give them (rollouts=[DIR, ...])")
    rollouts = [Path(r) for r in rollouts]
    for r in rollouts:
        if not (r / "manifest.json").is_file():
            raise WorkbenchError(f"{r / 'manifest.json'}: not found; rollouts are datasets written by hapticwam rollout")
    if tcfg.batch_size is None:
        tcfg = dataclasses.replace(tcfg, batch_size=64 if (mcfg.image or mcfg.locator) else 256)
    kind = bc_kind(mcfg)
    out_dir = Path(out_dir)
    run = {"train": dataclasses.asdict(tcfg), "model": dataclasses.asdict(mcfg), "data": str(data_dir),
           "data_fingerprint": data_fingerprint(data_dir), "tasks": list(model_tasks())}
    if mcfg.locator:
        read_checkpoint_config(locator_dir, "locator")                     # a locator, or a named error
        weights = (Path(locator_dir) / "weights.safetensors").read_bytes()
        run["locator"] = {"dir": str(locator_dir), "weights_sha256": hashlib.sha256(weights).hexdigest()[:16]}
    if rollouts:
        run["rollouts"] = [{"dir": str(r), "data_fingerprint": data_fingerprint(r)} for r in rollouts]
        run["relabel_grip"] = bool(relabel_grip)
    if (out_dir / "config.json").is_file():
        doc = read_checkpoint_config(out_dir, kind)
        same = {k: doc["config"].get(k) for k in ("train", "model", "data_fingerprint", "locator", "rollouts",
                                                  "relabel_grip")}
        for k, cls in (("train", BCTrainConfig), ("model", BCConfig)):   # fields added since: their defaults
            if isinstance(same[k], dict):
                same[k] = {**json.loads(json.dumps(dataclasses.asdict(cls()))), **same[k]}
        if same == {k: json.loads(json.dumps(run.get(k))) for k in same}:
            return json.loads((out_dir / "report.json").read_text())
        raise CheckpointError(f"{out_dir}: holds a {kind} run with another config or dataset; "
                              f"use another --out or delete it")
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)
    t0 = time.perf_counter()
    with_rgb = mcfg.image or mcfg.locator
    start = mcfg.locator_frame == "start"
    tr = load_samples(data_dir, "train", with_rgb, tcfg.max_episodes, start, pinch=mcfg.touch_history)
    try:
        va = load_samples(data_dir, "val", with_rgb, tcfg.max_episodes, start, pinch=mcfg.touch_history)
    except ValueError:
        va = None
    n_demo = len(tr["t"])
    # the demonstrations' grip rule relabels the rollouts
    squeeze = demonstrator_squeeze(read_manifest(data_dir)) if relabel_grip else {}
    for r in rollouts:
        tr = concat_samples(tr, load_samples(r, "train", with_rgb, None, start, relabel=relabel_grip,
                                             pinch=mcfg.touch_history, pace=relabel_grip and tcfg.relabel_pace,
                                             squeeze=squeeze))
    f_tr = obs_features(tr, mcfg.privileged, mcfg.uses_hidden_forces, run["tasks"], mcfg.touch_history)
    if not np.isfinite(f_tr).all():
        raise ValueError(f"{Path(data_dir) / 'manifest.json'}: some training episodes lack what rung "
                         f"{'1' if mcfg.privileged else '2'} reads (meta.hidden min_grip_n / crush_n or object "
                         f"poses): non-finite features")
    ap_ref = tr["prev_action"][:, 6] if mcfg.relative_aperture else 0.0
    y_tr = chunk_to_target(tr["actions"], ap_ref)
    norm = BCNorm.fit(f_tr[:n_demo], y_tr[:n_demo], mcfg.privileged, mcfg.uses_hidden_forces, run["tasks"],
                      mcfg.touch_history)
    net = BCNet(mcfg, norm, run["tasks"])
    if mcfg.locator:
        from hapticwam.train.locator import load_locator
        net.set_locator(load_locator(locator_dir))
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = head_schedule(opt, tcfg.steps)
    F = torch.as_tensor(f_tr)
    Y = torch.as_tensor(y_tr)
    W = torch.as_tensor(tr["weight"]) if "weight" in tr else None
    img = torch.as_tensor(tr["rgb"]) if with_rgb else None                # (N, H, W, 3) uint8
    fstd = net.feat_std
    losses = []
    bar = tqdm(range(tcfg.steps), desc=f"train {kind}", disable=not progress)
    net.train()
    for step in bar:
        idx = torch.as_tensor(rng.integers(0, len(F), tcfg.batch_size))
        f = F[idx] + tcfg.feature_noise * fstd * torch.as_tensor(rng.standard_normal((len(idx), F.shape[1])),
                                                                  dtype=torch.float32)
        im = _augment(img[idx], mcfg.crop, rng) if img is not None else None
        loss = net.loss(f, im, Y[idx], None if W is None else W[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    net.eval()
    report = {"kind": kind, "steps": tcfg.steps, "train_samples": int(len(F)), "rollout_samples": int(len(F) - n_demo),
              "train_loss_first": float(np.mean(losses[:50])), "train_loss_last": float(np.mean(losses[-50:])),
              "seconds": round(time.perf_counter() - t0, 1)}
    if va is not None:
        report.update(validate_bc(net, va))
    save_checkpoint(out_dir, net, kind, run, {"bc": norm.to_dict()}, extra={"report": report})
    write_json(out_dir / "report.json", report, indent=1)
    return report


def _augment(im: torch.Tensor, crop: int, rng) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float, each image shifted by up to ``crop`` px (edge pad)."""
    x = im.permute(0, 3, 1, 2).float()
    if crop <= 0:
        return x
    B, _, H, W = x.shape
    pad = torch.nn.functional.pad(x, (crop,) * 4, mode="replicate")
    dx, dy = rng.integers(0, 2 * crop + 1, size=(2, B))
    return torch.stack([pad[i, :, dy[i]:dy[i] + H, dx[i]:dx[i] + W] for i in range(B)])


@torch.no_grad()
def validate_bc(net: BCNet, va: dict) -> dict:
    f = obs_features(va, net.cfg.privileged, net.cfg.uses_hidden_forces, net.tasks, net.cfg.touch_history)
    pred = net.predict(f, va.get("rgb") if (net.cfg.image or net.cfg.locator) else None)
    y = va["actions"]
    pos_err = np.linalg.norm(np.cumsum(pred[..., :3], 1) - np.cumsum(y[..., :3], 1), axis=-1)   # (N, 16)
    still = np.linalg.norm(np.cumsum(y[..., :3], 1), axis=-1)
    return {"val_samples": int(len(f)), "val_pos_err_mm": float(1e3 * pos_err.mean()),
            "val_pos_err_no_move_mm": float(1e3 * still.mean()),
            "val_aperture_err_mm": float(1e3 * np.abs(pred[..., 6] - y[..., 6]).mean())}
