"""The console's pure parts: drive stepping, speed-limit validation, redaction, the view
built from ground truth and telemetry, and the ground-truth keys the console added."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from console_fixtures import MAC, fixed_view
from hypothesis import given
from hypothesis import strategies as st

from firmware_ref.net import control_proto as cp
from rig.console.backend import short_cipher
from rig.console.model import (
    CMD_TIMEOUT_MS,
    EventLog,
    SpeedLimitInputError,
    Twist,
    ViewBuilder,
    describe_bench_event,
    parse_speed_limit,
    redact,
    step_twist,
)
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator


def test_drive_keys_step_and_clamp_to_the_speed_limit() -> None:
    t = Twist()
    for _ in range(3):
        t = step_twist(t, "forward", 1.0)
    assert t == Twist(0.3, 0.0, 0.0)
    t = step_twist(step_twist(t, "right", 1.0), "rotate_left", 1.0)
    assert t == Twist(0.3, -0.1, 0.5)
    for _ in range(20):
        t = step_twist(t, "forward", 0.45)
    assert t.vx == 0.45
    for _ in range(40):
        t = step_twist(t, "back", 0.45)
    assert t.vx == -0.45
    for _ in range(20):
        t = step_twist(t, "rotate_right", 0.45)
    assert t.wz == -3.0


@given(st.lists(st.sampled_from(["forward", "back", "left", "right", "rotate_left",
                                 "rotate_right"]), max_size=60),
       st.floats(0.001, 1.2))
def test_stepped_twist_never_exceeds_the_limit(moves: list[str], limit: float) -> None:
    t = Twist()
    for move in moves:
        t = step_twist(t, move, limit)
        assert abs(t.vx) <= max(limit, 0.1) and abs(t.vy) <= max(limit, 0.1)
        assert abs(t.wz) <= 3.0


@pytest.mark.req("SAFE-CLAMP")
@pytest.mark.parametrize("text", ["", "abc", "nan", "inf", "0", "-0.5", "1.3", "1e308"])
def test_speed_limit_input_refused_with_a_reason(text: str) -> None:
    with pytest.raises(SpeedLimitInputError) as info:
        parse_speed_limit(text)
    assert str(info.value)


def test_speed_limit_input_accepted_and_rounded_to_mm() -> None:
    assert parse_speed_limit(" 0.5 ") == 0.5
    assert parse_speed_limit("1.2") == 1.2
    assert parse_speed_limit("0.1239") == 0.124


def test_redaction_removes_key_shaped_text() -> None:
    hexkey = "a1" * 32
    assert hexkey not in redact(f"robot said {hexkey}")
    assert "hunter2" not in redact("wifi password=hunter2 ok")
    assert "hunter2" not in redact("PSK: hunter2")
    assert redact("SAFETY_NORMAL -> SAFETY_ESTOPPED") == "SAFETY_NORMAL -> SAFETY_ESTOPPED"


def test_event_log_saves_redacted_lines(tmp_path: Path) -> None:
    log = EventLog(limit=3)
    for i in range(5):
        log.add(float(i), "state", f"entry {i} key={'ff' * 16}")
    path = log.save(tmp_path / "log.txt")
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and "entry 4" in lines[-1] and "ff" * 16 not in path.read_text()


def test_bench_events_are_classified() -> None:
    kind, text = describe_bench_event({"from": "SAFETY_NORMAL", "to": "SAFETY_DRIVER_FAULT",
                                       "reason": "DRV8833 nFAULT asserted", "source": "firmware",
                                       "detail": "driver 0"})
    assert kind == "fault" and "SAFETY_NORMAL -> SAFETY_DRIVER_FAULT" in text and "driver 0" in text
    assert describe_bench_event({"to": "SAFETY_NORMAL"})[0] == "state"


def test_view_recovery_countdown_authority_and_thresholds() -> None:
    v = fixed_view()
    assert v.state == "SAFETY_RECOVERY_PENDING"
    assert v.recovery_left_s == pytest.approx(7.4)
    assert v.links.holds_authority and v.links.authority_idle_left_s == pytest.approx(25.0)
    assert v.nfault == ("ok", "FAULT")
    assert v.thermal_warning and v.effective_limit_mps == 0.4
    assert v.relays[1] == ("K2", "off closed !welded")
    assert not v.cmd_timed_out and v.last_cmd_age_ms is not None


def _telemetry(seq: int, age_ms: int, holder: str = "") -> cp.Telemetry:
    return cp.Telemetry(
        seq=seq, uptime_us=0, state=cp.WireSafetyState.SAFETY_NORMAL, reason="x",
        flags=cp.TelemetryFlag.NONE, sessions=1, speed_limit_mps=1.0,
        motor_duty=(0.1, 0.1, 0.1, 0.1), wheel_radps=(1.0, 1.0, 1.0, 1.0), range_m=math.nan,
        temperature_c=25.0, bus_voltage_v=7.4, current_a=0.2, heading_deg=10.0,
        last_cmd_age_ms=age_ms, control_ticks=1, cmds_accepted=0, cmds_clamped=0,
        cmds_refused=0, datagrams_dropped=0, authority_holder=holder,
    )


def test_view_from_telemetry_only_counts_gaps_and_times_the_command() -> None:
    b = ViewBuilder("board")
    b.identity = "op-alice"
    b.on_telemetry(_telemetry(1, 100, "op-alice"), 1.00, "udp")
    b.on_telemetry(_telemetry(4, 0xFFFFFFFF), 1.05, "udp")  # two lost
    v = b.build(1.10)
    assert v.links.telemetry_gaps == 2 and v.links.telemetry_hz == pytest.approx(20.0)
    assert v.last_cmd_age_ms is None and v.range_m is None
    assert not v.links.holds_authority and v.state == "SAFETY_NORMAL"
    b.on_telemetry(_telemetry(5, 450, "op-alice"), 1.2, "udp")
    assert b.build(1.2).cmd_timed_out is False
    late = b.build(1.3)  # 450 ms at arrival + 100 ms since
    assert late.last_cmd_age_ms == pytest.approx(550) and late.cmd_timed_out
    assert late.links.holds_authority
    assert CMD_TIMEOUT_MS == 500
    stale = b.build(10.0)  # telemetry older than 2 s is not shown as live
    assert stale.state == "UNKNOWN" and stale.links.telemetry_source == "none"


def test_short_cipher_names() -> None:
    assert short_cipher("TLS-PSK-WITH-AES-128-GCM-SHA256") == "AES-128-GCM"
    assert short_cipher("TLS-PSK-WITH-AES-256-GCM-SHA384") == "AES-256-GCM"


def test_ground_truth_carries_nfault_lines_and_the_last_command(tmp_path: Path) -> None:
    """The keys rig/emulator/api_ops.py gained for the console (docs/console.md)."""
    opts = EmulatorOptions(state_dir=tmp_path / "s", mac=MAC, clock="stepped",
                           ports=PortPlan.from_base(0), pace=False)
    with InProcessEmulator(opts) as emu:
        act = BenchActions(BenchClient(emu.ready["control"]))
        act.advance_ms(205)
        safety = act.ground_truth()["safety"]
        assert safety["nfault"] == [False, False] and safety["last_command"] is None
        assert safety["last_command_age_us"] is None and safety["cmd_vel_timed_out"] is False
        fw = emu.board.firmware
        assert fw is not None
        emu.board.executor.call(lambda: fw.cmd_vel_callback("uros", 0.2, -0.1, 0.3))
        act.faults.nfault("rear")
        act.advance_ms(20)
        safety = act.ground_truth()["safety"]
        assert safety["last_command"] == {"source": "uros", "vx": 0.2, "vy": -0.1, "wz": 0.3}
        assert safety["nfault"] == [False, True]
        act.advance_ms(600)
        safety = act.ground_truth()["safety"]
        assert safety["state"] == "SAFETY_DRIVER_FAULT"
        act.client.close()


def _at(seq: int, uptime_s: float) -> cp.Telemetry:
    return cp.Telemetry(**{**vars(_telemetry(seq, 0)), "uptime_us": int(uptime_s * 1e6)})


def test_a_reboot_is_no_telemetry_gap() -> None:
    """After a reboot seq starts again at 0: unsigned (0 - 207) & MAX_SEQ would count
    4294967088 lost datagrams (the links panel showed `telemetry gaps 4294967089`)."""
    b = ViewBuilder("emu")
    b.on_telemetry(_at(205, 10.25), 1.0, "udp")
    b.on_telemetry(_at(207, 10.35), 1.1, "udp")  # one lost
    b.on_telemetry(_at(0, 0.05), 1.2, "udp")  # rebooted (provisioning, power cycle)
    b.on_telemetry(_at(1, 0.10), 1.3, "udp")
    b.on_telemetry(_at(3, 0.20), 1.4, "udp")  # one lost after the reboot
    assert b.build(1.4).links.telemetry_gaps == 2
    assert b.reboots == 1


def test_a_late_or_repeated_datagram_is_no_gap() -> None:
    b = ViewBuilder("emu")
    for seq, up in ((10, 1.0), (12, 1.1), (11, 1.05), (12, 1.1), (13, 1.15)):
        b.on_telemetry(_at(seq, up + 5), 1.0, "udp")
    assert b.build(1.0).links.telemetry_gaps == 1 and b.reboots == 0


def test_events_and_fault_results_read_as_words() -> None:
    from rig.console.model import words

    _, text = describe_bench_event({"from": "SAFETY_NORMAL", "to": "SAFETY_ESTOPPED",
                                    "reason": "E-stop pressed", "source": "button"})
    assert text == "SAFETY_NORMAL -> SAFETY_ESTOPPED: E-stop pressed (by button)"
    said = words({"kind": "relay", "channel": "K1", "mode": "stuck_open", "ms": None})
    assert said == "relay channel K1 mode stuck open"
    assert "{" not in words({"kind": "nfault", "driver": 0, "lines": [True, False]})
