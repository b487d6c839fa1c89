"""Train a frozen WAM's action readout (:mod:`hapticwam.models.readout`) on a dataset.

    report = train_readout("data_samples/checkpoints/teacher", "runs/dataset", "runs/teacher_ro",
                           config=get_profile("quick"))      # its readout section, offline flow steps
    hapticwam train-readout --model DIR --data DIR --out DIR [--set readout.steps=2000]

Two stages.  *Features*: on ``windows_per_episode`` windows at seeded uniform anchors of every
successful nominal episode, the WAM encodes the observation, self-generates the previous package
(as :meth:`HapticWAM.sample` does at a first replan), runs ACC and one DiT pass at tau = 1; the
state vector, ACC's gate and event distribution and the per-frame pooled hidden states are kept
with the expert's chunk (cached in ``out_dir/state/features_{split}.npz``, so an interrupted run
resumes there).  *Fit*: principal axes and floored normalisers, then an MLP by L1 on standardised
targets (the BC rungs' recipe).  ``out_dir`` gets a checkpoint of the same kind as the WAM (its
weights plus the readout's) that :func:`hapticwam.models.wam.load_wam`, ``evaluate`` and the ladder
use as is.  A finished run with the same settings, WAM and data is reused; another one refused.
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

from hapticwam.configs import LEGACY_MODEL_KEYS, ExperimentConfig, ReadoutTrainConfig, TrainConfig, WindowConfig
from hapticwam.data.episode import load_episode
from hapticwam.data.manifest import read_manifest
from hapticwam.data.events import tick_at
from hapticwam.data.windows import actions_at, action_times, collate, make_window
from hapticwam.errors import UsageError, WorkbenchError
from hapticwam.fileio import write_json
from hapticwam.models import layout as L
from hapticwam.models.acc import package_summary
from hapticwam.models.contact_codec import SUMMARY_DIM, decode_action_rows, encode_action_rows
from hapticwam.models.readout import ActionReadout, ReadoutConfig, touch_inputs
from hapticwam.models.wam import N_GEN, HapticWAM, wam_from_checkpoint
from hapticwam.models.wam_obs import to_tensors
from hapticwam.train.bc import _episodes, concat_samples, data_fingerprint
from hapticwam.train.relabel import demonstrator_squeeze, relabelled_rows
from hapticwam.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_config, save_checkpoint
from hapticwam.train.schedule import head_schedule

REPORT = "readout.json"      # the readout's report; report.json stays the WAM's


def deployed_name(wam: str, dagger_rounds: int) -> str:
    """The main job's directory name of its deployed ``wam`` (teacher, student, action_only): the
    demonstration-fitted readout ``<wam>_ro``, or after ``dagger_rounds`` DAgger rounds on the grip
    (``dagger`` section) the last round's ``<wam>_dag<rounds>``."""
    return f"{wam}_dag{int(dagger_rounds)}" if dagger_rounds else f"{wam}_ro"
KEYS = ("state", "task", "gate", "p_evt", "pooled", "target", "summary", "measured")


@torch.no_grad()
def window_features(model: HapticWAM, batch: dict, generator: torch.Generator,
                    flow_steps: int | None = None) -> dict[str, np.ndarray]:
    """The readout's inputs on a collated window batch (module docstring) and the expert's
    chunk in the ``"target"`` representation; the previous package is self-generated in
    ``max(1, flow_steps // 2)`` Euler steps (default: ``TrainConfig.offline_flow_steps``)."""
    flow_steps = flow_steps or TrainConfig().offline_flow_steps
    b = to_tensors(batch, model.device)
    obs = model.encode_observation(b)
    B = obs.frames.shape[0]
    shape = (B, N_GEN, L.LATENT_C, L.LATENT_H, L.LATENT_W)
    zeros = torch.zeros(B, SUMMARY_DIM, device=model.device)
    quick, _ = model.integrate(obs, model.run_acc(obs, zeros), torch.randn(shape, generator=generator),
                               max(1, flow_steps // 2))
    summary = package_summary(quick[:, model.sl_contact], model.codec)
    acc = model.run_acc(obs, summary)
    x1 = torch.randn(shape, generator=generator)
    v, hidden = model.denoise(obs, x1, torch.ones(B), acc, full_hidden=True)
    prev = b["prev_chunk"].float()
    target = encode_action_rows(b["actions"].float(), prev, "target")
    # the WAM's own chunk from the same pass (its x0 estimate at tau = 1), for comparison
    own = decode_action_rows(model.codec.unpack_actions((x1 - v)[:, model.sl_action]), prev, model.action_repr)
    measured = (torch.nan_to_num(b["contact_state"].float().flatten(1), nan=0.0) if not model.student
                else torch.zeros(B, 0))
    return {"state": obs.state.numpy(), "task": b["task_id"].reshape(B).numpy(),
            "summary": summary.numpy(), "measured": measured.numpy(),
            "gate": acc.gate.reshape(B).numpy(), "p_evt": acc.p_evt.reshape(B, -1).numpy(),
            "pooled": hidden.mean(2).flatten(1).numpy(), "target": target.numpy(),
            "wam_x0": encode_action_rows(own, prev, "target").numpy()}


def extract_features(model: HapticWAM, data_dir, split: str, cfg: ReadoutTrainConfig,
                     progress: bool = True, flow_steps: int | None = None,
                     relabel: bool = False, squeeze: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Features of every successful nominal ``split`` episode (module docstring).  ``relabel``:
    every nominal episode, failed ones too, with its grip rows relabelled by the expert's rule
    (:func:`hapticwam.train.relabel.grip_labels`; ``squeeze``: per task a fixed-grip demonstrator's,
    :func:`hapticwam.train.relabel.demonstrator_squeeze`) and a ``"weight"`` ``(N, 16, 7)`` per target
    element: 1 on a successful episode, on a failed one only on relabelled apertures."""
    wcfg = WindowConfig()
    root = Path(data_dir).resolve()
    ents = _episodes(data_dir, split, cfg.max_episodes, failed_too=relabel)
    if not ents:
        raise ValueError(f"{root / 'manifest.json'}: no {'' if relabel else 'successful '}nominal {split!r} "
                         f"episodes to read out")
    parts = {k: [] for k in KEYS + ("wam_x0",) + (("weight",) if relabel else ())}
    model.eval()
    split_seed = {"train": 0, "val": 1}.get(split, 2)
    for i, e in enumerate(tqdm(ents, desc=f"readout features ({split})", disable=not progress)):
        ep = load_episode(root / e["file"])
        rng = np.random.default_rng([cfg.seed, split_seed, i])
        t_end = float(ep.arrays["action/t"][-1])
        anchors = rng.uniform(0.0, max(t_end - 0.2, 0.0), size=cfg.windows_per_episode)
        if cfg.close_windows:
            t0, t1 = closing_span(ep)
            anchors = np.concatenate([anchors, rng.uniform(max(t0 - 1.0, 0.0), min(t1, t_end - 0.2),
                                                          size=cfg.close_windows)])
        anchors = np.sort(anchors)
        if relabel:
            labels, row_weight = relabelled_rows(ep, squeeze)
        g = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
        for s in range(0, len(anchors), cfg.batch_windows):
            ws = [make_window(ep, float(a), wcfg) for a in anchors[s:s + cfg.batch_windows]]
            if relabel:
                t_a = ep.arrays["action/t"]
                fut = [action_times(float(a), wcfg)[1] for a in anchors[s:s + cfg.batch_windows]]
                for w, ft in zip(ws, fut):
                    w["actions"][:, 6] = actions_at(t_a, labels, ft)[:, 6]
                parts["weight"].append(np.stack([row_weight[np.clip(tick_at(t_a, ft), 0, len(t_a) - 1)]
                                                 for ft in fut]))
            b = collate(ws)
            b["rgb"] = b["rgb"][:, 0]
            for k, v in window_features(model, b, g, flow_steps).items():
                parts[k].append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def closing_span(ep, min_step_m: float = 1e-4) -> tuple[float, float]:
    """``(t_first, t_last)`` (s) of the demonstration's closing: the last unbroken run of rows in
    which the commanded aperture falls by more than ``min_step_m`` (the approach's narrowing to the
    open aperture comes earlier, separated by the descent); an episode that never closes gives its
    whole length."""
    t = np.asarray(ep.arrays["action/t"], np.float64)
    ap = np.asarray(ep.arrays["action/value"], np.float64)[:, -1]          # the absolute aperture (m)
    falls = np.flatnonzero(np.diff(ap) < -min_step_m)
    if not len(falls):
        return float(t[0]), float(t[-1])
    breaks = np.flatnonzero(np.diff(falls) > 1)
    first = falls[breaks[-1] + 1] if len(breaks) else falls[0]
    return float(t[first]), float(t[falls[-1] + 1])


def _cached(path: Path, run_key: str, make) -> dict[str, np.ndarray]:
    if path.is_file():
        with np.load(path) as z:
            if str(z["run_key"]) == run_key and set(KEYS) <= set(z.files):
                return {k: z[k] for k in KEYS + ("wam_x0", "weight") if k in z.files}
    d = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, run_key=np.asarray(run_key), **d)
    tmp.replace(path)
    return d


def _tensors(d: dict) -> tuple[torch.Tensor, ...]:
    """``(state, task, pooled, gate, p_evt, touch)`` of extracted features (:func:`touch_inputs`)."""
    measured = torch.as_tensor(d["measured"])
    touch = touch_inputs(torch.as_tensor(d["summary"]), measured if measured.shape[1] else None)
    return tuple(torch.as_tensor(d[k]) for k in ("state", "task", "pooled", "gate", "p_evt")) + (touch,)


def chunk_errors(pred: np.ndarray, target: np.ndarray) -> dict:
    """Mean over windows of the RMS over rows of the cumulative position error (mm) and of the
    aperture error (mm), both in the ``"target"`` representation ``(N, 16, 7)``."""
    pos = np.sqrt(((pred[..., :3] - target[..., :3]) ** 2).sum(-1).mean(-1)) * 1e3
    grip = np.sqrt(((pred[..., 6] - target[..., 6]) ** 2).mean(-1)) * 1e3
    return {"pos_mm": float(pos.mean()), "aperture_mm": float(grip.mean())}


def readout_loss(pred: torch.Tensor, target: torch.Tensor, aperture_quantile: float = 0.5,
                 weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over ``(B, 16 * 7)`` standardised rows of L1, with the aperture channel (every 7th)
    by twice the pinball loss at ``aperture_quantile`` (equal to L1 at 0.5; below 0.5 a predicted
    aperture wider than the target costs more than a narrower one, so the fit is a firmer grip).
    ``weight`` (same shape): each element's loss weight, the mean then over the weighted ones."""
    err = target - pred
    loss = err.abs()
    if aperture_quantile != 0.5:
        q = float(aperture_quantile)
        grip = err[:, 6::7]
        loss[:, 6::7] = 2.0 * torch.maximum(q * grip, (q - 1.0) * grip)
    if weight is None:
        return loss.mean()
    return (loss * weight).sum() / weight.sum().clamp(min=1.0)


def fit_readout(tr: dict, cfg: ReadoutConfig, tcfg: ReadoutTrainConfig, progress: bool = True,
                desc: str = "train readout", tasks=None) -> tuple[ActionReadout, list[float]]:
    """Fit an :class:`ActionReadout` on extracted training features; returns it and the losses.
    ``tasks``: the WAM's task names (the features' ``task`` ids are positions in them)."""
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng(tcfg.seed)
    state, task, pooled, gate, p_evt, touch = _tensors(tr)
    ro = ActionReadout(cfg, state.shape[1], pooled.shape[1], touch.shape[1], tasks)
    ro.fit_normalisation(pooled, lambda: ro.raw_features(state, task, pooled, gate, p_evt, touch),
                         torch.as_tensor(tr["target"]))
    with torch.no_grad():
        Z = ro.standardised(ro.raw_features(state, task, pooled, gate, p_evt, touch))
        Y = (torch.as_tensor(tr["target"]).reshape(len(Z), -1) - ro.target_mean) / ro.target_std
    W = torch.as_tensor(tr["weight"]).reshape(len(Z), -1).float() if "weight" in tr else None
    opt = torch.optim.AdamW(ro.net.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = head_schedule(opt, tcfg.steps)
    losses = []
    bar = tqdm(range(tcfg.steps), desc=desc, disable=not progress)
    ro.train()
    for step in bar:
        idx = torch.as_tensor(rng.integers(0, len(Z), tcfg.batch_size))
        z = Z[idx] + tcfg.feature_noise * torch.as_tensor(rng.standard_normal((len(idx), Z.shape[1])),
                                                          dtype=torch.float32)
        loss = readout_loss(ro.predict_standardised(z), Y[idx], tcfg.aperture_quantile,
                            None if W is None else W[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    ro.eval()
    return ro, losses


@torch.no_grad()
def predict(ro: ActionReadout, d: dict) -> np.ndarray:
    return ro(*_tensors(d)).numpy()


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def train_readout(model_dir, data_dir, out_dir, tcfg: ReadoutTrainConfig | None = None,
                  cfg: ReadoutConfig | None = None, progress: bool = True,
                  config: ExperimentConfig | None = None, rollouts=(), refit: bool = False) -> dict:
    """Fit the readout of the WAM checkpoint ``model_dir`` on ``data_dir``; write the WAM with
    it to ``out_dir``; return the report (also ``out_dir/readout.json``; ``report.json`` and
    ``metrics.jsonl`` are the WAM's, copied).  ``config``: the experiment, whose ``readout``
    section is the default ``tcfg`` and whose ``train.offline_flow_steps`` the features use.
    ``rollouts``: datasets written by ``hapticwam rollout`` whose successful episodes join the
    training windows with their executed rows as targets (the paper's data loop: a failed rollout
    has no ground-truth action weight; validation stays the demonstrations'; with
    ``readout.relabel_rollouts`` every rollout joins, its grip relabelled by the expert's rule:
    :mod:`hapticwam.train.relabel`).  ``refit``: ``model_dir`` may carry a readout already (a
    shipped WAM); it is dropped and the new one fitted on the WAM alone."""
    tcfg = tcfg or (config.readout if config is not None else ReadoutTrainConfig())
    cfg = cfg or ReadoutConfig()
    flow_steps = config.train.offline_flow_steps if config is not None else None
    if tcfg.relabel_rollouts and not rollouts:
        raise UsageError("readout.relabel_rollouts relabels rollout datasets: give them (--rollouts DIR ...)")
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    doc = read_checkpoint_config(model_dir, ("teacher", "student"))
    replaces = bool(doc["config"].get("readout"))
    if replaces and not refit:
        raise CheckpointError(f"{model_dir}: already has an action readout; give the WAM it was fitted on, "
                              f"or --refit to replace it")
    kind = doc["kind"]
    run = {"readout_train": dataclasses.asdict(tcfg), "readout_model": dataclasses.asdict(cfg),
           "source": {"dir": str(model_dir), "weights_sha256": _sha(model_dir / "weights.safetensors")},
           "data": str(data_dir), "data_fingerprint": data_fingerprint(data_dir)}
    if replaces:
        run["replaces_readout"] = True
    rollouts = [Path(r) for r in rollouts]
    for r in rollouts:
        if not (r / "manifest.json").is_file():
            raise WorkbenchError(f"{r / 'manifest.json'}: not found; --rollouts takes datasets written by hapticwam rollout")
    if rollouts:
        run["rollouts"] = [{"dir": str(r), "data_fingerprint": data_fingerprint(r)} for r in rollouts]
    if (out_dir / "config.json").is_file():
        have = read_checkpoint_config(out_dir, kind)["config"].get("readout_run")
        if isinstance(have, dict) and isinstance(have.get("readout_train"), dict):
            # a setting added since that run was written had its default there
            have = {**have, "readout_train": {**dataclasses.asdict(ReadoutTrainConfig()), **have["readout_train"]}}
        if have == json.loads(json.dumps(run)) and (out_dir / REPORT).is_file():
            return json.loads((out_dir / REPORT).read_text())
        raise CheckpointError(f"{out_dir}: holds another readout run (other settings, WAM or dataset); "
                              f"use another --out or delete it")
    t0 = time.perf_counter()
    state, config, normalizers, _ = load_checkpoint(model_dir, kind)
    model = wam_from_checkpoint(state, config, normalizers).eval()
    if replaces:                      # the features are the WAM's own, as from the WAM it was fitted on
        model.attach_readout(None)
    key = hashlib.sha256(json.dumps({k: run[k] for k in ("source", "data_fingerprint")} |
                                    {"t": {k: v for k, v in run["readout_train"].items()
                                           if k in ("windows_per_episode", "close_windows", "seed",
                                                    "max_episodes")}},
                                    sort_keys=True).encode()).hexdigest()[:16]
    tr = _cached(out_dir / "state" / "features_train.npz", key,
                 lambda: extract_features(model, data_dir, "train", tcfg, progress, flow_steps))
    try:
        va = _cached(out_dir / "state" / "features_val.npz", key,
                     lambda: extract_features(model, data_dir, "val", tcfg, progress, flow_steps))
    except ValueError:
        va = None
    n_demo = len(tr["state"])
    # the demonstrations' grip rule relabels the rollouts
    squeeze = demonstrator_squeeze(read_manifest(data_dir)) if tcfg.relabel_rollouts else {}
    for i, r in enumerate(rollouts):
        relabel = tcfg.relabel_rollouts
        rkey = hashlib.sha256(f"{key}:{run['rollouts'][i]['data_fingerprint']}{':relabel' if relabel else ''}"
                              .encode()).hexdigest()[:16]
        more = _cached(out_dir / "state" / f"features_rollouts{i}.npz", rkey,
                       lambda r=r: extract_features(model, r, "train", tcfg, progress, flow_steps, relabel, squeeze))
        tr = concat_samples(tr, more, "target")
    t_feat = time.perf_counter() - t0
    ro, losses = fit_readout(tr, cfg, tcfg, progress, tasks=model.tasks)
    w = max(1, min(50, tcfg.steps // 4))
    report = {"kind": kind, "source": str(model_dir), "steps": tcfg.steps, "train_windows": int(len(tr["state"])),
              "rollout_windows": int(len(tr["state"]) - n_demo),
              "train_loss_first": float(np.mean(losses[:w])), "train_loss_last": float(np.mean(losses[-w:])),
              "feature_seconds": round(t_feat, 1), "seconds": round(time.perf_counter() - t0, 1)}
    if va is not None:
        report["val_windows"] = int(len(va["state"]))
        report["val_readout"] = chunk_errors(predict(ro, va), va["target"])
        report["val_no_move"] = chunk_errors(np.zeros_like(va["target"]), va["target"])
        if "wam_x0" in va:
            report["val_wam_x0"] = chunk_errors(va["wam_x0"], va["target"])
    model.attach_readout(ro)
    config = dict(config)
    # the replan settings a checkpoint from before the policy section recorded in its model config
    # (PolicyConfig.from_checkpoint) stay what they were: a readout does not change them
    legacy = {k: config["model"][k] for k in LEGACY_MODEL_KEYS if k in config.get("model", {})}
    config.update(model.checkpoint_config())
    config["model"] = {**config["model"], **legacy}
    config["readout_run"] = run
    save_checkpoint(out_dir, model, kind, config, normalizers, extra={"readout_report": report})
    for name in ("report.json", "metrics.jsonl"):          # the WAM's own training record
        if (model_dir / name).is_file():
            (out_dir / name).write_bytes((model_dir / name).read_bytes())
    write_json(out_dir / REPORT, report, indent=1)
    return report
