"""The console's link worker: one thread that owns the target, the bench client, the DTLS
session and the telemetry socket, and turns queued actions into requests.

The Textual app only calls :meth:`LiveBackend.submit` (never blocks) and reads
:meth:`LiveBackend.view` (a lock-protected copy). This module knows nothing of Textual.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from rig.console.model import (
    EventLog,
    LogEntry,
    ProvisionProgress,
    Twist,
    View,
    ViewBuilder,
    describe_bench_event,
    step_twist,
    words,
)
from rig.console.rosbridge_watch import RosbridgeWatch
from rig.emulator.bench_api import BenchApiError
from rig.errors import UserError
from rig.faultboard import FaultBoard
from rig.links import control_codec as cp
from rig.links.dtls_client import Credentials, DtlsControlClient, load_credentials
from rig.links.telemetry import TelemetryListener
from rig.target import Target
from rig.uros.agent import BackgroundAgent, SerialAgent, UrosError

if TYPE_CHECKING:
    from provisioning.flow import ProvisionRequest

log = logging.getLogger("rig.console")

POLL_S = 0.05  # ground truth is fetched at 20 Hz, the screen's rate; telemetry as it arrives
DRIVE_REPEAT_S = 0.1  # 10 Hz keeps a held twist far inside the 500 ms cmd_vel timeout
COUNTERS_EVERY_S = 1.0
RECONNECT_EVERY_S = 2.0
DTLS_TIMEOUT_S = 1.0
ESTOP_PULSE_S = 0.12  # longer than the 50 ms debounce, so press and release both register

# Every action the console offers: name -> what it does (help screen, command palette).
ACTIONS: dict[str, str] = {
    "forward": "drive: step forward speed up (+vx)",
    "back": "drive: step forward speed down (-vx)",
    "left": "drive: step strafe left (+vy)",
    "right": "drive: step strafe right (-vy)",
    "rotate_left": "drive: step rotation counter-clockwise (+wz)",
    "rotate_right": "drive: step rotation clockwise (-wz)",
    "stop": "drive: zero the twist and send one stop command",
    "soft_stop": "SOFT_STOP over DTLS (-> SAFETY_ESTOPPED)",
    "estop_press": "bench E-stop: press the button",
    "estop_release": "bench E-stop: release the button (a release requests a reset)",
    "reset": "reset request (RECOVERY_REQUEST, else a bench E-stop pulse)",
    "confirm": "RECOVERY_CONFIRM over DTLS (RECOVERY_PENDING -> NORMAL)",
    "claim": "claim authority (a zero VELOCITY, authority-bearing)",
    "release": "RELEASE authority",
    "service_relay": "bench service action: clear a latched relay fault",
    "power_cycle": "bench power cycle: power off, boot again from flash",
}
# the bench actions that need the emulator's bench API (a real bench has no such line)
BENCH_ONLY = {"service_relay": "the relay service action", "power_cycle": "a power cycle"}


class ActionError(UserError):
    """An action cannot run on this target (no bench API, no DTLS credentials, ...)."""


class Backend(Protocol):
    """What the app needs from a data source; tests and snapshots use a fixed one."""

    log: EventLog

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def view(self) -> View: ...

    def submit(self, action: str, **args: Any) -> None: ...

    def new_log_entries(self) -> list[LogEntry]: ...

    def provision_status(self) -> ProvisionProgress: ...


class ProvisionReporter:
    def __init__(self, sink: Callable[[str], None], bar: Callable[[str, int, int], None]) -> None:
        self._sink = sink
        self._bar = bar

    def step(self, message: str) -> None:
        self._sink(message)

    def progress(self, phase: str, done: int, total: int) -> None:
        self._bar(phase, done, total)


class LiveBackend:
    """Drives a real target (an emulator or a board) from one worker thread."""

    def __init__(
        self,
        make_target: Callable[[], Target],
        target_name: str,
        credentials: Credentials | None = None,
        credentials_path: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        rosbridge_url: str | None = None,
        shadow: bool = False,
    ) -> None:
        self._make_target = make_target
        self._want_shadow = shadow
        self._shadow: Any = None  # rig.oracle.live.LiveShadow with --shadow
        self._rosbridge_url = rosbridge_url
        self._rosbridge: RosbridgeWatch | None = None
        self._clock = clock
        self._t0 = clock()
        self.log = EventLog()
        self._fresh: list[LogEntry] = []
        self._lock = threading.Lock()
        self._builder = ViewBuilder(target_name)
        self._builder.banner = f"connecting to {target_name} ..."
        self._queue: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-backend", daemon=True)
        self.target: Target | None = None
        self.credentials = credentials
        self.credentials_path = credentials_path
        self._dtls: DtlsControlClient | None = None
        self._listener: TelemetryListener | None = None
        self._events_seq = 0
        self._last_drive_send = 0.0
        self._last_counters = -COUNTERS_EVERY_S
        self._last_connect = -RECONNECT_EVERY_S
        self._uart_bytes: int | None = None
        self._uart_active_until = 0.0
        self._last_result: dict[str, str] = {}
        self.provision = ProvisionProgress()
        self._provision_thread: threading.Thread | None = None
        self._temp: tempfile.TemporaryDirectory[str] | None = None
        self._fault_board: FaultBoard | None = None
        self._uros: BackgroundAgent | None = None
        self.error: str = ""
        self.ready = threading.Event()

    # -- the app's side (never blocks on I/O) --------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(15)

    def now_s(self) -> float:
        return self._clock() - self._t0

    def view(self) -> View:
        with self._lock:
            return self._builder.build(self.now_s())

    def submit(self, action: str, **args: Any) -> None:
        self._queue.put((action, args))

    def new_log_entries(self) -> list[LogEntry]:
        with self._lock:
            fresh, self._fresh = self._fresh, []
        return fresh

    def note(self, kind: str, text: str) -> None:
        with self._lock:
            self._fresh.append(self.log.add(self.now_s(), kind, text))

    def provision_status(self) -> ProvisionProgress:
        with self._lock:
            p = self.provision
            return ProvisionProgress(p.phase, p.done, p.total, list(p.lines), p.finished, p.error)

    # -- the worker ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self.target = self._make_target()
        except (UserError, OSError) as exc:
            self.error = str(exc)
            with self._lock:
                self._builder.banner = f"target unavailable: {exc}"
            self.note("error", str(exc))
            self.ready.set()
            return
        target = self.target
        with self._lock:
            self._builder.banner = _banner(target)
        self.note("link", f"target {target.kind}: {self._builder.banner}")
        if self._want_shadow:
            from rig.oracle.live import LiveShadow
            from rig.oracle.model import load_config

            self._shadow = LiveShadow(target, load_config())
            self._shadow.start(setattr)
        try:
            self._listener = target.telemetry_listener()
        except UserError as exc:
            self.note("link", f"no UDP telemetry: {exc}")
        # a companion beside the board: its own --rosbridge, or the emulator's ready line
        url = self._rosbridge_url or target.info.extra.get("rosbridge")
        if isinstance(url, str) and url:
            self._rosbridge = RosbridgeWatch(url).start()
            self.note("link", f"watching the companion's rosbridge clients at {url}")
        self.ready.set()
        try:
            while not self._stop.is_set():
                self._tick()
        finally:
            self._teardown()

    def _tick(self) -> None:
        now = self.now_s()
        if self._rosbridge is not None:
            summary = self._rosbridge.summary()
            with self._lock:
                self._builder.rosbridge = summary
        self._poll_bench(now)
        self._poll_dtls(now)
        self._poll_udp(now)
        self._drain_actions()
        self._repeat_drive()
        if self._dtls is None or not self._dtls.connected:
            self._stop.wait(POLL_S)

    def _poll_bench(self, now: float) -> None:
        target = self.target
        if target is None or not target.is_emulator:
            with self._lock:
                self._builder.bench = "none (real board)"
            if now - self._last_counters >= COUNTERS_EVERY_S:
                self._last_counters = now
                self._poll_uart_agent(target)
            return
        try:
            bench = target.bench()
            gt = bench.call("status")
            events = bench.call("events", since=self._events_seq)
            if now - self._last_counters >= COUNTERS_EVERY_S:
                self._last_counters = now
                self._poll_counters(bench.call("counters"), now)
        except (BenchApiError, OSError) as exc:
            with self._lock:
                self._builder.bench = f"lost: {exc}"
            self._stop.wait(0.5)
            return
        for ev in events.get("events", []):
            kind, text = describe_bench_event(ev)
            self.note(kind, text)
        self._events_seq = int(events.get("last", self._events_seq))
        if self._shadow is not None:
            self._poll_shadow(gt, events.get("events", []))
        with self._lock:
            self._builder.on_ground_truth(gt, now)
            self._builder.bench = f"ok ({target.info.control})"
        safety = gt.get("safety") or {}
        if safety.get("state") not in (None, "SAFETY_NORMAL"):
            self._cancel_drive(f"state {safety.get('state')}")

    def _poll_shadow(self, gt: dict[str, Any], events: list[dict[str, Any]]) -> None:
        """The live shadow's line; a divergence is logged the moment it is seen."""
        was = self._shadow.divergence
        line = str(self._shadow.poll(int(gt.get("now_us", 0)), events))
        with self._lock:
            self._builder.shadow = line
        if was is None and self._shadow.divergence is not None:
            self.note("error", f"shadow: {line}")

    def _poll_counters(self, counters: dict[str, Any], now: float) -> None:
        # an agent shows as bytes from the host; the node alone only sends (discovery)
        uart = counters.get("uart") or {}
        from_host = int(uart.get("bytes_from_host", 0))
        to_host = int(uart.get("bytes_to_host", 0))
        if self._uart_bytes is not None and from_host != self._uart_bytes:
            self._uart_active_until = now + 2 * COUNTERS_EVERY_S
        self._uart_bytes = from_host
        state = "agent" if now < self._uart_active_until else "no agent"
        line = f"{state} {from_host}/{to_host} B in/out"
        uros = counters.get("uros")
        if isinstance(uros, dict):
            # the node's own XRCE session, from the emulator (36 columns at 80x24)
            session = str(uros.get("session", "?"))
            if session == "established":
                session = "session up" if uros.get("ready") else "creating"
            line = f"{session}, {state} {from_host}/{to_host} B"
        with self._lock:
            self._builder.uart = line

    def _poll_uart_agent(self, target: Target | None) -> None:
        """Without a bench API the console serves the UART itself and shows its agent's own
        view of the micro-ROS session (the line never says "no agent" for ever)."""
        if target is None:
            return
        if self._uros is None:
            try:
                self._uros = BackgroundAgent(SerialAgent(target.info.uart)).start()
            except UrosError as exc:
                with self._lock:
                    self._builder.uart = f"cannot open: {exc}"[:120]
                return
        line = uart_agent_line(self._uros)
        with self._lock:
            self._builder.uart = line

    def _poll_dtls(self, now: float) -> None:
        target = self.target
        if target is None or self.credentials is None or self.provision_busy:
            return
        gt = self._builder.gt
        if gt is not None and (gt.get("download_mode") or not gt.get("provisioned")):
            return
        client = self._dtls
        if client is None or not client.connected:
            if now - self._last_connect < RECONNECT_EVERY_S:
                return
            self._last_connect = now
            self._connect_dtls(target)
            return
        try:
            client.pump(POLL_S)
        except UserError as exc:
            self._drop_dtls(f"DTLS lost: {exc}")
            return
        while client.telemetry:
            t = client.telemetry.popleft()
            self._on_telemetry(t, "dtls")

    def _connect_dtls(self, target: Target) -> None:
        assert self.credentials is not None
        try:
            client = target.dtls_client(self.credentials, timeout_s=DTLS_TIMEOUT_S)
            client.connect()
        except UserError as exc:
            with self._lock:
                self._builder.dtls = f"down: {exc}"[:120]
            return
        self._dtls = client
        with self._lock:
            self._builder.dtls = f"up {short_cipher(client.cipher)}"
            self._builder.identity = client.identity
        self.note("link", f"DTLS session up as {client.identity}")

    def _drop_dtls(self, why: str) -> None:
        if self._dtls is not None:
            with contextlib.suppress(Exception):
                self._dtls.close()
        self._dtls = None
        with self._lock:
            self._builder.dtls = why[:120]
        self.note("link", why)

    def _poll_udp(self, now: float) -> None:
        listener = self._listener
        if listener is None:
            return
        for _ in range(16):
            t = listener.receive(0.0)
            if t is None:
                break
            # with a DTLS session its telemetry (same bytes) is the one measured
            if self._dtls is None or not self._dtls.connected:
                self._on_telemetry(t, "udp")

    def _on_telemetry(self, t: cp.Telemetry, source: str) -> None:
        with self._lock:
            before = self._builder.telemetry
            self._builder.on_telemetry(t, self.now_s(), source)
        old_holder = before.authority_holder if before is not None else None
        if old_holder is not None and old_holder != t.authority_holder:
            self.note("authority", f"authority: {old_holder or 'nobody'} -> "
                                   f"{t.authority_holder or 'nobody'}")

    # -- actions ------------------------------------------------------------------------------
    @property
    def provision_busy(self) -> bool:
        return self._provision_thread is not None and self._provision_thread.is_alive()

    def _drain_actions(self) -> None:
        while True:
            try:
                action, args = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                self._do(action, args)
            except (UserError, BenchApiError, OSError) as exc:
                self.note("error", f"{action}: {exc}")

    def _do(self, action: str, args: dict[str, Any]) -> None:
        b = self._builder
        if action in ("forward", "back", "left", "right", "rotate_left", "rotate_right"):
            with self._lock:
                limit = b.build(self.now_s()).speed_limit_mps or 1.0
                b.drive = step_twist(b.drive, action, limit)
                twist = b.drive
            self._send_drive(twist, force=True)
        elif action == "stop":
            with self._lock:
                b.drive = Twist()
            self._send_drive(Twist(), force=True)
        elif action == "soft_stop":
            with self._lock:
                b.drive = Twist()
            self._reply("soft_stop", self._client().soft_stop())
        elif action == "confirm":
            self._reply("confirm", self._client().confirm_recovery(), authority=True)
        elif action == "claim":
            self._reply("claim", self._client().velocity(0.0, 0.0, 0.0), authority=True)
        elif action == "release":
            with self._lock:
                b.drive = Twist()
                b.last_authority_request_s = None
            self._reply("release", self._client().release())
        elif action == "speed_limit":
            self._reply("speed_limit", self._client().set_speed_limit(float(args["value"])),
                        authority=True)
        elif action == "estop_press":
            self._estop().estop_press()
            self.note("action", "bench E-stop pressed")
        elif action == "estop_release":
            self._estop().estop_release()
            self.note("action", "bench E-stop released")
        elif action == "reset":
            if self._request_reset_over_dtls():
                return
            bench = self._bench()
            bench.estop_press()
            self._stop.wait(ESTOP_PULSE_S)
            bench.estop_release()
            self.note("action", "reset request: bench E-stop pulsed (release -> safety_reset)")
            self._stop.wait(ESTOP_PULSE_S)  # the release's debounce, then the firmware's answer
            causes = self._active_causes()
            if causes:
                self.note("error", f"reset refused: still active: {causes}")
        elif action == "fault":
            result = self._inject(dict(args))
            self.note("fault", f"injected {words(result) if isinstance(result, dict) else result}")
        elif action == "fault_clear":
            if self.target is not None and self.target.is_emulator:
                result = self._bench().client.call("fault_clear", **args)
            else:
                fields = dict(args)
                result = self._board_faults().clear(str(fields.pop("kind")), **fields)
            self.note("fault", f"cleared {words(result) if isinstance(result, dict) else result}")
        elif action == "service_relay":
            outcome = self._bench_only(action).service_relay()
            self.note("action", f"relay service action: {outcome}"
                      + ("; the robot stays E-stopped until a reset passes the relay self-test"
                         if outcome == "accepted" else ""))
        elif action == "power_cycle":
            boots = self._bench_only(action).power_cycle()
            self._drop_dtls(f"DTLS closed by the power cycle (boot {boots})")
            self.note("action", f"power cycled: the board booted again (boot {boots})")
        elif action == "provision":
            self._start_provisioning(args)
        else:
            raise ActionError(f"unknown console action {action!r}")

    def _request_reset_over_dtls(self) -> bool:
        """RECOVERY_REQUEST (safety_reset) when the protocol and the robot have it; False
        means: use the bench E-stop pulse instead (its release requests the reset)."""
        client = self._dtls
        if client is None or not client.connected:
            return False
        reply = client.request(cp.RecoveryRequest(client.next_seq()))
        if reply.result in (cp.ResultCode.UNSUPPORTED_TYPE, cp.ResultCode.MALFORMED):
            return False
        self._reply("reset request", reply, authority=True)
        return True

    def _bench_only(self, action: str) -> Any:
        if self.target is None or not self.target.is_emulator:
            raise ActionError(f"{BENCH_ONLY[action]} needs the emulator's bench API; a real "
                              "bench has no line for it (docs/bench-wiring.md)")
        return self.target.actions

    def _active_causes(self) -> str:
        """Why a reset is refused, in words: the bench API's ``reset_blockers``, else what the
        robot's telemetry says (a real board names only its state and reason)."""
        target = self.target
        if target is not None and target.is_emulator:
            try:
                safety = target.bench().call("status").get("safety") or {}
            except (BenchApiError, OSError):
                safety = {}
            blockers = safety.get("reset_blockers")
            if isinstance(blockers, list):
                return "; ".join(str(b) for b in blockers)
        t = self._builder.telemetry
        if t is not None and t.state is not cp.WireSafetyState.SAFETY_NORMAL:
            return f"the robot does not say which; it reports {t.state.name} ({t.reason})"
        return ""

    def _client(self) -> DtlsControlClient:
        if self._dtls is None or not self._dtls.connected:
            why = "no credentials (use --credentials FILE or provision)" \
                if self.credentials is None else self._builder.dtls
            raise ActionError(f"no DTLS session: {why}")
        return self._dtls

    def _board_faults(self) -> FaultBoard:
        """The real bench's fault board (``faults=i2c-N`` in the board target), opened once."""
        if self._fault_board is None:
            bus = None if self.target is None else self.target.info.extra.get("faults")
            if not bus:
                raise ActionError(
                    "this board target has no fault board: add faults=i2c-N to --target "
                    "(docs/bench-wiring.md)"
                )
            self._fault_board = FaultBoard.open(str(bus))
        return self._fault_board

    def _estop(self) -> Any:
        """Whatever presses the E-stop here: the emulator's bench, or the fault board's loop."""
        if self.target is not None and self.target.is_emulator:
            return self._bench()
        return self._board_faults()

    def _inject(self, args: dict[str, Any]) -> Any:
        if self.target is not None and self.target.is_emulator:
            return self._bench().client.call("fault", **args)
        board = self._board_faults()
        kind = args.pop("kind")
        if kind == "relay":
            return board.relay(args["channel"], args["mode"])
        if kind == "nfault":
            return board.nfault(args["driver"], args.get("cycles"), args.get("ms"))
        if kind == "current":
            return board.current(float(args["amps"]))
        raise ActionError(f"the fault board cannot inject {kind!r}: that fault needs the emulator")

    def _bench(self) -> Any:
        if self.target is None or not self.target.is_emulator:
            raise ActionError(
                "this target has no bench API; on a real bench use the fault board (rig fault)"
            )
        return self.target.actions

    def _reply(self, what: str, reply: cp.Reply, authority: bool = False) -> None:
        ok = reply.result in (cp.ResultCode.ACCEPTED, cp.ResultCode.CLAMPED)
        if authority and ok:
            with self._lock:
                self._builder.last_authority_request_s = self.now_s()
        if reply.result in (cp.ResultCode.NOT_NORMAL, cp.ResultCode.ESTOPPED) and what in (
            "reset request", "confirm"
        ):
            causes = self._active_causes()
            if causes:
                self.note("error", f"{what}: {reply.result.name}: still active: {causes}")
                return
        self.note("reply", f"{what}: {reply.result.name}")

    def _send_drive(self, twist: Twist, force: bool = False) -> None:
        if self._dtls is None or not self._dtls.connected:
            if force:
                self.note("error", "drive: no DTLS session (credentials needed)")
            return
        self._last_drive_send = self.now_s()
        reply = self._dtls.velocity(twist.vx, twist.vy, twist.wz)
        ok = reply.result in (cp.ResultCode.ACCEPTED, cp.ResultCode.CLAMPED)
        if ok:
            with self._lock:
                self._builder.last_authority_request_s = self.now_s()
        name = reply.result.name
        if force or self._last_result.get("drive") != name:
            self.note("reply", f"drive {twist.describe()}: {name}")
        self._last_result["drive"] = name
        if reply.result in (cp.ResultCode.ESTOPPED, cp.ResultCode.NOT_NORMAL):
            self._cancel_drive(f"robot refused it ({name})")

    def _cancel_drive(self, why: str) -> None:
        """Forget the held twist: after a stop, recovery must not resume an old command."""
        with self._lock:
            if self._builder.drive.is_zero:
                return
            self._builder.drive = Twist()
        self.note("action", f"drive cancelled: {why}; press a drive key again after recovery")

    def _repeat_drive(self) -> None:
        with self._lock:
            twist = self._builder.drive
        if twist.is_zero or self.now_s() - self._last_drive_send < DRIVE_REPEAT_S:
            return
        try:
            self._send_drive(twist)
        except UserError as exc:
            self._drop_dtls(f"DTLS lost: {exc}")

    # -- provisioning -------------------------------------------------------------------------
    def _start_provisioning(self, args: dict[str, Any]) -> None:
        target = self.target
        if target is None or target.info.rom is None:
            raise ActionError("this target has no ROM port to provision through")
        if self.provision_busy:
            raise ActionError("provisioning is already running")
        if self._dtls is not None:
            self._drop_dtls("DTLS closed for provisioning")
        path = self.credentials_path
        if path is None:
            self._temp = tempfile.TemporaryDirectory(prefix="rig-console-")
            path = Path(self._temp.name) / "credentials.json"
        with self._lock:
            self.provision = ProvisionProgress(lines=[f"provisioning through {target.info.rom}"])
            self._builder.busy = "provisioning"
        from provisioning.flow import ProvisionRequest

        request = ProvisionRequest(
            operator_names=tuple(args.get("operators") or ()),
            speed_lim_mm_s=args.get("speed_limit_mm_s"),
            wifi_ssid=args.get("wifi_ssid") or None,
            wifi_password=args.get("wifi_password") or None,
            credentials_out=path, force=True, host=target.info.host,
            dtls_port=target.info.dtls_port,
        )
        self._provision_thread = threading.Thread(
            target=self._provision, args=(target, path, request), name="console-provision",
            daemon=True,
        )
        self._provision_thread.start()
        self.note("provision", f"provision-keys started on {target.info.rom}")

    def _provision(self, target: Target, path: Path, request: ProvisionRequest) -> None:
        from provisioning.errors import ProvisioningError
        from provisioning.flasher import EsptoolBoard
        from provisioning.flow import provision_board

        def line(text: str) -> None:
            with self._lock:
                self.provision.lines.append(text)

        def bar(phase: str, done: int, total: int) -> None:
            with self._lock:
                p = self.provision
                p.phase, p.done, p.total = phase, done, total

        assert target.info.rom is not None
        try:
            with EsptoolBoard(target.info.rom, log=None) as board:
                result = provision_board(board, request, ProvisionReporter(line, bar))
            creds = load_credentials(path)
        except (ProvisioningError, UserError, OSError) as exc:
            with self._lock:
                self.provision.error = str(exc)
                self.provision.finished = True
                self._builder.busy = ""
            self.note("error", f"provisioning failed: {exc}")
            return
        self.credentials = creds
        self.credentials_path = path
        self._last_connect = -RECONNECT_EVERY_S
        with self._lock:
            self.provision.lines.append(
                f"provisioned {result.identity}; credentials saved to {path}"
            )
            self.provision.finished = True
            self._builder.busy = ""
            self._builder.dtls = "waiting for the reboot"
        self.note("provision", f"provisioned as {result.identity}; credentials loaded")

    # -- teardown -----------------------------------------------------------------------------
    def _teardown(self) -> None:
        if self._dtls is not None:
            with contextlib.suppress(Exception):
                if not self._builder.drive.is_zero:
                    self._dtls.velocity(0.0, 0.0, 0.0)
                self._dtls.close()
            self._dtls = None
        if self._listener is not None:
            self._listener.close()
        if self._rosbridge is not None:
            self._rosbridge.stop()
        if self._uros is not None:
            with contextlib.suppress(Exception):
                self._uros.stop()
        if self._provision_thread is not None:
            self._provision_thread.join(10)
        if self._fault_board is not None:
            with contextlib.suppress(Exception):
                self._fault_board.close()  # releases every line: never leave the DUT E-stopped
        if self.target is not None:
            self.target.close()
        if self._temp is not None:
            with contextlib.suppress(OSError):
                self._temp.cleanup()


def uart_agent_line(agent: BackgroundAgent) -> str:
    """The console's own agent on the UART, in 36 columns: session, topics, bytes."""
    if agent.error is not None:
        return f"agent stopped: {agent.error}"[:120]
    stats = agent.link_stats()
    sessions = int(stats.get("sessions", 0)) - int(stats.get("sessions_lost", 0))
    state = "session up" if sessions > 0 else "waiting for the node"
    topics = len(agent.topics()) if sessions > 0 else 0
    return (f"{state}, {topics} topics, {stats.get('bytes_in', 0)}/"
            f"{stats.get('bytes_out', 0)} B")


def short_cipher(name: str) -> str:
    """TLS-PSK-WITH-AES-128-GCM-SHA256 -> AES-128-GCM (the panel is 36 columns at 80x24)."""
    core = name.removeprefix("TLS-PSK-WITH-")
    return core.rsplit("-SHA", 1)[0] if "-SHA" in core else core


def _banner(target: Target) -> str:
    if target.kind == "emu":
        clock = target.info.extra.get("clock", "?")
        return f"LOOPBACK EMULATOR started by the console ({clock} time); it stops on quit"
    if target.kind == "emu-attach":
        return f"attached emulator at {target.info.control}"
    return f"board {target.info.uart} @ {target.info.host}"
