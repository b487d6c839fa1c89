"""Model inspection figures: axis counts, NaN centres of pressure, codec round-trip numbers and
the ACC trace arithmetic, on small synthetic windows and a tiny random model."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from hapticwam.configs import ModelConfig, WindowConfig  # noqa: E402
from hapticwam.data import schema  # noqa: E402
from hapticwam.data.episode import Episode  # noqa: E402
from hapticwam.data.synthetic import synthetic_episode  # noqa: E402
from hapticwam.data.windows import WindowSampler, make_window  # noqa: E402
from hapticwam.eval import inspect as mi  # noqa: E402
from hapticwam.models.contact_codec import CodecScales, ContactCodec  # noqa: E402
from hapticwam.models.dit import DiT, DiTConfig  # noqa: E402
from hapticwam.models.vae import CausalVideoVAE, VAEConfig  # noqa: E402
from hapticwam.models.wam import HapticWAM, student_from_teacher  # noqa: E402
from hapticwam.configs import PolicyConfig  # noqa: E402
from hapticwam.policy.replan import HapticWAMPolicy  # noqa: E402

GRID = (12, 9)      # (W, H) small tactile grid
TINY = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def episode() -> Episode:
    return Episode(*synthetic_episode("waffles", 0, "nominal", tactile_grid=GRID), None)


@pytest.fixture(scope="module")
def touching(episode) -> dict:
    """A window held in contact (both CoPs defined at the anchor and at +1..+3 s)."""
    return make_window(episode, 3.5, WindowConfig())


@pytest.fixture(scope="module")
def free(episode) -> dict:
    """A window before contact: every CoP at the anchor undefined (NaN)."""
    w = make_window(episode, 0.5, WindowConfig())
    assert not np.isfinite(w["contact_state"][:, 7:9]).any()
    return w


def all_nan_cops(w: dict) -> dict:
    w = dict(w)
    w["c_cop"] = np.full_like(w["c_cop"], np.nan)
    w["contact_state"] = w["contact_state"].copy()
    w["contact_state"][:, 7:9] = np.nan
    return w


@pytest.fixture(scope="module")
def teacher() -> HapticWAM:
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    return HapticWAM(TINY, student=False, vae=CausalVideoVAE(VAEConfig(base_channels=8)), dit=dit).eval()


def test_frame_mosaic_layout():
    frame = np.arange(16 * 8 * 8, dtype=np.float32).reshape(16, 8, 8)
    m = mi.frame_mosaic(frame)
    assert m.shape == (35, 35)
    np.testing.assert_array_equal(m[9:17, 18:26], frame[6])                    # row 1, column 2
    assert np.isnan(m[8]).all() and np.isnan(m[:, 8]).all()


def test_hht_inputs_axes_and_nan_cop(touching, free):
    assert len(mi.plot_hht_inputs(touching).axes) == 14
    assert len(mi.plot_hht_inputs(all_nan_cops(free)).axes) == 14


def test_encode_gel_shapes_and_psnr(touching):
    vae = CausalVideoVAE(VAEConfig(base_channels=8)).eval()
    enc = mi.encode_gel(vae, touching["gel"])
    assert enc.images.shape == (2, 64, 64, 3) and enc.images.dtype == np.uint8
    assert enc.latents.shape == (2, 16, 8, 8)
    assert enc.recon.shape == (2, 64, 64, 3)
    assert enc.psnr_db.shape == (2,) and np.isfinite(enc.psnr_db).all()
    assert len(mi.plot_gel_encoding(enc).axes) == 6


def test_codec_round_trip_defined_cops(touching):
    rt = mi.codec_round_trip(touching, ContactCodec(CodecScales()))
    e = rt.errors
    assert rt.frames.shape == (3, 16, 8, 8) and rt.action_frames.shape == (4, 16, 8, 8)
    assert e["event_match"] == 1.0 and e["cop_nan_agrees"] is True
    assert e["actions"] == 0.0                                                 # power-of-two scales: bit-exact
    assert e["cop_mm"] < 1e-3                                                  # clean bump: exact fit
    assert max(e["dD_mm"], e["dFz_N"], e["mask"], e["slip"], e["tip_wrench"], e["arm_wrench"]) < 1e-5
    np.testing.assert_allclose(rt.unpacked["c_dFz"], rt.truth_grid["c_dFz"], atol=1e-6)


def test_codec_nan_cops_stay_undefined(free):
    w = all_nan_cops(free)
    rt = mi.codec_round_trip(w, ContactCodec())
    assert rt.errors["cop_nan_agrees"] is True and np.isnan(rt.errors["cop_mm"])
    assert np.isnan(rt.unpacked["c_cop"]).all()
    assert np.all(rt.frames[:, 8:10] == 0)                                     # no bump without a CoP
    assert len(mi.plot_codec(w, ContactCodec(), rt).axes) == 26


def test_find_window(episode):
    s = WindowSampler([episode], WindowConfig(), seed=0)
    i = mi.find_window(s, in_contact=True)
    assert np.isfinite(s[i]["contact_state"][:, 7:9]).all()
    j = mi.find_window(s, event="none", in_contact=False)
    assert s[j]["c_event"][0] == 0 and not np.isfinite(s[j]["contact_state"][:, 7:9]).any()
    present = {(int(s[k]["c_event"][0]), bool(np.isfinite(s[k]["contact_state"][:, 7:9]).any()))
               for k in range(len(s))}
    absent = next((e, c) for e in range(schema.N_EVENTS) for c in (False,) if (e, c) not in present)
    with pytest.raises(ValueError, match="no window"):
        mi.find_window(s, event=schema.EVENTS[absent[0]], in_contact=absent[1])
    with pytest.raises(ValueError, match="event must be"):
        mi.find_window(s, event="grip")


def test_predicted_package_axes(teacher, touching, free):
    assert len(mi.plot_predicted_package(teacher, touching, n_steps=2).axes) == 3 * 5 + 2
    student = student_from_teacher(teacher).eval()
    fig = mi.plot_predicted_package({"teacher": teacher, "student": student}, all_nan_cops(free), n_steps=2)
    assert len(fig.axes) == 3 * 6 + 2
    out = mi.sample_window(teacher, touching, n_steps=2, seed=3)
    again = mi.sample_window(teacher, touching, n_steps=2, seed=3)
    assert out.actions.shape == (1, 1, 16, 7)
    torch.testing.assert_close(out.actions, again.actions)                     # seeded


@pytest.fixture(scope="module")
def records(teacher, touching):
    policy = HapticWAMPolicy(teacher, PolicyConfig(n_candidates=2, flow_steps=2))
    obs = {"rgb": touching["rgb"][0], "robot_state": touching["robot_state"],
           "wrench_hist": touching["wrench_hist"], "task": "waffles",
           **{k: touching[k] for k in ("gel", "fields", "fields_prev", "contact_state")}}
    for i in range(3):
        policy.predict_action_chunk({**obs, "t": 0.8 * i})
    return policy.records


def test_acc_trace_matches_eqs(teacher, records):
    with torch.no_grad():
        teacher.acc.mu.copy_(torch.tensor([0.5, -2.0]))
        teacher.acc.zeta.copy_(torch.linspace(-1, 1, schema.N_EVENTS))
    try:
        tr = mi.acc_trace(records, teacher)
        p = np.stack([r.p_evt for r in records]).astype(np.float64)
        g = np.array([r.gate for r in records])
        b = teacher.acc.event_weight(torch.as_tensor(p, dtype=torch.float32)).detach().numpy()
        np.testing.assert_allclose(tr["b"], b, rtol=1e-5)
        np.testing.assert_allclose(tr["per_block"], (b * g)[:, None] * np.array([0.5, -2.0])[None], rtol=1e-5)
        np.testing.assert_allclose(tr["t"], [0.0, 0.8, 1.6])
        assert len(mi.plot_acc_over_rollout(records, teacher).axes) == 6
        table = mi.acc_table(records, teacher)
        assert table.count("\n") == 2 + len(records) - 1
    finally:
        with torch.no_grad():
            teacher.acc.mu.zero_()
            teacher.acc.zeta.zero_()


def test_acc_plot_from_dicts_without_model(records):
    dicts = [r.to_dict() for r in records]                                     # strict JSON: NaN -> None
    tr = mi.acc_trace(dicts)
    assert "bias" not in tr and tr["p_evt"].shape == (3, schema.N_EVENTS)
    assert len(mi.plot_acc_over_rollout(dicts).axes) == 6
    with pytest.raises(ValueError, match="no replan records"):
        mi.acc_trace([])
