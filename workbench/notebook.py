"""Notebook output for the Viser view: the live link plus a static PNG snapshot of the scene.

    show_viewer(panel.session)     # or a ReplaySession, a WorkbenchPanel or a ViserServer

    v = live_viewer("waffles", 101, "expert")          # a live trial stepped until both fingers press
    v = replay_viewer("runs/eval/trials/student__intact__waffles__101.npz")   # + its replan records
    v                              # the cell's value: the live link and the snapshot
    v.shutdown()                   # (last cell) remove the session, stop the server

The live view only exists while the kernel runs its server; the PNG stays visible wherever the
executed notebook is read (a code host strips ``<iframe>`` and scripts, never images).
"""
from __future__ import annotations

import base64
import contextlib
import html
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hapticwam.data.schema import CONTACT_STATE

SNAPSHOT_WINDOW = (960, 420)      # px: the snapshot's size (the initial camera is framed for it)
SNAPSHOT_TIMEOUT_S = 60.0         # the longest a snapshot waits for the browser to draw the scene
SNAPSHOT_ATTEMPTS = 2             # browsers tried before the PNG becomes a note saying why
SNAPSHOT_COLORS = 256            # palette PNG (encode_png): ~50 kB per snapshot in a committed notebook
SNAPSHOTS_ENV = "HAPTICWAM_SNAPSHOTS"   # "0": no browser is started, the note is written instead
# Viser's "software WebGL rendering" notification would cover the top left of every snapshot
_HIDE_NOTIFICATIONS = "<style>[class*=Notification],[class*=notification]{display:none!important}</style>"
_FZ = CONTACT_STATE.index("fz")


def _server(obj: Any):
    server = getattr(obj, "server", obj)
    if not hasattr(server, "scene") or not hasattr(server, "get_port"):
        raise TypeError(f"show_viewer: expected a session, a panel or a ViserServer, got {type(obj).__name__}")
    return server


# --- the PNG snapshot -----------------------------------------------------------------------------

class SnapshotUnavailable(RuntimeError):
    """No PNG snapshot could be made; the message says why (it becomes the note in the output)."""


def snapshot_document(server) -> str:
    """Viser's standalone HTML of ``server``'s scene as the snapshot renders it.

    As in :mod:`workbench.screenshot`, the environment map is left out (SwiftShader's image-based
    lighting prefilter takes ~15 s) and a hemisphere light fills in; both are restored on the live
    server right after the document is taken.  Viser's notifications are hidden."""
    scene = server.scene
    scene.configure_environment_map(None)
    fill = scene.add_light_hemisphere("/snapshot_fill", sky_color=(255, 255, 255), ground_color=(90, 90, 90))
    try:
        doc = scene.as_html()
    finally:
        fill.remove()
        scene.configure_environment_map()                # Viser's default, which every session uses
    head = doc.index("</head>")
    return doc[:head] + _HIDE_NOTIFICATIONS + doc[head:]


def _drawn(browser, timeout_s: float) -> np.ndarray:
    """The first screenshot with content that two following ones (0.5 s apart) repeat exactly."""
    deadline, prev, same = time.monotonic() + timeout_s, None, 0
    while time.monotonic() < deadline:
        time.sleep(0.5)
        image = browser.screenshot()
        same = same + 1 if prev is not None and np.array_equal(image, prev) else 0
        if image.std() > 10 and same >= 2:
            return image
        prev = image
    raise SnapshotUnavailable(f"the browser did not finish drawing the scene in {timeout_s:.0f} s")


def snapshot_png(obj: Any, window: tuple[int, int] = SNAPSHOT_WINDOW,
                 timeout_s: float = SNAPSHOT_TIMEOUT_S) -> bytes:
    """PNG bytes of the scene of ``obj`` (a session, panel or ViserServer) as headless Chromium
    draws it at ``window`` px; raises :class:`SnapshotUnavailable` saying why when it cannot.

    Chromium (``.ci/install_chromium``; SwiftShader WebGL) draws Viser's standalone HTML of the
    scene (``server.scene.as_html()``): the picture the live view shows, without its control panel;
    a viewer framed on the overlays is drawn twice, from the live view's camera (arm, object and
    bin) with its close-up on the pads as an inset in the lower left corner
    (:func:`snapshot_documents`, as the README's screenshots)."""
    from workbench import browser as chromium
    if os.environ.get(SNAPSHOTS_ENV, "1").strip() == "0":
        raise SnapshotUnavailable(f"{SNAPSHOTS_ENV}=0")
    if not os.path.exists(chromium.CHROMIUM):
        raise SnapshotUnavailable(f"no Chromium at {chromium.CHROMIUM} (.ci/install_chromium installs it)")
    docs = snapshot_documents(_server(obj))
    reasons = []
    for _ in range(SNAPSHOT_ATTEMPTS):               # a fresh browser when one fails (a loaded machine)
        try:
            images = _draw_documents(docs, window, timeout_s)
            break
        except SnapshotUnavailable as e:
            reasons.append(str(e))
    else:
        raise SnapshotUnavailable("; then ".join(reasons))
    if len(images) == 1:
        return encode_png(images[0])
    from workbench.screenshot import with_inset
    close, wide = images
    return encode_png(with_inset(wide, close, panel_px=0))


def _draw_documents(docs: list[str], window: tuple[int, int], timeout_s: float) -> list[np.ndarray]:
    """One headless Chromium drawing each document in turn; :class:`SnapshotUnavailable` says why not."""
    from workbench import browser as chromium
    images = []
    with tempfile.TemporaryDirectory(prefix="hapticwam-snapshot-") as tmp:
        try:
            b = chromium.HeadlessChromium(Path(tmp) / "profile", window)
        except Exception as e:                               # a browser that does not start
            raise SnapshotUnavailable(f"Chromium did not start ({type(e).__name__}: {e})") from e
        try:
            for i, doc in enumerate(docs):
                page = Path(tmp) / f"scene{i}.html"
                page.write_text(doc)
                b.open(page.as_uri())
                images.append(_drawn(b, timeout_s))
        except SnapshotUnavailable:
            raise
        except Exception as e:
            raise SnapshotUnavailable(f"rendering failed ({type(e).__name__}: {e})") from e
        finally:
            b.close()
    return images


def snapshot_documents(server) -> list[str]:
    """The documents a snapshot draws: the scene from the server's initial camera and, when that camera
    is a close-up (:func:`workbench.live.frame_overlays`), from the live view's camera as well -- the
    snapshot is then the live view's picture (arm, object and bin) with the close-up as an inset in its
    lower left corner, as the README's screenshots.  The initial camera is restored."""
    from workbench.live import CAMERA
    from workbench.screenshot import VIEWER_FOV
    close = snapshot_document(server)
    cam = server.initial_camera
    saved = (tuple(cam.position), tuple(cam.look_at), float(cam.fov))
    if np.allclose(saved[0], CAMERA["position"]) and np.allclose(saved[1], CAMERA["look_at"]):
        return [close]
    try:
        cam.fov = VIEWER_FOV
        cam.position = CAMERA["position"]
        cam.look_at = CAMERA["look_at"]                 # after the position: keeps looking at it
        wide = snapshot_document(server)
    finally:
        cam.fov = saved[2]
        cam.position = saved[0]
        cam.look_at = saved[1]
    return [close, wide]


def encode_png(bgr: np.ndarray, colors: int = SNAPSHOT_COLORS) -> bytes:
    """A compact PNG of a ``(H, W, 3)`` BGR picture: a palette of ``colors`` colours chosen by
    Pillow's octree quantiser (it keeps small saturated regions such as the magenta force arrows;
    a median cut turns them grey), about 10x smaller than the full-colour PNG; 0: full colour."""
    import io
    import cv2
    if colors:
        from PIL import Image                      # Pillow: a dependency of matplotlib
        pal = Image.fromarray(np.ascontiguousarray(bgr[..., ::-1])).quantize(colors, method=Image.Quantize.FASTOCTREE)
        buf = io.BytesIO()
        pal.save(buf, format="PNG", optimize=True)
        return buf.getvalue()
    ok, png = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise SnapshotUnavailable("the screenshot could not be encoded as PNG")
    return png.tobytes()


# --- what a cell shows --------------------------------------------------------------------------

def viewer_html(obj: Any, caption: str = "") -> str:
    """HTML: the caption (bold) and the live URL of ``obj``'s Viser server."""
    from workbench.view import server_url
    url = server_url(_server(obj))
    out = [f"<p><b>{html.escape(caption)}</b></p>"] if caption else []
    out.append(f'<p>Live Viser view (while this kernel runs): <a href="{url}" target="_blank">{url}</a></p>')
    return "\n".join(out)


class ViewerOutput:
    """The Viser view of ``server`` as a cell's value: the caption and the live link (HTML, with
    a plain-text copy), then the PNG snapshot or a one-line note saying why there is none (no
    Chromium, ``HAPTICWAM_SNAPSHOTS=0``, or the rendering failed)."""

    def __init__(self, server, caption: str = "", window: tuple[int, int] = SNAPSHOT_WINDOW):
        self.server, self.caption, self.window = _server(server), caption, tuple(window)

    @property
    def url(self) -> str:
        from workbench.view import server_url
        return server_url(self.server)

    def html(self) -> str:
        return viewer_html(self.server, self.caption)

    def text(self) -> str:
        head = f"{self.caption}\n" if self.caption else ""
        return f"{head}Live Viser view (while this kernel runs): {self.url}"

    def snapshot(self) -> tuple[bytes | None, str]:
        """``(png, "")``, or ``(None, note)`` when no snapshot can be made."""
        try:
            return snapshot_png(self.server, self.window), ""
        except SnapshotUnavailable as e:
            return None, f"(no static snapshot of the 3D view: {e})"

    def outputs(self) -> list[tuple[dict, dict]]:
        """``[(mime bundle, metadata), ...]``: what the cell displays (the link, then the PNG or the note)."""
        out = [({"text/html": self.html(), "text/plain": self.text()}, {})]
        png, note = self.snapshot()
        if png is None:
            out.append(({"text/plain": note}, {}))
        else:
            w, h = self.window
            out.append(({"image/png": base64.b64encode(png).decode("ascii"),
                         "text/plain": f"<snapshot of the 3D view, {w} x {h} px>"},
                        {"image/png": {"width": w, "height": h}}))
        return out

    def _ipython_display_(self) -> None:
        from IPython.display import display
        for bundle, metadata in self.outputs():
            display(bundle, metadata=metadata, raw=True)


def show_viewer(obj: Any, caption: str = "", window: tuple[int, int] = SNAPSHOT_WINDOW) -> ViewerOutput:
    """The live link and a PNG snapshot of ``obj``'s scene (a session, panel or ViserServer), as
    the value of a notebook cell."""
    return ViewerOutput(obj, caption, window)


class NotebookViewer(ViewerOutput):
    """A Viser server showing one :class:`~workbench.live.LiveSession` or
    :class:`~workbench.replay.ReplaySession`; as a cell's value, a :class:`ViewerOutput`."""

    def __init__(self, server, session, caption: str = "", window: tuple[int, int] = SNAPSHOT_WINDOW,
                 owns_server: bool = True):
        super().__init__(server, caption, window)
        self.session, self.owns_server = session, owns_server
        self.closed = False

    def outputs(self) -> list[tuple[dict, dict]]:
        return [({"text/plain": "(viewer shut down)"}, {})] if self.closed else super().outputs()

    def shutdown(self) -> None:
        """Remove the session from the view and stop the server if the viewer started it (idempotent)."""
        from workbench.view import stop_server
        if self.closed:
            return
        self.closed = True
        try:
            self.session.close()
        finally:
            if self.owns_server:
                stop_server(self.server)


@contextlib.contextmanager
def _owned_server(server):
    """``(server, owned)``: the given server, or a new one that is stopped again if building the
    view fails."""
    from workbench.view import start_server, stop_server
    own = server is None
    server = start_server(log=None) if own else server
    try:
        yield server, own
    except BaseException:
        if own:
            stop_server(server)
        raise


def live_viewer(task: str = "waffles", seed: int = 101, policy: Any = "expert", profile: str = "ci",
                until_pinch: float | None = 3.0, max_steps: int = 90, frame: bool = True,
                server=None) -> NotebookViewer:
    """A live trial (:class:`~workbench.live.LiveSession`) stepped until both fingers press with
    more than ``until_pinch`` N (None: straight to ``max_steps``) or ``max_steps`` 10 Hz steps,
    with the measured (and, for a replanning policy, predicted) overlays drawn.

    :func:`live_viewer` and :func:`replay_viewer` start their own server when ``server`` is None
    (:func:`workbench.view.start_server`: port 8080, else the next free one; stopped at interpreter
    exit at the latest; Viser's banner is not printed) and frame the initial camera on the overlays
    around the gripper (:func:`workbench.live.frame_overlays`; ``frame=False``: the workspace view)."""
    from workbench.live import LiveSession, frame_overlays
    with _owned_server(server) as (server, own):
        session = LiveSession(server, task, seed, policy, profile=profile)
        while not session.done and session.n_steps < max_steps and (
                until_pinch is None or session.obs["contact_state"][:, _FZ].min() <= until_pinch):
            session.step()
        if frame:
            frame_overlays(session, SNAPSHOT_WINDOW)
    pinch = session.obs["contact_state"][:, _FZ]
    caption = (f"{task} seed {seed} · {session.policy_name} · live, t = {session.time:.1f} s "
               f"(step {session.n_steps}), pinch {pinch[0]:.1f} / {pinch[1]:.1f} N")
    return NotebookViewer(server, session, caption, owns_server=own)


def replay_time(session, t: float | str | None = None) -> float:
    """The time a replay opens at: a number (s); ``"pinch"``: the firmest two-finger grip;
    ``"last_replan"``: the last replan record; None: the firmest grip if both fingers ever press
    (> 0.5 N), else the last replan, else 0."""
    if isinstance(t, (int, float)):
        return float(t)
    ep = session.episode
    grip, t_grip = -np.inf, 0.0
    if ep.has("tactile"):
        fz = np.nan_to_num(np.asarray(ep.arrays["tactile/state"], np.float64)[:, :, _FZ], nan=0.0).min(1)
        k = int(np.argmax(fz))
        grip, t_grip = float(fz[k]), float(ep.arrays["tactile/t"][k])
    last = float(session.records[-1].t) if session.records else None
    if t == "pinch" or (t is None and (grip > 0.5 or last is None)):
        return t_grip
    if t in ("last_replan", None):
        if last is None:
            raise ValueError("replay_time: the episode has no replan records")
        return last
    raise ValueError(f"replay_time: t must be a time, 'pinch', 'last_replan' or None, got {t!r}")


def replay_viewer(episode: Any, t: float | str | None = None, records: Any = None, frame: bool = True,
                  server=None, caption: str | None = None) -> NotebookViewer:
    """A recorded episode or evaluation trial (:class:`~workbench.replay.ReplaySession`, with the
    trial's replan records when ``<stem>.records.json`` lies beside it) shown at :func:`replay_time`."""
    from workbench.live import frame_overlays
    from workbench.replay import ReplaySession
    with _owned_server(server) as (server, own):
        session = ReplaySession(server, episode, records=records)
        session.seek(replay_time(session, t))
        if frame:
            frame_overlays(session, SNAPSHOT_WINDOW)
    if caption is None:
        rec = session.record
        drawn = (f", replan {rec.index + 1} of {len(session.records)} (t = {rec.t:.1f} s) drawn"
                 if rec is not None else "")
        name = Path(str(session.episode.path)).name if session.episode.path else session.episode.name
        caption = f"{name} · replay at t = {session.time:.2f} s of {session.duration:.1f} s{drawn}"
    return NotebookViewer(server, session, caption, owns_server=own)
