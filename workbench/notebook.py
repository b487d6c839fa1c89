"""Notebook output for the Viser view: the live link plus a static snapshot of the scene.

    show_viewer(panel.session)     # or a ReplaySession, a WorkbenchPanel or a ViserServer

The live view only exists while the kernel runs its server; the snapshot (Viser's standalone
HTML of the current scene, ``server.scene.as_html()``, in an ``<iframe srcdoc>``) stays visible
in an executed notebook.
"""
from __future__ import annotations

import html
from typing import Any

from IPython.display import HTML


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
