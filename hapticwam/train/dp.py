"""Diffusion Policy baseline training (paper, Baselines): same demonstrations, no failures, no rollouts.

    report = train_dp("data/quick", "ckpt/dp", profile="quick")     # also writes out_dir/report.json

1. windows: a :class:`~hapticwam.data.windows.WindowSampler` over the nominal, successful
   episodes of the train split (``episode_paths(dir, split="train", kind="nominal")``, failed
   demonstrations dropped: Chi et al.'s DP sees no deliberate failures and no rollouts) and one
   over the val split, wrapped in :class:`DPWindows`, which adds the observation history the
   windows lack (the frame and robot state ``obs_spacing_s`` before the anchor);
2. normalisation: :class:`~hapticwam.models.diffusion_policy.DPNormalizer` (min-max to [-1, 1])
   fitted on up to ``norm_windows`` evenly spread training windows (reused from the checkpoint
   on resume); it is saved inside the checkpoint (weights buffers and ``normalizers.json``);
3. the shared :class:`~hapticwam.train.trainer.Trainer` with kind ``"dp"`` (AdamW with Chi et
   al.'s betas, warm-up + cosine, EMA, atomic checkpoints, ``metrics.jsonl``, resume);
4. ``out_dir/report.json``: initial and final validation denoising loss and the action MSE of
   DDIM-sampled chunks against the ground truth of validation windows, next to the
   repeat-last-action baseline (the last row of ``prev_chunk`` repeated 16 times).

The experiment configs (:mod:`hapticwam.configs`) have no DP section yet, so the per-profile
training settings live here in :data:`DP_TRAIN_PROFILES` (``ci`` / ``quick`` / ``standard`` / ``paper``; the
paper: 100,000 updates at batch 64, all parameters trained from scratch, 263.0 M there and
265.0 M for the ``paper`` size here); the window timing comes from the experiment profile of
the same name.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hapticwam.configs import get_profile
from hapticwam.data.episode import read_meta
from hapticwam.data.events import tick_at
from hapticwam.data.manifest import episode_paths, manifest_fingerprint
from hapticwam.data.windows import WindowSampler, action_weight, collate
from hapticwam.models.diffusion_policy import KIND, DiffusionPolicy, DPConfig, DPNormalizer, dp_config
from hapticwam.train import ddp
from hapticwam.train.checkpoint import load_checkpoint, read_checkpoint_config
from hapticwam.train.evaluation import evaluation_batches, evaluation_indices
from hapticwam.train.teacher import StepBatches
from hapticwam.train.trainer import Trainer
from hapticwam.fileio import write_json

REPORT = "report.json"
INITIAL_EVAL = "eval_initial.json"
DP_KEYS = ("obs_rgb", "obs_state", "wrench_hist", "task_id", "actions", "prev_chunk", "action_weight",
           "episode", "anchor_t")


@dataclass(frozen=True)
class DPTrainConfig:
    """Diffusion Policy training schedule (Chi et al.: AdamW 1e-4, wd 1e-6, 500 warm-up, cosine, EMA)."""
    size: str = "tiny"                # key of hapticwam.models.diffusion_policy.DP_SIZES
    steps: int = 1500
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 1e-6
    warmup: int = 100
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    bf16: bool = True                 # autocast where the device supports it (CUDA)
    log_every: int = 10
    eval_every: int = 500
    ckpt_every: int = 500
    eval_batches: int = 4
    eval_batch_size: int = 8
    norm_windows: int = 256
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "eval_every", "ckpt_every", "eval_batches",
                     "eval_batch_size", "norm_windows"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"DPTrainConfig.{name} must be an integer >= 1, got {v!r}")
        if not 0 <= self.warmup <= self.steps:
            raise ValueError(f"DPTrainConfig.warmup must be in [0, steps={self.steps}], got {self.warmup}")
        if self.lr <= 0:
            raise ValueError(f"DPTrainConfig.lr must be > 0, got {self.lr}")
        dp_config(self.size)                              # raises ValueError for an unknown size


DP_TRAIN_PROFILES: dict[str, DPTrainConfig] = {
    "ci": DPTrainConfig(steps=40, batch_size=8, lr=1e-3, warmup=4, ema_decay=0.99, log_every=5, eval_every=20,
                        ckpt_every=20, eval_batches=2, eval_batch_size=8, norm_windows=64),
    "quick": DPTrainConfig(),
    # the standard profile: the same model, 4000 updates (DP trains thousands of epochs; 1500
    # updates at batch 16 are ~4 passes over the standard dataset's windows)
    "standard": DPTrainConfig(steps=4000, eval_every=1000, ckpt_every=500),
    "paper": DPTrainConfig(size="paper", steps=100_000, batch_size=64, lr=1e-4, warmup=500, ema_decay=0.9999,
                           log_every=50, eval_every=5000, ckpt_every=5000, eval_batches=16, eval_batch_size=16,
                           norm_windows=4096),
}


def dp_train_config(profile: str) -> DPTrainConfig:
    if profile not in DP_TRAIN_PROFILES:
        raise ValueError(f"unknown profile {profile!r}; expected one of {sorted(DP_TRAIN_PROFILES)}")
    return DP_TRAIN_PROFILES[profile]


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
    """Min-max statistics of actions, robot state and wrench over up to ``n`` evenly spread windows."""
    b = collate([windows[int(i)] for i in evaluation_indices(len(windows), n)])
    return DPNormalizer.fit(b["actions"], b["obs_state"], b["wrench_hist"])


# --- evaluation ----------------------------------------------------------------------------
def _rmse_parts(err: np.ndarray) -> dict:
    rms = lambda x: float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")   # noqa: E731
    return {"rmse_pos_mm": 1e3 * rms(err[..., :3]), "rmse_rot_deg": float(np.degrees(rms(err[..., 3:6]))),
            "rmse_grip_mm": 1e3 * rms(err[..., 6])}


@torch.no_grad()
def evaluate_dp(policy: DiffusionPolicy, batches: list[dict], seed: int = 0) -> dict[str, float]:
    """Validation metrics: denoising loss (fixed noise), sampled-chunk MSE vs repeat-last-action.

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


def _write_json(path: Path, obj) -> None:
    write_json(path, obj, indent=1, default=float)


# --- training ------------------------------------------------------------------------------
def train_dp(data_dir, out_dir, profile: str = "quick", resume: bool = False, steps: int | None = None,
             config: DPTrainConfig | None = None, progress: bool = True) -> dict:
    """Train the Diffusion Policy baseline; returns the report written to ``out_dir/report.json``.

    ``config`` overrides the profile's :class:`DPTrainConfig`; ``steps`` overrides its update
    count (warm-up, eval and checkpoint intervals are clipped to it).
    """
    tc = config or dp_train_config(profile)
    if steps is not None:
        tc = dataclasses.replace(tc, steps=int(steps), warmup=min(tc.warmup, int(steps)),
                                 eval_every=min(tc.eval_every, int(steps)), ckpt_every=min(tc.ckpt_every, int(steps)))
    exp = get_profile(profile)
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

    resuming = resume and (out_dir / "config.json").is_file()
    if resuming:
        _, _, norms, _ = load_checkpoint(out_dir, expected_kind=KIND)
        normalizer = DPNormalizer.from_dict(norms)
    else:
        normalizer = fit_normalizer(train_w, tc.norm_windows)
    policy = DiffusionPolicy(cfg, normalizer)
    run_config = {**policy.checkpoint_config(), "train": dataclasses.asdict(tc), "profile": profile,
                  "window": dataclasses.asdict(exp.window), "data": data_info}
    trainer = Trainer(policy, policy.param_groups(tc.lr, tc.weight_decay), steps=tc.steps, warmup=tc.warmup,
                      ema_decay=tc.ema_decay, out_dir=out_dir, kind=KIND, config=run_config,
                      normalizers=policy.normalizers(), grad_clip=tc.grad_clip, weight_decay=tc.weight_decay,
                      bf16=tc.bf16, log_every=tc.log_every, ckpt_every=tc.ckpt_every, seed=tc.seed, desc="dp",
                      progress=progress)

    val_batches = evaluation_batches(val_w, tc.eval_batches, tc.eval_batch_size)
    evaluate = lambda m: evaluate_dp(m, val_batches, seed=tc.seed)   # noqa: E731
    init_path = out_dir / INITIAL_EVAL
    if resuming and init_path.is_file():
        initial = json.loads(init_path.read_text())
    else:
        initial = evaluate(policy)
        if ddp.is_main():
            out_dir.mkdir(parents=True, exist_ok=True)
            _write_json(init_path, initial)

    t0 = time.perf_counter()
    result = trainer.fit(StepBatches(train_w, tc.batch_size), eval_fn=evaluate, eval_every=tc.eval_every,
                         resume=resume)
    wall = time.perf_counter() - t0
    final = dict(result["eval"]) if result.get("eval") else evaluate(trainer.ema_model)
    trainable, total = policy.report_params()
    baselines = {"val_loss_decreased": bool(final["loss"] < initial["loss"]),
                 "action_sampled_beats_repeat_last": bool(final["action_mse_sampled"] < final["action_mse_repeat_last"])}
    report = {
        "kind": KIND, "profile": profile, "size": tc.size, "steps": result["step"], "batch_size": tc.batch_size,
        "data": data_info, "params": {"trainable": trainable, "total": total},
        "val_loss": {"initial": initial["loss"], "final": final["loss"]},
        "action": {k: final[k] for k in final if k.startswith("action_")},
        "initial": initial, "final": final, "baselines": baselines,
        "learning_works": baselines["val_loss_decreased"] and baselines["action_sampled_beats_repeat_last"],
        "inference": {"num_inference_steps": cfg.num_inference_steps, "n_action_steps": cfg.n_action_steps,
                      "obs_horizon": cfg.obs_horizon, "obs_spacing_s": cfg.obs_spacing_s},
        "timing": {"fit_s": wall, "train_steps_per_s": result["metrics"].get("steps_per_s")},
        "checkpoint": str(out_dir),
    }
    if ddp.is_main():
        _write_json(out_dir / REPORT, report)
    read_checkpoint_config(out_dir, expected_kind=KIND)                 # the run left a checkpoint
    return report
