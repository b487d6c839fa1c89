"""The Viser view rendered by a real browser: headless Chromium (SwiftShader WebGL) screenshots
the demo scene with magenta force arrows; the picture must be non-blank and show them."""
import os
import time
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

from workbench.browser import HeadlessChromium
from workbench.demo import demo_model, squeeze
from workbench.overlay_geometry import contact_forces
from workbench.overlays import ForceArrows
from workbench.viser_scene import MujocoViserScene

CHROMIUM = "/usr/bin/chromium"
SCREENSHOT_COPY = Path("/tmp/hapticwam_viser_browser.png")
WINDOW = (1024, 768)
MAGENTA = (255, 0, 255)



def in_ci(env=os.environ) -> bool:
    """``CI=true`` (GitHub Actions, GitLab and most runners set it; ``.ci/test`` passes it on)."""
    return env.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_chromium(path: str = CHROMIUM, env=os.environ) -> None:
    """Skip without a browser on a workstation; in CI a missing browser fails the run, so the only
    real-browser test can never pass by being skipped."""
    if os.path.exists(path):
        return
    if in_ci(env):
        pytest.fail(f"{path} is not installed and CI={env.get('CI')}: the browser test must run in CI "
                    f"(.ci/install_chromium installs it)", pytrace=False)
    pytest.skip(f"{path} not installed (CI installs it with .ci/install_chromium)")


@pytest.fixture
def chromium():
    require_chromium()
    return CHROMIUM


def magenta_pixels(bgr: np.ndarray) -> int:
    b, g, r = (bgr[..., i].astype(int) for i in range(3))
    return int(((r > 150) & (b > 150) & (g < 100) & (np.abs(r - b) < 60)).sum())


def blue_pixels(bgr: np.ndarray) -> int:
    """Pixels of the blue crate, counted left of Viser's control panel and below its toast."""
    view = bgr[160:, : int(0.65 * WINDOW[0])].astype(int)
    b, g, r = view[..., 0], view[..., 1], view[..., 2]
    return int(((b > 110) & (b > r + 60) & (b > g + 30)).sum())


def test_a_missing_browser_skips_on_a_workstation_and_fails_in_ci(tmp_path):
    missing = str(tmp_path / "no-chromium")
    with pytest.raises(pytest.skip.Exception):
        require_chromium(missing, env={})
    with pytest.raises(pytest.skip.Exception):
        require_chromium(missing, env={"CI": "false"})
    for value in ("true", "1", "TRUE"):
        with pytest.raises(pytest.fail.Exception, match="the browser test must run in CI"):
            require_chromium(missing, env={"CI": value})
    (tmp_path / "chromium").write_text("")
    require_chromium(str(tmp_path / "chromium"), env={"CI": "true"})         # present: runs


def test_browser_renders_scene_and_force_arrows(chromium, server, tmp_path):
    model = demo_model()
    data = mujoco.MjData(model)
    squeeze(model, data, closing=0.05, seconds=0.4)
    MujocoViserScene(server, model).update(data)
    pads = {model.geom("pad_left_box").id, model.geom("pad_right_box").id}
    points, forces = contact_forces(model, data, pads)
    grid = np.array([[x, y, 0.0] for x in (-0.1, 0.1) for y in (-0.1, 0.1)])
    arrows = ForceArrows(server, "/overlays/contacts/forces", scale=0.01, shaft_radius=0.004, head_radius=0.01)
    drawn = arrows.set(np.concatenate([points, grid]), np.concatenate([forces, np.tile([0, 0, 15.0], (4, 1))]),
                       colors=MAGENTA)
    assert len(drawn.length) == len(points) + 4
    # Image-based lighting is prefiltered on the GPU when a client connects; SwiftShader takes
    # 10-20 s for it on 2 busy cores, so the test lights the scene with the default lights plus a hemisphere fill.
    server.scene.configure_environment_map(None)
    server.scene.add_light_hemisphere("/lights/fill", sky_color=(255, 255, 255), ground_color=(90, 90, 90))
    server.initial_camera.position = (0.45, -0.55, 0.45)
    server.initial_camera.look_at = (0.0, -0.02, 0.05)
    url = f"http://127.0.0.1:{server.get_port()}"

    def poll(done, timeout_s):
        """Screenshots every 0.5 s until ``done(image)``; returns the last one and the history."""
        deadline, image, seen = time.monotonic() + timeout_s, None, []
        while time.monotonic() < deadline:
            time.sleep(0.5)
            image = browser.screenshot()
            seen.append((round(float(image.std()), 1), magenta_pixels(image), blue_pixels(image)))
            if done(image):
                break
        return image, seen[-5:]

    browser = HeadlessChromium(tmp_path / "profile")
    try:
        browser.open(url)
        image, seen = poll(lambda im: im.std() > 10 and magenta_pixels(im) >= 300 and blue_pixels(im) >= 300, 45)
        cv2.imwrite(str(SCREENSHOT_COPY), image)
        arrows.clear()                       # a live update must take the arrows off the page
        cleared, seen_cleared = poll(lambda im: magenta_pixels(im) < 20, 15)
    finally:
        browser.close()
    assert image.shape == (WINDOW[1], WINDOW[0], 3)
    # (std, magenta pixels, blue pixels) of the last polls are in each message
    assert image.std() > 10, f"blank page: {seen}"
    assert magenta_pixels(image) >= 300, f"force arrows not visible: {seen}"
    assert blue_pixels(image) >= 300, f"MuJoCo scene (blue crate) not visible: {seen}"
    assert magenta_pixels(cleared) < 20, f"cleared arrows still drawn: {seen_cleared}"
    assert blue_pixels(cleared) >= 300, f"scene lost after clearing the arrows: {seen_cleared}"
