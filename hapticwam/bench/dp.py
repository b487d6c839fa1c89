"""``bench dp``: the latency of one Diffusion Policy replan (``predict_action_chunk``, batch 1).

:func:`dp_chunk_ms` is what the replan benchmark calls: the median wall time of ``n``
``predict_action_chunk`` calls on one synthetic observation (2 frames of 64 x 64 RGB, robot
state, 32 x 6 wrench history) after ``warmup`` untimed calls.  It times the whole replan:
image encoding of both history frames plus ``num_inference_steps`` DDIM U-Net evaluations.

Keys of ``run``: ``median_ms``, ``p10_ms``, ``p90_ms``, ``ms`` (every timed call),
``num_inference_steps``, ``size``, ``params``, ``threads``, ``n``, ``warmup``, ``torch``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hapticwam.models.diffusion_policy import DP_SIZES, DiffusionPolicy, dp_config


def example_obs(policy: DiffusionPolicy, batch: int = 1, seed: int = 0) -> dict:
    """A random observation batch of the policy's shapes (on its device)."""
    c, g = policy.cfg, torch.Generator().manual_seed(seed)
    dev = policy.device
    return {"obs_rgb": torch.randint(0, 256, (batch, c.obs_horizon, *c.image_size, 3), generator=g,
                                     dtype=torch.uint8).to(dev),
            "obs_state": torch.randn(batch, c.obs_horizon, c.state_dim, generator=g).to(dev),
            "wrench_hist": torch.randn(batch, c.wrench_history, 6, generator=g).to(dev),
            "task_id": torch.zeros(batch, dtype=torch.long).to(dev)}


def chunk_times_ms(policy: DiffusionPolicy, n: int = 20, warmup: int = 2, n_steps: int | None = None,
                   obs: dict | None = None) -> list[float]:
    """Wall times (ms) of ``n`` timed ``predict_action_chunk`` calls (CUDA synchronised)."""
    if n < 1 or warmup < 0:
        raise ValueError(f"dp_chunk_ms: need n >= 1 and warmup >= 0, got n={n}, warmup={warmup}")
    obs = obs or example_obs(policy)
    was = policy.training
    policy.eval()
    cuda = policy.device.type == "cuda"
    g = torch.Generator().manual_seed(0)
    out = []
    for i in range(warmup + n):
        if cuda:
            torch.cuda.synchronize(policy.device)
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, generator=g, n_steps=n_steps)
        if cuda:
            torch.cuda.synchronize(policy.device)
        if i >= warmup:
            out.append(1e3 * (time.perf_counter() - t0))
    policy.train(was)
    return out


def dp_chunk_ms(policy: DiffusionPolicy, n: int = 20, warmup: int = 2, n_steps: int | None = None) -> float:
    """Median milliseconds of one ``predict_action_chunk`` (batch 1) over ``n`` timed calls."""
    return float(np.median(chunk_times_ms(policy, n, warmup, n_steps)))


def add_parser(sub, parents) -> argparse.ArgumentParser:
    p = sub.add_parser("dp", parents=parents, help="Diffusion Policy replan latency (predict_action_chunk)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--size", default="tiny", choices=sorted(DP_SIZES), help="DP size (default tiny)")
    p.add_argument("--checkpoint", default=None, help="time this 'dp' checkpoint instead of fresh weights")
    p.add_argument("--n", type=int, default=20, help="timed calls (default 20)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls first (default 2)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the config's, 10)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    return p


def run(args) -> dict:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.checkpoint:
        from hapticwam.models.diffusion_policy import load_dp
        policy = load_dp(args.checkpoint)
    else:
        policy = DiffusionPolicy(dp_config(args.size))
    policy = policy.to(args.device).eval()
    ms = chunk_times_ms(policy, args.n, args.warmup, args.steps)
    return {"median_ms": float(np.median(ms)), "p10_ms": float(np.percentile(ms, 10)),
            "p90_ms": float(np.percentile(ms, 90)), "ms": ms,
            "num_inference_steps": args.steps or policy.cfg.num_inference_steps,
            "size": "checkpoint" if args.checkpoint else args.size, "checkpoint": args.checkpoint,
            "params": policy.report_params()[1], "threads": torch.get_num_threads(), "n": args.n,
            "warmup": args.warmup, "device": str(policy.device), "torch": torch.__version__}
