"""Every console control driven through Textual's pilot against a real-clock in-process
emulator; each test checks the emulator's ground truth (bench API), not only the screen."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from console_fixtures import (
    live_console_backend,
    provision_template,
    screen_text,
    state_of,
    until,
)
from textual.pilot import Pilot

from rig.console.app import DIALOGS, KEYS, ConsoleApp
from rig.console.backend import ACTIONS, LiveBackend
from rig.console.screens import FAULTS, FaultScreen, HelpScreen, ProvisionScreen, SpeedLimitScreen
from rig.emulator.faults import BenchActions
from rig.links.dtls_client import load_credentials

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return provision_template(tmp_path_factory.mktemp("console-template"))


class Rig:
    def __init__(self, app: ConsoleApp, pilot: Pilot[None], backend: LiveBackend,
                 bench: BenchActions, key_hex: list[str]) -> None:
        self.app, self.pilot, self.backend, self.bench = app, pilot, backend, bench
        self.key_hex = key_hex

    def gt(self) -> dict[str, Any]:
        return self.bench.ground_truth()

    def state(self) -> str:
        return state_of(self.bench)

    def drives(self) -> list[float]:
        return [float(m["drive"]) for m in self.gt()["motors"]]

    def net(self, name: str) -> int:
        return int(self.bench.counters()["net"].get(name, 0))

    def screen_text(self) -> str:
        return screen_text(self.app.export_screenshot())

    async def ready(self) -> None:
        await until(lambda: self.state() == "SAFETY_NORMAL", 5, "boot self-test")
        await until(lambda: self.backend.view().links.dtls.startswith("up"), 8, "DTLS up")

    async def press(self, *keys: str) -> None:
        await self.pilot.press(*keys)


@pytest.fixture
def live(template: tuple[Path, Path], tmp_path: Path) -> Iterator[tuple[Any, ...]]:
    state, creds = template
    with live_console_backend(state, tmp_path, creds) as (backend, bench, _emu):
        keys = [c.key.hex() for c in load_credentials(creds).identities]
        yield backend, bench, keys, tmp_path


Body = Callable[[Rig], Awaitable[None]]


def run(live: tuple[Any, ...], body: Body) -> None:
    """Run ``body`` against a console app on the live backend, at 80x24."""
    backend, bench, keys, tmp_path = live

    async def main() -> None:
        app = ConsoleApp(backend, log_dir=tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            r = Rig(app, pilot, backend, bench, keys)
            await r.ready()
            await body(r)
            for key in keys:  # no secret ever on screen
                assert key not in r.screen_text()

    asyncio.run(main())


def test_drive_keys_step_the_twist_and_the_repeat_beats_the_timeout(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_drive_keys_step_the_twist_and_the_repeat_beats_the_timeout(rig)

    run(live, body)


async def _test_drive_keys_step_the_twist_and_the_repeat_beats_the_timeout(rig: Rig) -> None:
    await rig.press("w", "w")
    await until(lambda: all(d > 0 for d in rig.drives()), 3, "all wheels forward")
    assert rig.backend.view().drive.vx == pytest.approx(0.2)
    # the twist is re-sent at 10 Hz, so it keeps driving well past the 500 ms timeout
    t = rig.app.last_view
    assert t is not None
    await rig.pilot.pause(1.2)
    assert all(d > 0 for d in rig.drives())
    assert rig.gt()["safety"]["cmd_vel_timed_out"] is False
    await rig.press("space")
    await until(lambda: all(d == 0 for d in rig.drives()), 3, "stop key stops the wheels")
    assert rig.backend.view().drive.is_zero
    assert rig.gt()["safety"]["last_command"]["vx"] == 0.0


def test_strafe_and_rotate_keys_drive_the_mecanum_pattern(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_strafe_and_rotate_keys_drive_the_mecanum_pattern(rig)

    run(live, body)


async def _test_strafe_and_rotate_keys_drive_the_mecanum_pattern(rig: Rig) -> None:
    await rig.press("d")  # strafe right: vy < 0 -> FL+, FR-, RL-, RR+
    await until(lambda: _signs(rig.drives()) == [1, -1, -1, 1], 3, "strafe right pattern")
    await rig.press("space", "q")  # rotate left: wz > 0 -> FL-, FR+, RL-, RR+
    await until(lambda: _signs(rig.drives()) == [-1, 1, -1, 1], 3, "rotate left pattern")
    cmd = rig.gt()["safety"]["last_command"]
    assert cmd["wz"] > 0 and cmd["vx"] == 0 and cmd["vy"] == 0
    await rig.press("space")


def _signs(values: list[float]) -> list[int]:
    return [(v > 0) - (v < 0) for v in values]


def test_soft_stop_then_reset_request_then_confirm(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_soft_stop_then_reset_request_then_confirm(rig)

    run(live, body)


async def _test_soft_stop_then_reset_request_then_confirm(rig: Rig) -> None:
    await rig.press("w")
    await until(lambda: any(d != 0 for d in rig.drives()), 3, "driving")
    await rig.press("x")
    await until(lambda: rig.state() == "SAFETY_ESTOPPED", 3, "soft stop")
    assert rig.gt()["safety"]["reason"] == "software stop requested"
    assert all(d == 0 for d in rig.drives())
    await rig.press("r")  # reset request (bench E-stop pulse: release -> safety_reset)
    await until(lambda: rig.state() == "SAFETY_RECOVERY_PENDING", 3, "reset accepted")
    await until(lambda: rig.backend.view().recovery_left_s is not None, 2, "countdown shown")
    left = rig.backend.view().recovery_left_s
    assert left is not None and 0 < left <= 10
    # the screen redraws at 20 Hz after the view changed: wait for it, do not race it
    await until(lambda: "confirm within" in rig.screen_text(), 2, "countdown on screen")
    await rig.press("c")
    await until(lambda: rig.state() == "SAFETY_NORMAL", 3, "confirmed")
    assert rig.gt()["relay"][0]["coil_commanded"] is True


def test_bench_estop_press_and_release(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_bench_estop_press_and_release(rig)

    run(live, body)


async def _test_bench_estop_press_and_release(rig: Rig) -> None:
    await rig.press("b")
    await until(lambda: rig.gt()["button_pressed"] is True, 2, "button pressed")
    await until(lambda: rig.state() == "SAFETY_ESTOPPED", 2, "E-stopped")
    assert rig.gt()["motor_power"] is False
    await until(lambda: "PRESSED" in rig.screen_text(), 2, "PRESSED on screen")
    await rig.press("n")
    await until(lambda: rig.gt()["button_pressed"] is False, 2, "button released")
    await until(lambda: rig.state() == "SAFETY_RECOVERY_PENDING", 3, "release resets")
    await rig.press("c")
    await until(lambda: rig.state() == "SAFETY_NORMAL", 3, "confirmed")


@pytest.mark.req("SAFE-RECOVERY")
def test_a_held_twist_does_not_resume_after_an_estop_and_recovery(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await rig.press("w", "w")
        await until(lambda: all(d > 0 for d in rig.drives()), 3, "driving")
        await rig.press("b")
        await until(lambda: rig.state() == "SAFETY_ESTOPPED", 2, "E-stopped")
        await until(lambda: rig.backend.view().drive.is_zero, 2, "console forgot the twist")
        await rig.press("n")
        await until(lambda: rig.state() == "SAFETY_RECOVERY_PENDING", 3, "reset")
        await rig.press("c")
        await until(lambda: rig.state() == "SAFETY_NORMAL", 3, "confirmed")
        await rig.pilot.pause(0.5)  # five drive repeat periods
        assert all(d == 0 for d in rig.drives())
        assert any("drive cancelled" in e.text for e in rig.backend.log.entries)

    run(live, body)


def test_claim_and_release_authority(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_claim_and_release_authority(rig)

    run(live, body)


async def _test_claim_and_release_authority(rig: Rig) -> None:
    claims, released = rig.net("authority.claims"), rig.net("authority.released_explicit")
    await rig.press("g")
    await until(lambda: rig.net("authority.claims") == claims + 1, 3, "claimed")
    await until(lambda: rig.backend.view().links.holds_authority, 3, "holder shown")
    idle = rig.backend.view().links.authority_idle_left_s
    assert idle is not None and 25 < idle <= 30
    await rig.press("u")
    await until(lambda: rig.net("authority.released_explicit") == released + 1, 3, "released")
    await until(lambda: rig.backend.view().links.authority_holder == "", 3, "nobody holds it")


def test_speed_limit_dialog_validates_then_sets_the_limit(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_speed_limit_dialog_validates_then_sets_the_limit(rig)

    run(live, body)


async def _test_speed_limit_dialog_validates_then_sets_the_limit(rig: Rig) -> None:
    await rig.press("l")
    await until(lambda: isinstance(rig.app.screen, SpeedLimitScreen), 3, "limit dialog")
    await rig.press("5", "enter")  # above the hard cap: refused in the dialog
    await until(lambda: isinstance(rig.app.screen, SpeedLimitScreen), 3, "limit dialog")
    assert "hard cap" in str(rig.app.screen.query_one("#limit-error").render())
    assert rig.gt()["safety"]["speed_limit_mps"] == 1.0
    await rig.press("backspace", "0", ".", "5", "enter")
    await until(lambda: not isinstance(rig.app.screen, SpeedLimitScreen), 3, "dialog closed")
    await until(lambda: rig.gt()["safety"]["speed_limit_mps"] == 0.5, 3, "limit 0.5")
    await until(lambda: "0.50 m/s" in rig.screen_text(), 2, "limit on screen")


@pytest.mark.parametrize(
    ("index", "check"),
    [
        (0, lambda r: r.gt()["relay"][0]["failure"] == "stuck_open"),
        (3, lambda r: r.state() == "SAFETY_DRIVER_FAULT"
         and r.gt()["safety"]["nfault"][0] is True),
        (6, lambda r: r.gt()["ina219_true_current_a"] >= 3.9
         and r.gt()["safety"]["temperature_c"] > 25.0),
        (8, lambda r: r.state() == "SAFETY_ESTOPPED"
         and r.gt()["safety"]["reason"] == "control loop watchdog expired"),
    ],
    ids=["relay", "nfault", "thermal", "stalled-loop"],
)
def test_fault_panel_injects_into_the_emulator(
    live: tuple[Any, ...], index: int, check: Any
) -> None:
    async def body(rig: Rig) -> None:
        await _test_fault_panel_injects_into_the_emulator(rig, index, check)

    run(live, body)


async def _test_fault_panel_injects_into_the_emulator(rig: Rig, index: int, check: Any) -> None:
    await rig.press("f")
    await until(lambda: isinstance(rig.app.screen, FaultScreen), 3, "FaultScreen shown")
    await rig.press(*(["down"] * index), "enter")
    await until(lambda: check(rig), 4, f"fault option {index}")
    await rig.press("escape")
    await until(lambda: any(e.kind == "fault" for e in rig.backend.log.entries), 2, "logged")


def test_fault_panel_clears_what_it_injected(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_fault_panel_clears_what_it_injected(rig)

    run(live, body)


async def _test_fault_panel_clears_what_it_injected(rig: Rig) -> None:
    await rig.press("f", "down", "down", "down", "enter")  # nFAULT front
    await until(lambda: rig.state() == "SAFETY_DRIVER_FAULT", 3, "driver fault")
    await rig.press("down", "down", "enter")  # clear both lines
    await until(lambda: rig.gt()["safety"]["nfault"] == [False, False], 3, "lines clear")
    await rig.press("escape", "r")
    await until(lambda: rig.state() == "SAFETY_RECOVERY_PENDING", 3, "reset after clearing")


def test_event_log_saves_without_secrets(live: tuple[Any, ...], tmp_path: Path) -> None:
    async def body(rig: Rig) -> None:
        await _test_event_log_saves_without_secrets(rig, tmp_path)

    run(live, body)


async def _test_event_log_saves_without_secrets(rig: Rig, tmp_path: Path) -> None:
    await rig.press("x")
    await until(lambda: rig.state() == "SAFETY_ESTOPPED", 3, "soft stop")
    await until(lambda: any("SAFETY_ESTOPPED" in e.text and "software stop" in e.text
                            for e in rig.backend.log.entries), 3, "transition logged")
    await rig.press("ctrl+s")
    assert rig.app.saved_logs
    text = rig.app.saved_logs[-1].read_text()
    assert "SAFETY_NORMAL -> SAFETY_ESTOPPED: software stop requested" in text
    assert "DTLS session up" in text
    for key in rig.key_hex:
        assert key not in text


def test_help_screen_lists_every_key(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_help_screen_lists_every_key(rig)

    run(live, body)


async def _test_help_screen_lists_every_key(rig: Rig) -> None:
    await rig.press("question_mark")
    await until(lambda: isinstance(rig.app.screen, HelpScreen), 3, "HelpScreen shown")
    rows = dict(rig.app.screen.rows)
    for _key, action, _, _ in KEYS:
        assert ACTIONS[action] in rows.values()
    for _key, _, what in DIALOGS:
        assert what in rows.values()
    await rig.press("escape")
    await until(lambda: not isinstance(rig.app.screen, HelpScreen), 3, "help closed")


def test_command_palette_has_every_action_and_runs_one(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await _test_command_palette_has_every_action_and_runs_one(rig)

    run(live, body)


async def _test_command_palette_has_every_action_and_runs_one(rig: Rig) -> None:
    titles = [c.title for c in rig.app.get_system_commands(rig.app.screen)]
    for _, action, _, _ in KEYS:
        assert any(t.startswith(action.replace("_", " ") + " [") for t in titles), action
    for _, method, _ in DIALOGS:
        if method != "quit":
            assert any(t.startswith(method.replace("_", " ") + " [") for t in titles), method
    assert sum(t.startswith("fault: ") for t in titles) == len(FAULTS)
    await rig.press("ctrl+p")
    await rig.pilot.pause(0.2)
    await rig.press(*"soft stop", "enter")
    await until(lambda: rig.state() == "SAFETY_ESTOPPED", 3, "soft stop from the palette")


@pytest.mark.timeout(180)
def test_provisioning_screen_provisions_and_loads_credentials(tmp_path: Path) -> None:
    asyncio.run(_provisioning(tmp_path))


async def _provisioning(tmp_path: Path) -> None:
    with live_console_backend(None, tmp_path, None) as (backend, bench, _emu):
        app = ConsoleApp(backend, log_dir=tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await until(lambda: bench.hello()["boots"] == 1 and state_of(bench)
                        == "SAFETY_NORMAL", 5, "first boot")
            assert bench.hello()["provisioned"] is False
            assert backend.view().links.dtls == "no credentials"
            await pilot.press("k")
            await until(lambda: isinstance(app.screen, ProvisionScreen), 3, "provisioning")
            await pilot.press(*"bob", "tab", *"LabNet", "tab", *"correct horse", "tab",
                              *"0.7")
            password = app.screen.query_one("#prov-password")
            assert "correct horse" not in screen_text(app.export_screenshot())
            assert password.value == "correct horse"  # typed, masked on screen
            await pilot.press("enter")
            await until(lambda: backend.provision_status().finished, 60, "provisioning")
            status = backend.provision_status()
            assert status.error == "" and status.total > 0 and status.done == status.total
            await until(lambda: bench.hello()["provisioned"], 10, "rebooted provisioned")
            assert bench.hello()["boots"] == 2
            assert bench.ground_truth()["safety"]["speed_limit_mps"] == pytest.approx(0.7)
            assert all("correct horse" not in e.text for e in backend.log.entries)
            assert all("correct horse" not in line for line in backend.provision_status().lines)
            await until(lambda: backend.view().links.dtls.startswith("up"), 10, "DTLS up")
            assert backend.view().links.identity == "op-bob"
            assert backend.credentials_path is not None
            keys = [c.key.hex() for c in load_credentials(backend.credentials_path).identities]
            await pilot.press("escape")
            await until(lambda: state_of(bench) == "SAFETY_NORMAL", 5, "self-test")
            await pilot.press("w")
            await until(lambda: all(float(m["drive"]) > 0
                                    for m in bench.ground_truth()["motors"]), 3, "drives")
            await pilot.press("space")
            screen = screen_text(app.export_screenshot())
            for key in keys:
                assert key not in screen


def test_no_target_starts_a_real_time_emulator_and_quitting_stops_it(tmp_path: Path) -> None:
    from rig.commands.console import target_factory

    factory, name = target_factory(None)
    backend = LiveBackend(factory, name)

    async def main() -> None:
        app = ConsoleApp(backend, log_dir=tmp_path)
        async with app.run_test(size=(80, 24)) as pilot:
            await until(lambda: backend.view().state == "SAFETY_NORMAL", 30, "emulator up")
            assert backend.target is not None and backend.target.kind == "emu"
            assert backend.target.info.extra["clock"] == "real"
            await until(lambda: "LOOPBACK EMULATOR" in screen_text(app.export_screenshot()),
                        2, "banner")
            await pilot.press("ctrl+q")

    asyncio.run(main())
    target = backend.target
    assert target is not None
    process = target.process  # type: ignore[attr-defined]
    assert process.poll() == 0  # SIGTERM -> clean exit


def test_uart_link_shows_an_agent_only_when_the_host_side_talks(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await rig.pilot.pause(1.5)
        # no agent yet: the node keeps trying to log in (its session state, from the bench)
        assert rig.backend.view().links.uart.startswith(("connecting, no agent",
                                                         "disconnected, no agent"))
        target = rig.backend.target
        assert target is not None
        fd = os.open(target.info.uart, os.O_RDWR | os.O_NOCTTY)
        try:
            before = int(rig.bench.counters()["uart"]["bytes_from_host"])
            for _ in range(3):
                os.write(fd, b"\x7e\x00\x00" * 8)  # bytes from "an agent" (framing noise)
                await rig.pilot.pause(0.3)
            assert int(rig.bench.counters()["uart"]["bytes_from_host"]) > before
            await until(lambda: ", agent " in rig.backend.view().links.uart, 3,
                        "agent traffic shown")
            # framing noise is traffic, not a session: the node is still not logged in
            assert "session up" not in rig.backend.view().links.uart
        finally:
            os.close(fd)

    run(live, body)


def test_power_cycle_and_relay_service_from_the_keyboard(live: tuple[Any, ...]) -> None:
    """p power-cycles the emulator (boot count, no telemetry gap in the billions after the
    reboot), v clears the relay-fault count a failed self-test left in NVS."""

    async def body(rig: Rig) -> None:
        boots = int(rig.bench.hello()["boots"])
        await rig.press("f")  # relay K1 stuck open: the boot self-test fails
        await until(lambda: isinstance(rig.app.screen, FaultScreen), 3, "FaultScreen shown")
        await rig.press("enter", "escape")
        await until(lambda: rig.gt()["relay"][0]["failure"] == "stuck_open", 3, "relay fault")
        await rig.press("p")
        await until(lambda: int(rig.bench.hello()["boots"]) == boots + 1, 5, "rebooted")
        await until(lambda: int(rig.gt()["safety"]["relay_fault_count"]) >= 1, 5,
                    "self-test failure counted")
        await until(lambda: rig.backend.view().links.telemetry_source != "none", 8,
                    "telemetry after the reboot")
        await rig.pilot.pause(0.5)
        assert rig.backend.view().links.telemetry_gaps < 100
        assert any("power cycled" in e.text for e in rig.backend.log.entries)
        await rig.press("v")
        await until(lambda: int(rig.gt()["safety"]["relay_fault_count"]) == 0, 3, "serviced")
        await until(lambda: any("relay service action: accepted" in e.text
                                for e in rig.backend.log.entries), 3, "service logged")

    run(live, body)


def test_a_refused_reset_names_the_cause_still_active(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await rig.press("f", "down", "down", "down", "enter", "escape")  # nFAULT front, held
        await until(lambda: rig.state() == "SAFETY_DRIVER_FAULT", 3, "driver fault")
        await rig.press("r")
        await until(lambda: any("still active: DRV8833 nFAULT still asserted" in e.text
                                for e in rig.backend.log.entries), 3, "cause named")
        assert rig.state() == "SAFETY_DRIVER_FAULT"

    run(live, body)


def test_fault_events_read_as_words(live: tuple[Any, ...]) -> None:
    async def body(rig: Rig) -> None:
        await rig.press("f", "enter", "escape")
        await until(lambda: any(e.kind == "fault" for e in rig.backend.log.entries), 3, "logged")
        texts = [e.text for e in rig.backend.log.entries if e.kind == "fault"]
        assert any("relay" in t and "stuck open" in t for t in texts), texts
        assert not any("{" in t or "'" in t for t in texts), texts

    run(live, body)


def test_without_a_bench_api_the_uart_line_is_the_consoles_own_agent(
    template: tuple[Path, Path], tmp_path: Path
) -> None:
    """A board target (no bench API): the console serves the UART itself, so the line shows
    its agent's session instead of "connecting, no agent" for ever."""
    from dataclasses import replace

    from rig.target import BoardTarget

    state, creds = template
    with live_console_backend(state, tmp_path, creds) as (_backend, _bench, emu):
        info = replace(emu.info, control=None)
        backend = LiveBackend(lambda: BoardTarget(info), "board-test")

        async def main() -> None:
            app = ConsoleApp(backend, log_dir=tmp_path)
            async with app.run_test(size=(80, 24)):
                await until(lambda: backend.view().links.uart.startswith("session up"), 15,
                            "the console's agent logged the node in")
                await until(lambda: " 6 topics" in backend.view().links.uart, 10, "graph")
                assert "no agent" not in screen_text(app.export_screenshot())

        asyncio.run(main())


def test_dialogs_do_not_import_the_app() -> None:
    """The app <-> dialogs cycle is broken: the screens get the backend as a typed Protocol,
    never through ``self.app.backend`` (not even under TYPE_CHECKING)."""
    import ast

    import rig.console.screens.dialogs as dialogs

    tree = ast.parse(Path(dialogs.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m and m.startswith("rig.console.app") for m in imported), imported
    attrs = {ast.unparse(n) for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert "self.app.backend" not in attrs and "app.backend" not in attrs
