"""``moirs view --sequence``: the page serves, and a real headless Chromium draws the arm and panel.

Chromium is Debian's ``chromium`` package (``make system-deps`` installs it). It has no GPU
here, so WebGL runs on SwiftShader, Chromium's software rasteriser.

The panel is checked over the Chrome DevTools Protocol (a websocket), not with
``--screenshot --virtual-time-budget``: virtual time races viser's websocket (the shot could
show viser's own disconnected panel, not ours), while here the test waits until the page
says it is ready (our panel's sliders are in the page), then shoots. The arm's colours are
checked on ``--screenshot`` shots, where virtual time lets viser's fade-in finish.
"""

from __future__ import annotations

import base64
import itertools
import json
import re
import shutil
import signal
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from websockets.sync.client import ClientConnection, connect

from tests.conftest import MOIRS, REPO

SEQUENCE = "H1-H4-L4"
_URL = re.compile(r"http://127\.0\.0\.1:(\d+)/")
_DEVTOOLS = re.compile(r"DevTools listening on (ws://127\.0\.0\.1:(\d+)/\S+)")
WINDOW_PX = (1000, 700)


def start_moirs(
    args: list[str], env: dict[str, str], marker: re.Pattern[str] = _URL
) -> tuple[subprocess.Popen[str], list[str]]:
    """A ``moirs`` child process and its output lines, once a line matches ``marker``."""
    child = subprocess.Popen(
        [*MOIRS, *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert child.stdout is not None
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        assert child.stdout is not None
        for line in child.stdout:
            lines.append(line)
            if marker.search(line):
                found.set()

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(180.0):  # the viewer's imports take a minute on a machine at load 30
        child.kill()
        pytest.fail(
            f"moirs {' '.join(args)} did not print {marker.pattern} in 180 s:\n{''.join(lines)}"
        )
    return child, lines


def page_url(lines: list[str]) -> str:
    match = _URL.search("".join(lines))
    assert match, lines
    return f"http://127.0.0.1:{match.group(1)}/"


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The URL of a ``moirs view --sequence`` child process (port picked by the OS)."""
    env = {
        "PYTHONPATH": str(REPO),
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path_factory.mktemp("home")),
    }
    child, lines = start_moirs(["view", "--sequence", SEQUENCE, "--port", "0"], env)
    try:
        yield page_url(lines)
    finally:
        interrupt(child, lines)


def interrupt(child: subprocess.Popen[str], lines: list[str]) -> None:
    """Ctrl-C ``child``: it must end cleanly (0, or 130 for "interrupted") with no traceback."""
    child.send_signal(signal.SIGINT)
    try:
        assert child.wait(15.0) in (0, 130), "".join(lines)
        assert "Traceback" not in "".join(lines), "".join(lines)
    finally:
        if child.poll() is None:
            child.kill()


class Browser:
    """One headless Chromium tab, driven over the DevTools protocol."""

    def __init__(self, user_data: Path) -> None:
        chromium = shutil.which("chromium")
        assert chromium, "Debian's chromium is not installed: apt-get install -y chromium"
        self.process = subprocess.Popen(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--mute-audio",
                # No GPU here: WebGL on SwiftShader, which Chromium only allows when asked.
                "--use-gl=angle",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
                f"--user-data-dir={user_data}",
                f"--window-size={WINDOW_PX[0]},{WINDOW_PX[1]}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.process.stderr is not None
        port = None
        for line in self.process.stderr:  # Chromium says its port first thing
            found = _DEVTOOLS.search(line)
            if found:
                port = int(found.group(2))
                break
        assert port, "chromium did not open its DevTools port"
        threading.Thread(target=self.process.stderr.read, daemon=True).start()  # drain
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as reply:
            tabs = [t for t in json.load(reply) if t.get("type") == "page"]
        self._ws: ClientConnection = connect(tabs[0]["webSocketDebuggerUrl"], max_size=None)
        self._ids = itertools.count(1)

    def call(self, method: str, timeout_s: float = 90.0, **params: Any) -> dict[str, Any]:
        """One DevTools command's result (events in between are dropped)."""
        ident = next(self._ids)
        self._ws.send(json.dumps({"id": ident, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            message = json.loads(self._ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if message.get("id") == ident:
                assert "error" not in message, (method, message)
                return dict(message.get("result", {}))

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def wait_until(self, expression: str, timeout_s: float, what: str) -> Any:
        """Poll a JavaScript expression in the page until it is truthy (a readiness wait)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.2)
        text = self.evaluate("document.body ? document.body.innerText : ''")
        pytest.fail(f"the page never showed {what} in {timeout_s} s; it says:\n{text}")

    def open(self, url: str) -> None:
        width, height = WINDOW_PX
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def screenshot(self, out: Path) -> Path:
        shot = self.call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["data"]))
        return out

    def close(self) -> None:
        try:
            self._ws.close()
        finally:
            self.process.terminate()
            try:
                self.process.wait(10.0)
            except subprocess.TimeoutExpired:
                self.process.kill()


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    tab = Browser(tmp_path / "chromium")
    try:
        yield tab
    finally:
        tab.close()


def panel_shows(*texts: str) -> str:
    """A JavaScript test that the page's text holds every one of ``texts``."""
    return " && ".join(f"document.body.innerText.includes({json.dumps(t)})" for t in texts)


def arm_counts(pixels: np.ndarray) -> dict[str, int]:
    """Pixels of the arm's colours in the middle of the canvas (the first camera looks there)."""
    middle = pixels[250:650, 250:750]
    r, g, b = middle[..., 0], middle[..., 1], middle[..., 2]
    return {
        "casing orange": int(((r > 150) & (r - b > 60) & (g > b)).sum()),
        "twist-unit blue": int(((b > 150) & (b - r > 40)).sum()),
        "actuator dark": int(((r < 110) & (g < 110) & (b < 120)).sum()),
    }


def test_page_serves_the_viser_client(page: str) -> None:
    with urllib.request.urlopen(page, timeout=10) as response:
        assert response.status == 200
        assert response.headers.get_content_type() == "text/html"
        html = response.read().decode()
    assert "<!doctype html>" in html.lower()
    # viser ships its client as one self-contained page, the script inline: nothing else is
    # fetched, so the page works offline.
    assert "<script" in html
    assert len(html) > 500_000
    assert not re.search(r'src="https?://', html)


def test_the_panel_shows_the_joint_sliders(page: str, browser: Browser, tmp_path: Path) -> None:
    browser.open(page)
    # Our panel, not viser's connection panel: the sequence, one slider per joint, the tool.
    browser.wait_until(
        panel_shows(SEQUENCE, "Joints (deg)", "joint_1", "joint_2", "joint_3", "Tool"),
        120.0,
        "the panel with the joint sliders",
    )
    sliders = browser.evaluate("document.querySelectorAll('.mantine-Slider-root').length")
    assert sliders == 3, f"{sliders} sliders in the page"
    # The panel fades in: on a busy machine the first frames after the text is in the page
    # are still pale (0 blue px once in CI). Wait for the drawing, as for the text.
    deadline = time.monotonic() + 60.0
    while True:
        shot = browser.screenshot(tmp_path / "panel.png")
        pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
        assert pixels.shape == (WINDOW_PX[1], WINDOW_PX[0], 3)
        # The panel (top right) holds the sliders' blue tracks and handles.
        panel = pixels[120:300, 660:990]
        r, g, b = panel[..., 0], panel[..., 1], panel[..., 2]
        slider_blue = int(((b > 180) & (b - r > 90) & (g > 100)).sum())
        if slider_blue > 200 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert slider_blue > 200, f"no slider drawn in the panel of {shot} ({slider_blue} px)"


def _screenshot(url: str, out: Path, user_data: Path) -> subprocess.CompletedProcess[str]:
    """One ``chromium --screenshot`` after a virtual-time budget, which lets viser's fade-in
    finish in a few real seconds (over the DevTools protocol, a loaded machine draws about
    one frame a second and the arm is still pale a minute later)."""
    chromium = shutil.which("chromium")
    assert chromium, "Debian's chromium is not installed: apt-get install -y chromium"
    try:
        return subprocess.run(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-extensions",
                "--mute-audio",
                "--use-gl=angle",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--user-data-dir={user_data}",
                f"--screenshot={out}",
                f"--window-size={WINDOW_PX[0]},{WINDOW_PX[1]}",
                "--virtual-time-budget=60000",
                url,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired as exc:  # a hung browser is one failed attempt, not the test
        return subprocess.CompletedProcess(exc.cmd, -9, "", f"chromium hung for {exc.timeout} s")


def test_headless_chromium_draws_the_arm(page: str, tmp_path: Path) -> None:
    # --screenshot fires after the virtual-time budget, which does not wait for viser's
    # websocket to deliver the scene; on a loaded machine the first shot can precede it.
    # So up to four shots: a page that never draws the arm fails all four. (A shot taken
    # while the arm is still fading in shows it pale: no "actuator dark"; seen at load 0.3.)
    attempts: list[tuple[int, dict[str, int]]] = []
    for attempt in range(4):
        shot = tmp_path / f"page{attempt}.png"
        result = _screenshot(page, shot, tmp_path / f"chromium{attempt}")
        if not shot.exists() and attempt < 3:
            attempts.append((0, {"no screenshot": result.returncode}))
            continue
        assert shot.exists(), f"no screenshot; chromium said:\n{result.stderr[-3000:]}"
        pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
        assert pixels.shape == (WINDOW_PX[1], WINDOW_PX[0], 3)
        counts = arm_counts(pixels)
        attempts.append((int(pixels.std()), counts))
        if pixels.std() > 10 and min(counts.values()) > 100:
            break
    spread, counts = attempts[-1]
    assert spread > 10, f"the screenshot is blank (pixel spread, counts): {attempts}"
    assert min(counts.values()) > 100, f"the arm was not drawn (pixel spread, counts): {attempts}"
