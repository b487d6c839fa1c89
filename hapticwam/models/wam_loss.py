"""The teacher objective, paper Eq. (13, teacher-loss), on one window batch (``HapticWAM.forward``).

    L = λ_a L_act + λ_v L_vid + λ_c L_con + λ_w L_w + λ_e (L_evt + L_band) + L_ACC + λ_σ ||log σ||²

with the weights of Eqs. (26, train-weights), (27, aux-weights).  ``has_tactile = 0`` masks every
contact term; ACC reads the previous-package summary of a gradient-free first pass.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Mapping

import torch

from hapticwam.models.acc import acc_loss
from hapticwam.models.contact_codec import GROUPS, split_groups
from hapticwam.models.heads import band_loss, event_loss, heteroscedastic_contact_loss, uncertainty_reg
from hapticwam.models.wam_obs import randn, to_tensors

if TYPE_CHECKING:
    from hapticwam.models.wam import HapticWAM

LOSS_TERMS = ("l_act", "l_vid", "l_con", "l_w", "l_evt", "l_band", "l_acc", "l_sigma")


def weighted_mean(per_sample: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Σ w_b x_b / max(Σ w_b, 1); samples with w = 0 contribute neither value nor gradient."""
    x = torch.where(w > 0, per_sample, torch.zeros_like(per_sample))
    return (x * w).sum() / w.sum().clamp(min=1.0)


def teacher_loss(model: "HapticWAM", batch: Mapping, generator: torch.Generator | None = None):
    """Eq. (13) on a window batch -> ``(loss, metrics)`` (floats)."""
    cfg = model.cfg
    b = to_tensors(batch, model.device)
    x0, rgb0 = model.targets(b)                                            # (B, 10, ...), (B, 16, 8, 8)
    B, dev = x0.shape[0], x0.device
    obs = model.encode_observation(b, rgb0=rgb0)
    has_t = b["has_tactile"].float().reshape(B)
    noise = randn(x0.shape, generator, dev)
    tau = model.flow.sample_tau(B, generator=generator,
                                device=generator.device if generator is not None else dev).to(dev)
    x_tau = model.flow.add_noise(x0, noise, tau)

    # ACC two-pass: a gradient-free sample (ACC fed a noisy target summary) gives c̄
    acc_out = model.run_acc(obs, model.two_pass_summary(obs, x0[:, model.sl_contact], generator))

    v, h_c = model.denoise(obs, x_tau, tau, acc_out)                       # (B, 10, ...), (B, 3, T, W)
    v_star = model.flow.target(x0, noise)
    sq = (v - v_star) ** 2
    # L_act / L_vid: velocity MSEs, weighted per sample (failed demonstrations: action_weight 0)
    w_act = b["action_weight"].float().reshape(B)
    w_vid = b["has_rgb"].float().reshape(B) if "has_rgb" in b else torch.ones(B, device=dev)
    l_act = weighted_mean(model.action_loss(sq[:, model.sl_action]), w_act)
    l_vid = weighted_mean(sq[:, model.sl_video].flatten(1).mean(1), w_vid)

    # contact terms on x̂0 = x_τ − τ v, Eq. (6, flow-prediction): L_con, Eq. (12, contact-loss), with
    # the squared residual averaged over each group's values; L_w the arm-wrench group's mean
    # squared error; the event head's CE and the packed event band's MSE
    x0_hat_c = model.flow.x0_estimate(x_tau[:, model.sl_contact], tau, v[:, model.sl_contact])
    x0_c = x0[:, model.sl_contact]
    ev_logits, log_sigma = model.heads(h_c)                                # (B, 3, 5), (B, 3, 7)
    l_con = heteroscedastic_contact_loss(x0_hat_c, x0_c, log_sigma, nu=cfg.nu, valid_mask=has_t,
                                         normalize=True)
    arm = GROUPS.index("arm_wrench")
    d_arm = ((split_groups(x0_hat_c)[arm] - split_groups(x0_c)[arm]) ** 2).mean(-1)   # (B, 3)
    l_w = weighted_mean(d_arm.mean(1), has_t)
    event = b["c_event"].long()
    l_evt = event_loss(ev_logits, event, valid_mask=has_t)
    l_band = band_loss(x0_hat_c, event, valid_mask=has_t)
    l_sigma = uncertainty_reg(log_sigma, valid_mask=has_t)
    keep = has_t > 0
    if bool(keep.any()):                                                   # ACC labels need tactile
        l_acc = acc_loss(acc_out.rows(keep), b["c_contact"].float().reshape(B)[keep],
                         event[keep, 0], lambda_g=cfg.lambda_g, lambda_e=cfg.lambda_e)
    else:
        l_acc = x0.new_zeros(())
    loss = (cfg.lambda_a * l_act + cfg.lambda_v * l_vid + cfg.lambda_c * l_con + cfg.lambda_w * l_w
            + cfg.lambda_e * (l_evt + l_band) + l_acc + cfg.lambda_sigma * l_sigma)
    with torch.no_grad():
        evt_acc = weighted_mean((ev_logits.argmax(-1) == event).float().mean(1), has_t)
    terms = dict(l_act=l_act, l_vid=l_vid, l_con=l_con, l_w=l_w, l_evt=l_evt, l_band=l_band,
                 l_acc=l_acc, l_sigma=l_sigma)
    metrics = {"loss": float(loss.detach())}
    metrics.update({k: float(t.detach()) for k, t in terms.items()})
    metrics.update(tau=float(tau.mean()), acc_gate=float(acc_out.gate.detach().mean()),
                   evt_acc=float(evt_acc), mu_abs=float(model.acc.mu.detach().abs().mean()))
    return loss, metrics
