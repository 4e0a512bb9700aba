"""A real browser at a phone-sized viewport, JavaScript off: the first-boot portal of a real
``rig emulate`` process, form filled and submitted, the board restarts and joins the network.

Needs Debian's ``chromium`` (/usr/bin/chromium) and the ``playwright`` package (.ci/run
installs both); skips with the reason when either is missing. Never downloads a browser.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from emulators import emulator_process

from rig.emulator.bench_api import BenchClient

CHROMIUM = os.environ.get("RIG_CHROMIUM", "/usr/bin/chromium")
PASSWORD = "correct horse battery"
PHONE = {"width": 390, "height": 844}
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

pytestmark = pytest.mark.slow


def _playwright() -> Any:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; .ci/run does)")
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; .ci/run does)")
    return sync_playwright


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[dict[str, Any]]:
    _playwright()  # skip before the board starts: its teardown checks that the board joined
    aps = tmp_path / "aps.json"
    aps.write_text(json.dumps({"access_points": [
        {"ssid": "HomeNet", "passphrase": PASSWORD, "rssi_dbm": -48},
        {"ssid": "<img src=x onerror=alert(1)>", "passphrase": "whatever1", "rssi_dbm": -77},
    ]}))  # fmt: skip
    with emulator_process(tmp_path, "--clock", "real", "--mac", "7C:DF:A1:A2:B3:C4",
                          "--wifi-aps", str(aps), "--verbose") as ready:
        yield ready
    text = (tmp_path / "emulator.log").read_text()
    assert "wifi: joining 'HomeNet'" in text  # the log is there, and has no password
    assert PASSWORD not in text


def _wait_state(bench: BenchClient, state: str, timeout_s: float = 20.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        status: dict[str, Any] = bench.call("wifi_status")
        if status["state"] == state or time.monotonic() > deadline:
            return status
        time.sleep(0.1)


@pytest.mark.req("PROV-WIFI")
def test_a_phone_browser_without_javascript_configures_wifi_and_the_board_connects(
    emulator: dict[str, Any], tmp_path: Path
) -> None:
    sync_playwright = _playwright()
    portal = emulator["portal"]
    assert emulator["ap_ssid"] == "RobotPlatform_B3C4"
    with sync_playwright() as pw, BenchClient(emulator["control"]) as bench:
        assert bench.call("wifi_status")["state"] == "AP_MODE"
        profile = tmp_path / "chromium-profile"
        try:
            context = pw.chromium.launch_persistent_context(
                str(profile),
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_ARGS,
                viewport=PHONE,
                is_mobile=True,
                has_touch=True,
                java_script_enabled=False,
            )
        except Exception as exc:  # a browser that cannot start here is an environment gap
            pytest.skip(f"Chromium at {CHROMIUM} would not start: {str(exc).splitlines()[0]}")
        try:
            # another site's page posting into the robot (CSRF) is refused, nothing saved
            evil = context.new_page()
            evil.set_content(
                f'<form method="post" action="{portal}connect"><input name="ssid" value="Evil">'
                '<input name="password" value="evil-passphrase"><button>go</button></form>'
            )
            evil.get_by_role("button", name="go").click()
            evil.wait_for_load_state()
            assert "robot's own page" in evil.content()
            evil.close()
            assert bench.call("wifi_status")["state"] == "AP_MODE"
            page = context.new_page()
            dialogs: list[str] = []
            page.on("dialog", lambda d: dialogs.append(d.message))
            # the phone's connectivity probe lands on the portal
            page.goto(portal + "generate_204")
            assert page.url == portal
            assert page.title() == "RobotPlatform_B3C4 Wi-Fi setup"
            assert page.get_by_text("<img src=x onerror=alert(1)>").count() == 1  # shown as text
            assert page.locator("img").count() == 0
            # JavaScript is off, so the layout is checked through the element boxes
            for selector in ("button[type=submit]", "#ssid", "#password", "li a"):
                box = page.locator(selector).first.bounding_box()
                assert box is not None and box["x"] >= 0
                assert box["x"] + box["width"] <= PHONE["width"], (
                    f"{selector} is wider than a phone"
                )
            page.get_by_role("link", name="HomeNet").click()  # fills the SSID without JS
            assert page.locator("#ssid").input_value() == "HomeNet"
            page.locator("#password").fill(PASSWORD)
            page.screenshot(path=str(tmp_path / "portal-form.png"), full_page=True)
            page.get_by_role("button", name="Save and restart").click()
            page.wait_for_load_state()
            assert "Saved: restarting" in page.content()
            assert PASSWORD not in page.content()
            page.screenshot(path=str(tmp_path / "portal-restarting.png"))
            assert dialogs == []
        finally:
            context.close()
        status = _wait_state(bench, "CONNECTED")
        assert (status["state"], status["ssid"], status["source"]) == (
            "CONNECTED",
            "HomeNet",
            "nvs",
        )
        assert status["boots"] == 2 and status["rssi_dbm"] == -48
    shots = os.environ.get("RIG_SCREENSHOTS")
    if shots:
        for name in ("portal-form.png", "portal-restarting.png"):
            shutil.copy(tmp_path / name, Path(shots) / name)
