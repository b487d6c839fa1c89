"""Notebook viewers (workbench.notebook): a live trial and recorded replays, each on its own server,
shown as the live link plus a PNG snapshot framed like the live view with a close-up inset on the overlays (or a one-line note without a
browser), and shut down cleanly; Viser's banner stays out of the output."""
import base64
import os
import socket
from pathlib import Path

import cv2

import numpy as np
import pytest

from hapticwam.data.schema import CONTACT_STATE
from workbench.live import FRAME_FOV, overlay_points
from workbench import browser, view
from workbench.notebook import (SNAPSHOT_WINDOW, SNAPSHOTS_ENV, NotebookViewer, live_viewer, replay_time,
                                replay_viewer, show_viewer, snapshot_document, snapshot_documents, encode_png)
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
        html = v.html()
        assert v.url in html and v.url in v.text() and "<iframe" not in html
        assert "scripted expert" in v.caption and f"step {s.n_steps}" in v.caption and "scripted expert" in html
        assert not refuses(port)
    finally:
        v.shutdown()
    assert refuses(port) and v.closed
    v.shutdown()                                                # idempotent
    assert v.outputs() == [({"text/plain": "(viewer shut down)"}, {})]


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


def test_without_a_browser_the_snapshot_is_a_one_line_note(server, monkeypatch, tmp_path):
    monkeypatch.setattr(browser, "CHROMIUM", str(tmp_path / "no-chromium"))
    (link, _), (note, meta) = show_viewer(server, caption="a caption").outputs()
    assert server.get_port() and f":{server.get_port()}" in link["text/html"] and "a caption" in link["text/html"]
    assert set(note) == {"text/plain"} and meta == {} and "\n" not in note["text/plain"]
    assert "no Chromium at" in note["text/plain"] and ".ci/install_chromium" in note["text/plain"]
    monkeypatch.setenv(SNAPSHOTS_ENV, "0")
    assert f"{SNAPSHOTS_ENV}=0" in show_viewer(server).outputs()[1][0]["text/plain"]


def test_a_browser_that_fails_is_replaced_once_before_the_note(server, monkeypatch, tmp_path):
    monkeypatch.setattr(browser, "CHROMIUM", __file__)                 # "installed"; never started
    picture = np.full((SNAPSHOT_WINDOW[1], SNAPSHOT_WINDOW[0], 3), 255, np.uint8)
    picture[::2] = 0                                                   # stripes: std > 10
    starts = []

    class Flaky:
        def __init__(self, profile, window):
            starts.append(window)
            if len(starts) == 1:
                raise RuntimeError("chromium did not open its DevTools port")

        def open(self, url):
            pass

        def screenshot(self):
            return picture

        def close(self):
            pass

    monkeypatch.setattr(browser, "HeadlessChromium", Flaky)
    _, (png, meta) = show_viewer(server).outputs()
    assert len(starts) == 2 and "image/png" in png and meta["image/png"]["width"] == SNAPSHOT_WINDOW[0]

    class Broken(Flaky):
        def __init__(self, profile, window):
            starts.append(window)
            raise RuntimeError(f"start {len(starts)} failed")

    monkeypatch.setattr(browser, "HeadlessChromium", Broken)
    _, (note, _) = show_viewer(server).outputs()
    assert len(starts) == 4 and set(note) == {"text/plain"} and "\n" not in note["text/plain"]
    assert "start 3 failed" in note["text/plain"] and "start 4 failed" in note["text/plain"]


def test_the_snapshot_document_leaves_the_live_scene_as_it_was(server):
    server.scene.configure_environment_map()                       # Viser's default, stated (as restored)
    before = server.scene.as_html()
    doc = snapshot_document(server)
    assert "__VISER_EMBED_DATA__" in doc and "display:none" in doc
    after = server.scene.as_html()
    assert len(doc) < len(before) - 10_000                         # no environment map (its HDRI) in the snapshot
    assert 0 <= len(after) - len(before) < 200                     # the fill light is gone again (a removal)


def test_a_framed_viewer_is_snapshot_from_the_live_view_with_the_close_up_inset():
    """A viewer framed on the overlays draws two documents (its close-up, then the live view's camera,
    composed as the README's screenshots); the initial camera is restored; an unframed one draws one."""
    from workbench.live import CAMERA
    v = live_viewer("waffles", 101, "expert", profile="ci")
    try:
        cam = v.server.initial_camera
        before = (tuple(cam.position), tuple(cam.look_at), cam.fov)
        docs = snapshot_documents(v.server)
        assert len(docs) == 2 and docs[0] != docs[1]
        assert (tuple(cam.position), tuple(cam.look_at), cam.fov) == before
        cam.position, cam.look_at = CAMERA["position"], CAMERA["look_at"]
        assert len(snapshot_documents(v.server)) == 1
    finally:
        v.shutdown()


def test_the_palette_png_keeps_a_small_magenta_arrow():
    y, x = np.mgrid[0:420, 0:960]
    noise = np.random.default_rng(0).integers(0, 12, (420, 960, 3))             # as SwiftShader's shading
    bgr = (np.stack([x / 960 * 200, y / 420 * 200, 100 + 0 * x], -1) + noise).astype(np.uint8)
    bgr[200:210, 500:530] = (255, 0, 255)                                        # 300 px of arrow magenta
    png = encode_png(bgr)
    back = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    b, g, r = (back[..., i].astype(int) for i in range(3))
    assert back.shape == bgr.shape and ((r > g + 60) & (b > g + 30))[200:210, 500:530].all()
    assert np.abs(back.astype(int) - bgr).mean() < 10 and len(png) < len(encode_png(bgr, colors=0)) / 2


def test_start_and_stop_print_no_viser_banner(capsys):
    s = view.start_server(port=0)
    view.stop_server(s)
    out = capsys.readouterr()
    assert "viser" not in out.out + out.err and "Websocket" not in out.out + out.err


@pytest.mark.skipif(not os.path.exists(browser.CHROMIUM), reason="needs Chromium (.ci/install_chromium)")
def test_the_snapshot_is_a_png_of_the_pressing_fingers(monkeypatch):
    monkeypatch.delenv(SNAPSHOTS_ENV, raising=False)
    v = live_viewer("waffles", 101, "expert", profile="ci")
    try:
        (_, _), (png, meta) = v.outputs()
    finally:
        v.shutdown()
    assert "image/png" in png, png.get("text/plain")          # the note says why there is no PNG
    image = cv2.imdecode(np.frombuffer(base64.b64decode(png["image/png"]), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (SNAPSHOT_WINDOW[1], SNAPSHOT_WINDOW[0], 3) and image.std() > 10
    assert meta == {"image/png": {"width": SNAPSHOT_WINDOW[0], "height": SNAPSHOT_WINDOW[1]}}
    b, g, r = (image[..., i].astype(int) for i in range(3))
    assert ((r > g + 60) & (b > g + 30)).sum() > 30                # the magenta measured force arrows
    assert isinstance(v, NotebookViewer)
