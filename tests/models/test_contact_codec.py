"""Contact/action codec: channel map, round trips, undefined CoP, scales."""
import dataclasses
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hapticwam.models import contact_codec as cc
from hapticwam.models.contact_codec import CodecScales, ContactCodec

# tolerances established by these tests
FIELD_ATOL = 1e-6       # x scale: grid fields vs the area-downsampled truth
COP_TOL_CELLS = 0.01    # CoP error in latent cells (0.045 mm in x, 0.034 mm in y)


def make_package(seed: int, B: int = 3, nan_frac: float = 0.3, s: CodecScales = CodecScales(),
                 hw: tuple[int, int] = (36, 48)) -> dict:
    g = torch.Generator().manual_seed(seed)
    H, W = hw
    cop = (torch.rand(B, 3, 2, 2, generator=g) - 0.5) * torch.tensor(cc.PAD_SIZE)
    cop[torch.rand(B, 3, 2, generator=g) < nan_frac] = float("nan")
    tip_scale = torch.tensor([s.tip_force_n] * 3 + [s.tip_torque_nm] * 3)
    arm_scale = torch.tensor([s.arm_force_n] * 3 + [s.arm_torque_nm] * 3)
    return {
        "c_event": torch.randint(0, 5, (B, 3), generator=g),
        "c_dD": torch.randn(B, 3, 2, 2, H, W, generator=g) * s.deform_mm,
        "c_dFz": torch.randn(B, 3, 2, H, W, generator=g) * s.force_z_n,
        "c_mask": (torch.rand(B, 3, 2, H, W, generator=g) > 0.5).float(),
        "c_cop": cop,
        "c_slip": torch.rand(B, 3, 2, generator=g),
        "c_wrench": (torch.rand(B, 3, 2, 6, generator=g) * 2 - 1) * tip_scale,
        "c_arm_wrench": (torch.rand(B, 3, 6, generator=g) * 2 - 1) * arm_scale,
    }


def cop_cells(codec: ContactCodec, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (codec.cop_to_grid(a) - codec.cop_to_grid(b)).abs()


def check_round_trip(codec: ContactCodec, pkg: dict) -> None:
    s = codec.scales
    frames = codec.pack(pkg)
    assert frames.shape == (pkg["c_event"].shape[0], 3, 16, 8, 8) and frames.dtype == torch.float32
    out = codec.unpack(frames)
    assert torch.equal(out["c_event"], pkg["c_event"])
    for key, scale in (("c_dD", s.deform_mm), ("c_dFz", s.force_z_n), ("c_mask", 1.0)):
        truth = codec.to_grid(pkg[key])
        assert out[key].shape == truth.shape
        torch.testing.assert_close(out[key], truth, rtol=0, atol=FIELD_ATOL * scale)
    nan_in = torch.isnan(pkg["c_cop"]).any(-1)
    assert torch.equal(torch.isnan(out["c_cop"]).all(-1), nan_in)
    assert torch.equal(torch.isnan(out["c_cop"]).any(-1), nan_in)
    if (~nan_in).any():
        assert cop_cells(codec, out["c_cop"][~nan_in], pkg["c_cop"][~nan_in]).max() < COP_TOL_CELLS
    for key in ("c_slip", "c_wrench", "c_arm_wrench"):
        torch.testing.assert_close(out[key], pkg[key], rtol=1e-6, atol=1e-7)


def test_groups_and_band_partition_the_frame():
    masks = list(cc.group_masks().values()) + [cc.event_band_mask()]
    assert len(masks) == 8 and all(m.shape == (16, 8, 8) for m in masks)
    cover = torch.stack(masks).sum(0)
    assert torch.equal(cover, torch.ones(16, 8, 8, dtype=cover.dtype))
    sizes = [int(m.sum()) for m in cc.group_masks().values()]
    assert sizes == [256, 128, 128, 128, 128, 128, 64]
    groups = cc.split_groups(torch.randn(2, 3, 16, 8, 8))
    assert [g.shape for g in groups] == [(2, 3, n) for n in sizes]


def test_channel_map_values():
    codec = ContactCodec()
    pkg = make_package(0, B=1, nan_frac=0.0)
    pkg["c_event"][:] = 3
    pkg["c_slip"][:] = torch.tensor([0.25, 0.75])
    frames = codec.pack(pkg)[0, 0]                                  # (16, 8, 8)
    band = frames[12].flatten()
    assert torch.equal(band[36:48], torch.ones(12)) and band.sum() == 12
    assert torch.equal(frames[10], torch.full((8, 8), 0.25))
    assert torch.equal(frames[11], torch.full((8, 8), 0.75))
    # arm wrench component 5 (tz) sits in rows 4-5, cols 4-7, divided by the arm torque scale
    tz = pkg["c_arm_wrench"][0, 0, 5] / codec.scales.arm_torque_nm
    assert torch.equal(frames[15, 4:6, 4:8], torch.full((2, 4), float(tz)))
    assert torch.equal(frames[13:16, 6:8], torch.zeros(3, 2, 8))
    # CoP bump peak at the packed location, amplitude exp(0) at the exact centre
    assert frames[8].max() <= 1.0 and frames[8].max() > 0.6


def test_round_trip_fixed_seeds():
    codec = ContactCodec()
    for seed in range(3):
        check_round_trip(codec, make_package(seed))


def test_area_resize_is_exact_area_average():
    r = cc.area_matrix(36, 8)
    torch.testing.assert_close(r.sum(1), torch.ones(8))
    assert torch.isclose(r[0, 4], torch.tensor(0.5 / 4.5))          # row 4 half in cell 0
    x = torch.randn(5, 36, 48)
    y = ContactCodec.to_grid(x)
    torch.testing.assert_close(y.mean((-2, -1)), x.mean((-2, -1)), rtol=0, atol=1e-6)
    # along W (48 -> 8, factor 6) it equals average pooling exactly
    xw = torch.randn(2, 8, 48)
    torch.testing.assert_close(ContactCodec.to_grid(xw), torch.nn.functional.avg_pool1d(xw, 6))
    assert torch.equal(ContactCodec.to_grid(torch.full((36, 48), 2.5)), torch.full((8, 8), 2.5))


def test_upsample_to_full_grid():
    codec = ContactCodec()
    frames = codec.pack(make_package(1))
    up = codec.unpack(frames, size=(36, 48))
    assert up["c_dD"].shape == (3, 3, 2, 2, 36, 48) and up["c_mask"].shape == (3, 3, 2, 36, 48)
    const = codec.upsample(torch.full((2, 8, 8), -0.3))
    torch.testing.assert_close(const, torch.full((2, 36, 48), -0.3))
    # a smooth field survives down -> up -> down within 10 % of its range (bilinear, edges)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 36), torch.linspace(0, 1, 48), indexing="ij")
    smooth = torch.sin(2 * xx) + yy
    down = codec.to_grid(smooth)
    err = (codec.to_grid(codec.upsample(down)) - down).abs().max()
    assert err < 0.1 * float(smooth.max() - smooth.min())


def test_undefined_cop_stays_undefined():
    codec = ContactCodec()
    pkg = make_package(2, nan_frac=0.0)
    pkg["c_cop"][0, 1, 0] = float("nan")
    pkg["c_cop"][2, 2, 1, 0] = float("nan")                         # one NaN coordinate: undefined
    frames = codec.pack(pkg)
    assert torch.equal(frames[0, 1, 8], torch.zeros(8, 8))
    assert torch.equal(frames[2, 2, 9], torch.zeros(8, 8))
    out = codec.unpack(frames)
    assert torch.isnan(out["c_cop"][0, 1, 0]).all() and torch.isnan(out["c_cop"][2, 2, 1]).all()
    assert int(torch.isnan(out["c_cop"]).any(-1).sum()) == 2
    zero = codec.unpack(torch.zeros(1, 3, 16, 8, 8))
    assert torch.isnan(zero["c_cop"]).all()
    assert torch.equal(zero["c_event"], torch.zeros(1, 3, dtype=torch.long))


def test_cop_at_pad_corners_and_clamping():
    codec = ContactCodec()
    pkg = make_package(3, B=1, nan_frac=0.0)
    hx, hy = cc.PAD_SIZE[0] / 2, cc.PAD_SIZE[1] / 2
    pkg["c_cop"][0, :, 0] = torch.tensor([[-hx, -hy], [hx, hy], [hx, -hy]])
    pkg["c_cop"][0, :, 1] = torch.tensor([[2 * hx, 0.0], [0.0, 0.0], [-hx, hy]])  # first is off-pad
    out = codec.unpack(codec.pack(pkg))
    truth = pkg["c_cop"].clone()
    truth[0, 0, 1, 0] = hx                                          # clamped to the pad edge
    assert cop_cells(codec, out["c_cop"], truth).max() < COP_TOL_CELLS


def test_pack_of_unpack_is_identity_on_packed_frames():
    codec = ContactCodec()
    frames = codec.pack(make_package(4))
    again = codec.pack(codec.unpack(frames))
    torch.testing.assert_close(again, frames, rtol=0, atol=1e-5)


def test_events_and_cop_survive_small_noise():
    codec = ContactCodec()
    pkg = make_package(5, B=16)
    frames = codec.pack(pkg)
    noisy = frames + 0.1 * torch.randn(frames.shape, generator=torch.Generator().manual_seed(0))
    out = codec.unpack(noisy)
    assert torch.equal(out["c_event"], pkg["c_event"])
    ok = ~torch.isnan(pkg["c_cop"]).any(-1)
    assert torch.equal(~torch.isnan(out["c_cop"]).any(-1), ok)
    assert cop_cells(codec, out["c_cop"][ok], pkg["c_cop"][ok]).mean() < 0.25


def test_summary_layout():
    codec = ContactCodec()
    pkg = make_package(6, nan_frac=0.0)
    frames = codec.pack(pkg)
    summ = codec.summarize(frames)
    assert summ.shape == (3, 3, cc.SUMMARY_DIM)
    torch.testing.assert_close(summ[..., :5], torch.nn.functional.one_hot(pkg["c_event"], 5).float())
    torch.testing.assert_close(summ[..., 15:17], pkg["c_slip"])
    torch.testing.assert_close(summ[..., 29:35], pkg["c_arm_wrench"] / codec._arm)


def test_action_round_trip_is_exact():
    codec = ContactCodec()
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(5, 16, 7, generator=g) * 0.01
    actions[..., 6] = torch.rand(5, 16, generator=g) * 0.085
    frames = codec.pack_actions(actions)
    assert frames.shape == (5, 4, 16, 8, 8)
    assert torch.equal(codec.unpack_actions(frames), actions)
    # step 6 = frame 1, quadrant 2 (bottom-left), in channels d and 8 + d
    v = actions[0, 6, 4] / codec.scales.action_rot_rad
    assert torch.equal(frames[0, 1, 4, 4:8, 0:4], torch.full((4, 4), float(v)))
    assert torch.equal(frames[0, 1, 12, 4:8, 0:4], torch.full((4, 4), float(v)))
    assert torch.equal(frames[:, :, [7, 15]], torch.zeros(5, 4, 2, 8, 8))
    with pytest.raises(ValueError, match="pack_actions"):
        codec.pack_actions(torch.zeros(1, 15, 7))


def test_scales_round_trip_fit_and_validation():
    s = CodecScales(deform_mm=0.3, cop_sigma_cells=0.8)
    assert CodecScales.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="unknown keys"):
        CodecScales.from_dict({"bogus": 1.0})
    with pytest.raises(ValueError, match="deform_mm"):
        CodecScales(deform_mm=0.0)
    with pytest.raises(ValueError, match="action_pos_m"):
        CodecScales(action_pos_m=0.01)
    pkg = make_package(7, B=8, s=CodecScales(deform_mm=2.0, tip_force_n=4.0))
    signs = torch.randint(0, 2, (8, 16, 7), generator=torch.Generator().manual_seed(0)) * 2 - 1
    actions = signs * torch.tensor([0.03] * 3 + [0.1] * 3 + [0.07])
    batch = dict(pkg, actions=actions, has_tactile=torch.ones(8))
    fit = CodecScales.fit(batch)
    for name, v in fit.to_dict().items():
        assert math.log2(v) == round(math.log2(v)), name
    got = (fit.tip_force_n, fit.action_pos_m, fit.action_rot_rad, fit.action_grip_m)
    assert got == (4.0, 2 ** -5, 2 ** -3, 2 ** -4)
    # untouched groups (all zero) keep their defaults
    zero = dict(batch, c_arm_wrench=torch.zeros(8, 3, 6))
    assert CodecScales.fit(zero).arm_force_n == CodecScales().arm_force_n
    check_round_trip(ContactCodec(fit), pkg)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), B=st.integers(1, 4), nan_frac=st.floats(0.0, 1.0),
       sigma=st.sampled_from([0.75, 1.0, 1.5]), hw=st.sampled_from([(36, 48), (8, 8), (9, 12)]))
def test_round_trip_property(seed, B, nan_frac, sigma, hw):
    codec = ContactCodec(CodecScales(cop_sigma_cells=sigma))
    check_round_trip(codec, make_package(seed, B, nan_frac, codec.scales, hw))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), B=st.integers(1, 4),
       mag=st.sampled_from([1e-4, 1e-2, 1.0]))
def test_action_round_trip_property(seed, B, mag):
    codec = ContactCodec()
    actions = torch.randn(B, 16, 7, generator=torch.Generator().manual_seed(seed)) * mag
    assert torch.equal(codec.unpack_actions(codec.pack_actions(actions)), actions)


def test_fit_action_residual_scales_are_the_residual_rms():
    # chunks that move by a constant 0.04 m step from the last executed action: the residual
    # (what the model packs) has RMS 0.04 -> 2^-5 (nearest power of two), the absolute actions
    # a 99 % quantile near 1.0 -> 1.0
    g = torch.Generator().manual_seed(1)
    prev = torch.rand(8, 16, 7, generator=g)
    signs = torch.randint(0, 2, (8, 16, 7), generator=g) * 2 - 1
    actions = prev[:, -1:] + 0.04 * signs
    pkg = make_package(3, B=8)
    batch = dict(pkg, actions=actions, prev_chunk=prev, has_tactile=torch.ones(8))
    res = CodecScales.fit(batch, action_residual=True)
    assert (res.action_pos_m, res.action_rot_rad, res.action_grip_m) == (2 ** -5,) * 3
    absolute = CodecScales.fit(batch)
    assert absolute.action_pos_m == 1.0
    # the non-action groups do not depend on the switch
    assert dataclasses.replace(res, action_pos_m=1.0, action_rot_rad=1.0, action_grip_m=1.0) == \
        dataclasses.replace(absolute, action_pos_m=1.0, action_rot_rad=1.0, action_grip_m=1.0)
    with pytest.raises(ValueError, match="prev_chunk"):
        CodecScales.fit({k: v for k, v in batch.items() if k != "prev_chunk"}, action_residual=True)


def test_action_representations_round_trip_and_target_is_cumulative():
    from hapticwam.models.contact_codec import ACTION_REPRS, decode_action_rows, encode_action_rows
    g = torch.Generator().manual_seed(5)
    a, prev = torch.randn(3, 16, 7, generator=g), torch.randn(3, 16, 7, generator=g)
    for r in ACTION_REPRS:
        torch.testing.assert_close(decode_action_rows(encode_action_rows(a, prev, r), prev, r), a, atol=1e-5, rtol=0)
    t = encode_action_rows(a, prev, "target")
    torch.testing.assert_close(t[:, -1, :3], a[:, :, :3].sum(1), atol=1e-5, rtol=0)
    torch.testing.assert_close(t[..., 6], a[..., 6] - prev[:, -1:, 6])
    # "stay where you are" is the zero of the residual representation only when the last row moved
    moving = torch.zeros(1, 16, 7)
    moving[..., 0] = 0.01
    stay = torch.zeros(1, 16, 7)
    assert encode_action_rows(moving, moving, "residual").abs().max() == 0
    assert encode_action_rows(moving, stay, "target")[0, -1, 0] == pytest.approx(0.16)
    with pytest.raises(ValueError, match="action representation"):
        encode_action_rows(a, prev, "absolute")
