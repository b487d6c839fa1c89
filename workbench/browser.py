"""Headless Chromium driven over the DevTools protocol (the protocol chromedriver speaks):
load a page, wait, and take screenshots.  Used by the real-browser test and by
``python -m workbench.screenshot``.  Needs Debian's ``chromium`` (``.ci/install_chromium``)."""
import base64
import json
import os
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
from websockets.sync.client import connect

CHROMIUM = "/usr/bin/chromium"
WINDOW = (1024, 768)


class HeadlessChromium:
    """Headless Chromium driven over the DevTools protocol (the protocol chromedriver speaks).

    The browser renders in real time, so the test can poll screenshots until the WebGL
    scene has arrived over Viser's websocket instead of guessing a fixed delay.
    """

    def __init__(self, profile: Path, window: tuple[int, int] = WINDOW):
        self.window = tuple(window)
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-gpu-sandbox", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", f"--window-size={window[0]},{window[1]}",
             "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.ws, self._id, self.events = None, 0, []
        try:
            self._connect(profile, window)
        except BaseException:
            self.close()                       # no browser is left running when it cannot be driven
            raise

    def _connect(self, profile: Path, window: tuple[int, int]) -> None:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        pages = []
        while not pages:   # the first page target appears shortly after the port
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
            except OSError:                      # the port is written a moment before it listens
                pages = []
            if not pages:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("chromium opened its DevTools port but showed no page")
                time.sleep(0.1)
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        self.call("Emulation.setDeviceMetricsOverride",
                  width=window[0], height=window[1], deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]
            self.events.append(msg.get("method"))

    def open(self, url: str, timeout_s: float = 30) -> None:
        """Navigate and wait for the page's load event."""
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + timeout_s
        while "Page.loadEventFired" not in self.events:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{url} did not load; events: {self.events[-10:]}")
            self.events.append(json.loads(self.ws.recv(timeout=timeout_s)).get("method"))

    def screenshot(self) -> np.ndarray:
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)   # chromium's own process group, started above
        self.proc.wait()
