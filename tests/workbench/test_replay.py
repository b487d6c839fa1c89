"""ReplaySession: a shipped dataset episode replayed through the GUI time slider, its HTML snapshot, and an
evaluation trial's replan records drawn as the predicted package and candidate chunks."""
from pathlib import Path

import numpy as np
import pytest

from hapticwam.data.schema import CONTACT_STATE
from workbench import overlay_geometry as og
from workbench.overlays import FORCE_SCALE
from workbench.predicted import predicted_contact_geometry
from workbench.replay import ReplaySession, load_records, records_path, sample_index

ROOT = Path(__file__).resolve().parents[2]
EPISODE = ROOT / "data_samples/dataset/episodes/waffles_nominal_01000.npz"
FZ, COP_X = CONTACT_STATE.index("fz"), CONTACT_STATE.index("cop_x")


@pytest.fixture
def replay(server):
    r = ReplaySession(server, EPISODE)
    yield r
    r.close()


def test_sample_index_takes_the_latest_sample_at_or_before_t():
    t = np.array([0.0, 0.125, 0.25, 0.375])
    assert [sample_index(t, x) for x in (-1.0, 0.0, 0.1, 0.125, 0.3, 9.0)] == [0, 0, 0, 1, 2, 3]


def test_slider_time_sets_the_recorded_poses(replay):
    ep = replay.episode
    obj_t, obj_pos, obj_quat = ep.arrays["object/t"], ep.arrays["object/pos"], ep.arrays["object/quat"]
    lifted = int(np.argmax(obj_pos[:, 2]))               # the object held up in the air
    for i in (0, len(obj_t) // 3, lifted):
        replay.slider.value = float(obj_t[i])            # what dragging the slider does (on_update)
        assert replay.time == pytest.approx(obj_t[i])
        pos, quat = replay.object_pose()
        np.testing.assert_allclose(pos, obj_pos[i], atol=1e-6)
        np.testing.assert_allclose(np.abs(quat @ obj_quat[i]), 1.0, atol=1e-5)
        b = replay.scene_info.object_body
        np.testing.assert_allclose(replay.scene.body_handles[b].position, obj_pos[i], atol=1e-6)
        r = replay.index["robot"]
        np.testing.assert_allclose(replay.data.qpos[replay.scene_info.arm_qpos], ep.arrays["robot/q"][r], atol=1e-6)
        tcp = replay.data.site_xpos[replay.scene_info.tcp_site]
        np.testing.assert_allclose(tcp, ep.arrays["robot/ee_pos"][r], atol=2e-4)   # FK of the recorded q
        ap = replay.data.qpos[replay.scene_info.finger_qpos].sum()
        assert ap == pytest.approx(ep.arrays["robot/gripper"][r, 0], abs=1e-6)
    assert obj_pos[lifted, 2] > obj_pos[0, 2] + 0.03


def test_measured_overlays_follow_tactile_state(replay):
    ep = replay.episode
    st = ep.arrays["tactile/state"]
    k = int(np.argmax(st[:, :, FZ].min(1)))              # the firmest two-finger grip
    replay.seek(float(ep.arrays["tactile/t"][k]))
    assert replay.index["tactile"] == k
    sc, d = replay.scene_info, replay.data
    for i, site in enumerate(sc.pad_sites):
        pos, rot = d.site_xpos[site], d.site_xmat[site].reshape(3, 3)
        np.testing.assert_allclose(replay.measured.cops[i].position,
                                   og.pad_point_to_world(pos, rot, st[k, i, COP_X:COP_X + 2]), atol=1e-9)
    lengths = np.sort(replay.measured.forces.geometry.length)
    np.testing.assert_allclose(lengths, np.sort(FORCE_SCALE * np.linalg.norm(st[k, :, :3], axis=1)), rtol=1e-6)
    assert replay.gel_panel.last.shape == (36, 98, 3) and replay.rgb_panel.last.shape == (64, 64, 3)


def test_export_html_writes_a_standalone_snapshot(replay, tmp_path):
    replay.seek(5.0)
    out = replay.export_html(tmp_path / "snap" / "replay.html")
    text = out.read_text()
    assert out.stat().st_size > 100_000
    assert text.lstrip().lower().startswith("<!doctype html") and "__VISER_EMBED_DATA__" in text
    assert not [p for p in out.parent.iterdir() if p.name != "replay.html"]   # no temporary left behind


def test_trial_records_draw_the_latest_replan(server, recorded_trial):
    path, records = recorded_trial
    r = ReplaySession(server, path)                       # loads trial.records.json beside it
    try:
        assert [rec.t for rec in r.records] == [1.0, 3.0, 5.0]
        assert "3 replan records" in r.status.content
        r.seek(0.5)                                       # before the first replan: nothing predicted
        assert r.record is None and r.predicted.geometry is None
        assert not r.chunks.chosen.visible and not r.predicted.arrows[0].shaft.visible
        for t, k in ((1.0, 0), (4.2, 1), (9.0, 2)):
            r.slider.value = t                            # as dragging the slider does
            rec = r.record
            assert rec.index == records[k].index and rec.t == records[k].t
            poses = [(r.data.site_xpos[s].copy(), r.data.site_xmat[s].reshape(3, 3).copy())
                     for s in r.scene_info.pad_sites]
            want = predicted_contact_geometry(rec.package, poses)
            np.testing.assert_allclose(r.predicted.geometry.origins, want.origins, atol=1e-9)
            np.testing.assert_allclose(r.predicted.geometry.forces, want.forces, atol=1e-9)
            np.testing.assert_array_equal(r.predicted.geometry.events, [2, 2, 3])
            assert [a.count for a in r.predicted.arrows] == [2, 2, 2]
            np.testing.assert_allclose(r.chunks.chosen.points, r.chunks.segments(records[k].polylines[rec.chosen]),
                                       atol=1e-6)
            np.testing.assert_allclose(r.chunks.veto_points, records[k].polylines[2, 8:9], atol=1e-6)
            assert r.chunks.chosen.visible and r.chunks.candidates.visible
    finally:
        r.close()


def test_records_can_be_given_or_switched_off(server, recorded_trial):
    path, records = recorded_trial
    r = ReplaySession(server, path, records=False)
    r.seek(4.0)
    assert r.records == [] and r.record is None and r.predicted.geometry is None
    r.close()
    r = ReplaySession(server, EPISODE, records=records[:1])   # ReplanRecord objects for a dataset episode
    r.seek(4.0)
    assert r.record is records[0] and r.chunks.chosen.visible
    r.close()
    r = ReplaySession(server, EPISODE)                        # a dataset episode has no records
    assert r.records == []
    r.close()
    with pytest.raises(FileNotFoundError, match="no replan records"):
        ReplaySession(server, EPISODE, records=True)
    assert records_path(path).name == "trial.records.json"
    assert [rec.t for rec in load_records(path.with_name("trial.records.json"))] == [1.0, 3.0, 5.0]
