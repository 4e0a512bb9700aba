"""The bench control API's operations on an emulated board: ground truth, E-stop, faults, power.

Each operation takes the request's ``args`` dict and returns JSON-friendly data (documented
in docs/bench-api.md); it runs on the board thread under the board lock. It knows the
SimBoard's fault surface and the Firmware's public API, nothing of sockets or the codec.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

from firmware_ref.board import BNO055_ADDR, INA219_ADDR, MCP23017_ADDR
from firmware_ref.firmware import Firmware
from firmware_ref.hal import US_PER_MS, SteppedClock
from firmware_ref.safety.state import RequestResult, SafetyState
from rig.emulator.bench_api import PROTOCOL_VERSION, BenchApiError
from rig.emulator.board import EmulatedBoard
from rig.emulator.uros_service import UrosService
from rig.sim.relay import RelayFailure
from rig.sim.stall import stall_control_loop

Handler = Callable[[dict[str, Any]], Any]

I2C_NAMES = {"mcp23017": MCP23017_ADDR, "ina219": INA219_ADDR, "bno055": BNO055_ADDR}
# Longest single advance/wait, so one request cannot hold the board for minutes.
MAX_ADVANCE_MS = 600_000
FAULT_KINDS = (
    "relay", "nfault", "current", "brownout", "stall", "i2c_nack", "obstacle", "uart", "jam",
)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, 6)


def _arg(args: dict[str, Any], name: str, kind: type, default: Any = ...) -> Any:
    if name not in args or args[name] is None:
        if default is ...:
            raise BenchApiError(f'missing argument "{name}"')
        return default
    value = args[name]
    if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        value = float(value)
        if not math.isfinite(value):
            raise BenchApiError(f'"{name}" must be a finite number')
        return value
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind is str and isinstance(value, str):
        return value
    if kind is bool and isinstance(value, bool):
        return value
    raise BenchApiError(f'"{name}" must be a {kind.__name__}, got {value!r}')


def _index(args: dict[str, Any], name: str, names: dict[str, int]) -> int:
    """A channel/driver as 0/1 or by its name (K1/K2, front/rear)."""
    value = args.get(name)
    if isinstance(value, str) and value.lower() in names:
        return names[value.lower()]
    if isinstance(value, int) and not isinstance(value, bool) and value in names.values():
        return value
    raise BenchApiError(f'"{name}" must be one of {sorted(names)} or {sorted(set(names.values()))}')


RELAY_CHANNELS = {"k1": 0, "k2": 1}
DRIVERS = {"front": 0, "rear": 1, "drv0": 0, "drv1": 1}


def _i2c_address(value: object) -> int:
    if isinstance(value, str):
        if value.lower() in I2C_NAMES:
            return I2C_NAMES[value.lower()]
        with contextlib.suppress(ValueError):
            value = int(value, 0)
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 0x7F:
        return value
    raise BenchApiError(f'"address" must be a 7-bit address or one of {sorted(I2C_NAMES)}')


class BenchOps:
    """The operations; :meth:`handlers` maps op names to callables for the Dispatcher."""

    def __init__(self, board: EmulatedBoard) -> None:
        self.board = board

    def handlers(self) -> dict[str, Handler]:
        on_board: dict[str, Handler] = {
            "hello": self.hello,
            "status": self.ground_truth,
            "ground_truth": self.ground_truth,
            "estop": self.estop,
            "fault": self.fault,
            "fault_clear": self.fault_clear,
            "service_relay": self.service_relay,
            "power_cycle": self.power_cycle,
            "events": self.events,
            "counters": self.counters,
            "motors": self.motors,
            "dtls_sessions": self.dtls_sessions,
        }
        out: dict[str, Handler] = {name: self._on_board(fn) for name, fn in on_board.items()}
        # these step the board themselves (a stepped advance runs timers on the board thread)
        out["advance"] = self.advance
        out["wait_state"] = self.wait_state
        return out

    def _on_board(self, fn: Handler) -> Handler:
        def run(args: dict[str, Any]) -> Any:
            return self.board.executor.call(lambda: fn(args))

        return run

    def _firmware(self) -> Firmware:
        firmware = self.board.firmware
        if firmware is None:
            raise BenchApiError("the board is in download mode (ROM port open); no firmware runs")
        return firmware

    # -- read ----------------------------------------------------------------------------------
    def hello(self, args: dict[str, Any]) -> dict[str, Any]:
        b = self.board
        return {
            "protocol": PROTOCOL_VERSION,
            "clock": b.options.clock,
            "mac": str(b.mac),
            "provisioned": b.settings.provisioned,
            "boots": b.boots,
            "ops": sorted(self.handlers()),
            "fault_kinds": list(FAULT_KINDS),
        }

    def ground_truth(self, args: dict[str, Any]) -> dict[str, Any]:
        b = self.board
        sim = b.sim
        motors = []
        for i, name in enumerate(("fl", "fr", "rl", "rr")):
            out = sim.motor_output(i)
            motors.append(
                {
                    "name": name,
                    "in1": round(out.in1, 6),
                    "in2": round(out.in2, 6),
                    "drive": round(out.drive, 6),
                    "mode": out.mode,
                    "powered": out.powered,
                }
            )
        relay = []
        for ch, name in enumerate(("K1", "K2")):
            st = sim.relay_state(ch)
            relay.append(
                {
                    "channel": name,
                    "coil_commanded": st.coil_commanded,
                    "coil_energised": st.coil_energised,
                    "main_closed": st.main_closed,
                    "mirror_closed": st.mirror_closed,
                    "failure": st.failure.value,
                }
            )
        pose = sim.pose
        body: dict[str, Any] = {
            "now_us": b.clock.now_us(),
            "boots": b.boots,
            "download_mode": b.download_mode,
            # who holds it there: a client on the ROM port, dropped after its idle timeout
            "rom_client": b.rom is not None and b.rom.client_connected,
            "rom_idle_timeout_s": b.options.rom_idle_timeout_s,
            "provisioned": b.settings.provisioned,
            "motors": motors,
            "motor_power": sim.motor_power_present,
            "relay": relay,
            "wheel_speeds_radps": [round(w, 6) for w in sim.wheel_speeds_radps()],
            "encoder_counts": list(sim.encoder_counts()),
            "ina219_true_current_a": round(sim.ina_true_current_a, 6),
            "motor_supply_current_a": round(sim.motor_supply_current_a, 6),
            "battery_v": round(sim.battery_voltage_v, 6),
            "pose": {"x_m": pose.x_m, "y_m": pose.y_m, "yaw_rad": pose.yaw_rad},
            "obstacle_m": _num(sim.obstacle_distance_m),
            "button_pressed": sim.button_pressed,
            "safety": None,
        }
        firmware = b.firmware
        if firmware is not None:
            s = firmware.core.status()
            body["safety"] = {
                "state": s.state.value,
                "reason": s.reason.value,
                "estop_active": s.estop_active,
                "last_transition_us": s.last_transition_us,
                "speed_limit_mps": s.speed_limit_mps,
                "effective_speed_limit_mps": s.effective_speed_limit_mps,
                "wheel_duties": list(s.wheel_duties),
                "motors_stopped": s.motors_stopped,
                "relay_fault_count": s.relay_fault_count,
                "relay_fault_latched": s.relay_fault_latched,
                "self_test_passed": s.self_test_passed,
                "temperature_c": _num(s.temperature_c),
                "thermal_warning": s.thermal_warning,
                "watchdog_armed": s.watchdog_armed,
                "recovery_deadline_us": s.recovery_deadline_us,
                # the console's nFAULT lines and "last command" (additive keys)
                "nfault": None if s.nfault is None else list(s.nfault),
                "last_command": None if s.last_command is None else {
                    "source": s.last_command.source,
                    "vx": s.last_command.twist.vx_mps,
                    "vy": s.last_command.twist.vy_mps,
                    "wz": s.last_command.twist.wz_radps,
                },
                "last_command_age_us": s.last_command_age_us,
                "cmd_vel_timed_out": s.cmd_vel_timed_out,
                "control_ticks": s.counters.ticks,
                "counters": dict(vars(s.counters)),
                # what still forbids a reset (empty: allowed), so a refusal can say which cause
                "reset_blockers": firmware.core.reset_blockers(),
            }
        return body

    def motors(self, args: dict[str, Any]) -> dict[str, Any]:
        """Just the signed drive reaching each motor: a cheap probe for latency measurements."""
        return {
            "now_us": self.board.clock.now_us(),
            "drive": [round(d, 6) for d in self.board.sim.motor_drive_duties()],
        }

    def dtls_sessions(self, args: dict[str, Any]) -> dict[str, Any]:
        """The DTLS server's sessions (no key material): who, which suite, handshake time."""
        net = self.board.net
        dtls = None if net is None else net.stack.dtls
        if dtls is None:
            return {"serving": False, "sessions": []}
        return {
            "serving": True,
            "sessions": [
                {
                    "address": f"{s.address[0]}:{s.address[1]}",
                    "identity": s.identity,
                    "cipher": s.cipher,
                    "established": s.established,
                    "handshake_us": s.handshake_us,
                    "holds_authority": s.holds_authority,
                    "resumed": s.resumed,
                }
                for s in dtls.sessions()
            ],
        }

    def counters(self, args: dict[str, Any]) -> dict[str, Any]:
        b = self.board
        net = {} if b.net is None else b.net.stack.counters()
        uart = {} if b.uart is None else dict(vars(b.uart.counters))
        uros = next(
            (s.session_summary() for s in b.services if isinstance(s, UrosService)), None
        )
        return {
            "net": net,
            "uros": uros,
            "net_send_errors": 0 if b.net is None else b.net.send_errors,
            "uart": uart,
            "uart_rx_bytes": b.uart_rx_bytes,
            "rom_sessions": b.rom_sessions,
            "rom_flash_writes": b.rom_flash_writes,
            "boots": b.boots,
            "events_dropped": max(0, b._event_seq - len(b.events)),
        }

    def events(self, args: dict[str, Any]) -> dict[str, Any]:
        since = _arg(args, "since", int, 0)
        return {"events": self.board.events_since(since), "last": self.board._event_seq}

    # -- the bench -----------------------------------------------------------------------------
    def estop(self, args: dict[str, Any]) -> dict[str, Any]:
        action = _arg(args, "action", str)
        if action == "press":
            self.board.sim.press_button()
        elif action == "release":
            self.board.sim.release_button()
        else:
            raise BenchApiError('"action" must be "press" or "release"')
        return {"button_pressed": self.board.sim.button_pressed}

    def service_relay(self, args: dict[str, Any]) -> dict[str, Any]:
        result = self._firmware().service_clear_relay_fault("bench")
        return {"result": result.value if isinstance(result, RequestResult) else str(result)}

    def power_cycle(self, args: dict[str, Any]) -> dict[str, Any]:
        self.board.power_cycle()
        return {"boots": self.board.boots, "provisioned": self.board.settings.provisioned}

    def advance(self, args: dict[str, Any]) -> dict[str, Any]:
        delta_ms = _arg(args, "ms", float)
        if not 0 <= delta_ms <= MAX_ADVANCE_MS:
            raise BenchApiError(f'"ms" must be 0..{MAX_ADVANCE_MS}, got {delta_ms}')
        if not isinstance(self.board.clock, SteppedClock):
            raise BenchApiError(
                "this emulator runs on real time (--clock real); advance needs --clock stepped"
            )
        now = self.board.executor.advance_us(round(delta_ms * US_PER_MS))
        return {"now_us": now}

    def wait_state(self, args: dict[str, Any]) -> dict[str, Any]:
        """Let time pass until the safety state is ``state`` or ``timeout_ms`` runs out."""
        want = _arg(args, "state", str)
        try:
            target = SafetyState(want)
        except ValueError:
            names = ", ".join(s.value for s in SafetyState)
            raise BenchApiError(f'"state" must be one of {names}') from None
        timeout_ms = _arg(args, "timeout_ms", float, 5000.0)
        if not 0 <= timeout_ms <= MAX_ADVANCE_MS:
            raise BenchApiError(f'"timeout_ms" must be 0..{MAX_ADVANCE_MS}')
        executor = self.board.executor

        def current() -> str | None:
            fw = self.board.firmware
            return None if fw is None else fw.core.state.value

        if isinstance(self.board.clock, SteppedClock):
            step_ms = 10.0
            waited = 0.0
            while True:
                state = executor.call(current)
                if state == target.value:
                    return {"reached": True, "state": state, "waited_ms": waited}
                if waited >= timeout_ms:
                    break
                # one 10 ms job at a time: the board lock is free between the steps
                executor.advance_us(round(step_ms * US_PER_MS))
                waited += step_ms
            return {"reached": False, "state": state, "waited_ms": round(waited, 3)}
        # Real time: sleep on the board's transition condition, never under the board lock,
        # and look again at every transition (and at least every 0.25 s: reboots, download
        # mode). Only this client's worker waits; other clients go on.
        board = self.board
        start = time.monotonic()
        end = start + timeout_ms / 1000
        while True:
            seq = board.event_seq
            state = executor.call(current)
            if state == target.value:
                waited = (time.monotonic() - start) * 1000
                return {"reached": True, "state": state, "waited_ms": round(waited, 3)}
            remaining = end - time.monotonic()
            if remaining <= 0 or not executor.running:
                break
            def changed(seq: int = seq) -> bool:
                return board.event_seq != seq

            with board.transitions:
                board.transitions.wait_for(changed, timeout=min(remaining, 0.25))
        waited = min(timeout_ms, (time.monotonic() - start) * 1000)
        return {"reached": False, "state": state, "waited_ms": round(waited, 3)}

    # -- faults --------------------------------------------------------------------------------
    def fault(self, args: dict[str, Any]) -> dict[str, Any]:
        kind = _arg(args, "kind", str)
        sim = self.board.sim
        period_us = self.board.config.control_period_us
        match kind:
            case "relay":
                channel = _index(args, "channel", RELAY_CHANNELS)
                mode = _arg(args, "mode", str)
                try:
                    failure = RelayFailure(mode)
                except ValueError:
                    raise BenchApiError(
                        '"mode" must be stuck_open, stuck_closed or welded'
                    ) from None
                if failure is RelayFailure.NONE:
                    raise BenchApiError('use fault_clear to heal a relay, not mode "none"')
                sim.relay_fail(channel, failure)
                return {"kind": kind, "channel": channel, "mode": failure.value}
            case "nfault":
                driver = _index(args, "driver", DRIVERS)
                cycles = _arg(args, "cycles", int, None)
                duration_ms = _arg(args, "ms", float, None)
                if cycles is not None and duration_ms is not None:
                    raise BenchApiError('give "cycles" or "ms" (or neither: permanent), not both')
                if cycles is not None:
                    sim.nfault_inject_cycles(driver, cycles, period_us)
                    duration_us: int | None = cycles * period_us
                elif duration_ms is not None:
                    if duration_ms <= 0:
                        raise BenchApiError('"ms" must be positive')
                    duration_us = round(duration_ms * US_PER_MS)
                    sim.nfault_inject(driver, duration_us)
                else:
                    duration_us = None
                    sim.nfault_inject(driver, None)
                return {"kind": kind, "driver": driver, "duration_us": duration_us}
            case "current":
                if "start_a" in args or "end_a" in args:
                    start = _arg(args, "start_a", float)
                    end = _arg(args, "end_a", float)
                    ramp_ms = _arg(args, "ms", float)
                    if ramp_ms <= 0:
                        raise BenchApiError('"ms" (ramp duration) must be positive')
                    sim.inject_current_ramp(start, end, round(ramp_ms * US_PER_MS))
                    return {"kind": kind, "start_a": start, "end_a": end, "ms": ramp_ms}
                amps = _arg(args, "amps", float)
                sim.inject_current(amps)
                return {"kind": kind, "amps": amps}
            case "brownout":
                volts = _arg(args, "volts", float)
                if volts < 0:
                    raise BenchApiError('"volts" cannot be negative')
                brown_ms = _arg(args, "ms", float, None)
                sim.brownout(volts, None if brown_ms is None else round(brown_ms * US_PER_MS))
                return {"kind": kind, "volts": volts, "ms": brown_ms}
            case "stall":
                stall_ms = _arg(args, "ms", float)
                stall_control_loop(self._firmware(), stall_ms)
                return {"kind": kind, "ms": stall_ms}
            case "i2c_nack":
                address = _i2c_address(args.get("address"))
                transactions = _arg(args, "transactions", int, None)
                sim.i2c_nack(address, transactions)
                return {"kind": kind, "address": address, "transactions": transactions}
            case "obstacle":
                distance = _arg(args, "distance_m", float, None)
                sim.set_obstacle_distance(distance)
                return {"kind": kind, "distance_m": distance}
            case "uart":
                uart = self.board.uart
                if uart is None:
                    raise BenchApiError("the UART is not running")
                ber = _arg(args, "bit_error_rate", float, 0.0)
                drop = _arg(args, "drop_rate", float, 0.0)
                pause = _arg(args, "pause_ms", float, 0.0)
                uart.set_faults(ber, drop, pause)
                return {"kind": kind, "bit_error_rate": ber, "drop_rate": drop, "pause_ms": pause}
            case "jam":
                index = _arg(args, "motor", int)
                if not 0 <= index <= 3:
                    raise BenchApiError('"motor" must be 0..3 (FL, FR, RL, RR)')
                sim.jam_motor(index, True)
                return {"kind": kind, "motor": index}
        raise BenchApiError(f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}")

    def fault_clear(self, args: dict[str, Any]) -> dict[str, Any]:
        kind = _arg(args, "kind", str)
        sim = self.board.sim
        match kind:
            case "relay":
                channels = (
                    [_index(args, "channel", RELAY_CHANNELS)] if "channel" in args else [0, 1]
                )
                for ch in channels:
                    sim.relay_clear(ch)
            case "nfault":
                drivers = [_index(args, "driver", DRIVERS)] if "driver" in args else [0, 1]
                for d in drivers:
                    sim.nfault_clear(d)
            case "current":
                sim.clear_injected_current()
            case "brownout":
                sim.clear_brownout()
            case "i2c_nack":
                sim.i2c_clear_nack(_i2c_address(args["address"]) if "address" in args else None)
            case "obstacle":
                sim.set_obstacle_distance(None)
            case "uart":
                if self.board.uart is not None:
                    self.board.uart.set_faults()
            case "jam":
                for i in range(4):
                    sim.jam_motor(i, False)
            case "stall":
                raise BenchApiError("a stall ends by itself after its ms; nothing to clear")
            case _:
                raise BenchApiError(
                    f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}"
                )
        return {"kind": kind, "cleared": True}


def make_handlers(board: EmulatedBoard) -> dict[str, Handler]:
    return BenchOps(board).handlers()
