"""Bench API operations on an in-process emulated board (stepped clock): each one changes the
ground truth as docs/bench-api.md says, and hostile input on every port moves nothing."""

from __future__ import annotations

import json
import os
import random
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_ref.config import DEFAULT_CONFIG
from rig.emulator.bench_api import MAX_LINE_BYTES, BenchApiError, BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator
from rig.links import control_codec as cp

MAC = "7C:DF:A1:00:00:42"


class Bench:
    def __init__(self, emu: InProcessEmulator) -> None:
        self.emu = emu
        self.board = emu.board
        self.client = BenchClient(emu.ready["control"])
        self.act = BenchActions(self.client)

    def drive(self, vx: float = 0.3) -> None:
        """A /cmd_vel as the micro-ROS node would deliver it (channel "uros")."""
        fw = self.board.firmware
        assert fw is not None
        self.board.executor.call(lambda: fw.cmd_vel_callback("uros", vx, 0.0, 0.0))

    def gt(self) -> dict[str, Any]:
        return self.act.ground_truth()

    def state(self) -> str:
        return str(self.gt()["safety"]["state"])

    def moving(self) -> bool:
        return any(m["drive"] != 0.0 for m in self.gt()["motors"])


def _emulator(tmp_path: Path, **config: Any) -> InProcessEmulator:
    return InProcessEmulator(
        EmulatorOptions(
            state_dir=tmp_path / "state",
            mac=MAC,
            clock="stepped",
            ports=PortPlan.from_base(0),
            config=DEFAULT_CONFIG.replace(**config),
            pace=False,
        )
    )


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Bench]:
    with _emulator(tmp_path) as emu:
        b = Bench(emu)
        b.act.advance_ms(205)  # past the relay self-test, off the 10 ms tick phase
        assert b.state() == "SAFETY_NORMAL"
        yield b
        b.client.close()


def test_hello_names_protocol_clock_and_mac(bench: Bench) -> None:
    hello = bench.act.hello()
    assert hello["protocol"] == 1 and hello["clock"] == "stepped" and hello["mac"] == MAC
    assert hello["provisioned"] is False
    assert {"estop", "fault", "fault_clear", "advance", "power_cycle", "events"} <= set(
        hello["ops"]
    )


def test_advance_moves_time_exactly(bench: Bench) -> None:
    before = bench.gt()
    assert before["now_us"] == 205_000
    assert bench.act.advance_ms(1234.5) == 1_439_500
    after = bench.gt()
    assert after["now_us"] == 1_439_500
    # the 10 ms loop ran once per period in between, no more, no less
    ticks = after["safety"]["control_ticks"] - before["safety"]["control_ticks"]
    assert ticks == 123


@pytest.mark.req("SAFE-ESTOP")
def test_estop_press_stops_motors_and_release_needs_confirm(bench: Bench) -> None:
    bench.drive()
    bench.act.advance_ms(50)
    assert bench.moving()
    bench.act.estop_press()
    bench.act.advance_ms(100)
    gt = bench.gt()
    assert gt["safety"]["state"] == "SAFETY_ESTOPPED" and gt["button_pressed"]
    assert not bench.moving() and not gt["motor_power"]
    bench.drive()
    bench.act.advance_ms(20)
    assert not bench.moving()
    bench.act.estop_release()
    bench.act.advance_ms(100)
    assert bench.state() == "SAFETY_RECOVERY_PENDING" and not bench.moving()
    events = bench.act.events()
    assert [e["to"] for e in events][-2:] == ["SAFETY_ESTOPPED", "SAFETY_RECOVERY_PENDING"]
    assert all(e["t_us"] <= bench.gt()["now_us"] for e in events)
    assert bench.act.events(since=events[-1]["seq"]) == []


@pytest.mark.req("SAFE-RELAY")
def test_relay_stuck_open_is_a_fault_and_three_latch_until_service(bench: Bench) -> None:
    bench.drive()
    bench.act.faults.relay("K1", "stuck_open")
    bench.act.advance_ms(100)
    gt = bench.gt()
    assert gt["safety"]["state"] != "SAFETY_NORMAL" and not bench.moving()
    assert gt["relay"][0]["failure"] == "stuck_open" and not gt["relay"][0]["main_closed"]
    for _ in range(4):
        bench.act.power_cycle()
        bench.act.advance_ms(300)
    gt = bench.gt()
    assert gt["safety"]["state"] == "SAFETY_RELAY_FAULT" and gt["safety"]["relay_fault_latched"]
    bench.act.faults.clear("relay")
    bench.act.power_cycle()  # the latch is in NVS: healing the relay alone does not clear it
    bench.act.advance_ms(300)
    assert bench.state() == "SAFETY_RELAY_FAULT"
    assert bench.act.service_relay() == "accepted"
    gt = bench.gt()  # cleared, but still stopped until a relay self-test passes again
    assert gt["safety"]["state"] == "SAFETY_ESTOPPED" and not gt["safety"]["relay_fault_latched"]
    bench.act.power_cycle()
    bench.act.advance_ms(300)
    assert bench.state() == "SAFETY_NORMAL"


@pytest.mark.req("SAFE-NFAULT")
@pytest.mark.parametrize(("cycles", "stops"), [(2, False), (3, True)])
def test_nfault_two_cycles_ignored_three_stop(bench: Bench, cycles: int, stops: bool) -> None:
    bench.drive()
    bench.act.faults.nfault(1, cycles=cycles)
    bench.act.advance_ms(cycles * 10)
    assert (bench.state() == "SAFETY_DRIVER_FAULT") is stops
    assert bench.moving() is not stops
    bench.act.advance_ms(30)
    glitches = bench.gt()["safety"]["counters"]["nfault_glitches_ignored"]
    assert (glitches >= 1) is not stops


@pytest.mark.req("SAFE-WATCHDOG")
def test_stall_1200_ms_trips_the_watchdog(bench: Bench) -> None:
    bench.act.advance_ms(295)  # the 500 ms tick fed it last
    bench.drive()
    bench.act.faults.stall(1200)
    bench.act.advance_ms(990)
    assert bench.state() == "SAFETY_NORMAL"
    bench.act.advance_ms(20)
    gt = bench.gt()
    assert gt["safety"]["state"] == "SAFETY_ESTOPPED" and "watchdog" in gt["safety"]["reason"]
    assert gt["safety"]["counters"]["watchdog_expiries"] == 1
    assert not bench.moving() and not gt["motor_power"]


def test_power_cycle_keeps_nvs(bench: Bench) -> None:
    fw = bench.board.firmware
    assert fw is not None
    bench.board.executor.call(lambda: fw.safety_set_speed_limit(0.6, "test"))
    boots = bench.act.power_cycle()
    assert boots == 2
    bench.act.advance_ms(300)
    gt = bench.gt()
    assert gt["boots"] == 2 and gt["safety"]["speed_limit_mps"] == pytest.approx(0.6)
    assert gt["safety"]["state"] == "SAFETY_NORMAL"


def test_current_brownout_obstacle_nack_and_uart_faults_reach_the_chips(bench: Bench) -> None:
    f = bench.act.faults
    f.current(2.5)
    bench.act.advance_ms(20)
    assert bench.gt()["ina219_true_current_a"] == pytest.approx(2.5, abs=0.05)
    f.clear("current")
    f.current_ramp(0.0, DEFAULT_CONFIG.overcurrent_limit_a + 1.0, 1000)
    bench.act.advance_ms(1000)
    gt = bench.gt()
    assert gt["safety"]["state"] == "SAFETY_DRIVER_FAULT"  # over-current limit passed
    assert gt["safety"]["counters"]["overcurrent_events"] == 1
    f.clear("current")
    f.obstacle(0.42)
    assert bench.gt()["obstacle_m"] == pytest.approx(0.42)
    f.brownout(3.0, ms=50)
    bench.act.advance_ms(10)
    assert bench.gt()["battery_v"] < 3.5
    bench.act.advance_ms(100)
    assert bench.gt()["battery_v"] > 7.0
    f.i2c_nack("mcp23017", transactions=5)
    f.uart(bit_error_rate=0.01, drop_rate=0.1, pause_ms=5)
    assert bench.board.uart is not None and bench.board.uart.faults.drop_rate == 0.1
    f.clear("uart")
    assert bench.board.uart.faults.drop_rate == 0.0


def test_advance_refused_on_a_real_clock(tmp_path: Path) -> None:
    emu = InProcessEmulator(
        EmulatorOptions(state_dir=tmp_path, clock="real", ports=PortPlan.from_base(0), pace=False)
    )
    with emu, BenchClient(emu.ready["control"]) as client:
        with pytest.raises(BenchApiError, match="real time"):
            client.call("advance", ms=10)
        assert client.call("hello")["clock"] == "real"


@pytest.mark.parametrize(
    ("op", "args", "message"),
    [
        ("fault", {"kind": "relay", "channel": 7, "mode": "welded"}, "channel"),
        ("fault", {"kind": "relay", "channel": "K1", "mode": "melted"}, "mode"),
        ("fault", {"kind": "nfault", "driver": 0, "cycles": 2, "ms": 5}, "not both"),
        ("fault", {"kind": "stall", "ms": "soon"}, "float"),
        ("fault", {"kind": "teleport"}, "unknown fault kind"),
        ("estop", {"action": "smash"}, "press"),
        ("advance", {"ms": -1}, "0.."),
        ("events", {"since": "x"}, "int"),
        ("nope", {}, "unknown op"),
    ],
)
def test_bad_requests_get_clear_errors_and_move_nothing(
    bench: Bench, op: str, args: dict[str, Any], message: str
) -> None:
    before = bench.gt()
    with pytest.raises(BenchApiError, match=message):
        bench.client.call(op, **args)
    after = bench.gt()
    assert after["now_us"] == before["now_us"] and after["safety"] == before["safety"]


def _raw_bench(address: str, payload: bytes) -> list[dict[str, Any]]:
    host, _, port = address.rpartition(":")
    with socket.create_connection((host, int(port)), timeout=5) as sock:
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    return [json.loads(line) for line in data.splitlines() if line.strip()]


def test_garbage_on_the_bench_api_is_answered_and_the_server_survives(bench: Bench) -> None:
    address = bench.emu.ready["control"]
    replies = _raw_bench(address, b"\xff\xfe garbage\n[1,2]\n{\"op\": 5}\n{\"op\": \"hello\"}\n")
    assert [r["ok"] for r in replies] == [False, False, False, True]
    oversized = _raw_bench(address, b"x" * (MAX_LINE_BYTES + 10))
    assert oversized and not oversized[0]["ok"] and "longer" in oversized[0]["error"]
    truncated = _raw_bench(address, b'{"op": "estop", "args": {"action": "pre')
    assert truncated == []  # an unfinished line is never executed
    assert not bench.gt()["button_pressed"] and bench.state() == "SAFETY_NORMAL"


def _hostile_datagrams() -> list[bytes]:
    rng = random.Random(7)
    good = cp.encode(cp.Velocity(1, 1.0, 0.0, 0.0))
    return (
        [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(40)]
        + [good[:n] for n in range(1, len(good))]
        + [good + b"\x00" * 1500, os.urandom(9000), b"\x16\xfe\xfd" + os.urandom(60)]
    )


def test_hostile_datagrams_on_dtls_and_command_ports_move_nothing(tmp_path: Path) -> None:
    with _emulator(tmp_path) as emu:
        b = Bench(emu)
        b.act.advance_ms(205)
        ready = emu.ready
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for data in _hostile_datagrams():
                sock.sendto(data, ("127.0.0.1", ready["dtls_port"]))
                sock.sendto(data, ("127.0.0.1", ready["command_port"]))
        b.act.advance_ms(50)
        counters: dict[str, int] = {}
        n = len(_hostile_datagrams())
        # the net thread drains each socket on its own, in wall time: wait for both
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            counters = b.act.counters()["net"]
            if (counters["plaintext.received"] >= n
                    and counters["dtls.dropped_unprovisioned"] >= n):
                break
            b.act.advance_ms(10)
        assert counters["plaintext.received"] == n
        assert counters["plaintext.dropped_disabled"] == n
        assert counters["dtls.dropped_unprovisioned"] == n
        assert counters["dispatch.target_calls"] == 0
        gt = b.gt()
        assert gt["safety"]["state"] == "SAFETY_NORMAL" and not b.moving()
        assert gt["safety"]["counters"]["cmd_accepted"] == 0
        b.client.close()


def test_hostile_datagrams_with_plaintext_enabled_are_decoded_and_counted(tmp_path: Path) -> None:
    with _emulator(tmp_path, allow_plaintext_ctrl=True) as emu:
        b = Bench(emu)
        b.act.advance_ms(205)
        hostile = [d for d in _hostile_datagrams() if not d.startswith(cp.encode(
            cp.Velocity(1, 1.0, 0.0, 0.0)))]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for data in hostile:
                sock.sendto(data, ("127.0.0.1", emu.ready["command_port"]))
        counters: dict[str, int] = {}
        deadline = time.monotonic() + 30.0  # the net thread drains its socket in wall time
        while time.monotonic() < deadline:
            counters = b.act.counters()["net"]
            if counters["plaintext.received"] >= len(hostile):
                break
            b.act.advance_ms(10)
        assert counters["plaintext.received"] == len(hostile)
        assert counters["dispatch.target_calls"] == 0
        assert counters["dropped_total"] >= len(hostile)
        assert not b.moving() and b.state() == "SAFETY_NORMAL"
        b.client.close()


ROBOT_ID = "robot-7CDFA1000042"
ROBOT_KEY = bytes(range(16, 48))


def _provisioned_state(tmp_path: Path) -> Path:
    """A state dir whose flash already holds an NVS image from provisioning's own builder."""
    from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE
    from firmware_ref.settings import PskIdentity
    from provisioning.image import ProvisioningPlan, build_image
    from rig.rom.flashfile import open_flash_file

    state = tmp_path / "state"
    state.mkdir()
    flash = open_flash_file(state / "flash.bin")
    image = build_image(ProvisioningPlan(PskIdentity(ROBOT_ID, ROBOT_KEY)).layout(),
                        DEFAULT_NVS_SIZE)
    flash.write(DEFAULT_NVS_OFFSET, image)
    flash.close()
    return state


@pytest.mark.req("NET-DTLS")
def test_provisioned_board_survives_hostile_dtls_datagrams(tmp_path: Path) -> None:
    from rig.links.dtls_client import Credential, DtlsControlClient

    state = _provisioned_state(tmp_path)
    emu = InProcessEmulator(EmulatorOptions(
        state_dir=state, mac=MAC, clock="stepped", ports=PortPlan.from_base(0), pace=False))
    with emu:
        b = Bench(emu)
        assert emu.ready["provisioned"] is True and emu.ready["identity"] == ROBOT_ID
        b.act.advance_ms(205)
        port = emu.ready["dtls_port"]
        hostile = _hostile_datagrams()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for data in hostile:
                sock.sendto(data, ("127.0.0.1", port))
        client = DtlsControlClient("127.0.0.1", port, Credential(ROBOT_ID, ROBOT_KEY, "robot"))
        try:
            client.connect()  # a legitimate client still gets in after the garbage
            assert client.velocity(0.2).result is cp.ResultCode.ACCEPTED
            assert b.moving()
        finally:
            client.close()
        counters = b.act.counters()["net"]
        assert counters["dtls.sessions"] <= 1
        # every hostile datagram dropped before Mbed TLS, and counted
        assert counters["dtls.oversized"] + counters["dtls.not_client_hello"] == len(hostile)
        assert counters["dropped_total"] == len(hostile)
        assert counters["dtls.handshakes_completed"] == 1
        assert counters["dispatch.target_calls"] == 1  # only the legitimate command
        assert b.gt()["safety"]["counters"]["cmd_accepted"] == 1
        b.client.close()


def test_rom_port_client_holds_the_board_in_download_mode_until_it_leaves(bench: Bench) -> None:
    bench.drive()
    bench.act.advance_ms(20)
    assert bench.moving()
    host, _, port = bench.emu.ready["rom"].removeprefix("socket://").rpartition(":")
    with socket.create_connection((host, int(port)), timeout=5):
        gt: dict[str, Any] = {}
        deadline = time.monotonic() + 30  # generous: a loaded runner is slow, never wrong
        while time.monotonic() < deadline:
            gt = bench.gt()
            if gt["download_mode"]:
                break
            time.sleep(0.01)
        assert gt["download_mode"] and gt["safety"] is None
        assert not bench.moving() and not any(r["coil_commanded"] for r in gt["relay"])
        with pytest.raises(BenchApiError, match="download mode"):
            bench.act.faults.stall(100)
        # the radio is down too: a plaintext command is dropped and counted
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(b"x", ("127.0.0.1", bench.emu.ready["command_port"]))
    deadline = time.monotonic() + 30
    while bench.gt()["download_mode"] and time.monotonic() < deadline:
        time.sleep(0.01)
    gt = bench.gt()
    assert not gt["download_mode"] and gt["boots"] == 2
    assert bench.act.counters()["rom_sessions"] == 1
    bench.act.advance_ms(300)
    assert bench.state() == "SAFETY_NORMAL" and not bench.moving()
