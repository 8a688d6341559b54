"""End to end in a real browser: robot -> proxy -> EventBus -> RerunSink(web) -> web viewer -> Chromium.

A real openpi-client robot drives the real proxy (upstream fixture answering out-of-bounds chunks),
the sink serves the live recording on 127.0.0.1, and headless Chromium (Debian package, driven over
the DevTools protocol with ``websockets``) opens the printed URL. The test passes only when the
viewer page loaded (title, canvas, no error page) **and** drew the recording: the screenshot must
contain the enforced-action colour and the bound colour of our blueprint's plots, which the empty
viewer or an error page never shows, and the robot's camera frame (a flat magenta image it sends in
its observations, which the proxy's camera hook hands to the sink undecoded): what the robot sees.
The screenshot is kept as test-artifacts/dashboard_web.png.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets.sync.client
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from PIL import Image

from safecontract.dashboard.sink import RerunSink
from safecontract.proxy.contract.model import Contract
from safecontract.proxy.service.config import ProxyConfig
from safecontract.proxy.service.server import ProxyServer

sys.path.insert(0, str(Path(__file__).parent))
from upstream_fixtures import UpstreamServer

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
H, D, K = 10, 4, 5
LOAD_TIMEOUT_S = 40.0
ENFORCED_RGB = (31, 119, 180)  # sink._COLORS["enforced"]
BOUND_RGB = (214, 39, 40)  # sink._COLORS["lower"/"upper"]
CAMERA_RGB = (230, 30, 230)  # the robot's camera frame (no plot or UI element has this colour)


def chromium_binary() -> str:
    exe = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if exe is None:
        pytest.fail("Chromium is not installed: run `apt-get install -y chromium` (./dev test installs it)",
                    pytrace=False)
    return exe


class CDP:
    """A minimal DevTools-protocol client: one page target, request/response by id."""

    def __init__(self, ws_url: str) -> None:
        self.ws = websockets.sync.client.connect(ws_url, max_size=None, open_timeout=10)
        self._id = 0
        self.exceptions: list[str] = []

    def call(self, method: str, timeout: float = 20.0, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("method") == "Runtime.exceptionThrown":
                self.exceptions.append(str(msg["params"]["exceptionDetails"].get("text")))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"CDP {method} failed: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression: str) -> Any:
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def close(self) -> None:
        self.ws.close()


def start_chromium(profile: Path) -> tuple[subprocess.Popen[bytes], int]:
    cmd = [
        chromium_binary(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
        f"--user-data-dir={profile}", "--window-size=1400,1000",
        "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", "about:blank",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + 20
    while not port_file.exists() or not port_file.read_text().strip():
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_process_group(proc)
            pytest.fail(f"Chromium did not start its DevTools endpoint (exit code {proc.poll()})")
        time.sleep(0.1)
    return proc, int(port_file.read_text().split()[0])


def stop_process_group(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        except ProcessLookupError:
            pass


def colour_pixels(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> int:
    return int((np.abs(img.astype(np.int32) - np.array(rgb)).sum(axis=2) < tol).sum())


def test_live_web_viewer_shows_the_recording(tmp_path: Path) -> None:
    chromium_binary()  # fail fast, before starting anything
    contract = Contract.box(lower=-1.0, upper=1.0, max_delta=0.1, dim=D, name="box")
    cfile = tmp_path / "box.json"
    contract.to_json(cfile)
    ARTIFACTS.mkdir(exist_ok=True)
    with UpstreamServer(horizon=H, dim=D, behavior="oob", oob_value=3.0) as up:
        cfg = ProxyConfig(upstream=up.url, port=0, contract=str(cfile), exec_steps=K, db_path=tmp_path / "p.db",
                          log_level="warning")
        with ProxyServer(cfg) as srv:
            bus = srv.service.bus
            sink = RerunSink(bus, ["web"], contract=contract, app_id="safecontract-browser-test").start()
            browser: subprocess.Popen[bytes] | None = None
            try:
                assert sink.web_url is not None and sink.web_url.startswith("http://127.0.0.1:")
                robot = WebsocketClientPolicy(srv.ws_url)
                frame = np.empty((48, 64, 3), np.uint8)
                frame[:] = CAMERA_RGB
                for i in range(40):
                    robot.infer({"observation.state": np.full(D, 0.01 * i, dtype=np.float32),
                                 "observation.images.top": frame})
                    time.sleep(0.03)  # ~1.2 s of chunks: the hook samples observations at 2 Hz
                robot._ws.close()
                deadline = time.monotonic() + 10
                while sink.stats()["taken"] < bus.published and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert sink.stats()["taken"] == bus.published and sink.dropped == 0

                browser, port = start_chromium(tmp_path / "chromium-profile")
                targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5))
                page = next(t for t in targets if t["type"] == "page")
                cdp = CDP(page["webSocketDebuggerUrl"])
                try:
                    cdp.call("Runtime.enable")
                    cdp.call("Page.enable")
                    cdp.call("Emulation.setDeviceMetricsOverride", width=1400, height=1000, deviceScaleFactor=1,
                             mobile=False)
                    cdp.call("Page.navigate", url=sink.web_url)
                    png, state, counts = b"", {}, (0, 0, 0.0, 0)
                    deadline = time.monotonic() + LOAD_TIMEOUT_S
                    while time.monotonic() < deadline:
                        time.sleep(2.0)
                        state = cdp.evaluate(
                            "({title: document.title, canvases: document.querySelectorAll('canvas').length,"
                            " text: (document.body ? document.body.innerText : '').slice(0, 500), href: location.href})"
                        ) or {}
                        png = base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])
                        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
                        counts = (colour_pixels(img, ENFORCED_RGB), colour_pixels(img, BOUND_RGB), float(img.std()),
                                  colour_pixels(img, CAMERA_RGB))
                        if counts[0] > 500 and counts[1] > 200 and counts[2] > 10 and counts[3] > 300:
                            break
                    (ARTIFACTS / "dashboard_web.png").write_bytes(png)
                finally:
                    try:
                        cdp.call("Browser.close", timeout=5)
                    except Exception:  # noqa: BLE001 (the process group is stopped below either way)
                        pass
                    cdp.close()
            finally:
                if browser is not None:
                    stop_process_group(browser)
                sink.close()

    assert state.get("title") == "Rerun Viewer", state
    assert state.get("canvases", 0) >= 1, state
    assert "error" not in state.get("text", "").lower(), state
    assert state.get("href", "").startswith("http://127.0.0.1:"), state
    enforced_px, bound_px, std, camera_px = counts
    assert std > 10, f"screenshot is (nearly) uniform: std={std:.1f}"
    assert enforced_px > 500 and bound_px > 200, (
        f"viewer did not draw the recording within {LOAD_TIMEOUT_S:g} s: enforced-colour px={enforced_px}, "
        f"bound-colour px={bound_px}; JS exceptions: {cdp.exceptions}; see {ARTIFACTS / 'dashboard_web.png'}"
    )
    assert camera_px > 300, (f"the robot's camera frame is not on screen (camera-colour px={camera_px}); "
                             f"see {ARTIFACTS / 'dashboard_web.png'}")
