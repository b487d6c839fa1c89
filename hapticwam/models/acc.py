"""Anticipatory Contact Coupling, paper Eqs. (14, acc-e)-(20, acc-loss): from leading signals and the
package imagined at the previous replan, a gate and an event distribution that bias the backbone's
self-attention to haptic keys.  The formulas are :class:`ACC`'s; :func:`acc_loss` is Eq. (20).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from hapticwam.data import schema
from hapticwam.models.contact_codec import SUMMARY_DIM, ContactCodec
from hapticwam.models.hht import HHTNorm, mlp
from hapticwam.models.layout import OBS_GEL, OBS_MECH, OBS_RGB, Layout, token_frame_types

N_CHANGE = schema.N_FINGERS * schema.N_MECH      # reactive-gate input features (16)


class ACCOutput(NamedTuple):
    gate: torch.Tensor              # (B,) g = α g_ant + (1 - α) g_react
    g_ant: torch.Tensor             # (B,)
    g_react: torch.Tensor | None    # (B,) teacher only, None for the student
    alpha: torch.Tensor             # (B,) ones for the student
    p_evt: torch.Tensor             # (B, 5)
    event_logits: torch.Tensor      # (B, 5)
    key_bias: torch.Tensor          # (B, N) b(p) g on haptic tokens, 0 elsewhere
    key_bias_scale: torch.Tensor    # (depth,) μ_ℓ

    def rows(self, rows: torch.Tensor) -> "ACCOutput":
        """The per-sample fields indexed by ``rows`` (bool mask or indices); μ is shared."""
        return self._replace(**{k: getattr(self, k)[rows] for k in self._fields
                                if k != "key_bias_scale" and getattr(self, k) is not None})


def mean_abs_field_change(fields: torch.Tensor, fields_prev: torch.Tensor,
                          mech_scale: torch.Tensor | tuple[float, ...] | None = None) -> torch.Tensor:
    """``(B, 2, 8, H, W)`` x 2 -> ``(B, 16)``: mean |X_t - X_{t-1}| per finger and channel,
    divided by the per-channel scale (default ``HHTNorm().mech_scale``); NaN counts as 0."""
    scale = torch.as_tensor(mech_scale if mech_scale is not None else HHTNorm().mech_scale,
                            dtype=torch.float32, device=fields.device)
    d = torch.nan_to_num(fields.float() - fields_prev.float()).abs().mean((-2, -1))   # (B, 2, 8)
    return (d / scale).flatten(1)


def package_summary(frames: torch.Tensor, codec: ContactCodec | None = None, step: int = 0) -> torch.Tensor:
    """Packed package ``(B, 3, 16, 8, 8)`` -> ``c̄`` ``(B, SUMMARY_DIM)`` from step ``step``."""
    return (codec or ContactCodec()).summarize(frames[:, step])


@torch.no_grad()
def noisy_package_summary(target_frames: torch.Tensor, codec: ContactCodec | None = None,
                          tau_max: float = 0.5, step: int = 0,
                          generator: torch.Generator | None = None) -> torch.Tensor:
    """Inner-pass ``c̄`` ``(B, SUMMARY_DIM)``: the ground-truth package ``(B, 3, 16, 8, 8)``
    noised as in rectified flow, ``(1 - τ) x_0 + τ ε`` with ``τ ~ U(0, tau_max)`` per sample,
    then summarised; no gradients."""
    if not 0.0 <= tau_max <= 1.0:
        raise ValueError(f"noisy_package_summary: tau_max must be in [0, 1], got {tau_max}")
    x0 = target_frames[:, step].float()                                       # (B, 16, 8, 8)
    B = x0.shape[0]
    tau = torch.rand(B, generator=generator).to(x0.device) * tau_max          # (B,)
    eps = torch.randn(x0.shape, generator=generator).to(x0.device)
    t = tau[:, None, None, None]
    return (codec or ContactCodec()).summarize((1 - t) * x0 + t * eps)


class ACC(nn.Module):
    """Anticipatory Contact Coupling for a ``tactile`` teacher or a student sequence.

    ``tokens_per_frame`` T and ``depth`` (backbone blocks) size the key bias and μ;
    ``vis_dim`` is the width of the tokens pooled for ``z̄_vis``; ``wrench_dim`` the width of
    the pooled wrench encoding.

    A fusion MLP φ maps ``[E_w(w) pooled, z̄_vis, MLP(a_prev), MLP(c̄_{t+1|t-1})]`` to ``u_t``;

    * ``g_ant = sigmoid(W_g u)``, ``p_evt = softmax(W_e u)``, ``α = sigmoid(W_α u)``;
    * teacher (``tactile=True``): ``g_react = sigmoid(MLP(mean |ΔX|))`` over the 2 x 8 per-finger,
      per-channel mean absolute tactile-field changes (:func:`mean_abs_field_change`), and
      ``g = α g_ant + (1 - α) g_react``; student (``tactile=False``): ``α ≡ 1``, ``g = g_ant``;
    * ``b(p) = Σ_e p_e softplus(ζ_e)`` (ζ learned, zero-initialised);
    * ``key_bias[b, n] = b(p_b) g_b`` on the tokens of the layout's haptic frames
      (``Layout.haptic``: teacher gel, mech, contact; student proprio, contact), 0 elsewhere;
    * ``key_bias_scale = μ`` (one per backbone block, zero-initialised).

    The backbone adds ``key_bias_scale[ℓ] * key_bias[:, None, None, :]`` to the pre-softmax
    self-attention scores of block ℓ (Eq. (18, acc-bias)).

    ``z̄_vis`` pools the backbone's input tokens ``(B, N, vis_dim)`` over the rgb0 frame (student)
    or rgb0 + gel + mech frames (teacher).  The previous-package summary ``c̄`` is
    ``ContactCodec.summarize`` of one packed step of the package imagined at the previous replan
    (:func:`package_summary`, default step 0, the nearest future step): event band means, channel
    means of the ΔD/ΔF^z/mask channels, CoP bump peaks, slip and the three wrenches, all in
    packed units (``SUMMARY_DIM`` = 35).  Zeros are the "no package" input.

    Two-pass training: pass 1 runs without gradients with ``c̄ = noisy_package_summary(target)``
    (a noised ground-truth package ends the recursion); pass 2 uses
    ``package_summary(pass-1 sample)``.  At deployment ``c̄`` is the previous replan's package.
    """

    def __init__(self, tokens_per_frame: int, depth: int, vis_dim: int, wrench_dim: int = 64,
                 hidden: int = 128, tactile: bool = True, chunk_len: int = 16,
                 norm: HHTNorm | None = None):
        super().__init__()
        if tokens_per_frame < 1 or depth < 1:
            raise ValueError(f"ACC: tokens_per_frame and depth must be >= 1, got {tokens_per_frame}, {depth}")
        norm = norm or HHTNorm()
        self.tactile, self.tokens_per_frame, self.depth = tactile, tokens_per_frame, depth
        self.layout = Layout.teacher() if tactile else Layout.student()
        ft = token_frame_types(self.layout, tokens_per_frame)                 # (N,)
        haptic = torch.zeros(self.layout.n_frames, dtype=torch.bool)
        haptic[self.layout.haptic] = True
        self.register_buffer("haptic_tokens", haptic.repeat_interleave(tokens_per_frame).float(),
                             persistent=False)                                # (N,)
        vis_types = (OBS_RGB, OBS_GEL, OBS_MECH) if tactile else (OBS_RGB,)
        vis = torch.isin(ft, torch.tensor(vis_types))
        self.register_buffer("vis_tokens", vis.float() / vis.sum(), persistent=False)  # (N,) pooling weights
        self.register_buffer("action_offset", torch.tensor(norm.action_offset), persistent=False)
        self.register_buffer("action_scale", torch.tensor(norm.action_scale), persistent=False)

        self.vis_norm = nn.LayerNorm(vis_dim)
        self.chunk_mlp = mlp(chunk_len * schema.ACTION_DIM, hidden, hidden)
        self.package_mlp = mlp(SUMMARY_DIM, hidden, hidden)
        self.phi = mlp(wrench_dim + vis_dim + 2 * hidden, hidden, hidden)
        self.w_g = nn.Linear(hidden, 1)
        self.w_e = nn.Linear(hidden, schema.N_EVENTS)
        self.w_alpha = nn.Linear(hidden, 1) if tactile else None
        self.react = mlp(N_CHANGE, 32, 1) if tactile else None
        self.zeta = nn.Parameter(torch.zeros(schema.N_EVENTS))
        self.mu = nn.Parameter(torch.zeros(depth))

    @property
    def n_tokens(self) -> int:
        return self.layout.n_frames * self.tokens_per_frame

    def event_weight(self, p_evt: torch.Tensor) -> torch.Tensor:
        """b(p) = Σ_e p_e softplus(ζ_e): ``(B, 5) -> (B,)``."""
        return p_evt @ F.softplus(self.zeta)

    def forward(self, wrench_vec: torch.Tensor, tokens: torch.Tensor, prev_chunk: torch.Tensor,
                prev_summary: torch.Tensor, tactile_change: torch.Tensor | None = None) -> ACCOutput:
        """``wrench_vec (B, wrench_dim)``, ``tokens (B, N, vis_dim)`` (the whole sequence, N =
        frames x T), ``prev_chunk (B, 16, 7)``, ``prev_summary (B, SUMMARY_DIM)``,
        ``tactile_change (B, 16)`` (teacher only)."""
        if tokens.shape[1] != self.n_tokens:
            raise ValueError(f"ACC: expected {self.n_tokens} tokens ({self.layout.n_frames} frames "
                             f"x {self.tokens_per_frame}), got {tokens.shape[1]}")
        if self.tactile and tactile_change is None:
            raise ValueError("ACC(tactile=True) needs tactile_change (B, 16)")
        z_vis = torch.einsum("bnd,n->bd", self.vis_norm(tokens), self.vis_tokens)          # (B, vis_dim)
        a = self.chunk_mlp(((prev_chunk.float() - self.action_offset) / self.action_scale).flatten(1))
        c = self.package_mlp(prev_summary.float())                                         # (B, hidden)
        u = self.phi(torch.cat([wrench_vec, z_vis, a, c], -1))                             # (B, hidden)
        g_ant = torch.sigmoid(self.w_g(u))[:, 0]                                           # (B,)
        logits = self.w_e(u)                                                               # (B, 5)
        p_evt = logits.softmax(-1)
        if self.tactile:
            alpha = torch.sigmoid(self.w_alpha(u))[:, 0]                                   # (B,)
            g_react = torch.sigmoid(self.react(tactile_change.float()))[:, 0]              # (B,)
            gate = alpha * g_ant + (1 - alpha) * g_react
        else:
            alpha, g_react, gate = torch.ones_like(g_ant), None, g_ant
        key_bias = (self.event_weight(p_evt) * gate)[:, None] * self.haptic_tokens[None]  # (B, N)
        return ACCOutput(gate, g_ant, g_react, alpha, p_evt, logits, key_bias, self.mu)


def acc_loss(out: ACCOutput, y_contact: torch.Tensor, event_next: torch.Tensor,
             lambda_g: float = 0.2, lambda_e: float = 0.5, eps: float = 1e-6) -> torch.Tensor:
    """L_ACC = λ_g BCE(g, y) + λ_e CE(p_evt, e_{t+1}) (Eq. acc-loss), batch means.
    ``y_contact (B,)`` in {0, 1} (``c_contact``), ``event_next (B,)`` int64 (``c_event[:, 0]``)."""
    bce = F.binary_cross_entropy(out.gate.clamp(eps, 1 - eps), y_contact.float())
    ce = F.cross_entropy(out.event_logits, event_next.long())
    return lambda_g * bce + lambda_e * ce
