"""Screenshot of the Viser view during a live trial with overlays (headless Chromium over DevTools).

    MUJOCO_GL=egl .venv/bin/python -m workbench.screenshot OUT.png [POLICY [MAX_STEPS [wide]]]

POLICY: "expert" or a checkpoint dir (default: the shipped student, else the expert).  The trial
(waffles, seed 101, ci profile) runs until both fingers press with > 3 N or MAX_STEPS (140) steps.
"""
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from workbench.live import LiveSession
from workbench.view import default_policy, start_server, stop_server

from workbench.browser import HeadlessChromium


def magenta_pixels(bgr: np.ndarray) -> int:
    b, g, r = (bgr[..., i].astype(int) for i in range(3))
    return int(((r > 150) & (b > 150) & (g < 100) & (np.abs(r - b) < 60)).sum())


out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/viewer_live.png")
policy, label = default_policy(sys.argv[2] if len(sys.argv) > 2 else None)
print("policy:", label)
server = start_server(port=0)
server.scene.configure_environment_map(None)      # SwiftShader: skip the slow IBL prefilter (as test_browser)
server.scene.add_light_hemisphere("/lights/fill", sky_color=(255, 255, 255), ground_color=(90, 90, 90))
session = LiveSession(server, "waffles", seed=101, policy=policy, profile="ci", set_camera=False)
MAX_STEPS = int(sys.argv[3]) if len(sys.argv) > 3 else 140
while session.n_steps < MAX_STEPS and session.obs["contact_state"][:, 2].min() < 3.0:
    session.step()                                 # until both fingers press with > 3 N
for _ in range(3):
    session.step()
print(f"t = {session.time:.1f} s, pinch = {session.obs['contact_state'][:, 2].round(2)} N, "
      f"replans = {len(getattr(session.policy, 'records', []))}")
tcp = session.env.data.site_xpos[session.env.scene.tcp_site]
WIDE = len(sys.argv) > 4 and sys.argv[4] == "wide"      # close-up on the fingers, or the workspace
server.initial_camera.look_at = tuple(tcp + np.array([0.0, 0.02, -0.06] if WIDE else [0.0, 0.0, -0.025]))
server.initial_camera.position = tuple(tcp + np.array([0.30, -0.26, 0.14] if WIDE else [0.15, -0.10, 0.09]))
browser = HeadlessChromium(Path(tempfile.mkdtemp(prefix="hapticwam-chromium-")))
try:
    browser.open(f"http://127.0.0.1:{server.get_port()}")
    deadline, image, prev = time.monotonic() + 90, None, None
    time.sleep(4.0)
    while time.monotonic() < deadline:           # until the scene has arrived and stopped changing
        time.sleep(1.0)
        image = browser.screenshot()
        if prev is not None and image.std() > 10 and np.abs(image.astype(int) - prev).mean() < 0.05:
            break
        prev = image.astype(int)
    browser.call("Runtime.evaluate", expression=(   # dismiss the "software WebGL rendering" notification
        "document.querySelectorAll('[class*=Notification] button, [class*=notification] button')"
        ".forEach(b => b.click())"))
    time.sleep(1.0)
    image = browser.screenshot()
finally:
    browser.close()
    session.close()
    stop_server(server)
out.parent.mkdir(parents=True, exist_ok=True)
cv2.imwrite(str(out), image)
print(f"{out}: {image.shape[1]}x{image.shape[0]}, std {image.std():.1f}, magenta px {magenta_pixels(image)}")
