"""``moirs view --sequence``: the page serves, and a real headless Chromium draws the arm.

Chromium is Debian's ``chromium`` package (``.ci/run`` installs it). It has no GPU here, so
WebGL runs on SwiftShader, Chromium's software rasteriser.
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import MOIRS, REPO

SEQUENCE = "H1-H4-L4"
_URL = re.compile(r"http://127\.0\.0\.1:(\d+)/")


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The URL of a ``moirs view --sequence`` child process (port picked by the OS)."""
    env = {
        "PYTHONPATH": str(REPO),
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path_factory.mktemp("home")),
    }
    child = subprocess.Popen(
        [*MOIRS, "view", "--sequence", SEQUENCE, "--port", "0"],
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
            if "moirs view:" in line:
                found.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        if not found.wait(30.0):
            pytest.fail(f"moirs view did not start within 30 s:\n{''.join(lines)}")
        match = _URL.search("".join(line for line in lines if "moirs view:" in line))
        assert match, lines
        yield f"http://127.0.0.1:{match.group(1)}/"
    finally:
        child.send_signal(signal.SIGINT)
        try:
            assert child.wait(10.0) == 0, "".join(lines)
        finally:
            if child.poll() is None:
                child.kill()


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


def _screenshot(url: str, out: Path, user_data: Path) -> subprocess.CompletedProcess[str]:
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
                # No GPU here: WebGL on SwiftShader, which Chromium only allows when asked.
                "--use-gl=angle",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--user-data-dir={user_data}",
                f"--screenshot={out}",
                "--window-size=1000,700",
                "--virtual-time-budget=15000",
                url,
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    except subprocess.TimeoutExpired as exc:  # a hung browser is one failed attempt, not the test
        return subprocess.CompletedProcess(exc.cmd, -9, "", f"chromium hung for {exc.timeout} s")


def _arm_pixels(shot: Path) -> tuple[np.ndarray, dict[str, int]]:
    pixels = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    # The initial camera looks at the arm, so the arm is in the middle of the canvas; the
    # panel (top right) and notices (top left) are outside this window.
    middle = pixels[250:650, 250:750]
    r, g, b = middle[..., 0], middle[..., 1], middle[..., 2]
    counts = {
        "casing orange": int(((r > 150) & (r - b > 60) & (g > b)).sum()),
        "twist-unit blue": int(((b > 150) & (b - r > 40)).sum()),
        "actuator dark": int(((r < 110) & (g < 110) & (b < 120)).sum()),
    }
    return pixels, counts


def test_headless_chromium_draws_the_arm(page: str, tmp_path: Path) -> None:
    # --screenshot fires after the virtual-time budget, which does not wait for viser's
    # websocket to deliver the scene; on a loaded machine the first shot can precede it.
    # So up to three shots: a page that never draws the arm fails all three.
    attempts: list[tuple[int, dict[str, int]]] = []
    for attempt in range(3):
        shot = tmp_path / f"page{attempt}.png"
        result = _screenshot(page, shot, tmp_path / f"chromium{attempt}")
        if not shot.exists() and attempt < 2:
            attempts.append((0, {"no screenshot": result.returncode}))
            continue
        assert shot.exists(), f"no screenshot; chromium said:\n{result.stderr[-3000:]}"
        pixels, counts = _arm_pixels(shot)
        assert pixels.shape == (700, 1000, 3)
        attempts.append((int(pixels.std()), counts))
        if pixels.std() > 10 and min(counts.values()) > 100:
            break
    spread, counts = attempts[-1]
    assert spread > 10, f"the screenshot is blank (pixel spread, counts): {attempts}"
    assert min(counts.values()) > 100, f"the arm was not drawn (pixel spread, counts): {attempts}"
