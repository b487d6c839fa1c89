"""Notebook viewers (workbench.notebook): a live trial and recorded replays, each on its own server,
shown as the live link plus a standalone snapshot framed on the overlays, and shut down cleanly."""
import socket
from pathlib import Path

import numpy as np
import pytest

from hapticwam.data.schema import CONTACT_STATE
from workbench.live import FRAME_FOV, overlay_points
from workbench.notebook import SNAPSHOT_WINDOW, live_viewer, replay_time, replay_viewer
from workbench.overlay_geometry import project

DATASET_EPISODE = Path(__file__).resolve().parents[2] / "data_samples/dataset/episodes/waffles_nominal_01000.npz"
FZ = CONTACT_STATE.index("fz")


def refuses(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as c:
        c.settimeout(1.0)
        return c.connect_ex(("127.0.0.1", port)) != 0


def assert_framed(viewer):
    """Every overlay point lies inside the snapshot window seen by the initial camera."""
    cam = viewer.server.initial_camera
    assert cam.fov == pytest.approx(FRAME_FOV)
    xy = project(overlay_points(viewer.session), cam.position, cam.look_at, cam.fov, SNAPSHOT_WINDOW)
    w, h = SNAPSHOT_WINDOW
    assert np.isfinite(xy).all() and (xy >= 0).all() and (xy[:, 0] <= w).all() and (xy[:, 1] <= h).all()


def test_live_viewer_shows_the_pressing_expert_and_shuts_down():
    v = live_viewer("waffles", 101, "expert", profile="ci")
    port = v.server.get_port()
    try:
        s = v.session
        assert (s.obs["contact_state"][:, FZ] > 3.0).all() and 0 < s.n_steps < 90
        assert s.measured.forces.count == 2                    # both measured arrows are drawn
        assert_framed(v)
        html = v._repr_html_()
        assert v.url in html and "<iframe srcdoc=" in html and "__VISER_EMBED_DATA__" in html
        assert "scripted expert" in v.caption and f"step {s.n_steps}" in v.caption
        assert not refuses(port)
    finally:
        v.shutdown()
    assert refuses(port) and v.closed
    v.shutdown()                                                # idempotent
    assert "shut down" in v._repr_html_()


def test_replay_viewer_opens_a_dataset_episode_at_the_firmest_grip(server):
    v = replay_viewer(DATASET_EPISODE, server=server)           # a server of the caller's: left running
    try:
        st = v.session.episode.arrays["tactile/state"][:, :, FZ]
        k = int(np.argmax(st.min(1)))
        assert v.session.time == pytest.approx(float(v.session.episode.arrays["tactile/t"][k]))
        assert v.session.record is None and "waffles_nominal_01000.npz" in v.caption
        assert_framed(v)
    finally:
        v.shutdown()
    assert not v.owns_server and not refuses(server.get_port())


def test_replay_viewer_draws_a_trials_last_replan(recorded_trial):
    path, records = recorded_trial
    v = replay_viewer(path, t="last_replan")
    try:
        assert v.session.time == pytest.approx(5.0) and v.session.record.index == records[-1].index
        assert "replan 3 of 3" in v.caption
        assert [a.count for a in v.session.predicted.arrows] == [2, 2, 2] and v.session.chunks.chosen.visible
        assert_framed(v)
        assert replay_time(v.session, 2.5) == 2.5
        assert replay_time(v.session, None) == pytest.approx(replay_time(v.session, "pinch"))   # both fingers press
        with pytest.raises(ValueError, match="must be a time"):
            replay_time(v.session, "end")
    finally:
        v.shutdown()


def test_replay_time_without_records(server):
    v = replay_viewer(DATASET_EPISODE, t=1.0, server=server, frame=False)
    try:
        assert v.session.time == pytest.approx(1.0)
        with pytest.raises(ValueError, match="no replan records"):
            replay_time(v.session, "last_replan")
    finally:
        v.shutdown()
