"""Notebook output for the Viser view: the live link plus a static snapshot of the scene.

    show_viewer(panel.session)     # or a ReplaySession, a WorkbenchPanel or a ViserServer

    v = live_viewer("waffles", 101, "expert")          # a live trial stepped until both fingers press
    v = replay_viewer("runs/eval/trials/student__intact__waffles__101.npz")   # + its replan records
    v                              # the cell's value: the live link and the snapshot
    v.shutdown()                   # (last cell) remove the session, stop the server

The live view only exists while the kernel runs its server; the snapshot (Viser's standalone HTML
of the current scene, ``server.scene.as_html()``, in an ``<iframe srcdoc>``) stays visible in an
executed notebook.  :func:`live_viewer` and :func:`replay_viewer` start their own server
(:func:`workbench.view.start_server`: port 8080, else the next free one; stopped at interpreter
exit at the latest) and frame the initial camera on the overlays around the gripper
(:func:`workbench.live.frame_overlays`; ``frame=False``: the workspace view).
"""
from __future__ import annotations

import contextlib

import html
from pathlib import Path
from typing import Any

import numpy as np
from IPython.display import HTML

from hapticwam.data.schema import CONTACT_STATE

SNAPSHOT_WINDOW = (960, 420)      # px: the snapshot iframe as a notebook shows it (width 100 %, height)
_FZ = CONTACT_STATE.index("fz")


def _server(obj: Any):
    server = getattr(obj, "server", obj)
    if not hasattr(server, "scene") or not hasattr(server, "get_port"):
        raise TypeError(f"show_viewer: expected a session, a panel or a ViserServer, got {type(obj).__name__}")
    return server


def viewer_html(obj: Any, height: int = 420, snapshot: bool = True) -> str:
    """HTML with the live URL and (``snapshot``) the current scene embedded as a standalone viewer."""
    from workbench.view import server_url
    server = _server(obj)
    url = server_url(server)
    out = [f'<p>Live Viser view (while this kernel runs): <a href="{url}" target="_blank">{url}</a></p>']
    if snapshot:
        doc = server.scene.as_html()
        out.append(f'<iframe srcdoc="{html.escape(doc, quote=True)}" width="100%" height="{int(height)}" '
                   'style="border:1px solid #ddd"></iframe>')
    return "\n".join(out)


def show_viewer(obj: Any, height: int = 420, snapshot: bool = True) -> HTML:
    """``IPython.display.HTML``: the live link and a static snapshot (the value of a notebook cell)."""
    return HTML(viewer_html(obj, height, snapshot))


class NotebookViewer:
    """A Viser server showing one :class:`~workbench.live.LiveSession` or
    :class:`~workbench.replay.ReplaySession`; as a cell's value it renders :func:`viewer_html`."""

    def __init__(self, server, session, caption: str = "", height: int = 420, owns_server: bool = True):
        self.server, self.session, self.caption, self.height = server, session, caption, height
        self.owns_server = owns_server
        self.closed = False

    @property
    def url(self) -> str:
        from workbench.view import server_url
        return server_url(self.server)

    def html(self, snapshot: bool = True) -> str:
        text = viewer_html(self.server, self.height, snapshot)
        return (f"<p><b>{html.escape(self.caption)}</b></p>\n" + text) if self.caption else text

    def show(self, snapshot: bool = True) -> HTML:
        return HTML(self.html(snapshot))

    def _repr_html_(self) -> str:
        if self.closed:
            return "<p>(viewer shut down)</p>"
        return self.html()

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
                server=None, height: int = 420) -> NotebookViewer:
    """A live trial (:class:`~workbench.live.LiveSession`) stepped until both fingers press with
    more than ``until_pinch`` N (None: straight to ``max_steps``) or ``max_steps`` 10 Hz steps,
    with the measured (and, for a replanning policy, predicted) overlays drawn."""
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
    return NotebookViewer(server, session, caption, height, owns_server=own)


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
                  server=None, caption: str | None = None, height: int = 420) -> NotebookViewer:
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
    return NotebookViewer(server, session, caption, height, owns_server=own)
