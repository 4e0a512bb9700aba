"""The bench host's operations: the bench API subset a real bench can do, plus its instruments.

Each op takes the request's ``args`` and returns JSON-friendly data (docs/bench-host.md). It
drives a :class:`~rig.faultboard.FaultBoard` only; what a bench cannot do (the emulator's
ground truth, a stepped clock, firmware internals) is refused naming the missing capability.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from rig.emulator.bench_api import PROTOCOL_VERSION, BenchApiError
from rig.faultboard import LOAD_STEPS, FaultBoard, FaultBoardError

Handler = Callable[[dict[str, Any]], Any]

# What a bench host offers, as target capabilities (rig/target.py uses the same names).
CAPABILITIES = ("duty_meter", "estop_actuator", "faults", "instruments", "power_control")
FAULT_KINDS = ("relay", "nfault", "current")
# Ops of the emulator's bench API a real bench host refuses: op -> (capability, what instead)
REFUSED_OPS: dict[str, tuple[str, str]] = {
    "status": ("ground_truth", "read the instruments op and the board's telemetry"),
    "ground_truth": ("ground_truth", "read the instruments op and the board's telemetry"),
    "motors": ("ground_truth", "read the duty op (each motor's signed duty at its terminals)"),
    "advance": ("stepped_clock", "a real bench runs on the wall clock: wait instead"),
    "wait_state": ("firmware_internals", "watch the safety state in the board's telemetry"),
    "events": ("firmware_internals", "watch the board's telemetry and DTLS replies"),
    "counters": ("firmware_internals", "the board's telemetry carries its counters"),
    "dtls_sessions": ("firmware_internals", "telemetry carries the session count"),
    "service_relay": ("firmware_internals", "the technician's service is `provision-keys "
                      "service clear-relay-fault` through the board's ROM port"),
    "wifi_status": ("simulated_radio", "the board's telemetry carries its Wi-Fi state"),
    "wifi_aps": ("simulated_radio", "a real bench has real access points"),
    "wifi_ap_set": ("simulated_radio", "a real bench has real access points"),
    "wifi_ap_remove": ("simulated_radio", "a real bench has real access points"),
}
# Fault kinds of the emulator a bench cannot make physically: kind -> capability, hint
REFUSED_FAULTS: dict[str, tuple[str, str]] = {
    "stall": ("test_hooks", "a firmware built with CONFIG_ROBOT_TEST_HOOKS=y stalls its own "
              "loop on a DTLS TEST_HOOK request (BoardTarget.faults.stall)"),
    "brownout": ("fault:brownout", "the fault and instrument board has no programmable supply"),
    "i2c_nack": ("fault:i2c_nack", "the board cannot make the DUT's own I2C chips NACK"),
    "obstacle": ("fault:obstacle", "put a real obstacle in front of the ultrasonic sensor"),
    "uart": ("fault:uart", "the board does not sit in the micro-ROS UART"),
    "jam": ("fault:jam", "block a wheel by hand"),
}


def refusal(what: str, capability: str, hint: str) -> BenchApiError:
    return BenchApiError(
        f"a real bench host cannot do {what}: it lacks the capability {capability!r} "
        f"(only the emulator has it); {hint}"
    )


def _arg(args: dict[str, Any], name: str, kind: type, default: Any = ...) -> Any:
    value = args.get(name)
    if value is None:
        if default is ...:
            raise BenchApiError(f'missing argument "{name}"')
        return default
    if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise BenchApiError(f'"{name}" must be a finite number')
        return float(value)
    if kind is str and isinstance(value, str):
        return value
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    raise BenchApiError(f'"{name}" must be a {kind.__name__}, got {value!r}')


def _channel(value: object) -> int | str:
    if isinstance(value, int | str) and not isinstance(value, bool):
        return value
    raise BenchApiError('"channel" must be 0/1 or "K1"/"K2"')


class BenchHostOps:
    """The bench host's ops on one fault and instrument board."""

    def __init__(self, board: FaultBoard) -> None:
        self.board = board

    def handlers(self) -> dict[str, Handler]:
        served: dict[str, Handler] = {
            "hello": self.hello,
            "estop": self.estop,
            "fault": self.fault,
            "fault_clear": self.fault_clear,
            "load": self.load,
            "senses": self.senses,
            "supply": self.supply,
            "duty": self.duty,
            "instruments": self.instruments,
            "outputs": self.outputs,
            "power": self.power,
            "power_cycle": self.power_cycle,
            "release_all": self.release_all,
        }
        out = {name: self._guarded(fn) for name, fn in served.items()}
        for op, (capability, hint) in REFUSED_OPS.items():
            out[op] = self._refuse(op, capability, hint)
        return out

    @staticmethod
    def _guarded(fn: Handler) -> Handler:
        def run(args: dict[str, Any]) -> Any:
            try:
                return fn(args)
            except FaultBoardError as exc:
                raise BenchApiError(str(exc)) from None

        return run

    @staticmethod
    def _refuse(op: str, capability: str, hint: str) -> Handler:
        def run(args: dict[str, Any]) -> Any:
            raise refusal(f"op {op!r}", capability, hint)

        return run

    @property
    def capabilities(self) -> list[str]:
        """What this bench offers; no instruments without the sense chip and the monitor, no
        duty meter without its ADCs (and the monitor it divides by)."""
        board = self.board
        has_instruments = board.sense_address is not None and board.monitor_address is not None
        has_duty = board.duty_addresses is not None and board.monitor_address is not None
        lacking = {c for c, have in (("instruments", has_instruments), ("duty_meter", has_duty))
                   if not have}
        return [c for c in CAPABILITIES if c not in lacking]

    @property
    def served_ops(self) -> list[str]:
        return sorted(set(self.handlers()) - set(REFUSED_OPS))

    # -- read ------------------------------------------------------------------------------------
    def hello(self, args: dict[str, Any]) -> dict[str, Any]:
        board = self.board
        return {
            "protocol": PROTOCOL_VERSION,
            "kind": "bench-host",
            "clock": "real",
            "ops": self.served_ops,
            "refused_ops": sorted(REFUSED_OPS),
            "fault_kinds": list(FAULT_KINDS),
            "capabilities": self.capabilities,
            "load_steps": {s.name: {"ohms": s.ohms, "nominal_a": round(s.nominal_a(), 3)}
                           for s in LOAD_STEPS.values()},
            "senses": board.sense_address is not None,
            "monitor": board.monitor_address is not None,
            "duty_meter": board.duty_addresses is not None,
        }

    def senses(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.board.senses()

    def supply(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.board.supply()

    def duty(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.board.duty()

    def outputs(self, args: dict[str, Any]) -> dict[str, Any]:
        return self.board.state()

    def instruments(self, args: dict[str, Any]) -> dict[str, Any]:
        """Everything the bench sees of the DUT in one reply."""
        body: dict[str, Any] = {"outputs": self.board.state()}
        if self.board.sense_address is not None:
            body["senses"] = self.board.senses()
        if self.board.monitor_address is not None:
            body["supply"] = self.board.supply()
            if self.board.duty_addresses is not None:
                body["duty"] = self.board.duty()
        return body

    # -- act -------------------------------------------------------------------------------------
    def estop(self, args: dict[str, Any]) -> dict[str, Any]:
        action = _arg(args, "action", str)
        if action == "press":
            self.board.estop_press()
        elif action == "release":
            self.board.estop_release()
        else:
            raise BenchApiError('"action" must be "press" or "release"')
        return {"button_pressed": self.board.estop_pressed, "loop_open": self.board.estop_pressed}

    def fault(self, args: dict[str, Any]) -> dict[str, Any]:
        kind = _arg(args, "kind", str)
        board = self.board
        if kind == "relay":
            return board.relay(_channel(args.get("channel")), _arg(args, "mode", str))
        if kind == "nfault":
            driver = args.get("driver")
            if not isinstance(driver, int | str) or isinstance(driver, bool):
                raise BenchApiError('"driver" must be 0/1 or "front"/"rear"')
            return board.nfault(driver, _arg(args, "cycles", int, None),
                                _arg(args, "ms", float, None))
        if kind == "current":
            if "start_a" in args or "end_a" in args:
                raise BenchApiError(
                    "a bench has fixed load steps, not ramps: "
                    + ", ".join(f"{s.name} ~{s.nominal_a():.1f} A" for s in LOAD_STEPS.values())
                )
            if args.get("step") is not None:
                return board.load(_arg(args, "step", str))
            return board.current(_arg(args, "amps", float))
        if kind in REFUSED_FAULTS:
            capability, hint = REFUSED_FAULTS[kind]
            raise refusal(f"fault {kind!r}", capability, hint)
        raise BenchApiError(
            f"unknown fault kind {kind!r}; this bench makes {', '.join(FAULT_KINDS)}"
        )

    def fault_clear(self, args: dict[str, Any]) -> dict[str, Any]:
        kind = _arg(args, "kind", str)
        if kind in ("relay", "nfault", "current", "estop"):
            extra = {k: args[k] for k in ("channel", "driver") if args.get(k) is not None}
            return self.board.clear(kind, **extra)
        if kind in REFUSED_FAULTS:
            # nothing of that kind can have been injected here
            return {"kind": kind, "cleared": True}
        raise BenchApiError(f"unknown fault kind {kind!r}")

    def load(self, args: dict[str, Any]) -> dict[str, Any]:
        step = args.get("step")
        if step is not None and not isinstance(step, str):
            raise BenchApiError('"step" must be a load step name or "off"')
        result = self.board.load(step)
        if self.board.monitor_address is not None:
            result["measured"] = self.board.supply()
        return result

    def power(self, args: dict[str, Any]) -> dict[str, Any]:
        action = _arg(args, "action", str)
        if action == "off":
            self.board.power_off()
        elif action == "on":
            self.board.power_on()
        elif action == "cycle":
            return self.power_cycle(args)
        else:
            raise BenchApiError('"action" must be "off", "on" or "cycle"')
        return {"dut_powered": self.board.powered}

    def power_cycle(self, args: dict[str, Any]) -> dict[str, Any]:
        off_ms = _arg(args, "off_ms", float, 500.0)
        result = self.board.power_cycle(off_ms)
        # a bench cannot know the boot count; the board's telemetry uptime restarts instead
        return {**result, "boots": None, "dut_powered": self.board.powered}

    def release_all(self, args: dict[str, Any]) -> dict[str, Any]:
        """Every output released: no fault, E-stop loop closed, no load, DUT powered."""
        self.board.release_all()
        return self.board.state()


def make_handlers(board: FaultBoard) -> dict[str, Handler]:
    return BenchHostOps(board).handlers()
