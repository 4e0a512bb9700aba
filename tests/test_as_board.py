"""``rig emulate --as-board``: the ready line, and a BoardTarget built from its board_target
injecting a fault and observing it through the instruments and the board's own channels."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import emulators
import pytest
from emulators import provisioned_rehearsal
from test_bench_host import SERVED

from provisioning.flasher import EsptoolBoard
from provisioning.flow import ProvisionRequest, provision_board
from rig.bench_host.rehearsal import BoardRehearsal
from rig.emulator.bench_api import BenchApiError, BenchClient
from rig.emulator.board import EmulatorError, EmulatorOptions, PortPlan
from rig.links import control_codec as cp
from rig.links.dtls_client import load_credentials
from rig.target import (
    GROUND_TRUTH,
    STEPPED_CLOCK,
    BoardTarget,
    MissingCapability,
    ReadyInfo,
    SpawnedEmulator,
    parse_board_spec,
)


def until(cond: Callable[[], bool], timeout_s: float = 20.0, what: str = "") -> None:
    emulators.until(cond, timeout_s, what)


@pytest.fixture
def rehearsal(tmp_path: Path) -> Iterator[tuple[BoardRehearsal, Path]]:
    with provisioned_rehearsal(tmp_path, ("alice", "bob"), boot_timeout_s=20.0) as pair:
        yield pair


def test_fault_injection_observed_through_instruments_and_dtls(
        rehearsal: tuple[BoardRehearsal, Path]) -> None:
    r, creds = rehearsal
    ready = r.ready()
    assert ready["control"] is None and ready["as_board"] is True
    spec = ready["board_target"]
    assert spec.startswith("board:") and f"bench={ready['bench_host']}" in spec
    target = BoardTarget(parse_board_spec(spec.removeprefix("board:")),
                         credentials=load_credentials(creds))
    try:
        assert not target.is_emulator and STEPPED_CLOCK not in target.capabilities
        assert {"instruments", "power_control", "estop_actuator"} <= target.capabilities
        with pytest.raises(MissingCapability) as info:
            target.ground_truth()
        assert info.value.capability == GROUND_TRUTH
        start = target.strategy().to_normal(load_credentials(creds))
        assert start["state"] == "SAFETY_NORMAL" and start["provisioned"] is True
        instruments = target.instruments()
        assert instruments.senses()["motor_supply"] is True
        assert {"duty_meter"} <= target.capabilities

        # the duty meter (ADS1115s through the same driver) sees a DTLS velocity at the motors
        with target.dtls_client(load_credentials(creds), identity="op-alice") as client:
            client.connect()
            assert client.velocity(0.5).result is cp.ResultCode.ACCEPTED
            until(lambda: min(instruments.duty()["duty"].values()) > 0.3,
                  what="the duty meter to see the motors driven")
            reading = instruments.duty()
            assert reading["duty"]["fl"] == pytest.approx(0.5 / 1.35, abs=0.005)
            assert 0 < reading["resolution"] < 0.001
            client.release()
        # the 500 ms command timeout stops them; the meter reads exactly 0 again
        until(lambda: set(instruments.duty()["duty"].values()) == {0.0}, what="motors stopped")

        target.actions.estop_press()
        until(lambda: not instruments.senses()["motor_supply"], what="motor supply to drop")
        assert instruments.senses()["estop_loop_closed"] is False
        assert target.wait_telemetry_state("SAFETY_ESTOPPED", 15.0) == "SAFETY_ESTOPPED"
        target.actions.estop_release()
        assert target.wait_telemetry_state("SAFETY_RECOVERY_PENDING", 15.0)
        with target.dtls_client(load_credentials(creds), identity="op-alice") as client:
            client.connect()
            assert client.confirm_recovery().result is cp.ResultCode.ACCEPTED
            client.release()
        assert target.wait_telemetry_state("SAFETY_NORMAL", 15.0) == "SAFETY_NORMAL"
        until(lambda: instruments.senses()["motor_supply"], what="motor supply back")

        # a power cycle through the DUT supply switch: the board boots again
        boots = r.board.boots
        target.actions.power_cycle(off_ms=200)
        # the DUT boots on its own thread once the supply switch closes, as a real one does
        # after the bench host's I2C write returned
        until(lambda: r.board.boots == boots + 1, what="the board to boot again")
        assert r.board.boots == boots + 1
        assert target.wait_telemetry_state("SAFETY_NORMAL", 20.0) == "SAFETY_NORMAL"

        # a stall needs the firmware's test hook, which this build does not have
        with pytest.raises(MissingCapability, match="test_hooks"):
            target.faults.stall(1500)
        with pytest.raises(MissingCapability, match="fault:brownout"):
            target.faults.brownout(3.0)
    finally:
        target.close()


def test_test_hook_stall_trips_the_watchdog_when_built_in(tmp_path: Path) -> None:
    from firmware_ref.config import FirmwareConfig

    options = EmulatorOptions(state_dir=tmp_path / "board", clock="real",
                              ports=PortPlan.from_base(0), pace=False,
                              config=FirmwareConfig(test_hooks=True))
    creds = tmp_path / "creds.json"
    with BoardRehearsal(options, services=[]) as r:
        with EsptoolBoard(r.ready()["rom"]) as rom:
            provision_board(rom, ProvisionRequest(operator_names=("alice",),
                                                  credentials_out=creds, force=True))
        until(lambda: r.board.settings.provisioned and r.board.firmware is not None,
              what="the board to boot provisioned")
        spec = r.ready()["board_target"]
        assert "hooks=1" in spec
        target = BoardTarget(parse_board_spec(spec.removeprefix("board:")),
                             credentials=load_credentials(creds))
        try:
            assert "stall" in target.fault_kinds
            assert target.wait_telemetry_state("SAFETY_NORMAL", 20.0)
            target.faults.stall(1500)
            assert target.wait_telemetry_state("SAFETY_ESTOPPED", 15.0) == "SAFETY_ESTOPPED"
        finally:
            target.close()


def test_as_board_needs_the_real_clock(tmp_path: Path) -> None:
    options = EmulatorOptions(state_dir=tmp_path, clock="stepped", ports=PortPlan.from_base(0))
    with pytest.raises(EmulatorError, match="wall clock"):
        BoardRehearsal(options, services=[])


def test_rig_emulate_as_board_ready_line(tmp_path: Path) -> None:
    emu = SpawnedEmulator.start(tmp_path / "b", clock="real",
                                extra_args=["--as-board", "--no-pace"], stderr=subprocess.DEVNULL)
    try:
        info: ReadyInfo = emu.info
        assert info.control is None and info.extra["as_board"] is True
        board = parse_board_spec(str(info.extra["board_target"]).removeprefix("board:"))
        assert (board.uart, board.rom, board.dtls_port) == (info.uart, info.rom, info.dtls_port)
        assert board.extra["bench"] == info.extra["bench_host"]
        # exactly a real bench host's ops, even with every emulator service running
        with BenchClient(str(info.extra["bench_host"]), timeout_s=30) as client:
            assert client.call("hello")["ops"] == SERVED
            for op, capability in (("status", "ground_truth"), ("advance", "stepped_clock"),
                                   ("wifi_status", "simulated_radio"),
                                   ("counters", "firmware_internals")):
                with pytest.raises(BenchApiError, match=f"lacks the capability '{capability}'"):
                    client.call(op)
    finally:
        emu.close()
    proc = subprocess.run([sys.executable, "-m", "rig", "emulate", "--state-dir",
                           str(tmp_path / "c"), "--port-base", "0", "--clock", "stepped",
                           "--as-board"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "wall clock" in proc.stderr
