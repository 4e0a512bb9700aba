"""Targets by capability: the board string, emulator capabilities, and ``auto`` resolution
(bench file, an ESP32-S3 on USB confirmed by its ROM loader, else the emulator)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from rig.target import (
    GROUND_TRUTH,
    STEPPED_CLOCK,
    AttachedEmulator,
    BoardTarget,
    MissingCapability,
    ReadyInfo,
    TargetError,
    format_board_spec,
    parse_board_spec,
    resolve_auto,
)

READY = {"mac": "AA:BB:CC:DD:EE:FF", "uart": "/dev/pts/7", "rom": "socket://127.0.0.1:4000",
         "dtls_port": 5684, "command_port": 8888, "telemetry_port": 9999,
         "control": "127.0.0.1:4001", "clock": "stepped"}


@dataclass
class Port:
    device: str
    vid: int | None
    pid: int | None


def test_board_string_round_trips() -> None:
    spec = format_board_spec({"uart": "/dev/ttyACM0", "rom": "/dev/ttyACM0", "host": "10.0.0.5",
                              "dtls_port": 5684, "bench": "10.0.0.2:7070", "hooks": True})
    assert spec == ("board:uart=/dev/ttyACM0,rom=/dev/ttyACM0,host=10.0.0.5,dtls_port=5684,"
                    "bench=10.0.0.2:7070,hooks=1")
    info = parse_board_spec(spec.removeprefix("board:"))
    assert info.extra == {"bench": "10.0.0.2:7070", "hooks": True} and info.control is None
    with pytest.raises(TargetError, match="not HOST:PORT"):
        parse_board_spec("uart=u,host=h,bench=nowhere")
    with pytest.raises(TargetError, match="cannot hold"):
        format_board_spec({"uart": "a,b", "host": "h"})


def test_emulator_capabilities_are_declared() -> None:
    target = AttachedEmulator(ReadyInfo.parse(json.dumps(READY)))
    assert {GROUND_TRUTH, STEPPED_CLOCK, "instruments", "power_control", "uros",
            "provisioning"} <= target.capabilities
    assert "stall" in target.fault_kinds
    assert target.describe()["board_mode"] is False


def test_a_board_without_a_bench_lacks_faults_and_instruments() -> None:
    target = BoardTarget(parse_board_spec("uart=/dev/null,host=127.0.0.1"))
    assert target.capabilities == frozenset({"dtls", "telemetry", "uros"})
    with pytest.raises(MissingCapability, match="'instruments'"):
        target.instruments()
    with pytest.raises(MissingCapability, match="'estop_actuator'"):
        target.actions.estop_press()
    with pytest.raises(MissingCapability, match="'stepped_clock'"):
        target.actions.advance_ms(10)
    with pytest.raises(MissingCapability, match="'fault:relay'"):
        target.faults.relay("K1", "welded")
    assert target.describe()["board_mode"] is True


def no_probe(port: str) -> str | None:
    raise AssertionError(f"probed {port}")


def test_auto_prefers_the_env_named_bench_file(tmp_path: Path) -> None:
    bench = tmp_path / "lab.toml"
    bench.write_text('[board]\nuart = "/dev/ttyACM0"\nhost = "10.0.0.5"\n'
                     '[bench]\nbench = "10.0.0.2:7070"\nhooks = true\n')
    (tmp_path / "rig-bench.toml").write_text('[board]\nuart = "/dev/x"\nhost = "h"\n')
    choice = resolve_auto(cwd=tmp_path, env={"RIG_BENCH": str(bench)}, ports=list,
                          probe=no_probe)
    assert choice.source == "file" and "RIG_BENCH" in choice.reason
    assert choice.spec == "board:uart=/dev/ttyACM0,host=10.0.0.5,bench=10.0.0.2:7070,hooks=1"
    local = resolve_auto(cwd=tmp_path, env={}, ports=list, probe=no_probe)
    assert local.spec == "board:uart=/dev/x,host=h" and "rig-bench.toml" in local.reason


@pytest.mark.parametrize(("text", "message"), [
    ("not toml [", "is not TOML"), ("[bench]\n", "no \\[board\\] table"),
    ('[board]\nuart = "u"\nhost = "h"\ncolour = "red"\n', "unknown key 'colour'"),
    ('[board]\nuart = "u"\n', "needs host"),
])
def test_bad_bench_files_are_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "rig-bench.toml").write_text(text)
    with pytest.raises(TargetError, match=message):
        resolve_auto(cwd=tmp_path, env={}, ports=list, probe=no_probe)


def test_auto_finds_an_esp32s3_on_usb_confirmed_by_its_rom(tmp_path: Path) -> None:
    probed: list[str] = []

    def probe(port: str) -> str | None:
        probed.append(port)
        return {"/dev/ttyUSB0": "ESP32", "/dev/ttyACM0": "ESP32-S3"}.get(port)

    ports = [Port("/dev/ttyS0", None, None), Port("/dev/ttyUSB0", 0x10C4, 0xEA60),
             Port("/dev/ttyACM1", 0x2341, 0x0043), Port("/dev/ttyACM0", 0x303A, 0x1001)]
    choice = resolve_auto(cwd=tmp_path, env={}, ports=lambda: ports, probe=probe)
    assert probed == ["/dev/ttyUSB0", "/dev/ttyACM0"]  # only ports with known USB ids
    assert choice.source == "usb"
    assert choice.spec == "board:uart=/dev/ttyACM0,rom=/dev/ttyACM0,host=192.168.4.1"
    assert "Espressif USB-Serial/JTAG on /dev/ttyACM0" in choice.reason


def test_auto_falls_back_to_the_emulator_saying_why(tmp_path: Path) -> None:
    ports = [Port("/dev/ttyACM0", 0x303A, 0x1001)]
    choice = resolve_auto(cwd=tmp_path, env={}, ports=lambda: ports, probe=lambda p: None)
    assert choice.spec == "emu" and choice.source == "emulator"
    assert "ROM loader says nothing" in choice.reason and "\n" not in choice.reason
    empty = resolve_auto(cwd=tmp_path, env={}, ports=list, probe=no_probe)
    assert empty.spec == "emu" and "no port with its USB ids" in empty.reason


def test_a_board_shares_one_telemetry_listener_and_reopens_a_closed_one() -> None:
    target = BoardTarget(parse_board_spec("uart=/dev/null,host=127.0.0.1,telemetry_port=0"))
    try:
        first = target.telemetry_listener()
        assert target.telemetry_listener() is first
        first.close()  # as the plugin does at the end of its session
        again = target.telemetry_listener()
        assert again is not first and not again.closed
    finally:
        target.close()
    assert again.closed


def test_emulator_instruments_read_like_the_benchs(tmp_path: Path) -> None:
    from rig.emulator.board import EmulatorOptions, PortPlan
    from rig.emulator.process import InProcessEmulator

    options = EmulatorOptions(state_dir=tmp_path, clock="stepped", ports=PortPlan.from_base(0),
                              pace=False)
    with InProcessEmulator(options, services=[]) as emu:
        target = emu.target()
        try:
            target.wait(300)
            instruments = target.instruments()
            senses = instruments.senses()
            assert senses["motor_supply"] and senses["estop_loop_closed"]
            assert set(senses["motors"].values()) == {"stopped"}
            assert instruments.supply()["bus_v"] == pytest.approx(7.4, abs=0.1)
            duty = instruments.duty()
            assert duty["duty"] == {"fl": 0.0, "fr": 0.0, "rl": 0.0, "rr": 0.0}
            assert 0 < duty["resolution"] < 0.001
            target.actions.estop_press()
            target.wait(100)
            senses = target.instruments().senses()
            assert not senses["motor_supply"] and not senses["estop_loop_closed"]
            assert target.strategy().to_normal()["state"] == "SAFETY_NORMAL"
            assert target.instruments().senses()["motor_supply"]
        finally:
            target.close()
