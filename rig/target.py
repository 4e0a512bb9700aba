"""Targets: the thing under test, whether an emulator the rig spawns, one already running, or a
real board on a serial port and a network address beside a bench host.

The labgrid shape: a target is a set of resources (:class:`ReadyInfo`: UART, ROM port,
network host and ports, bench host), drivers for them (the bench client, the instruments,
the fault injector, DTLS and telemetry links) and a strategy (:meth:`Target.strategy`) that
brings the board to a known state: provisioned, booted, SAFETY_NORMAL, no faults. What a
target can do is explicit in :attr:`Target.capabilities` (docs/bench-host.md); asking for
what it lacks raises :class:`MissingCapability` naming it. Suites and the console use only
this API. :func:`resolve_auto` picks the target when none is named.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from rig.emulator.bench_api import BenchApiError, BenchClient, Dispatcher, encode_request
from rig.emulator.faults import BenchActions, FaultInjector
from rig.errors import UserError
from rig.links.control_codec import Telemetry as TelemetryMessage
from rig.links.dtls_client import Credentials, DtlsControlClient, DtlsTimeout, load_credentials
from rig.links.telemetry import TelemetryListener

READY_KEYS = ("mac", "uart", "rom", "dtls_port", "command_port", "telemetry_port", "control")

# -- capabilities ------------------------------------------------------------------------------
STEPPED_CLOCK = "stepped_clock"  # time moves only when the rig says so
GROUND_TRUTH = "ground_truth"  # the simulation's own state (motor drive, relay armature, pose)
FIRMWARE_INTERNALS = "firmware_internals"  # safety events, counters, service action, wait_state
SIMULATED_RADIO = "simulated_radio"  # access points the rig makes up
INSTRUMENTS = "instruments"  # senses and supply current, seen from outside the DUT
DUTY_METER = "duty_meter"  # each motor's signed duty measured at its terminals (ADS1115s)
FAULTS = "faults"  # physical fault injection (see Target.fault_kinds for which)
ESTOP_ACTUATOR = "estop_actuator"  # the rig can press and release the E-stop
POWER_CONTROL = "power_control"  # the rig can cut and restore the DUT's supply
TEST_HOOKS = "test_hooks"  # firmware built with CONFIG_ROBOT_TEST_HOOKS=y (DTLS TEST_HOOK)
PROVISIONING = "provisioning"  # a ROM loader port for esptool / provision-keys
UROS = "uros"  # the micro-ROS UART
DTLS = "dtls"  # the board's DTLS control channel
TELEMETRY = "telemetry"  # the board's UDP telemetry
# the bench holds a CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y build and the production build
# (app images, rig image build) and a ROM port to flash them through
PLAINTEXT_IMAGE = "image:plaintext"
EMULATOR_FAULT_KINDS = frozenset({"relay", "nfault", "current", "brownout", "stall", "i2c_nack",
                                  "obstacle", "uart", "jam"})


class TargetError(UserError):
    """A target could not be started, attached or reached."""


class MissingCapability(TargetError):
    """The target cannot do what was asked; ``capability`` names what it lacks."""

    def __init__(self, target_kind: str, capability: str, what: str, hint: str = "") -> None:
        self.capability = capability
        super().__init__(
            f"the {target_kind} target cannot {what}: it lacks the capability {capability!r}"
            + (f"; {hint}" if hint else "")
        )


@dataclass(frozen=True)
class ReadyInfo:
    """The emulator's ready line (**contract**, docs/emulator.md), or a real board's equivalent."""

    mac: str
    uart: str
    rom: str | None
    dtls_port: int
    command_port: int
    telemetry_port: int
    control: str | None
    host: str = "127.0.0.1"
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def parse(cls, line: str) -> ReadyInfo:
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise TargetError(f"emulator ready line is not JSON ({exc}): {line[:200]!r}") from None
        if not isinstance(data, dict):
            raise TargetError(f"emulator ready line is not a JSON object: {line[:200]!r}")
        missing = [k for k in READY_KEYS if k not in data]
        if missing:
            raise TargetError(f"emulator ready line lacks {', '.join(missing)}: {line[:200]!r}")
        extra = {k: v for k, v in data.items() if k not in READY_KEYS and k != "host"}
        return cls(
            mac=str(data["mac"]),
            uart=str(data["uart"]),
            rom=None if data["rom"] is None else str(data["rom"]),
            dtls_port=int(data["dtls_port"]),
            command_port=int(data["command_port"]),
            telemetry_port=int(data["telemetry_port"]),
            control=None if data["control"] is None else str(data["control"]),
            host=str(data.get("host", "127.0.0.1")),
            extra=extra,
        )

    def to_json(self) -> str:
        body: dict[str, Any] = {k: getattr(self, k) for k in READY_KEYS}
        body["host"] = self.host
        body.update(self.extra)
        return json.dumps(body)


class Target:
    """Common face of every target kind."""

    kind = "target"

    def __init__(self, info: ReadyInfo) -> None:
        self.info = info
        self._bench: BenchClient | None = None
        self._listener: TelemetryListener | None = None

    @property
    def is_emulator(self) -> bool:
        return self.info.control is not None

    # -- capabilities --------------------------------------------------------------------------
    @property
    def capabilities(self) -> frozenset[str]:
        """What this target can do (the module's capability names)."""
        caps = {DTLS, TELEMETRY}
        if self.info.uart:
            caps.add(UROS)
        if self.info.rom:
            caps.add(PROVISIONING)
        if self.is_emulator:
            caps |= {GROUND_TRUTH, FIRMWARE_INTERNALS, SIMULATED_RADIO, INSTRUMENTS, DUTY_METER,
                     FAULTS, ESTOP_ACTUATOR, POWER_CONTROL}
            if self.stepped:
                caps.add(STEPPED_CLOCK)
        return frozenset(caps)

    @property
    def fault_kinds(self) -> frozenset[str]:
        """Which ``faults`` kinds this target can inject."""
        return EMULATOR_FAULT_KINDS if self.is_emulator else frozenset()

    def require(self, capability: str, what: str = "do this") -> None:
        if capability not in self.capabilities:
            raise MissingCapability(self.kind, capability, what)

    def describe(self) -> dict[str, Any]:
        """Kind, resources and capabilities (for reports and the console)."""
        resources = {"uart": self.info.uart, "rom": self.info.rom, "host": self.info.host,
                     "dtls_port": self.info.dtls_port, "telemetry_port": self.info.telemetry_port,
                     "control": self.info.control}
        for key in ("bench", "faults", "plain_image", "prod_image"):
            if key in self.info.extra:
                resources[key] = self.info.extra[key]
        return {"kind": self.kind, "board_mode": not self.is_emulator,
                "capabilities": sorted(self.capabilities),
                "fault_kinds": sorted(self.fault_kinds), "resources": resources}

    def instruments(self) -> Instruments:
        """The bench's view of the DUT from outside (senses, supply current)."""
        self.require(INSTRUMENTS, "read instruments")
        return EmulatorInstruments(self.actions)

    def strategy(self) -> Strategy:
        """What brings this target to a known state (provisioned, booted, NORMAL, no faults)."""
        return EmulatorStrategy(self)

    def bench(self) -> BenchClient:
        """The bench control API (emulators only; a real bench uses the fault board)."""
        if self.info.control is None:
            raise TargetError(f"{self.kind} target has no bench control API")
        if self._bench is None:
            self._bench = BenchClient(self.info.control)
        return self._bench

    @property
    def stepped(self) -> bool:
        """True when time on this target moves only through :meth:`wait` (a stepped emulator)."""
        return self.is_emulator and self.info.extra.get("clock") == "stepped"

    @property
    def actions(self) -> BenchActions:
        """E-stop, power cycle, service action, ground truth (emulators only)."""
        return BenchActions(self.bench())

    @property
    def faults(self) -> FaultInjector:
        """Fault injection through the bench API (emulators only)."""
        return FaultInjector(self.bench())

    def ground_truth(self) -> dict[str, Any]:
        """The emulator's ground truth (docs/bench-api.md, ``status``)."""
        self.require(GROUND_TRUTH, "report the simulation's ground truth")
        return self.actions.ground_truth()

    def wait(self, ms: float) -> None:
        """Let ``ms`` of board time pass: advance a stepped clock, or sleep on real time."""
        if ms < 0:
            raise ValueError(f"cannot wait a negative time ({ms} ms)")
        if self.stepped:
            self.actions.advance_ms(ms)
        else:
            time.sleep(ms / 1000)

    def dtls_client(
        self,
        credentials: Credentials | str | Path,
        identity: str | None = None,
        role: str | None = None,
        timeout_s: float = 5.0,
    ) -> DtlsControlClient:
        """A (not yet connected) DTLS control client to this target for a credentials file."""
        creds = (
            credentials if isinstance(credentials, Credentials) else load_credentials(credentials)
        )
        return DtlsControlClient.from_credentials(
            creds, identity=identity, role=role, host=self.info.host,
            port=self.info.dtls_port, timeout_s=timeout_s,
        )

    def telemetry_listener(self) -> TelemetryListener:
        """The one listener on the UDP port this target sends telemetry to (a second socket
        on the same port would get none, or half, of the datagrams): shared by the suites,
        the plugin's fixture and this target's own state waits, opened again if closed."""
        if self._listener is None or self._listener.closed:
            self._listener = TelemetryListener("127.0.0.1" if self.is_emulator else "0.0.0.0",
                                               self.info.telemetry_port)
        return self._listener

    def close(self) -> None:
        if self._bench is not None:
            self._bench.close()
            self._bench = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> Target:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AttachedEmulator(Target):
    """An emulator someone else started; we only know its ready line."""

    kind = "emu-attach"

    @classmethod
    def from_file(cls, path: str | Path) -> AttachedEmulator:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise TargetError(f"cannot read the ready line from {path}: {exc.strerror}") from None
        lines = [line for line in text.splitlines() if line.strip().startswith("{")]
        if not lines:
            raise TargetError(f"{path} holds no emulator ready line (a JSON object)")
        return cls(ReadyInfo.parse(lines[-1]))


class SpawnedEmulator(Target):
    """An emulator process this rig starts and stops (``rig emulate``)."""

    kind = "emu"

    def __init__(self, info: ReadyInfo, process: subprocess.Popen[str], state_dir: Path,
                 temp: tempfile.TemporaryDirectory[str] | None) -> None:
        super().__init__(info)
        self.process = process
        self.state_dir = state_dir
        self._temp = temp

    @classmethod
    def start(
        cls,
        state_dir: str | Path | None = None,
        clock: str = "stepped",
        mac: str | None = None,
        extra_args: list[str] | None = None,
        timeout_s: float = 30.0,
        stderr: IO[str] | int | None = None,
    ) -> SpawnedEmulator:
        temp = None
        if state_dir is None:
            temp = tempfile.TemporaryDirectory(prefix="rig-emu-")
            state_dir = temp.name
        args = [sys.executable, "-m", "rig", "emulate", "--state-dir", str(state_dir),
                "--port-base", "0", "--clock", clock]
        if mac is not None:
            args += ["--mac", mac]
        args += extra_args or []
        proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=stderr, stdin=subprocess.DEVNULL, text=True,
        )
        assert proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        line = ""
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.strip().startswith("{") or not line:
                break
        if not line.strip().startswith("{"):
            proc.kill()
            proc.wait()
            raise TargetError(
                f"emulator did not print its ready line within {timeout_s:.0f} s "
                f"(exit status {proc.returncode}); run `rig emulate` by hand to see why"
            )
        return cls(ReadyInfo.parse(line), proc, Path(state_dir), temp)

    def close(self) -> None:
        super().close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()
        if self._temp is not None:
            with contextlib.suppress(OSError):
                self._temp.cleanup()


# -- the board string ----------------------------------------------------------------------------
# ``board:KEY=VALUE,...``: what --target takes for a real board (and `rig emulate --as-board`
# prints as its ready line's "board_target"). Values hold no commas.
BOARD_KEYS = {
    "uart": "micro-ROS UART (a serial device, or a pty)",
    "rom": "ROM loader port for esptool (serial device or socket://HOST:PORT)",
    "host": "the board's IP address (DTLS, plaintext commands)",
    "dtls_port": "DTLS control port (default 5684)",
    "command_port": "plaintext command port (default 8888)",
    "telemetry_port": "UDP port the board sends telemetry to (default 9999)",
    "bench": "the bench host's bench API, HOST:PORT (rig bench-host)",
    "faults": "a fault and instrument board on this machine's I2C bus, i2c-N",
    "mac": "the board's eFuse MAC",
    "hooks": "1: the firmware was built with CONFIG_ROBOT_TEST_HOOKS=y",
    "plain_image": "app image built with CONFIG_ROBOT_ALLOW_PLAINTEXT_CTRL=y (a file here)",
    "prod_image": "the production app image flashed back after the plaintext tests",
}
BOARD_KEY_ORDER = ("uart", "rom", "host", "dtls_port", "command_port", "telemetry_port", "bench",
                   "faults", "mac", "hooks", "plain_image", "prod_image")
IMAGE_KEYS = {"plaintext": "plain_image", "production": "prod_image"}  # rig-bench.toml [images]


def parse_board_spec(spec: str) -> ReadyInfo:
    """``uart=/dev/ttyUSB0,host=IP[,rom=PORT][,bench=HOST:PORT]...`` -> a real board's
    ReadyInfo (keys: :data:`BOARD_KEYS`)."""
    fields: dict[str, str] = {}
    for part in spec.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key or not value:
            raise TargetError(f"board target part {part!r} is not KEY=VALUE")
        fields[key.strip()] = value.strip()
    for required in ("uart", "host"):
        if required not in fields:
            raise TargetError(f"board target needs {required}=...: got {spec!r}")
    unknown = set(fields) - set(BOARD_KEYS)
    if unknown:
        raise TargetError(
            f"board target has unknown keys {sorted(unknown)}; known: {sorted(BOARD_KEYS)}"
        )
    bench = fields.get("bench")
    if bench is not None:
        bhost, _, bport = bench.rpartition(":")
        if not bhost or not bport.isdigit():
            raise TargetError(f"board target bench={bench!r} is not HOST:PORT")
    if fields.get("hooks", "0") not in ("0", "1"):
        raise TargetError(f"board target hooks={fields['hooks']!r}: give 0 or 1")
    extra: dict[str, Any] = {k: fields[k] for k in ("faults", "bench", *IMAGE_KEYS.values())
                             if k in fields}
    if fields.get("hooks") == "1":
        extra["hooks"] = True
    try:
        return ReadyInfo(
            mac=fields.get("mac", ""),
            uart=fields["uart"],
            rom=fields.get("rom"),
            dtls_port=int(fields.get("dtls_port", "5684")),
            command_port=int(fields.get("command_port", "8888")),
            telemetry_port=int(fields.get("telemetry_port", "9999")),
            control=None,
            host=fields["host"],
            extra=extra,
        )
    except ValueError as exc:
        raise TargetError(f"board target port is not a number: {exc}") from None


def format_board_spec(fields: Mapping[str, object]) -> str:
    """The ``board:...`` string for ``--target`` from resource values (None: left out)."""
    unknown = set(fields) - set(BOARD_KEYS)
    if unknown:
        raise TargetError(f"unknown board keys {sorted(unknown)}")
    parts = []
    for key in BOARD_KEY_ORDER:
        value = fields.get(key)
        if value is None or value is False or value == "":
            continue
        text = "1" if value is True else str(value)
        if "," in text or "=" in text:
            raise TargetError(f"board key {key}={text!r} cannot hold ',' or '='")
        parts.append(f"{key}={text}")
    spec = "board:" + ",".join(parts)
    parse_board_spec(spec.removeprefix("board:"))  # what we print must parse
    return spec


# -- drivers -------------------------------------------------------------------------------------
class BenchCaller(Protocol):
    """A bench API connection: :class:`BenchClient`, or a bench host in this process."""

    def call(self, op: str, **args: Any) -> Any: ...

    def close(self) -> None: ...


class LocalBenchHost:
    """The bench host's ops run in this process on a local fault board (``faults=i2c-N``):
    the same requests and replies as over TCP, through the same dispatcher."""

    def __init__(self, bus: str) -> None:
        from rig.bench_host.ops import BenchHostOps
        from rig.faultboard import FaultBoard

        self.board = FaultBoard.open(bus)
        self._dispatcher = Dispatcher(BenchHostOps(self.board).handlers())
        self._next = 1

    def call(self, op: str, **args: Any) -> Any:
        self._next += 1
        reply = json.loads(self._dispatcher.handle_line(encode_request(self._next, op, args)))
        if not reply.get("ok"):
            raise BenchApiError(str(reply.get("error")))
        return reply.get("result")

    def close(self) -> None:
        self.board.close()


class Instruments(Protocol):
    """The bench's view of the DUT from outside: the same face on an emulator and a board."""

    def senses(self) -> dict[str, Any]: ...

    def supply(self) -> dict[str, Any]: ...

    def duty(self) -> dict[str, Any]:
        """``{"duty": {motor: signed duty}, "supply_v", "resolution", ...}``."""
        ...


class BenchHostInstruments:
    """Senses, the current monitor and the duty meter of a bench host (docs/bench-host.md)."""

    def __init__(self, client: BenchCaller) -> None:
        self.client = client

    def senses(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("senses")
        return result

    def supply(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("supply")
        return result

    def duty(self) -> dict[str, Any]:
        result: dict[str, Any] = self.client.call("duty")
        return result


# the bench's direction senses see a motor as driven above this duty (rig/sim/bench_board.py)
DIRECTION_SENSE_MIN_DUTY = 0.05


class EmulatorInstruments:
    """What a bench's instruments would read, derived from the emulator's ground truth."""

    def __init__(self, actions: BenchActions) -> None:
        self.actions = actions

    def senses(self) -> dict[str, Any]:
        gt = self.actions.ground_truth()

        def direction(drive: float) -> str:
            if drive > DIRECTION_SENSE_MIN_DUTY:
                return "forward"
            return "reverse" if drive < -DIRECTION_SENSE_MIN_DUTY else "stopped"

        return {
            "motor_supply": bool(gt["motor_power"]),
            "k1_output": bool(gt["relay"][0]["main_closed"]),
            "estop_loop_closed": not gt["button_pressed"],
            "dut_supply": True,
            "motors": {m["name"]: direction(float(m["drive"])) for m in gt["motors"]},
        }

    def supply(self) -> dict[str, Any]:
        gt = self.actions.ground_truth()
        return {"current_a": gt["ina219_true_current_a"], "bus_v": gt["battery_v"],
                "overflow": False}

    def duty(self) -> dict[str, Any]:
        """What the bench's duty meter would read: each duty to one ADS1115 LSB at the
        terminals over the nominal bench supply (rig/faultboard.py's arithmetic), so the same
        drive always reads the same; ``resolution`` as the bench reports it."""
        from rig import faultboard as fb

        gt = self.actions.ground_truth()
        supply_v = round(float(gt["battery_v"]) / 4e-3) * 4e-3
        step = fb.ADS_PGA_FS_V / 32768 / fb.DUTY_DIVIDER_RATIO / fb.NOMINAL_SUPPLY_V
        powered = bool(gt["motor_power"])
        duties = {str(m["name"]): round(round(float(m["drive"]) / step) * step, 5)
                  if powered else 0.0 for m in gt["motors"]}
        return {"duty": duties, "supply_v": round(supply_v, 3),
                "resolution": round(fb.FaultBoard.duty_resolution(supply_v), 6)}


class BoardActions:
    """The bench's actions on a real board: E-stop loop, DUT supply; waiting on telemetry."""

    def __init__(self, target: BoardTarget) -> None:
        self.target = target

    def _bench(self, capability: str, what: str) -> BenchCaller:
        self.target.require(capability, what)
        caller: BenchCaller = self.target.bench()
        return caller

    def hello(self) -> dict[str, Any]:
        result: dict[str, Any] = self.target.bench().call("hello")
        return result

    def ground_truth(self) -> dict[str, Any]:
        raise MissingCapability("board", GROUND_TRUTH, "report the simulation's ground truth",
                                "use target.instruments() and the board's telemetry")

    def estop_press(self) -> None:
        self._bench(ESTOP_ACTUATOR, "press the E-stop").call("estop", action="press")

    def estop_release(self) -> None:
        self._bench(ESTOP_ACTUATOR, "release the E-stop").call("estop", action="release")

    def power_cycle(self, off_ms: float = 500.0) -> None:
        self._bench(POWER_CONTROL, "power-cycle the board").call("power_cycle", off_ms=off_ms)

    def service_relay(self) -> str:
        raise MissingCapability("board", FIRMWARE_INTERNALS, "run the relay service action",
                                "a technician clears the relay latch on the robot")

    def advance_ms(self, ms: float) -> int:
        raise MissingCapability("board", STEPPED_CLOCK, "advance a stepped clock",
                                "a board runs on the wall clock")

    def wait_state(self, state: str, timeout_ms: float = 5000.0) -> bool:
        """Wait until the board's telemetry reports ``state`` (its own channel)."""
        return self.target.wait_telemetry_state(state, timeout_ms / 1000) is not None


class BoardFaults:
    """Fault injection on a real bench: the physical ones through the bench host, a stalled
    control loop through the firmware's test hook over DTLS."""

    def __init__(self, target: BoardTarget) -> None:
        self.target = target

    def _fault(self, kind: str, **args: Any) -> dict[str, Any]:
        if kind not in self.target.fault_kinds:
            raise MissingCapability("board", f"fault:{kind}", f"inject a {kind} fault",
                                    "only the emulator makes it")
        result: dict[str, Any] = self.target.bench().call("fault", kind=kind, **args)
        return result

    def relay(self, channel: int | str, mode: str) -> dict[str, Any]:
        return self._fault("relay", channel=channel, mode=mode)

    def nfault(self, driver: int | str, cycles: int | None = None,
               ms: float | None = None) -> dict[str, Any]:
        """nFAULT low for ``ms`` of wall-clock time (``cycles`` is refused on a bench: see
        docs/bench-wiring.md for the unambiguous pulse lengths), or until cleared."""
        return self._fault("nfault", driver=driver, cycles=cycles, ms=ms)

    def current(self, amps: float) -> dict[str, Any]:
        return self._fault("current", amps=amps)

    # the emulator's other kinds, refused unless the bench says it can make them
    def current_ramp(self, start_a: float, end_a: float, ms: float) -> dict[str, Any]:
        return self._fault("current_ramp", start_a=start_a, end_a=end_a, ms=ms)

    def brownout(self, volts: float, ms: float | None = None) -> dict[str, Any]:
        return self._fault("brownout", volts=volts, ms=ms)

    def i2c_nack(self, address: int | str, transactions: int | None = None) -> dict[str, Any]:
        return self._fault("i2c_nack", address=address, transactions=transactions)

    def obstacle(self, distance_m: float | None) -> dict[str, Any]:
        return self._fault("obstacle", distance_m=distance_m)

    def uart(self, bit_error_rate: float = 0.0, drop_rate: float = 0.0,
             pause_ms: float = 0.0) -> dict[str, Any]:
        return self._fault("uart", bit_error_rate=bit_error_rate, drop_rate=drop_rate,
                           pause_ms=pause_ms)

    def jam(self, motor: int) -> dict[str, Any]:
        return self._fault("jam", motor=motor)

    def load(self, step: str | None) -> dict[str, Any]:
        self.target.require(FAULTS, "switch a load step")
        result: dict[str, Any] = self.target.bench().call("load", step=step)
        return result

    def stall(self, ms: float) -> dict[str, Any]:
        """The firmware stalls its own control loop (CONFIG_ROBOT_TEST_HOOKS=y builds)."""
        self.target.require(TEST_HOOKS, "stall the control loop")
        reply = self.target.test_hook_stall(ms)
        return {"kind": "stall", "ms": ms, "result": reply}

    def clear(self, kind: str, **args: Any) -> dict[str, Any]:
        if self.target.bench_configured:
            result: dict[str, Any] = self.target.bench().call("fault_clear", kind=kind, **args)
            return result
        return {"kind": kind, "cleared": True}


class Strategy(Protocol):
    def to_normal(self, credentials: Credentials | None = None) -> dict[str, Any]: ...


# the speed limit every start is brought back to (docs/safety.md's default)
DEFAULT_SPEED_LIMIT_MPS = 1.0


def restore_speed_limit(target: Target, credentials: Credentials) -> None:
    """Set the default speed limit as an operator over DTLS (it persists in NVS)."""
    with target.dtls_client(credentials, role="operator") as client:
        client.connect()
        client.set_speed_limit(DEFAULT_SPEED_LIMIT_MPS)
        client.release()


class EmulatorStrategy:
    """An emulator to a known state through its bench API: no faults, button up, no relay
    history, a fresh boot in SAFETY_NORMAL at the default speed limit (set with the
    credentials, when given, if an earlier test changed it)."""

    def __init__(self, target: Target) -> None:
        self.target = target

    def to_normal(self, credentials: Credentials | None = None) -> dict[str, Any]:
        target = self.target
        for kind in sorted(EMULATOR_FAULT_KINDS - {"stall"}):
            target.faults.clear(kind)
        actions = target.actions
        gt = actions.ground_truth()
        if gt["button_pressed"]:
            actions.estop_release()
            target.wait(100)  # past the debounce, so the next boot sees the button up
        safety = gt.get("safety") or {}
        if safety.get("relay_fault_count") or safety.get("relay_fault_latched"):
            actions.service_relay()
        actions.power_cycle()
        target.wait(300)
        safety = actions.ground_truth().get("safety") or {}
        if safety.get("speed_limit_mps") != DEFAULT_SPEED_LIMIT_MPS and credentials is not None:
            restore_speed_limit(target, credentials)
            actions.power_cycle()
            target.wait(300)
            safety = actions.ground_truth().get("safety") or {}
        state = safety.get("state")
        if state != "SAFETY_NORMAL":
            raise TargetError(f"could not bring the emulator to SAFETY_NORMAL (it is {state})")
        return {"state": state, "power_cycled": True, "provisioned": gt["provisioned"]}


# How long a board may take from power-on to its first telemetry in SAFETY_NORMAL (boot, relay
# self-test, Wi-Fi join).
BOOT_TIMEOUT_S = 20.0
# How long a NORMAL board may keep driving on a previous command: its 500 ms command timeout,
# with room for a busy bench host
MOTORS_STOP_TIMEOUT_S = 10.0


class BoardStrategy:
    """A real board to a known state through the bench host and the board's own channels:
    every fault output released, then (if it is not already NORMAL) a power cycle, then the
    board's telemetry must say SAFETY_NORMAL, and with credentials a DTLS handshake must work
    (it is provisioned with them) and the speed limit its telemetry reports is put back to the
    default if a test changed it."""

    def __init__(self, target: BoardTarget, boot_timeout_s: float = BOOT_TIMEOUT_S) -> None:
        self.target = target
        self.boot_timeout_s = boot_timeout_s

    def to_normal(self, credentials: Credentials | None = None) -> dict[str, Any]:
        target = self.target
        if target.bench_configured:
            target.bench().call("release_all")
        message = target.telemetry_message(timeout_s=2.0)
        state = None if message is None else message.state.name
        # an earlier test's operator may still hold authority (it lasts 30 s idle, and over a
        # reconnect): a known start has nobody holding it, as after a fresh boot
        holder = "" if message is None else message.authority_holder
        cycled = False
        if (state != "SAFETY_NORMAL" or holder) and POWER_CONTROL in target.capabilities:
            target.actions.power_cycle()
            cycled = True
            reached = target.wait_telemetry_state("SAFETY_NORMAL", self.boot_timeout_s)
            state = reached or target.telemetry_state(timeout_s=1.0)
        if state != "SAFETY_NORMAL":
            how = "after a power cycle" if cycled else "and this bench cannot power-cycle it"
            raise TargetError(
                f"the board is not in SAFETY_NORMAL {how} (its telemetry says {state or 'nothing'}"
                f" on UDP {target.info.telemetry_port})"
            )
        if INSTRUMENTS in target.capabilities:
            self._wait_motors_stopped()
        provisioned = None
        if credentials is not None:
            # a board that has just booted (or a busy host) may take a while to answer its
            # first handshake: retry within the boot allowance before calling it unprovisioned
            deadline = time.monotonic() + self.boot_timeout_s
            while True:
                try:
                    with target.dtls_client(credentials, role="operator") as client:
                        client.connect()
                    break
                except DtlsTimeout:
                    if time.monotonic() > deadline:
                        raise
            provisioned = True
            limit = target.telemetry_speed_limit()
            if limit is not None and abs(limit - DEFAULT_SPEED_LIMIT_MPS) > 0.0005:
                restore_speed_limit(target, credentials)
        return {"state": state, "power_cycled": cycled, "provisioned": provisioned}


    def _wait_motors_stopped(self) -> None:
        """A board still NORMAL may be driving on an earlier test's last command until its
        500 ms command timeout: wait (on the motor terminal senses) until every motor stops."""
        senses = self.target.instruments()
        deadline = time.monotonic() + MOTORS_STOP_TIMEOUT_S
        while any(d != "stopped" for d in senses.senses()["motors"].values()):
            if time.monotonic() > deadline:
                raise TargetError(f"the board's motors still run {MOTORS_STOP_TIMEOUT_S:g} s "
                                  "after the last test (its command timeout is 500 ms)")
            time.sleep(0.05)


class BoardTarget(Target):
    """A real board: its own channels (UART, ROM port, DTLS, telemetry) plus a bench host
    (``bench=HOST:PORT``, or a local fault board ``faults=i2c-N``) for faults, instruments
    and power."""

    kind = "board"

    def __init__(self, info: ReadyInfo, credentials: Credentials | None = None) -> None:
        super().__init__(info)
        self.credentials = credentials
        self._caller: BenchCaller | None = None
        self._hello: dict[str, Any] | None = None

    @property
    def bench_configured(self) -> bool:
        return bool(self.info.extra.get("bench") or self.info.extra.get("faults"))

    def bench(self) -> Any:
        """The bench host's API (``call(op, **args)``), connected once."""
        if self._caller is None:
            address = self.info.extra.get("bench")
            local = self.info.extra.get("faults")
            if address:
                try:
                    self._caller = BenchClient(str(address), timeout_s=30.0)
                except OSError as exc:
                    raise TargetError(
                        f"cannot reach the bench host at {address}: {exc.strerror or exc}; is "
                        "`rig bench-host` running there?"
                    ) from None
            elif local:
                self._caller = LocalBenchHost(str(local))
            else:
                raise MissingCapability(
                    "board", FAULTS, "reach a bench", "add bench=HOST:PORT (rig bench-host) or "
                    "faults=i2c-N to the board target"
                )
        return self._caller

    def _bench_hello(self) -> dict[str, Any]:
        if self._hello is None:
            self._hello = self.bench().call("hello") if self.bench_configured else {}
        assert self._hello is not None
        return self._hello

    @property
    def capabilities(self) -> frozenset[str]:
        caps = set(super().capabilities)
        caps |= set(self._bench_hello().get("capabilities", ()))
        if self.info.extra.get("hooks"):
            caps.add(TEST_HOOKS)
        if self.images is not None:
            caps.add(PLAINTEXT_IMAGE)
        return frozenset(caps)

    @property
    def images(self) -> tuple[Path, Path] | None:
        """(the plaintext build, the production build) when the bench holds both and the
        board has a ROM port to flash them through; else None."""
        plain, prod = (self.info.extra.get(k) for k in ("plain_image", "prod_image"))
        if not (plain and prod and self.info.rom):
            return None
        return Path(str(plain)), Path(str(prod))

    @property
    def fault_kinds(self) -> frozenset[str]:
        kinds = set(self._bench_hello().get("fault_kinds", ()))
        if self.info.extra.get("hooks"):
            kinds.add("stall")
        return frozenset(kinds)

    @property
    def stepped(self) -> bool:
        return False

    @property
    def actions(self) -> BoardActions:  # type: ignore[override]
        return BoardActions(self)

    @property
    def faults(self) -> BoardFaults:  # type: ignore[override]
        return BoardFaults(self)

    def instruments(self) -> Instruments:
        self.require(INSTRUMENTS, "read instruments")
        return BenchHostInstruments(self.bench())

    def strategy(self) -> Strategy:
        return BoardStrategy(self)

    def ground_truth(self) -> dict[str, Any]:
        return self.actions.ground_truth()

    def wait(self, ms: float) -> None:
        if ms < 0:
            raise ValueError(f"cannot wait a negative time ({ms} ms)")
        time.sleep(ms / 1000)

    # -- the board's own channels --------------------------------------------------------------
    def telemetry_state(self, timeout_s: float = 2.0) -> str | None:
        """The safety state in the board's next UDP telemetry datagram (None: none came)."""
        listener = self.telemetry_listener()
        listener.drain()
        message = listener.receive(timeout_s)
        return None if message is None else message.state.name

    def telemetry_message(self, timeout_s: float = 2.0) -> TelemetryMessage | None:
        """The board's next UDP telemetry datagram (None: none came)."""
        listener = self.telemetry_listener()
        listener.drain()
        return listener.receive(timeout_s)

    def telemetry_speed_limit(self, timeout_s: float = 2.0) -> float | None:
        """The speed limit (m/s) the board's next telemetry datagram reports."""
        listener = self.telemetry_listener()
        listener.drain()
        message = listener.receive(timeout_s)
        return None if message is None else float(message.speed_limit_mps)

    def wait_telemetry_state(self, state: str, timeout_s: float) -> str | None:
        """Listen to telemetry until it reports ``state``; None if it did not in time."""
        deadline = time.monotonic() + timeout_s
        listener = self.telemetry_listener()
        listener.drain()
        while (left := deadline - time.monotonic()) > 0:
            message = listener.receive(min(left, 1.0))
            if message is not None and message.state.name == state:
                return state
        return None

    def test_hook_stall(self, ms: float) -> str:
        """Ask the firmware (over DTLS, holding authority) to stall its control loop."""
        from rig.links import control_codec as cp

        if self.credentials is None:
            raise TargetError("a test hook goes over DTLS: give the target its credentials")
        with self.dtls_client(self.credentials, role="operator") as client:
            client.connect()
            reply = client.request(cp.TestHook(client.next_seq(),
                                               cp.TestHookKind.STALL_CONTROL_LOOP, round(ms)))
            client.release()
        if reply.result is not cp.ResultCode.ACCEPTED:
            raise TargetError(f"the firmware refused the stall test hook: {reply.result.name}"
                              + (" (built without CONFIG_ROBOT_TEST_HOOKS)"
                                 if reply.result is cp.ResultCode.NOT_ENABLED else ""))
        return reply.result.name

    def close(self) -> None:
        if self._caller is not None:
            self._caller.close()
            self._caller = None
        super().close()


# -- auto: a board if one is configured or attached, else the emulator ---------------------------
BENCH_FILE = "rig-bench.toml"
BENCH_ENV = "RIG_BENCH"
# USB ids of an ESP32-S3's own USB-Serial/JTAG, and of the USB-UART bridges dev boards carry;
# either way a port counts only once the ROM loader says it is an ESP32-S3.
ESPRESSIF_USB_JTAG = (0x303A, 0x1001)
USB_BRIDGES = {
    (0x10C4, 0xEA60): "Silicon Labs CP210x",
    (0x1A86, 0x7523): "WCH CH340",
    (0x1A86, 0x55D4): "WCH CH9102",
}
# where a board found on USB is reached over the network when no bench file says: its own
# access point's address (the captive portal's), until it is told to join a network
DEFAULT_BOARD_HOST = "192.168.4.1"


@dataclass(frozen=True)
class AutoChoice:
    """What ``--target auto`` resolved to, and the one line saying why."""

    spec: str
    reason: str
    source: str  # "file", "usb" or "emulator"


class PortLike(Protocol):
    device: str
    vid: int | None
    pid: int | None


def board_spec_from_file(path: Path) -> str:
    """A bench configuration file (docs/bench-host.md) -> the ``board:...`` string."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise TargetError(f"cannot read the bench file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise TargetError(f"bench file {path} is not TOML: {exc}") from None
    board = data.get("board")
    if not isinstance(board, dict):
        raise TargetError(f"bench file {path} has no [board] table")
    bench = data.get("bench", {})
    if not isinstance(bench, dict):
        raise TargetError(f"bench file {path}: [bench] must be a table")
    images = data.get("images", {})
    if not isinstance(images, dict) or set(images) - set(IMAGE_KEYS):
        raise TargetError(f"bench file {path}: [images] takes {' and '.join(IMAGE_KEYS)} "
                          "(app image files, relative to the bench file)")
    fields: dict[str, object] = {
        IMAGE_KEYS[k]: str(path.parent / str(v)) for k, v in images.items()}
    for key, value in [*board.items(), *bench.items()]:
        if key not in BOARD_KEYS:
            raise TargetError(f"bench file {path}: unknown key {key!r}; known: "
                              f"{', '.join(sorted(BOARD_KEYS))}")
        if not isinstance(value, str | int) or (isinstance(value, bool) and key != "hooks"):
            raise TargetError(f"bench file {path}: {key} must be a string or a number")
        fields[key] = value
    try:
        return format_board_spec(fields)
    except TargetError as exc:
        raise TargetError(f"bench file {path}: {exc}") from None


def esptool_chip_name(port: str) -> str | None:
    """The chip the ROM loader on ``port`` reports (esptool's detect_chip), then a reset back
    into the firmware; None if no ROM loader answered."""
    import io

    import esptool

    try:
        # esptool narrates on stdout; a caller's stdout may be a ready line or a screen
        with contextlib.redirect_stdout(io.StringIO()):
            chip = esptool.detect_chip(port, connect_attempts=2)
    except Exception:  # esptool raises FatalError, OSError, SerialException... on a silent port
        return None
    try:
        return str(chip.CHIP_NAME)
    finally:
        with contextlib.suppress(Exception), contextlib.redirect_stdout(io.StringIO()):
            chip.hard_reset()
        with contextlib.suppress(Exception):
            chip._port.close()


def find_usb_board(ports: Iterable[PortLike],
                   probe: Callable[[str], str | None]) -> tuple[str | None, str]:
    """The first port whose USB ids are an ESP32-S3's (or a known bridge) and whose ROM loader
    says ESP32-S3: (device, why) or (None, why not)."""
    seen: list[str] = []
    for port in ports:
        if port.vid is None or port.pid is None:
            continue  # not a USB port
        ids = (port.vid, port.pid)
        name = "Espressif USB-Serial/JTAG" if ids == ESPRESSIF_USB_JTAG else USB_BRIDGES.get(ids)
        if name is None:
            continue
        chip = probe(port.device)
        if chip == "ESP32-S3":
            return port.device, f"{name} on {port.device}, ROM loader says ESP32-S3"
        seen.append(f"{port.device} ({name}: ROM loader says {chip or 'nothing'})")
    if seen:
        return None, "no ESP32-S3 on USB: " + "; ".join(seen)
    return None, "no ESP32-S3 on USB (no port with its USB ids)"


def resolve_auto(
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
    ports: Callable[[], Iterable[PortLike]] | None = None,
    probe: Callable[[str], str | None] | None = None,
) -> AutoChoice:
    """``--target auto``: a bench file (``$RIG_BENCH``, else ./rig-bench.toml), else an
    ESP32-S3 on a USB serial port, else the emulator (saying why no board was used)."""
    env = os.environ if env is None else env
    cwd = Path.cwd() if cwd is None else cwd
    named = env.get(BENCH_ENV)
    if named:
        path = Path(named)
        if not path.is_file():
            raise TargetError(f"${BENCH_ENV} names {named}, which is not a file")
        return AutoChoice(board_spec_from_file(path), f"board from {path} (${BENCH_ENV})", "file")
    local = cwd / BENCH_FILE
    if local.is_file():
        return AutoChoice(board_spec_from_file(local), f"board from {local}", "file")
    if ports is None:
        from serial.tools import list_ports

        ports = list_ports.comports
    device, why = find_usb_board(ports(), probe or esptool_chip_name)
    if device is not None:
        host = env.get("RIG_BOARD_HOST", DEFAULT_BOARD_HOST)
        spec = format_board_spec({"uart": device, "rom": device, "host": host})
        return AutoChoice(spec, f"board: {why}; network host {host} (set it in {BENCH_FILE})",
                          "usb")
    return AutoChoice("emu", f"no board used: no {BENCH_FILE} here, no ${BENCH_ENV}, {why}; "
                      "using the loopback emulator", "emulator")
