"""Diffusion Policy baseline training (paper, Baselines): same demonstrations, no failures, no rollouts.

    report = train_dp("data/quick", "ckpt/dp", config=get_profile("quick"))   # also writes out_dir/report.json

Windows of the successful nominal episodes only (Chi et al.'s DP sees no deliberate failures and
no rollouts), with DP's observation history added (:class:`DPWindows`); a min-max normaliser that
travels inside the checkpoint; the shared :class:`~hapticwam.train.trainer.Trainer` with kind
``"dp"`` (AdamW with Chi et al.'s betas).  The report checks that learning works: the validation
loss falls and sampled chunks beat repeating the last action.  The paper trains 100,000 updates at
batch 64, all parameters from scratch, 263.0 M there and 265.0 M for the ``paper`` size here.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from hapticwam.configs import DPTrainConfig, ExperimentConfig, get_profile
from hapticwam.data.episode import read_meta
from hapticwam.data.events import tick_at
from hapticwam.data.manifest import episode_paths, manifest_fingerprint
from hapticwam.data.windows import WindowSampler, action_weight, collate
from hapticwam.models.diffusion_policy import KIND, DiffusionPolicy, DPConfig, DPNormalizer, dp_config
from hapticwam.checkpoint import load_checkpoint
from hapticwam.train.evaluation import evaluation_batches, evaluation_indices
from hapticwam.train.runner import Outcome, is_resuming, run_training
from hapticwam.train.teacher import StepBatches
from hapticwam.train.trainer import Trainer

DP_KEYS = ("obs_rgb", "obs_state", "wrench_hist", "task_id", "actions", "prev_chunk", "action_weight",
           "episode", "anchor_t")


# --- data ----------------------------------------------------------------------------------
class DPWindows:
    """A :class:`WindowSampler` whose windows carry Diffusion Policy's observation history.

    Item ``i`` is window ``i`` of the sampler restricted to :data:`DP_KEYS`, plus ``obs_rgb``
    (To, H, W, 3) uint8 and ``obs_state`` (To, 16): the frame / robot state at
    ``anchor - k * obs_spacing_s``, k = To-1 .. 0 (oldest first; clamped to the first sample of
    the episode), so ``obs_rgb[-1]`` is the window's current frame ``rgb[0]``.
    """

    def __init__(self, sampler: WindowSampler, cfg: DPConfig):
        if cfg.wrench_history != sampler.cfg.wrench_history:
            raise ValueError(f"DPWindows: DPConfig.wrench_history={cfg.wrench_history} but the windows hold "
                             f"{sampler.cfg.wrench_history} wrench ticks")
        self.sampler, self.cfg = sampler, cfg

    def __len__(self) -> int:
        return len(self.sampler)

    def epoch_order(self, epoch: int = 0) -> np.ndarray:
        return self.sampler.epoch_order(epoch)

    def __getitem__(self, i: int) -> dict:
        w = self.sampler[i]
        ep = self.sampler.episode(int(i) // self.sampler.cfg.windows_per_episode)
        times = w["anchor_t"] - self.cfg.obs_spacing_s * np.arange(self.cfg.obs_horizon - 1, -1, -1)
        a = ep.arrays
        if ep.has("rgb"):
            obs_rgb = a["rgb/frames"][np.maximum(tick_at(a["rgb/t"], times), 0)]
        else:
            obs_rgb = np.zeros((self.cfg.obs_horizon, *w["rgb"].shape[1:]), np.uint8)
        obs_state = a["robot/state"][np.maximum(tick_at(a["robot/t"], times), 0)].astype(np.float32)
        out = {k: w[k] for k in DP_KEYS if k in w}
        out.update(obs_rgb=obs_rgb, obs_state=obs_state)
        return out


def demonstration_paths(data_dir, split: str) -> list[str]:
    """Nominal episodes of ``split`` whose outcome is a success (what DP learns from)."""
    return [p for p in episode_paths(data_dir, split=split, kind="nominal") if action_weight(read_meta(p)) > 0]


def fit_normalizer(windows, n: int) -> DPNormalizer:
    """Min-max statistics (to [-1, 1]) of actions, robot state and wrench over up to ``n`` evenly
    spread windows; saved inside the checkpoint (weight buffers and ``normalizers.json``) and
    reused from it on resume."""
    b = collate([windows[int(i)] for i in evaluation_indices(len(windows), n)])
    return DPNormalizer.fit(b["actions"], b["obs_state"], b["wrench_hist"])


# --- evaluation ----------------------------------------------------------------------------
def _rmse_parts(err: np.ndarray) -> dict:
    rms = lambda x: float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")   # noqa: E731
    return {"rmse_pos_mm": 1e3 * rms(err[..., :3]), "rmse_rot_deg": float(np.degrees(rms(err[..., 3:6]))),
            "rmse_grip_mm": 1e3 * rms(err[..., 6])}


@torch.no_grad()
def evaluate_dp(policy: DiffusionPolicy, batches: list[dict], seed: int = 0) -> dict[str, float]:
    """Validation metrics: denoising loss (fixed noise), sampled-chunk MSE vs repeat-last-action
    (the last row of ``prev_chunk`` repeated 16 times).

    Errors in physical units over windows with ``action_weight > 0``; each batch uses the
    generator ``seed + i`` for both the loss and the DDIM draw, so two evaluations of the same
    weights agree exactly.
    """
    was = policy.training
    policy.eval()
    loss, errs = 0.0, {"sampled": [], "repeat_last": []}
    for i, b in enumerate(batches):
        tb = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) and v.dtype.kind in "biuf" else v
              for k, v in b.items()}
        l, _ = policy(tb, generator=torch.Generator().manual_seed(seed + i))
        loss += float(l)
        chunk = policy.predict_action_chunk(tb, generator=torch.Generator().manual_seed(seed + i))
        ok = np.asarray(b["action_weight"]) > 0
        gt = np.asarray(b["actions"], np.float64)[ok]                             # (b, 16, 7)
        errs["sampled"].append(chunk.double().cpu().numpy()[ok] - gt)
        last = np.asarray(b["prev_chunk"], np.float64)[ok][:, -1:]                # (b, 1, 7)
        errs["repeat_last"].append(np.broadcast_to(last, gt.shape) - gt)
    policy.train(was)
    res = {"loss": loss / len(batches)}
    for name, e in errs.items():
        err = np.concatenate(e)
        res[f"action_mse_{name}"] = float(np.mean(err ** 2)) if err.size else float("nan")
        res.update({f"action_{k}_{name}": v for k, v in _rmse_parts(err).items()})
    res["action_windows"] = float(sum(len(e) for e in errs["sampled"]))
    return res


# --- training ------------------------------------------------------------------------------
def train_dp(data_dir, out_dir, profile: str = "quick", resume: bool = False, steps: int | None = None,
             config: ExperimentConfig | None = None, progress: bool = True,
             train: DPTrainConfig | None = None) -> dict:
    """Train the Diffusion Policy baseline; returns the report written to ``out_dir/report.json``.

    Run by :func:`~hapticwam.train.runner.run_training` (initial and final :func:`evaluate_dp` on
    the val split's windows, warm-up + cosine, EMA, atomic checkpoints, ``metrics.jsonl``, resume).
    ``config``: the experiment (default: the profile ``profile``) whose ``baseline`` section
    (:class:`~hapticwam.configs.DPTrainConfig`, per profile in :data:`hapticwam.configs.PROFILES`) is
    the schedule (``train`` replaces it) and ``window`` section the window timing; ``steps``
    overrides the update count (warm-up, eval and checkpoint intervals are clipped to it).  The
    checkpoint's config records the resolved experiment (``experiment``).
    """
    exp = config if config is not None else get_profile(profile)
    if train is not None:
        exp = exp.replace(baseline=train)
    tc = exp.baseline
    if steps is not None:
        tc = dataclasses.replace(tc, steps=int(steps), warmup=min(tc.warmup, int(steps)),
                                 eval_every=min(tc.eval_every, int(steps)), ckpt_every=min(tc.ckpt_every, int(steps)))
    out_dir = Path(out_dir)
    torch.manual_seed(tc.seed)
    cfg = dp_config(tc.size, wrench_history=exp.window.wrench_history)

    train_paths, val_paths = demonstration_paths(data_dir, "train"), demonstration_paths(data_dir, "val")
    if not train_paths:
        raise ValueError(f"{data_dir}: no successful nominal training episodes (split 'train')")
    if not val_paths:
        raise ValueError(f"{data_dir}: no successful nominal validation episodes (split 'val'); "
                         f"collect with val_fraction > 0")
    train_w = DPWindows(WindowSampler(train_paths, exp.window, seed=tc.seed), cfg)
    val_w = DPWindows(WindowSampler(val_paths, exp.window, seed=tc.seed + 1), cfg)
    data_info = {"data_dir": str(data_dir), "manifest": manifest_fingerprint(data_dir),
                 "train_episodes": len(train_paths), "val_episodes": len(val_paths),
                 "train_windows": len(train_w), "val_windows": len(val_w), "kind": "nominal, successful"}

    resuming = is_resuming(out_dir, resume)
    if resuming:
        _, _, norms, _ = load_checkpoint(out_dir, expected_kind=KIND)
        normalizer = DPNormalizer.from_dict(norms)
    else:
        normalizer = fit_normalizer(train_w, tc.norm_windows)
    policy = DiffusionPolicy(cfg, normalizer)
    run_config = {**policy.checkpoint_config(), "train": dataclasses.asdict(tc), "profile": exp.name,
                  "window": dataclasses.asdict(exp.window), "data": data_info, "experiment": exp.to_dict()}
    trainer = Trainer(policy, policy.param_groups(tc.lr, tc.weight_decay), steps=tc.steps, warmup=tc.warmup,
                      ema_decay=tc.ema_decay, out_dir=out_dir, kind=KIND, config=run_config,
                      normalizers=policy.normalizers(), grad_clip=tc.grad_clip, weight_decay=tc.weight_decay,
                      bf16=tc.bf16, log_every=tc.log_every, ckpt_every=tc.ckpt_every, seed=tc.seed, desc="dp",
                      progress=progress)

    val_batches = evaluation_batches(val_w, tc.eval_batches, tc.eval_batch_size)
    evaluate = lambda m: evaluate_dp(m, val_batches, seed=tc.seed)   # noqa: E731

    def report(o: Outcome) -> dict:
        initial, final = o.initial, o.final
        trainable, total = policy.report_params()
        baselines = {"val_loss_decreased": bool(final["loss"] < initial["loss"]),
                     "action_sampled_beats_repeat_last": bool(final["action_mse_sampled"]
                                                              < final["action_mse_repeat_last"])}
        return {
            "kind": KIND, "profile": exp.name, "size": tc.size, "steps": o.result["step"], "batch_size": tc.batch_size,
            "data": data_info, "params": {"trainable": trainable, "total": total},
            "val_loss": {"initial": initial["loss"], "final": final["loss"]},
            "action": {k: final[k] for k in final if k.startswith("action_")},
            "initial": initial, "final": final, "baselines": baselines,
            "learning_works": baselines["val_loss_decreased"] and baselines["action_sampled_beats_repeat_last"],
            "inference": {"num_inference_steps": cfg.num_inference_steps, "n_action_steps": cfg.n_action_steps,
                          "obs_horizon": cfg.obs_horizon, "obs_spacing_s": cfg.obs_spacing_s},
            "timing": {"fit_s": o.fit_s, "train_steps_per_s": o.result["metrics"].get("steps_per_s")},
            "checkpoint": str(out_dir),
        }

    return run_training(trainer, StepBatches(train_w, tc.batch_size), evaluate, tc.eval_every, report,
                        resume=resume)
