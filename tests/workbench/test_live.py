"""LiveSession: the rig stepped under the scripted expert on the ci profile, and the overlay
geometry of measured and predicted contact checked against the numbers it was drawn from."""
from types import SimpleNamespace

import numpy as np
import pytest

from hapticwam.data.schema import CONTACT_STATE, N_EVENTS
from workbench import overlay_geometry as og
from workbench.live import OBJECT_OPACITY, WRENCH_TORQUE_SCALE, LiveSession, pad_poses
from workbench.predicted import EVENT_COLORS, HORIZON_FADE, HORIZON_OPACITY, faded_color, predicted_contact_geometry
from workbench.overlays import FORCE_SCALE

FX, FZ, COP_X = CONTACT_STATE.index("fx"), CONTACT_STATE.index("fz"), CONTACT_STATE.index("cop_x")


def arrow_extent(arrows):
    """Start, tip and length of each drawn arrow, read back from its shaft and head instances."""
    shaft, head = arrows.shaft, arrows.head
    start = np.asarray(shaft.batched_positions, np.float64)
    r = og.quat_to_mat(np.asarray(head.batched_wxyzs, np.float64))
    tip = np.asarray(head.batched_positions) + r[:, :, 2] * np.asarray(head.batched_scales)[:, 2:3]
    length = np.asarray(shaft.batched_scales)[:, 2] + np.asarray(head.batched_scales)[:, 2]
    return start, tip, length


class RecordedPolicy:
    """Holds the gripper still and exposes one fixed ReplanRecord-like record."""

    def __init__(self, record):
        self.records = [record]

    def select_action(self, obs):
        return np.concatenate([np.zeros(6), [obs["prev_action"][6]]]).astype(np.float32)


def synthetic_record(ee):
    rng = np.random.default_rng(3)
    package = {
        "c_cop": np.array([[[0.004, -0.003], [np.nan, np.nan]],
                           [[0.006, 0.002], [-0.005, 0.001]],
                           [[0.0, 0.0], [0.01, -0.008]]]),                       # (3, 2, 2) m, pad frame
        "c_wrench": np.concatenate([rng.uniform(-3, 3, (3, 2, 2)), rng.uniform(2, 12, (3, 2, 1)),
                                    rng.normal(0, 0.01, (3, 2, 3))], -1),         # (3, 2, 6)
        "c_event": np.array([2, 2, 3]),                                          # hold, hold, slip
        "c_slip": np.zeros((3, 2)),
    }
    K = 3
    actions = np.zeros((K, 16, 7), np.float32)
    actions[..., 0] = 0.002 * np.arange(1, K + 1)[:, None]
    actions[..., 6] = 0.08
    actions[2, 5:, 6] = np.linspace(0.06, 0.02, 11)                              # candidate 2 closes ...
    polylines = ee[None, None] + np.cumsum(actions[..., :3], 1)
    probs = np.tile(np.eye(N_EVENTS)[2] * 0.6 + 0.08, (K, 3, 1))
    return SimpleNamespace(package=package, polylines=polylines, actions=actions, chosen=1,
                           vetoed=np.array([False, False, True]), event_probs=probs)  # ... and is vetoed


@pytest.fixture(scope="module")
def grasped(request):
    """A live expert trial of the waffles stepped until both fingers press (shared by the module)."""
    import viser
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = LiveSession(server, "waffles", seed=101, policy="expert", profile="ci")
    start = {b: session.scene.body_handles[b].position.copy() for b in session.scene.moving_bodies}
    t0, steps = session.time, 0
    while steps < 90 and session.obs["contact_state"][:, FZ].min() < 1.0:
        session.step()
        steps += 1
    yield SimpleNamespace(server=server, session=session, start=start, t0=t0, steps=steps)
    session.close()
    server.stop()


def test_stepping_advances_time_and_poses_the_bodies(grasped):
    s = grasped.session
    assert grasped.t0 == 0.0
    assert s.time == pytest.approx(0.1 * grasped.steps)
    assert s.obs["contact_state"][:, FZ].min() >= 1.0, "the expert should be pressing the waffles by now"
    data = s.env.data
    for b in s.scene.moving_bodies:
        np.testing.assert_allclose(s.scene.body_handles[b].position, data.xpos[b], atol=1e-6)
        np.testing.assert_allclose(np.abs(s.scene.body_handles[b].wxyz @ data.xquat[b]), 1.0, atol=1e-6)
    gripper = s.env.model.body("gripper").id
    assert np.linalg.norm(s.scene.body_handles[gripper].position - grasped.start[gripper]) > 0.05
    ser = s.series.arrays()
    assert ser["t"].shape == (grasped.steps + 1,) and ser["pinch"].shape == (grasped.steps + 1, 2)
    np.testing.assert_allclose(ser["pinch"][-1], s.obs["contact_state"][:, FZ], rtol=1e-6)
    assert np.isnan(ser["event_probs"]).all()          # the expert makes no replans
    assert "waffles" in s.status.content and "scripted expert" in s.status.content
    assert s.scene.geom_handles[s.env.scene.object_geom].opacity == pytest.approx(OBJECT_OPACITY)  # see-through


def test_measured_arrows_start_at_the_cop_with_the_documented_scale(grasped):
    s = grasped.session
    st = np.asarray(s.obs["contact_state"], np.float64)
    start, tip, length = arrow_extent(s.measured.forces)
    assert len(length) == 2
    for i, (pos, rot) in enumerate(pad_poses(s.env)):
        cop = og.pad_point_to_world(pos, rot, st[i, COP_X:COP_X + 2])
        np.testing.assert_allclose(s.measured.cops[i].position, cop, atol=1e-9)
        np.testing.assert_allclose(s.measured.cops[i].handle.position, cop, atol=1e-6)
        f_world = rot @ st[i, FX:FX + 3]
        np.testing.assert_allclose(start[i], cop, atol=1e-6)
        np.testing.assert_allclose(tip[i], cop + FORCE_SCALE * f_world, atol=1e-5)
        assert length[i] == pytest.approx(FORCE_SCALE * np.linalg.norm(st[i, FX:FX + 3]), rel=1e-5)
    # the heatmap shows force_z of each pad and the wrist arrow the latest wrench estimate
    assert s.measured.heatmaps[0].frame.visible and s.measured.heatmaps[0].rgb.shape[:2] == (36, 48)
    w = s.obs["wrench_hist"][-1]
    tcp = s.env.data.site_xpos[s.env.scene.tcp_site]
    tips = s.wrench.arrows.geometry.head_tip                 # force, torque (both drawn while pressing)
    np.testing.assert_allclose(tips[0], tcp + FORCE_SCALE * w[:3], atol=1e-6)
    np.testing.assert_allclose(tips[1], tcp + WRENCH_TORQUE_SCALE * w[3:], atol=1e-6)
    assert s.rgb_panel.last.shape == (64, 64, 3) and s.gel_panel.last.shape == (36, 98, 3)


def test_predicted_package_geometry_matches_the_package(grasped):
    s = grasped.session
    rec = synthetic_record(s.env.data.site_xpos[s.env.scene.tcp_site].copy())
    saved = s.policy, s.expert
    s.policy, s.expert = RecordedPolicy(rec), None
    try:
        s.draw()
        s._log()
        poses = pad_poses(s.env)
        pk = rec.package
        for j, arrows in enumerate(s.predicted.arrows):
            start, tip, length = arrow_extent(arrows)
            assert len(length) == 2
            for f, (pos, rot) in enumerate(poses):
                cop = pk["c_cop"][j, f]
                at = pos if np.isnan(cop).any() else pos + rot @ np.array([cop[0], cop[1], 0.0])
                force = rot @ pk["c_wrench"][j, f, :3]
                np.testing.assert_allclose(start[f], at, atol=1e-6)
                np.testing.assert_allclose(tip[f], at + FORCE_SCALE * force, atol=1e-5)
                assert length[f] == pytest.approx(FORCE_SCALE * np.linalg.norm(pk["c_wrench"][j, f, :3]), rel=1e-5)
        # CoP markers: 5 finite CoPs of 6, at the package CoP carried to world by the pad pose
        g = s.predicted.geometry
        cops = np.asarray(s.predicted.cops.batched_positions)
        assert cops.shape == (5, 3)
        expect = [og.pad_point_to_world(*poses[f], pk["c_cop"][j, f]) for j in range(3) for f in range(2)
                  if np.isfinite(pk["c_cop"][j, f]).all()]
        np.testing.assert_allclose(cops, np.asarray(expect), atol=1e-6)
        np.testing.assert_array_equal(g.events, [2, 2, 3])
        np.testing.assert_array_equal(g.colors[0], EVENT_COLORS[2])     # +1 s: pure "hold" colour
        # candidate chunks: chosen path highlighted, the vetoed closing marked where it closes
        np.testing.assert_allclose(s.chunks.chosen.points, s.chunks.segments(rec.polylines[1]), atol=1e-6)
        assert s.chunks.candidates.points.shape == (2 * 15, 2, 3)
        np.testing.assert_allclose(s.chunks.veto_points, rec.polylines[2, 15][None], atol=1e-6)
        np.testing.assert_allclose(s.series.arrays()["event_probs"][-1], rec.event_probs[1, 0])
    finally:
        s.policy, s.expert = saved


def test_predicted_arrows_fade_with_horizon(grasped):
    s = grasped.session
    opac = [1.0 if a.shaft.opacity is None else a.shaft.opacity for a in s.predicted.arrows]
    assert opac == list(HORIZON_OPACITY) and opac[0] > opac[1] > opac[2]
    radii = [a.shaft_radius for a in s.predicted.arrows]
    assert radii[0] > radii[1] > radii[2]
    for event in range(N_EVENTS):
        c = np.array([faded_color(event, j) for j in range(3)], np.float64)
        whiteness = (255 - c).sum(1)                    # distance from white shrinks with the horizon
        assert whiteness[0] > whiteness[1] > whiteness[2] or whiteness[0] == 0
        np.testing.assert_allclose(c[1], np.round((1 - HORIZON_FADE[1]) * EVENT_COLORS[event] + HORIZON_FADE[1] * 255))
    pk = {"c_cop": np.zeros((3, 2, 2)), "c_wrench": np.tile([0, 0, 5.0, 0, 0, 0], (3, 2, 1)),
          "c_event": np.array([2, 2, 2])}
    g = predicted_contact_geometry(pk, [(np.zeros(3), np.eye(3))] * 2)
    assert (np.diff(g.opacity) < 0).all() and (np.diff(g.colors.astype(int).sum(1)) > 0).all()
    np.testing.assert_allclose(g.forces[:, :, 2], 5.0)


def test_reset_restarts_the_trial(grasped):
    s = grasped.session
    s.reset(102)
    assert s.time == 0.0 and s.seed == 102 and len(s.series) == 1 and not s.done
    assert not s.predicted.arrows[0].shaft.visible            # the expert's trial has no predictions
    assert s.run(3) == 3 and s.time == pytest.approx(0.3)
