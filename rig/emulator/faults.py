"""Typed faces of the bench control API: fault injection and the bench's own actions.

What suites, the console and the shell commands call instead of spelling op names; it knows
the bench API's operations (docs/bench-api.md), nothing of how the emulator implements them.
"""

from __future__ import annotations

from typing import Any

from rig.emulator.bench_api import BenchClient


class FaultInjector:
    """Every fault the emulated bench can inject, through one bench API connection."""

    def __init__(self, client: BenchClient) -> None:
        self.client = client

    def _fault(self, kind: str, **args: Any) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("fault", kind=kind, **args)
        return result

    def relay(self, channel: int | str, mode: str) -> dict[str, Any]:
        """K1 (0) or K2 (1) fails: ``stuck_open``, ``stuck_closed`` or ``welded``."""
        return self._fault("relay", channel=channel, mode=mode)

    def nfault(
        self, driver: int | str, cycles: int | None = None, ms: float | None = None
    ) -> dict[str, Any]:
        """DRV8833 nFAULT low for ``cycles`` control periods, or ``ms``, or (neither) for good."""
        return self._fault("nfault", driver=driver, cycles=cycles, ms=ms)

    def current(self, amps: float) -> dict[str, Any]:
        """Extra current through the INA219 shunt (a short, a stalled load)."""
        return self._fault("current", amps=amps)

    def current_ramp(self, start_a: float, end_a: float, ms: float) -> dict[str, Any]:
        return self._fault("current", start_a=start_a, end_a=end_a, ms=ms)

    def brownout(self, volts: float, ms: float | None = None) -> dict[str, Any]:
        """Battery sags to ``volts`` for ``ms`` (None: until cleared)."""
        return self._fault("brownout", volts=volts, ms=ms)

    def stall(self, ms: float) -> dict[str, Any]:
        """Hold the control loop for ``ms`` (the watchdog keeps counting)."""
        return self._fault("stall", ms=ms)

    def i2c_nack(self, address: int | str, transactions: int | None = None) -> dict[str, Any]:
        return self._fault("i2c_nack", address=address, transactions=transactions)

    def obstacle(self, distance_m: float | None) -> dict[str, Any]:
        return self._fault("obstacle", distance_m=distance_m)

    def uart(
        self, bit_error_rate: float = 0.0, drop_rate: float = 0.0, pause_ms: float = 0.0
    ) -> dict[str, Any]:
        return self._fault(
            "uart", bit_error_rate=bit_error_rate, drop_rate=drop_rate, pause_ms=pause_ms
        )

    def jam(self, motor: int) -> dict[str, Any]:
        return self._fault("jam", motor=motor)

    def clear(self, kind: str, **args: Any) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("fault_clear", kind=kind, **args)
        return result


class BenchActions:
    """The bench's buttons and probes: E-stop, service action, power, time, ground truth."""

    def __init__(self, client: BenchClient) -> None:
        self.client = client
        self.faults = FaultInjector(client)

    def hello(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("hello")
        return result

    def ground_truth(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("status")
        return result

    def estop_press(self) -> None:
        self.client.call("estop", action="press")

    def estop_release(self) -> None:
        self.client.call("estop", action="release")

    def service_relay(self) -> str:
        return str(self.client.call("service_relay")["result"])

    def power_cycle(self) -> int:
        return int(self.client.call("power_cycle")["boots"])

    def advance_ms(self, ms: float) -> int:
        return int(self.client.call("advance", ms=ms)["now_us"])

    def wait_state(self, state: str, timeout_ms: float = 5000.0) -> bool:
        return bool(self.client.call("wait_state", state=state, timeout_ms=timeout_ms)["reached"])

    def events(self, since: int = 0) -> list[dict[str, Any]]:
        events: list[dict[str, Any]] = self.client.call("events", since=since)["events"]
        return events

    def counters(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("counters")
        return result
