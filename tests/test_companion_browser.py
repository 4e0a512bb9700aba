"""roslibjs in headless Chromium: the example page examples/rosbridge-joystick/ against a real
``rig emulate --port-base 0 --companion``. The joystick drives the motors; the bench E-stop
shows on the page.

Needs Debian's ``chromium`` (/usr/bin/chromium), the ``playwright`` package and ``npm`` (the
test installs the ``roslib`` package into a temporary folder, never into the repository);
skips with the reason when one is missing. Never downloads a browser.
"""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from emulators import emulator_process

from rig.emulator.bench_api import BenchClient
from rig.pytest_plugin.links import motor_drive

CHROMIUM = os.environ.get("RIG_CHROMIUM", "/usr/bin/chromium")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rosbridge-joystick"
DEADLINE_S = 30.0
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]

pytestmark = pytest.mark.slow


def _playwright() -> Any:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; .ci/run does)")
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run does)")
    return sync_playwright


def until(done: Callable[[], Any], what: str) -> Any:
    deadline = time.monotonic() + DEADLINE_S
    while not (got := done()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {DEADLINE_S:g} s")
        time.sleep(0.02)
    return got


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example page with roslib installed beside it, in a temporary folder."""
    npm = shutil.which("npm")
    if npm is None:
        pytest.skip("npm is not installed (apt-get install npm)")
    folder = tmp_path_factory.mktemp("joystick")
    shutil.copy(EXAMPLE / "index.html", folder / "index.html")
    done = subprocess.run([npm, "install", "--no-save", "--no-audit", "--no-fund",
                           "--prefix", str(folder), "roslib@2"],
                          capture_output=True, text=True, timeout=300, check=False)
    if done.returncode != 0:
        pytest.skip(f"npm could not install roslib: {done.stderr.strip()[-200:]}")
    return folder


@pytest.fixture(scope="module")
def http_root(site: Path) -> Iterator[str]:
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:
            pass

    handler = functools.partial(Quiet, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture(scope="module")
def emulator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("companion-browser")
    with emulator_process(tmp, "--companion") as ready:
        yield ready


@pytest.mark.req("NET-ROSBRIDGE")
def test_the_joystick_page_drives_the_motors_and_shows_the_estop(
    emulator: dict[str, Any], http_root: str, tmp_path: Path
) -> None:
    sync_playwright = _playwright()
    with sync_playwright() as pw, BenchClient(emulator["control"]) as bench:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.goto(f"{http_root}/index.html?url={emulator['rosbridge']}")
            try:
                page.wait_for_selector('#estop[data-state="clear"]', timeout=DEADLINE_S * 1000)
            except Exception as exc:
                raise AssertionError(f"the page never showed the E-stop state: {errors} "
                                     f"{page.locator('#link').inner_text()}") from exc
            assert errors == []

            def drive() -> float:
                return motor_drive(bench.call("ground_truth"))

            box = page.locator("#pad").bounding_box()
            assert box is not None
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx, cy - box["height"] / 2, steps=5)  # full forward
            until(lambda: drive() > 0, "the joystick did not drive the motors")
            page.mouse.up()
            until(lambda: drive() == 0, "the motors did not stop when the joystick was let go")

            bench.call("estop", action="press")
            try:
                page.wait_for_selector('#estop[data-state="pressed"]',
                                       timeout=DEADLINE_S * 1000)
                assert page.locator("#estop").inner_text() == "E-STOP"
            finally:
                bench.call("estop", action="release")
        finally:
            browser.close()
