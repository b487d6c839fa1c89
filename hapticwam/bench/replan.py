"""``bench replan``: the latency of one HapticWAM replan (teacher, student) and of one DP replan.

Times :meth:`hapticwam.policy.replan.HapticWAMPolicy.predict_action_chunk` -- the whole replan:
observation encoding, the batched sample of ``--candidates`` chunks with ``--flow-steps`` Euler
steps, screening, selection, veto and playback -- on one observation with the shapes of the rig.
Models: the checkpoints in ``--checkpoints`` when present, else random ones of ``--size`` (random
weights cost the same time).  Targets (reported, never asserted): student <= 100 ms median on 2
CPU cores as deployed (``student_within_target``; a WAM with an action readout replans with
``PolicyConfig.readout_candidates`` / ``readout_flow_steps``) and not slower than DP
(``student_not_slower_than_dp``); the same two for the compiled student.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import time
from pathlib import Path

import numpy as np
import torch

TARGET_MS = 100.0
DEFAULT_CKPTS = Path(__file__).resolve().parents[2] / "data_samples" / "checkpoints"


def example_obs(task: str = "waffles", tactile_grid=(48, 36), seed: int = 0) -> dict:
    """An environment-shaped observation (teacher + student keys) from a synthetic episode: 64 x 64
    RGB, 48 x 36 tactile grid, 32 x 6 wrench history, as on the rig."""
    from hapticwam.configs import WindowConfig
    from hapticwam.data.episode import Episode
    from hapticwam.data.synthetic import synthetic_episode
    from hapticwam.data.windows import make_window
    ep = Episode(*synthetic_episode(task, seed, "nominal", tactile_grid=tuple(tactile_grid)), None)
    w = make_window(ep, 1.0, WindowConfig())
    return {"rgb": w["rgb"][0], "robot_state": w["robot_state"], "wrench_hist": w["wrench_hist"],
            "prev_action": w["prev_chunk"][-1].copy(), "t": 1.0, "task": task,
            **{k: w[k] for k in ("gel", "fields", "fields_prev", "contact_state")}}


def build_models(size: str = "tiny", checkpoints: str | Path | None = None):
    """``(teacher, student, source)``: loaded from ``checkpoints/{teacher,student}`` when both exist,
    else random of ``size`` (tiny: DiT width 128, 6 blocks) and its :func:`student_from_teacher`."""
    from hapticwam.configs import ModelConfig
    from hapticwam.models.wam import HapticWAM, load_wam, student_from_teacher
    ck = Path(checkpoints) if checkpoints else None
    if ck is not None and (ck / "teacher" / "config.json").is_file() and (ck / "student" / "config.json").is_file():
        return (load_wam(ck / "teacher", "teacher").eval(), load_wam(ck / "student", "student").eval(),
                f"checkpoints:{ck}")
    torch.manual_seed(0)
    teacher = HapticWAM(ModelConfig(dit_size=size), student=False).eval()
    return teacher, student_from_teacher(teacher).eval(), f"random:{size}"


def replan_times_ms(policy, obs: dict, n: int = 20, warmup: int = 2) -> tuple[float, list[float]]:
    """``(first_ms, steady_ms)``: the first replan after ``reset`` and ``n`` timed replans after
    ``warmup`` more (CUDA synchronised).  The first also self-generates the previous package, so it
    is reported apart; the steady ones reuse the previous package as in deployment."""
    if n < 1 or warmup < 0:
        raise ValueError(f"replan_times_ms: need n >= 1 and warmup >= 0, got n={n}, warmup={warmup}")
    cuda = policy.model.device.type == "cuda"
    policy.reset()

    def one() -> float:
        if cuda:
            torch.cuda.synchronize(policy.model.device)
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs)
        if cuda:
            torch.cuda.synchronize(policy.model.device)
        return 1e3 * (time.perf_counter() - t0)

    first = one()
    for _ in range(warmup):
        one()
    return first, [one() for _ in range(n)]


def add_parser(sub, parents) -> argparse.ArgumentParser:
    p = sub.add_parser("replan", parents=parents, help="HapticWAM teacher/student (and DP) replan latency",
                       description=__doc__.splitlines()[0])
    p.add_argument("--candidates", type=int, default=None,
                   help="candidate chunks per replan, with or without an action readout (default: as "
                        "deployed, PolicyConfig.sampling of the checkpoints' policy)")
    p.add_argument("--flow-steps", type=int, default=None,
                   help="Euler steps per replan, with or without an action readout (default: as deployed)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--n", type=int, default=12, help="timed replans per model (default 12, at least 10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed replans after the first (default 2)")
    p.add_argument("--size", default="tiny", help="DiT size of the random models (default tiny)")
    p.add_argument("--checkpoints", default=str(DEFAULT_CKPTS),
                   help="directory with teacher/ and student/ checkpoints to time instead (when present)")
    p.add_argument("--no-dp", action="store_true", help="skip the Diffusion Policy measurement")
    p.add_argument("--compile", action="store_true",
                   help="also time both models with compiled DiT kernels (PolicyConfig.compile; "
                        "tens of seconds to compile each)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    return p


def _timed(result: dict, name: str, policy, obs, args) -> None:
    first, ms = replan_times_ms(policy, obs, args.n, args.warmup)
    result.update({f"{name}_ms_median": float(np.median(ms)), f"{name}_ms_p90": float(np.percentile(ms, 90)),
                   f"{name}_first_ms": first, f"{name}_ms": ms})


def run(args) -> dict:
    """The bench's result dict: ``{teacher,student}_ms_median`` / ``_ms_p90`` / ``_first_ms``, the
    student references (``student_plain_ms_median``: the training-path DiT forward, against which
    ``student_fast_path_speedup`` measures the in-place inference path of :mod:`hapticwam.models.dit`;
    ``student_unmerged_lora_ms_median``, ``student_merge_speedup``), ``dp_ms_median`` when
    :mod:`hapticwam.models.diffusion_policy` exists, and with ``--compile`` ``*_compiled_ms_median``
    / ``*_compile_s`` (:mod:`hapticwam.models.compiled`).  ``--flow-steps`` defaults to the student
    checkpoint's recorded ``policy.flow_steps`` (what deployment uses;
    :func:`hapticwam.policy.replan.checkpoint_policy`), for random models to :class:`PolicyConfig`'s.
    """
    from hapticwam.models import lora
    from hapticwam.configs import PolicyConfig
    from hapticwam.policy.replan import HapticWAMPolicy, checkpoint_policy
    if args.n < 10:
        raise SystemExit(f"bench replan: --n must be >= 10 (medians over at least 10 replans), got {args.n}")
    for flag, v in (("--flow-steps", args.flow_steps), ("--candidates", args.candidates)):
        if v is not None and v < 1:
            raise SystemExit(f"bench replan: {flag} must be >= 1, got {v}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    teacher, student, source = build_models(args.size, args.checkpoints)
    ckpt = source.startswith("checkpoints:")
    deployed = checkpoint_policy(Path(args.checkpoints) / "student") if ckpt else PolicyConfig()
    # the deployed sampling (a WAM with an action readout: PolicyConfig.readout_*), or what is asked
    cfg = PolicyConfig(n_candidates=deployed.n_candidates, flow_steps=deployed.flow_steps,
                       readout_candidates=deployed.readout_candidates, readout_flow_steps=deployed.readout_flow_steps
                       ).with_sampling(args.candidates, args.flow_steps)
    obs = example_obs()
    candidates, steps = cfg.sampling(student.readout is not None)
    result = {"candidates": candidates, "flow_steps": steps, "threads": torch.get_num_threads(),
              "models": source, "device": args.device, "n": args.n, "warmup": args.warmup}
    for name, model in (("teacher", teacher), ("student", student)):
        model = model.to(args.device)
        pol = HapticWAMPolicy(model, cfg)
        result.update({f"{name}_candidates": pol.n_candidates, f"{name}_flow_steps": pol.flow_steps,
                       f"{name}_readout": model.readout is not None})
        _timed(result, name, pol, obs, args)
        result.update({f"{name}_params": model.report_params()[1],
                       f"{name}_dit": dataclasses.asdict(model.backbone.cfg)})
    # references, the same student replan: the training-path DiT forward under no_grad (no
    # in-place inference path), and the unmerged (two-path) LoRA forward on top of that
    student.backbone.fast_inference = False
    try:
        _timed(result, "student_plain", HapticWAMPolicy(student, cfg), obs, args)
        lora.set_merge_at_inference(student, False)
        try:
            _timed(result, "student_unmerged_lora", HapticWAMPolicy(student, cfg), obs, args)
        finally:
            lora.set_merge_at_inference(student, True)
    finally:
        student.backbone.fast_inference = True
    result["student_fast_path_speedup"] = result["student_plain_ms_median"] / result["student_ms_median"]
    result["student_merge_speedup"] = result["student_unmerged_lora_ms_median"] / result["student_plain_ms_median"]
    if args.compile:
        ccfg = cfg.replace(compile=True)
        for name, model in (("teacher", teacher), ("student", student)):
            pol = HapticWAMPolicy(model, ccfg)
            result[f"{name}_compile_s"] = pol.compiled.warmup_s
            _timed(result, f"{name}_compiled", pol, obs, args)
            result[f"{name}_compiled_calls"] = dict(pol.compiled.calls)
        result["student_compiled_speedup"] = result["student_ms_median"] / result["student_compiled_ms_median"]
    if not args.no_dp and importlib.util.find_spec("hapticwam.models.diffusion_policy") is not None:
        from hapticwam.bench.dp import chunk_times_ms
        from hapticwam.models.diffusion_policy import DiffusionPolicy, dp_config
        torch.manual_seed(0)
        dp = DiffusionPolicy(dp_config("tiny")).to(args.device).eval()
        ms = chunk_times_ms(dp, args.n, args.warmup)
        result.update(dp_ms_median=float(np.median(ms)), dp_ms_p90=float(np.percentile(ms, 90)), dp_ms=ms,
                      dp_num_inference_steps=dp.cfg.num_inference_steps, dp_params=dp.report_params()[1])
    result["target_ms"] = TARGET_MS
    for key in ("student", "student_compiled"):
        if f"{key}_ms_median" not in result:
            continue
        result[f"{key}_within_target"] = bool(result[f"{key}_ms_median"] <= TARGET_MS)
        if "dp_ms_median" in result:
            result[f"{key}_not_slower_than_dp"] = bool(result[f"{key}_ms_median"] <= result["dp_ms_median"])
    result["torch"] = torch.__version__
    return result
