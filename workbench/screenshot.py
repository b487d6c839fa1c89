"""Screenshot of the Viser view during a live trial with overlays (headless Chromium over DevTools).

    MUJOCO_GL=egl .venv/bin/python -m workbench.screenshot OUT.png [POLICY [MAX_STEPS [close]]]

The pictures in docs/ (from the repository root; Chromium from ``.ci/install_chromium``)::

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python -m workbench.screenshot docs/viewer_student.png data_samples/checkpoints/student 30
    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python -m workbench.screenshot docs/viewer_live.png expert

The script exits 1 when a check of :func:`main` fails (after writing the picture).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

TASK, SEED, PROFILE = "waffles", 101, "ci"
# default MAX_STEPS: the expert presses at ~5 s; by step 30 a replanning policy has made a few replans
# with the gripper low over the object (docs/viewer_student.png is the shipped student at that
# default: since session 12 it grasps by about 4.5 s, where its candidate paths are too short to see
# in the close-up)
EXPERT_MAX_STEPS, REPLAN_MAX_STEPS = 140, 30
WIDE_OFFSET = np.array([0.30, -0.26, 0.14])        # camera - look_at of a framed close-up (m) (live.FRAME_DIRECTION)
CLOSE_OFFSET = np.array([0.15, -0.10, 0.09])       # camera - TCP of the expert's close-up on the fingers (m)
VIEWER_FOV = 75.0 * np.pi / 180.0                  # rad, Viser's default vertical field of view (the live view's)
INSET_SCALE = 0.4                                  # the close-up inset's size, a share of the picture's
INSET_MARGIN = 12                                  # px from the picture's left and bottom edges
PANEL_PX = 340                                     # width of Viser's control panel on the right (px)
MIN_PIXELS = 30                                    # an overlay group counts as visible from this many pixels
CHANGED = 30                                       # a pixel changed when a channel moves by more than this


# --- picture checks (no browser needed) -------------------------------------------------------

def magenta_pixels(bgr: np.ndarray) -> int:
    """Pixels of the measured force arrows' magenta (255, 0, 255), shaded, also as seen through the
    see-through object (about (140, 40, 100)): red and blue well above green."""
    b, g, r = (bgr[..., i].astype(int) for i in range(3))
    return int(((r > g + 60) & (b > g + 30)).sum())


def green_pixels(bgr: np.ndarray) -> int:
    """Pixels of the chosen chunk's green (0, 200, 80), as the browser draws it (about (80, 200, 100))."""
    b, g, r = (bgr[..., i].astype(int) for i in range(3))
    return int(((g > 150) & (g > r + 50) & (g > b + 50)).sum())


def color_pixels(bgr: np.ndarray, rgb: Sequence[int], tol: int = 40) -> int:
    """Pixels within ``tol`` (every channel) of the RGB colour ``rgb``."""
    target = np.asarray(rgb, int)[::-1]
    return int((np.abs(bgr.astype(int) - target).max(-1) <= tol).sum())


def changed_mask(a: np.ndarray, b: np.ndarray, threshold: int = CHANGED) -> np.ndarray:
    """``(H, W)`` bool: where two screenshots differ by more than ``threshold`` in some channel."""
    return np.abs(a.astype(int) - b.astype(int)).max(-1) > threshold


def with_inset(image: np.ndarray, close: np.ndarray, scale: float = INSET_SCALE, panel_px: int = PANEL_PX,
               margin: int = INSET_MARGIN) -> np.ndarray:
    """``image`` with the close-up ``close`` pasted into its lower left corner, ``margin`` px from the
    edges and outlined in dark grey (2 px): of ``close``, the part left of Viser's ``panel_px`` wide
    control panel, cut to the picture's aspect ratio (centred vertically) and shrunk to ``scale`` of the
    picture's width.  Both ``(H, W, 3)`` uint8, the same shape."""
    if image.shape != close.shape or image.ndim != 3:
        raise ValueError(f"with_inset: image {image.shape} and close-up {close.shape} must be the same (H, W, 3)")
    h, w = image.shape[:2]
    cw = w - int(panel_px)
    ch = min(h, int(round(cw * h / w)))
    top = (h - ch) // 2
    iw = int(round(w * scale))
    ih = int(round(iw * ch / cw))
    small = cv2.resize(close[top:top + ch, :cw], (iw, ih), interpolation=cv2.INTER_AREA)
    out = image.copy()
    y0, x0 = h - margin - ih, margin
    out[y0 - 2:y0 + ih + 2, x0 - 2:x0 + iw + 2] = 60
    out[y0:y0 + ih, x0:x0 + iw] = small
    return out


def set_view(server, position, look_at, fov: float) -> None:
    """Move every connected browser's camera (the initial camera only reaches new clients)."""
    for client in server.get_clients().values():
        with client.atomic():
            client.camera.fov = float(fov)
            client.camera.position = tuple(position)
            client.camera.look_at = tuple(look_at)          # after the position: keeps looking at it


# --- the trial ----------------------------------------------------------------------------------

def run_trial(server, policy, max_steps: int):
    """The live session, stepped until both fingers press with > 3 N or ``max_steps``, then three more."""
    from workbench.live import LiveSession
    session = LiveSession(server, TASK, seed=SEED, policy=policy, profile=PROFILE, set_camera=False)
    while session.n_steps < max_steps and session.obs["contact_state"][:, 2].min() < 3.0:
        session.step()
    for _ in range(3):
        session.step()
    return session


def drawn_record_checks(session) -> list[str]:
    """Failures of the server-side checks: the last replan record's package and chunks are set."""
    rec = session.last_record
    if rec is None:
        return []
    bad = []
    if session._drawn_record is not rec:
        bad.append("the chunks drawn are not the last replan record's")
    if not session.chunks.chosen.visible:
        bad.append("the chosen chunk is hidden")
    if sum(a.count for a in session.predicted.arrows) == 0:
        bad.append("no predicted arrow is drawn")
    return bad


# --- the browser ------------------------------------------------------------------------------

def settle(browser, timeout_s: float = 60.0, first_wait: float = 1.0) -> np.ndarray:
    """Screenshots every second until the page has content and stopped changing; the last one."""
    deadline, image, prev = time.monotonic() + timeout_s, None, None
    time.sleep(first_wait)
    while time.monotonic() < deadline:
        time.sleep(1.0)
        image = browser.screenshot()
        if prev is not None and image.std() > 10 and np.abs(image.astype(int) - prev).mean() < 0.05:
            break
        prev = image.astype(int)
    return image


def hidden_mask(server, browser, handles: Iterable, image: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: the pixels of ``image`` that change when ``handles`` are hidden (shown again after)."""
    handles = [h for h in handles if h.visible]
    if not handles:
        return np.zeros(image.shape[:2], bool)
    with server.atomic():
        for h in handles:
            h.visible = False
    without = settle(browser, 30.0)
    with server.atomic():
        for h in handles:
            h.visible = True
    settle(browser, 30.0)
    return changed_mask(image, without)


def main(argv: list[str]) -> int:
    """POLICY: "expert" or a checkpoint dir (default: the shipped student, else the expert); the trial
    (waffles, seed 101, ci profile) runs until both fingers press with > 3 N or MAX_STEPS steps, then
    three more (:func:`run_trial`).

    Camera: framed as the live view (``hapticwam view``, :data:`workbench.live.CAMERA` at Viser's
    default field of view): the UR3, the object and the bin, with a close-up inset of the pads in its
    lower left corner (:func:`with_inset`, outlined), where the overlays are drawn large enough to
    read.  The close-up is the expert's fingers, or, for a policy with replan records, what its
    overlays draw -- the TCP, the pads, the predicted force arrows of its last replan and the
    candidate end-effector paths -- left of Viser's control panel
    (:func:`workbench.live.frame_overlays`).  ``close``: the close-up alone.

    Checks: the session drew the policy's last replan record (predicted arrows and chunks set on the
    server), and the overlays are visible in the close-up: each overlay group is hidden in turn and
    the pixels that change counted (measured force arrows when the fingers press; predicted package
    and candidate chunks for a replanning policy), together with pixels of the overlays' own colours
    (magenta measured arrows, green chosen chunk, the predicted event colours).  Returns 1 when one
    fails."""
    from hapticwam.data.schema import EVENTS
    from workbench.browser import WINDOW, HeadlessChromium
    from workbench.live import CAMERA, frame_overlays
    from workbench.predicted import faded_color
    from workbench.view import CHECKPOINTS, default_policy, start_server, stop_server

    out = Path(argv[0] if argv else "docs/viewer_student.png")
    policy, label = default_policy(argv[1] if len(argv) > 1 else None,
                                   Path(os.path.relpath(CHECKPOINTS)))   # the status line names it relative
    replans = hasattr(policy, "records")
    if replans:                                      # the sampled trial must not depend on the core count
        import torch
        torch.set_num_threads(1)
    max_steps = int(argv[2]) if len(argv) > 2 else (REPLAN_MAX_STEPS if replans else EXPERT_MAX_STEPS)
    close_only = len(argv) > 3 and argv[3] == "close"
    print("policy:", label)
    server = start_server(port=0)
    server.scene.configure_environment_map(None)  # SwiftShader: skip the slow IBL prefilter (as test_browser)
    server.scene.add_light_hemisphere("/lights/fill", sky_color=(255, 255, 255), ground_color=(90, 90, 90))
    session = run_trial(server, policy, max_steps)
    pinch = session.obs["contact_state"][:, 2]
    rec = session.last_record
    print(f"t = {session.time:.1f} s, {session.n_steps} steps, pinch = {pinch.round(2)} N, "
          f"replans = {len(getattr(session.policy, 'records', []))}")
    failures = drawn_record_checks(session)
    tcp = session.env.data.site_xpos[session.env.scene.tcp_site]
    if rec is not None:                              # the close-up: the predicted package and the chunks
        frame_overlays(session, WINDOW, panel_px=PANEL_PX, direction=WIDE_OFFSET)
    else:                                            # the close-up on the fingers
        look, pos = tcp + np.array([0.0, 0.0, -0.025]), tcp + CLOSE_OFFSET
        server.initial_camera.look_at, server.initial_camera.position = tuple(look), tuple(pos)
    masks = {}
    profile = Path(tempfile.mkdtemp(prefix="hapticwam-chromium-"))
    browser = HeadlessChromium(profile)
    try:
        browser.open(f"http://127.0.0.1:{server.get_port()}")
        settle(browser, 90.0, first_wait=4.0)        # until the scene has arrived and stopped changing
        browser.call("Runtime.evaluate", expression=(   # dismiss the "software WebGL rendering" notification
            "document.querySelectorAll('[class*=Notification] button, [class*=notification] button')"
            ".forEach(b => b.click())"))
        image = settle(browser, 30.0)
        m = session.measured.forces
        masks["measured"] = hidden_mask(server, browser, (m.shaft, m.head), image)
        if rec is not None:
            pred = [h for a in session.predicted.arrows for h in (a.shaft, a.head)] + [session.predicted.cops]
            masks["predicted"] = hidden_mask(server, browser, pred, image)
            c = session.chunks
            masks["chunks"] = hidden_mask(server, browser, (c.candidates, c.chosen, c.vetoed), image)
        close = image
        if not close_only:                           # the live view's framing, the close-up inset
            set_view(server, CAMERA["position"], CAMERA["look_at"], VIEWER_FOV)
            image = with_inset(settle(browser, 30.0), close)
    finally:
        browser.close()
        shutil.rmtree(profile, ignore_errors=True)
        session.close()
        stop_server(server)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), image)
    print(f"{out}: {image.shape[1]}x{image.shape[0]}, std {image.std():.1f}")
    counts = {"measured force arrows: px that change when hidden": int(masks["measured"].sum()),
              "  of them magenta": magenta_pixels(close * masks["measured"][..., None])}
    if rec is not None:
        g = session.predicted.geometry
        counts["predicted package (arrows + CoPs): px that change when hidden"] = int(masks["predicted"].sum())
        for j, e in enumerate(g.events):
            counts[f"  of them near the +{j + 1} s colour ({EVENTS[e]}, faded)"] = color_pixels(
                close * masks["predicted"][..., None], faded_color(e, j), tol=60)
        counts["candidate chunks: px that change when hidden"] = int(masks["chunks"].sum())
        counts["  of them green (the chosen chunk)"] = green_pixels(close * masks["chunks"][..., None])
    for k, v in counts.items():
        print(f"  {k}: {v}")
    if (pinch > 3.0).all() and masks["measured"].sum() < MIN_PIXELS:
        failures.append("the fingers press but the measured force arrows are not visible")
    if rec is not None:
        for k in ("predicted", "chunks"):
            if masks[k].sum() < MIN_PIXELS:
                failures.append(f"the {k} overlay is not visible ({masks[k].sum()} px)")
        if counts["  of them green (the chosen chunk)"] < MIN_PIXELS:
            failures.append("the chosen chunk is not visible")
    for f in failures:
        print("check failed:", f, file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
