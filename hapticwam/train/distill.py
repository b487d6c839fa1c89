"""Haptic-Imagination Distillation (paper Algorithm 1, Eqs. (21, hid-w)-(25, student-loss)): tactile teacher -> student.

    report = distill("ckpt/teacher", "data/quick", "ckpt/student", rollouts=["data/rollouts"], profile="quick")

Per minibatch (:class:`HIDObjective`): 1. the student's view of the window drops the tactile keys;
2. the frozen teacher samples one candidate without gradients (its ACC input by the two-pass
recipe it was trained with) and its contact frames are re-packed into a valid package pack(ĉ^T);
3. both models' velocities are taken at one shared x_τ, Eq. (4, flow), built from the recorded
video and actions and the teacher's package; 4. the loss is Eq. (25) with ω_j of Eq. (21) and
the weights of Eq. (28, student-weights).  L_traj and L_evt^S use tactile windows only, L_beh
every window (failed rollouts too: the expert query), L_con^ro detached hidden states;
``action_only=True`` drops L_traj and L_evt^S alone.  The teacher sits outside the module tree,
so every Trainer checkpoint is a plain student checkpoint (:func:`~hapticwam.models.wam.load_wam`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hapticwam.configs import DistillConfig, ExperimentConfig, ModelConfig, get_profile
from hapticwam.models import layout as L
from hapticwam.models.acc import ACCOutput, acc_loss
from hapticwam.models.contact_codec import GROUPS, split_groups
from hapticwam.models.heads import heteroscedastic_contact_loss, hid_step_weights
from hapticwam.models.lora import merge_lora_
from hapticwam.models.wam_loss import weighted_mean
from hapticwam.models.wam_obs import randn, to_tensors
from hapticwam.models.wam import N_GEN, TACTILE_KEYS, HapticWAM, ObsEncoding, load_wam, student_from_teacher
from hapticwam.checkpoint import CheckpointError, read_checkpoint_config
from hapticwam.train.evaluation import baseline_comparisons, evaluate_teacher, evaluation_batches, window_samplers
from hapticwam.train.runner import Outcome, is_resuming, run_training
from hapticwam.train.teacher import EVENT_REPORT_KEYS, StepBatches
from hapticwam.train.trainer import Trainer

KIND = "student"
TEACHER_KIND = "teacher"
HID_TERMS = ("l_traj", "l_evt_kl", "l_beh", "l_acc", "l_act", "l_vid", "l_w", "l_con_ro")
OMEGA_KEYS = ("omega_min", "omega_max", "omega_mean")
TEACHER_COMPARE = ("action_mse_sampled", "action_mse_x0", "action_mse_repeat_last", "event_accuracy",
                   "event_macro_f1")
_FRAME = (L.LATENT_C, L.LATENT_H, L.LATENT_W)


def student_view(batch: Mapping) -> dict:
    """The student's half of a paired observation: the batch without the tactile observations."""
    return {k: v for k, v in batch.items() if k not in TACTILE_KEYS}


def step_weights(event_logits: torch.Tensor, log_sigma: torch.Tensor, cfg: DistillConfig) -> torch.Tensor:
    """ω_j (Eq. hid-w) from the teacher's heads ``(B, J, 5)``, ``(B, J, 7)`` -> ``(B, J)``, no gradient.
    With (η, ρ) = (4, 1) it lies in ``[exp(-σ̄), 5 exp(-σ̄)]`` (Eq. gap-weight)."""
    return hid_step_weights(event_logits, log_sigma, eta=cfg.eta, rho=cfg.rho)


# --- the denoiser at a given x_τ, τ ---------------------------------------------------------------

class Prediction(NamedTuple):
    v: torch.Tensor              # (B, 10, 16, 8, 8) velocities of the generated frames
    x0_contact: torch.Tensor     # (B, 3, 16, 8, 8) x̂0 = x_τ - τ v on the contact frames
    h_contact: torch.Tensor      # (B, 3, T, width) contact-frame hidden states
    event_logits: torch.Tensor   # (B, 3, 5) ψ_e(h^c)
    log_sigma: torch.Tensor      # (B, 3, 7) ψ_σ(h^c)


def predict_at(model: HapticWAM, obs: ObsEncoding, x_tau: torch.Tensor, tau: torch.Tensor,
               acc_out: ACCOutput | None) -> Prediction:
    """Run ``model``'s denoiser at the noisy chunk ``x_tau (B, 10, 16, 8, 8)`` and level ``tau (B,)``."""
    v, h_c = model.denoise(obs, x_tau, tau, acc_out)
    x0_c = model.flow.x0_estimate(x_tau[:, model.sl_contact], tau, v[:, model.sl_contact])
    ev, log_sigma = model.heads(h_c)
    return Prediction(v, x0_c, h_c, ev, log_sigma)


class TeacherTargets(NamedTuple):
    package: torch.Tensor        # (B, 3, 16, 8, 8) pack(ĉ^T): the sample unpacked and re-packed
    frames: torch.Tensor         # (B, 3, 16, 8, 8) the raw sampled contact frames
    event_logits: torch.Tensor   # (B, 3, 5)
    event_probs: torch.Tensor    # (B, 3, 5) p̂^T
    log_sigma: torch.Tensor      # (B, 3, 7) log σ^T per output group
    acc: ACCOutput               # the teacher's ACC (also used for v^T)


@torch.no_grad()
def teacher_targets(teacher: HapticWAM, obs: ObsEncoding, x0_contact: torch.Tensor, n_steps: int,
                    generator: torch.Generator | None = None) -> TeacherTargets:
    """One frozen-teacher sample per window (``n_steps`` Euler steps, one candidate)."""
    B, dev = x0_contact.shape[0], x0_contact.device
    acc = teacher.run_acc(obs, teacher.two_pass_summary(obs, x0_contact, generator))
    x, h_c = teacher.integrate(obs, acc, randn((B, N_GEN) + _FRAME, generator, dev), n_steps)
    ev, log_sigma = teacher.heads(h_c)
    frames = x[:, teacher.sl_contact]
    package = teacher.codec.pack(teacher.codec.unpack(frames))
    return TeacherTargets(package, frames, ev, ev.softmax(-1), log_sigma, acc)


# --- the objective ---------------------------------------------------------------------------

class _Frozen:
    """Holds the frozen teacher outside the module tree: not a parameter or state_dict entry of
    the objective, and shared (not copied) by deep copies such as the Trainer's EMA model."""

    def __init__(self, module: nn.Module):
        self.module = module

    def __deepcopy__(self, memo):
        return self


class HIDObjective(nn.Module):
    """``forward(batch) -> (loss, metrics)`` of Haptic-Imagination Distillation (module docstring).

    ``student`` is trained; ``teacher`` is frozen in place (``eval()``, ``requires_grad_(False)``).
    ``model_cfg`` supplies ν and the ACC weights λ_g, λ_e (default: the student's config).
    ``state_dict`` / ``load_state_dict`` are the student's, so checkpoints load with ``load_wam``.
    """

    def __init__(self, student: HapticWAM, teacher: HapticWAM, cfg: DistillConfig | None = None,
                 model_cfg: ModelConfig | None = None, action_only: bool = False):
        super().__init__()
        if not student.student:
            raise ValueError("HIDObjective: the `student` argument is a teacher model (student=False)")
        if teacher.student:
            raise ValueError("HIDObjective: the `teacher` argument is a student model; HID needs the tactile teacher")
        if student.codec_scales.to_dict() != teacher.codec_scales.to_dict():
            raise ValueError("HIDObjective: student and teacher pack contact in different units (codec scales); "
                             "build the student with student_from_teacher")
        sv, tv = student.vae.state_dict(), teacher.vae.state_dict()
        if sv.keys() != tv.keys() or not all(torch.equal(sv[k].cpu(), tv[k].cpu()) for k in sv):
            raise ValueError("HIDObjective: student and teacher must share the frozen VAE (paired observations "
                             "use one latent of the current frame)")
        self.student = student
        self.cfg = cfg or DistillConfig()
        self.model_cfg = model_cfg or student.cfg
        self.action_only = bool(action_only)
        teacher.eval().requires_grad_(False)
        self._frozen = _Frozen(teacher)

    @property
    def teacher(self) -> HapticWAM:
        return self._frozen.module

    # the objective's state is the student's
    def state_dict(self, *args, **kwargs):
        return self.student.state_dict(*args, **kwargs)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        return self.student.load_state_dict(state_dict, strict=strict, assign=assign)

    def step_weights(self, event_logits: torch.Tensor, log_sigma: torch.Tensor) -> torch.Tensor:
        return step_weights(event_logits, log_sigma, self.cfg)

    def forward(self, batch: Mapping, generator: torch.Generator | None = None):
        s, t, dc, mc = self.student, self.teacher, self.cfg, self.model_cfg
        if t.device != s.device:
            t.to(s.device)
        t.eval()
        b = to_tensors(batch, s.device)
        x0, rgb0 = s.targets(b)                                                # (B, 10, 16, 8, 8), (B, 16, 8, 8)
        B, dev = x0.shape[0], x0.device
        gdev = generator.device if generator is not None else dev
        has_t = b["has_tactile"].float().reshape(B)
        tact = has_t > 0
        x0_c = x0[:, s.sl_contact]                                             # (B, 3, 16, 8, 8) recorded package

        # 1-2. paired observations; frozen-teacher contact, events and uncertainty
        obs_s = s.encode_observation(student_view(b), rgb0=rgb0)
        with torch.no_grad():
            obs_t = t.encode_observation(b, rgb0=rgb0)
            tt = teacher_targets(t, obs_t, x0_c, dc.teacher_flow_steps, generator)
            c_tgt = torch.where(tact[:, None, None, None, None], tt.package, x0_c)   # (B, 3, 16, 8, 8)
            omega = self.step_weights(tt.event_logits, tt.log_sigma)              # (B, 3)

        # 3. shared noise and noise level; both velocities at the same x_τ
        x_tgt = torch.cat([x0[:, s.sl_video], c_tgt, x0[:, s.sl_action]], 1)   # (B, 10, 16, 8, 8)
        noise = randn(x0.shape, generator, dev)
        tau = s.flow.sample_tau(B, generator=generator, device=gdev).to(dev)   # (B,)
        x_tau = s.flow.add_noise(x_tgt, noise, tau)
        with torch.no_grad():
            v_t, _ = t.denoise(obs_t, x_tau, tau, tt.acc)                      # (B, 10, 16, 8, 8)
        acc_s = s.run_acc(obs_s, s.two_pass_summary(obs_s, x0_c, generator))
        pred = predict_at(s, obs_s, x_tau, tau, acc_s)

        # 4. HID terms
        err_c = ((pred.x0_contact - c_tgt) ** 2).flatten(2).mean(-1)           # (B, 3)
        l_traj = weighted_mean((omega * err_c).sum(1), has_t)
        kl = F.kl_div(pred.event_logits.log_softmax(-1), tt.event_probs, reduction="none").sum(-1)   # (B, 3)
        l_evt_kl = weighted_mean(kl.mean(1), has_t)
        act = s.sl_action
        l_beh = s.action_loss((pred.v[:, act] - v_t[:, act]) ** 2).mean()

        # ground-truth terms (failed episodes: action_weight 0)
        sq = (pred.v - s.flow.target(x_tgt, noise)) ** 2
        w_vid = b["has_rgb"].float().reshape(B) if "has_rgb" in b else torch.ones(B, device=dev)
        l_act = weighted_mean(s.action_loss(sq[:, act]), b["action_weight"].float().reshape(B))
        l_vid = weighted_mean(sq[:, s.sl_video].flatten(1).mean(1), w_vid)
        arm = GROUPS.index("arm_wrench")
        d_arm = ((split_groups(pred.x0_contact)[arm] - split_groups(x0_c)[arm]) ** 2).mean(-1)   # (B, 3)
        l_w = weighted_mean(d_arm.mean(1), has_t)

        # ACC auxiliaries (α ≡ 1) and the uncertainty readout on detached hidden states
        if bool(tact.any()):
            l_acc = acc_loss(acc_s._replace(gate=acc_s.gate[tact], event_logits=acc_s.event_logits[tact]),
                             b["c_contact"].float().reshape(B)[tact], b["c_event"].long()[tact, 0],
                             lambda_g=mc.lambda_g, lambda_e=mc.lambda_e)
        else:                                                                  # keeps every ACC parameter in the graph
            l_acc = 0.0 * (acc_s.gate.sum() + acc_s.event_logits.sum())
        log_sigma_ro = s.heads.sigma(pred.h_contact.detach())                  # (B, 3, 7)
        l_con_ro = heteroscedastic_contact_loss(pred.x0_contact.detach(), x0_c, log_sigma_ro, nu=mc.nu,
                                                valid_mask=has_t, normalize=True)

        loss = (l_beh + l_acc + dc.lambda_gt * (l_act + l_vid + l_w) + dc.lambda_sigma_ro * l_con_ro)
        if not self.action_only:
            loss = loss + l_traj + l_evt_kl

        with torch.no_grad():
            pairs = tact if bool(tact.any()) else torch.ones_like(tact)
            om = omega[pairs]
            sigma_bar = tt.log_sigma[pairs].exp().mean(-1)
            event_mass = 1.0 - tt.event_probs[pairs][..., 0]
        terms = dict(l_traj=l_traj, l_evt_kl=l_evt_kl, l_beh=l_beh, l_acc=l_acc, l_act=l_act, l_vid=l_vid,
                     l_w=l_w, l_con_ro=l_con_ro)
        metrics = {"loss": float(loss.detach())}
        metrics.update({k: float(v.detach()) for k, v in terms.items()})
        metrics.update(omega_min=float(om.min()), omega_max=float(om.max()), omega_mean=float(om.mean()),
                       teacher_sigma_bar=float(sigma_bar.mean()), teacher_event_mass=float(event_mass.mean()),
                       tau=float(tau.mean()), acc_gate=float(acc_s.gate.detach().mean()))
        return loss, metrics


@torch.no_grad()
def hid_validation(objective: HIDObjective, batches: list, seed: int = 0) -> dict[str, float]:
    """The HID terms on fixed validation batches (noise seeded per batch): term means over
    batches, ω min / max over all batches and its mean of batch means."""
    was = objective.training
    objective.eval()
    rows = [objective(b, generator=torch.Generator().manual_seed(seed + i))[1] for i, b in enumerate(batches)]
    objective.train(was)
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["omega_min"] = min(r["omega_min"] for r in rows)
    out["omega_max"] = max(r["omega_max"] for r in rows)
    return out


def evaluate_student(objective: HIDObjective, batches: list, n_batches: int, seed: int = 0,
                     n_steps: int | None = None) -> dict[str, float]:
    """The shared offline evaluation of the student plus the HID terms (``"hid/"`` keys)."""
    out = evaluate_teacher(objective.student, batches, n_batches, n_steps=n_steps, seed=seed)
    out.update({f"hid/{k}": v for k, v in hid_validation(objective, batches, seed).items()})
    return out


# --- checkpoints and data ----------------------------------------------------------------------

def load_teacher(ckpt_dir) -> HapticWAM:
    """The tactile teacher of a kind-"teacher" checkpoint (a student checkpoint is refused by name)."""
    model = load_wam(ckpt_dir, expected_kind=TEACHER_KIND)
    if model.student:
        raise CheckpointError(f"{ckpt_dir}: a 'teacher' checkpoint holding a student model (config student=true); "
                              f"HID needs the tactile teacher")
    return model


def load_student(ckpt_dir) -> HapticWAM:
    """The distilled student of a kind-"student" checkpoint (a teacher checkpoint is refused by name)."""
    model = load_wam(ckpt_dir, expected_kind=KIND)
    if not model.student:
        raise CheckpointError(f"{ckpt_dir}: a 'student' checkpoint holding a teacher model (config student=false)")
    return model


def _split_eval(flat: dict) -> tuple[dict, dict]:
    """A flat evaluation dict -> (student metrics, HID metrics)."""
    return ({k: v for k, v in flat.items() if not k.startswith("hid/")},
            {k[4:]: v for k, v in flat.items() if k.startswith("hid/")})


def _check_resumable(out_dir: Path, action_only: bool) -> None:
    doc = read_checkpoint_config(out_dir, expected_kind=KIND)
    saved = bool(doc["config"].get("action_only", False))
    if saved != action_only:
        raise CheckpointError(f"{out_dir}: the run there has action_only={saved}, this one action_only={action_only}; "
                              f"resume with the same setting or use a new out_dir")


# --- the run -----------------------------------------------------------------------------------

def distill(teacher_dir, data_dir, out_dir, rollouts=(), profile: str = "quick", resume: bool = False,
            action_only: bool = False, config: ExperimentConfig | None = None, progress: bool = True) -> dict:
    """Distil the teacher checkpoint ``teacher_dir`` into a student in ``out_dir``; returns the
    report written to ``out_dir/report.json``.  ``config`` overrides the named ``profile``."""
    exp = config or get_profile(profile)
    dc, tc = exp.distill, exp.train
    out_dir = Path(out_dir)
    if out_dir.resolve() == Path(teacher_dir).resolve():
        raise ValueError(f"distill: out_dir {out_dir} is the teacher checkpoint; choose another directory")
    teacher = load_teacher(teacher_dir)
    resuming = is_resuming(out_dir, resume)
    if resuming:
        _check_resumable(out_dir, bool(action_only))
    torch.manual_seed(dc.seed)
    train_s, val_s, data_info = window_samplers(exp, data_dir, tuple(rollouts), seed=exp.distill.seed)

    student = student_from_teacher(teacher)            # inherits the teacher's LoRA, then the teacher is
    merge_lora_(teacher.backbone)                      # frozen for good: fold its adapters (faster targets)
    objective = HIDObjective(student, teacher, dc, action_only=action_only)
    steps = dc.steps
    run_config = {**student.checkpoint_config(), "profile": exp.name, "experiment": exp.to_dict(),
                  "stage": "distill", "action_only": bool(action_only), "teacher_dir": str(teacher_dir),
                  "data": data_info}
    trainer = Trainer(objective, student.param_groups(dc), steps=steps, warmup=min(dc.warmup, steps),
                      ema_decay=dc.ema_decay, out_dir=out_dir, kind=KIND, config=run_config,
                      normalizers=student.normalizers(), grad_clip=tc.grad_clip, weight_decay=tc.weight_decay,
                      bf16=tc.bf16, log_every=dc.log_every, ckpt_every=dc.ckpt_every, seed=dc.seed,
                      desc="distill-action-only" if action_only else "distill", progress=progress)

    val_batches = evaluation_batches(val_s, tc.eval_batches, dc.batch_size)
    evaluate = lambda m: evaluate_student(m, val_batches, tc.eval_batches, seed=dc.seed,   # noqa: E731
                                          n_steps=tc.offline_flow_steps)
    initial_doc = lambda: {"student": evaluate(objective),                                  # noqa: E731
                           "teacher": evaluate_teacher(teacher, val_batches, tc.eval_batches, seed=dc.seed,
                                                       n_steps=tc.offline_flow_steps)}

    def report(o: Outcome) -> dict:
        initial, initial_hid = _split_eval(o.initial["student"])
        final, final_hid = _split_eval(o.final)
        teacher_val = o.initial["teacher"]
        trainable, total = student.report_params()
        terms = sorted(k for k in initial if k == "loss" or k.startswith("l_"))
        train_m = o.result["metrics"]
        doc = {
            "kind": KIND, "profile": exp.name, "stage": "distill", "action_only": bool(action_only),
            "steps": o.result["step"], "batch_size": dc.batch_size, "teacher": str(teacher_dir), "data": data_info,
            "hid": {"eta": dc.eta, "rho": dc.rho, "lambda_gt": dc.lambda_gt, "lambda_sigma_ro": dc.lambda_sigma_ro,
                    "teacher_flow_steps": dc.teacher_flow_steps,
                    "terms": [k for k in HID_TERMS if not (action_only and k in ("l_traj", "l_evt_kl"))]},
            "params": {"trainable": trainable, "total": total},
            "val_loss": {k: {"initial": initial[k], "final": final[k]} for k in terms},
            "val_hid": {k: {"initial": initial_hid[k], "final": final_hid[k]} for k in ("loss",) + HID_TERMS},
            "omega": {"val": {k[6:]: final_hid[k] for k in OMEGA_KEYS},
                      "train": {k[6:]: train_m[k] for k in OMEGA_KEYS if k in train_m}},
            "event": {k: final.get(k) for k in EVENT_REPORT_KEYS},
            "action": {k: final[k] for k in final if k.startswith("action_")},
            "teacher_val": {k: teacher_val.get(k) for k in TEACHER_COMPARE},
            "initial": initial, "final": final, "baselines": baseline_comparisons(final),
            "timing": {"fit_s": o.fit_s, "train_steps_per_s": train_m.get("steps_per_s")},
            "checkpoint": str(out_dir),
        }
        doc["learning_works"] = doc["baselines"]["learning_works"]
        return doc

    # the Trainer evaluates the EMA student at the last step (same fixed batches and noise)
    return run_training(trainer, StepBatches(train_s, dc.batch_size), evaluate, dc.eval_every, report,
                        resume=resume, initial=initial_doc)


def add_parser(sub):
    """``hapticwam distill`` (the registration pattern: :mod:`hapticwam.cliargs`)."""
    from hapticwam.cliargs import training_parser
    ds = training_parser(sub, "distill", "Haptic-Imagination Distillation of a student from a teacher",
                         inputs=(("--teacher", "teacher checkpoint directory (kind 'teacher')"),
                                 ("--data", "dataset directory (train split for training, val for reports)")),
                         out="student checkpoint directory")
    ds.add_argument("--rollouts", nargs="*", default=[], metavar="DIR",
                    help="rollout dataset directories; all their episodes are training data")
    ds.add_argument("--action-only", action="store_true",
                    help="ablation: drop the contact (L_traj) and event (KL) distillation terms")
    return ds


def run(args) -> int:
    import json
    from hapticwam.cliargs import resolve_config
    report = distill(args.teacher, args.data, args.out, rollouts=tuple(args.rollouts or ()),
                     config=resolve_config(args), resume=args.resume, action_only=args.action_only)
    print(json.dumps(report, indent=1, default=str))
    return 0
