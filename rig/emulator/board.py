"""The emulated board: the firmware port on a SimBoard, booted from a flash file, with its ROM
loader, micro-ROS UART, UDP ports and bench API, all serialised by one board lock.

It assembles parts that know their own protocols (rig.rom, firmware_ref.net, rig.sim); it
knows nothing of the command line, signals or stdout (see rig.emulator.process).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.firmware import FIRMWARE_VERSION, Firmware
from firmware_ref.hal import US_PER_S, Clock, SteppedClock
from firmware_ref.net.authority import AuthorityConfig
from firmware_ref.net.control_interface import TargetStatus
from firmware_ref.net.control_proto import ResultCode
from firmware_ref.net.dtls_server import DtlsServerConfig
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.net.stack import NetConfig, NetStack
from firmware_ref.nvs.encrypted import NvsKeysError
from firmware_ref.nvs.errors import NvsError
from firmware_ref.nvs.mount import nvs_flash_init, nvs_security_keys
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.partitions import PartitionError
from firmware_ref.safety.state import Transition
from firmware_ref.scheduler import Scheduler
from firmware_ref.settings import MemorySettingsStore, PersistedSettings, SettingsStore
from rig.emulator.bench_api import BenchApiServer, Dispatcher
from rig.emulator.clocks import MonotonicClock
from rig.emulator.executor import BoardExecutor, ExecutorStopped
from rig.emulator.fair_lock import FairRLock
from rig.emulator.net_host import NetHost, NetHostError
from rig.emulator.state_dir import StateDir
from rig.emulator.uart import PtyUart
from rig.errors import UserError
from rig.firmware_image import (
    AppImage,
    ImageError,
    build_app_image,
    read_app_image,
    write_app_image,
)
from rig.rom.chip import EfuseBlock
from rig.rom.flashfile import open_flash_file
from rig.rom.protocol import Event, FlashErased, FlashWritten, RomLoader
from rig.rom.server import RomServer, esptool_stub_entries
from rig.sim.board import SimBoard
from rig.sim.efuse import EfuseError, Efuses, KeyPurpose
from rig.sim.flash import FileFlash

log = logging.getLogger("rig.emulator")

ClockKind = Literal["real", "stepped"]
EFUSE_FILE = "efuse.json"  # the chip's eFuses (keys): 0600 in the 0700 state directory
# Transitions kept for the bench API's ``events``; older ones are dropped (counted).
MAX_EVENTS = 4096


class EmulatorError(UserError):
    """The emulator could not start: a port in use, a bad option, an unusable state directory."""


@dataclass(frozen=True)
class PortPlan:
    """Where the emulated board listens; 0 picks a free port (the ready line has the real one).

    ``telemetry`` is where the board *sends* its UDP telemetry (127.0.0.1:telemetry), the port
    a listener binds, as 9999 on a real network.
    """

    dtls: int = 5684
    command: int = 8888
    telemetry: int = 9999
    rom: int = 0
    control: int = 0

    @classmethod
    def from_base(cls, base: int) -> PortPlan:
        """``--port-base N``: DTLS N, command N+1, telemetry N+2, ROM N+3, bench API N+4."""
        if base == 0:
            return cls(0, 0, 0, 0, 0)
        if not 1 <= base <= 65535 - 4:
            raise EmulatorError(f"--port-base {base} leaves no room for 5 ports; use 1..65531 or 0")
        return cls(base, base + 1, base + 2, base + 3, base + 4)


@dataclass(frozen=True)
class EmulatorOptions:
    state_dir: Path
    mac: str | None = None
    clock: ClockKind = "stepped"
    ports: PortPlan = field(default_factory=PortPlan)
    host: str = "127.0.0.1"
    config: FirmwareConfig = DEFAULT_CONFIG
    baud: int | None = None  # None: the sdkconfig's CONFIG_ROBOT_UART_BAUD
    pace: bool = True
    seed: int = 0
    # a ROM-port client silent this long is dropped and the board boots its firmware
    rom_idle_timeout_s: float = 30.0
    # the bootloader enables flash encryption (development mode) at the first boot: an XTS
    # key burned read-protected in eFuse, partitions flagged encrypted read through it
    flash_encryption: bool = False
    # the app image written to the app partition at start (rig.firmware_image); None: the
    # production image built from ``config``. Every boot runs what the partition holds then.
    app_image: bytes | None = None


class BoardService(Protocol):
    """Something attached to the board's lifetime (a micro-ROS node, a captive portal...).

    ``start`` runs once with the board up and returns its ready-line keys; ``on_boot`` runs
    on the board thread after every boot with the new Firmware; ``stop`` at shutdown.
    """

    name: str

    def start(self, board: EmulatedBoard) -> Mapping[str, Any]: ...

    def on_boot(self, firmware: Firmware) -> None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class SafetyEvent:
    """One safety transition as the bench API reports it."""

    seq: int
    boot: int
    t_us: int
    from_state: str
    to_state: str
    reason: str
    source: str
    detail: str

    def to_json(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "boot": self.boot,
            "t_us": self.t_us,
            "from": self.from_state,
            "to": self.to_state,
            "reason": self.reason,
            "source": self.source,
            "detail": self.detail,
        }


class _GuardedTarget:
    """The network's view of the firmware: refuses everything once that firmware is powered
    off (download mode, reboot), so a datagram in flight cannot touch a dead board's pins."""

    def __init__(self, firmware: Firmware, alive: Callable[[Firmware], bool]) -> None:
        self._inner = FirmwareControlTarget(firmware)
        self._firmware = firmware
        self._alive = alive

    def cmd_vel(self, source: str, vx_mps: float, vy_mps: float, wz_radps: float) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.cmd_vel(source, vx_mps, vy_mps, wz_radps)

    def request_reset(self, source: str) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.request_reset(source)

    def confirm_reset(self, source: str) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.confirm_reset(source)

    def set_speed_limit(self, source: str, speed_limit_mps: float) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.set_speed_limit(source, speed_limit_mps)

    def soft_stop(self, source: str) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.soft_stop(source)

    def test_hook(self, source: str, hook: int, arg: int) -> ResultCode:
        if not self._alive(self._firmware):
            return ResultCode.NOT_NORMAL
        return self._inner.test_hook(source, hook, arg)

    def status(self) -> TargetStatus:
        return self._inner.status()


class _DownloadModeFlash:
    """The flash as the ROM loader sees it: any erase or write first makes sure the firmware
    is not running (it would otherwise keep a stale NVS cache and write over esptool's data).
    The loader calls it under the board lock."""

    SECTOR_SIZE = FileFlash.SECTOR_SIZE

    def __init__(self, flash: FileFlash, enter_download_mode: Callable[[], None]) -> None:
        self._flash = flash
        self._enter = enter_download_mode

    @property
    def size(self) -> int:
        return self._flash.size

    def read(self, offset: int, length: int) -> bytes:
        return self._flash.read(offset, length)

    def write(self, offset: int, data: bytes) -> None:
        self._enter()
        self._flash.write(offset, data)

    def erase(self, offset: int, length: int) -> None:
        self._enter()
        self._flash.erase(offset, length)


class _FlashDecryption:
    """The flash-encryption engine on the firmware's reads of encrypted partitions."""

    def __init__(self, flash: FileFlash, efuses: Efuses) -> None:
        self._flash = flash
        self._efuses = efuses

    def read_decrypted(self, address: int, length: int) -> bytes:
        return self._efuses.flash_decrypt(address, self._flash.read(address, length))

    def read_raw(self, address: int, length: int) -> bytes:
        return self._flash.read(address, length)


class _BoardRomLoader(RomLoader):
    """The ROM loader, telling the board when esptool opens the port (the chip is then held
    in download mode, its firmware not running)."""

    def __init__(self, *args: Any, on_connect: Callable[[], None], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._on_connect = on_connect

    def connection_made(self) -> None:
        super().connection_made()
        self._on_connect()


def net_config_for(config: FirmwareConfig, settings: PersistedSettings) -> NetConfig:
    """The network stack's options from the firmware options and the NVS allow-list."""
    period_us = max(1, US_PER_S // config.telemetry_rate_hz)
    allowlist = None if settings.allowlist is None else frozenset(settings.allowlist)
    return NetConfig(
        allow_plaintext_ctrl=config.allow_plaintext_ctrl,
        authority=AuthorityConfig(
            idle_timeout_us=config.authority_idle_timeout_us,
            resume_window_us=config.dtls_resume_window_us,
            allowlist=allowlist,
        ),
        dtls=DtlsServerConfig(
            max_sessions=config.dtls_max_sessions,
            max_handshakes=min(2, config.dtls_max_sessions),
            telemetry_period_us=period_us,
        ),
        udp_telemetry_period_us=period_us,
    )


def free_udp_port(host: str) -> int:
    """A UDP port nobody holds right now (for the telemetry destination with port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


class EmulatedBoard:
    """One emulated ESP32-S3 robot board; :meth:`start` brings every port up and boots it.

    Threads: the board thread (:class:`BoardExecutor`: firmware timers, bench API operations,
    reboots), the network host, the ROM server, the UART pumps and the bench API server. Every
    one of them touches the board only under :attr:`lock`.
    """

    def __init__(self, options: EmulatorOptions, services: list[BoardService] | None = None):
        self.options = options
        self.config = options.config
        self.services: list[BoardService] = list(services or [])
        self.state = StateDir(options.state_dir)
        self.state.lock()  # one emulator per state directory, released by stop()
        try:
            self.mac = self.state.mac(options.mac)
            self.flash: FileFlash = open_flash_file(self.state.flash_path)
            self.efuses = Efuses(self.state.path / EFUSE_FILE)
            if options.flash_encryption:
                self.efuses.ensure_flash_encryption()
            # as `idf.py flash` before a run: the command line's build goes to the app
            # partition; later boots run whatever was flashed since (esptool write-flash)
            image = options.app_image or build_app_image(options.config)
            write_app_image(self.flash, image)
            self.flash.flush()
        except ImageError as exc:
            self.state.unlock()
            raise EmulatorError(str(exc)) from None
        except EfuseError as exc:
            self.state.unlock()
            raise EmulatorError(str(exc)) from None
        except BaseException:
            self.state.unlock()
            raise
        self.clock: Clock = SteppedClock() if options.clock == "stepped" else MonotonicClock()
        self.scheduler = Scheduler(self.clock)
        self.lock = FairRLock()  # first come, first served: see rig/emulator/fair_lock.py
        self.executor = BoardExecutor(self.clock, self.scheduler, self.lock)
        self.sim = SimBoard(self.clock, self.scheduler, flash=self.flash, seed=options.seed)
        self.firmware: Firmware | None = None
        self.settings: PersistedSettings = PersistedSettings()
        self.store: SettingsStore = MemorySettingsStore()
        self.boots = 0
        self.app: AppImage | None = None  # the image the last boot ran (None: refused)
        self.boot_refusals: deque[str] = deque(maxlen=16)  # the newest refusals' reasons
        self._last_app: bytes | None = None
        self.download_mode = False
        self.rom_sessions = 0
        self.rom_flash_writes = 0
        self.nvs_mount_errors: list[str] = []
        self.events: deque[SafetyEvent] = deque(maxlen=MAX_EVENTS)
        self._event_seq = 0
        # notified at every safety transition: bench API waits block on it, not on the board
        self.transitions = threading.Condition()
        self.uart_rx_handlers: list[Callable[[bytes], None]] = []
        self.uart_rx_bytes = 0
        self._service_keys: dict[str, Any] = {}
        self.net: NetHost | None = None
        self.rom: RomServer | None = None
        self.uart: PtyUart | None = None
        self.api: BenchApiServer | None = None
        self.telemetry_port = 0
        self._stack: NetStack | None = None
        self._started = False
        self._stopping = False
        self._flash_closed = False

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, handlers: Mapping[str, Callable[[dict[str, Any]], Any]] | None = None) -> None:
        """Open every port, then boot; ``handlers`` are the bench API operations (api_ops)."""
        if self._started:
            raise EmulatorError("the emulated board is already running")
        self._started = True
        opts = self.options
        try:
            # first boot before any port opens: the ready line is final
            if self._boot_locked() is None:
                raise EmulatorError(f"the app image does not boot: {self.boot_refusals[-1]}")
            assert self.firmware is not None and self._stack is not None
            self.telemetry_port = opts.ports.telemetry or free_udp_port(opts.host)
            self.net = NetHost(
                self._stack,
                host=opts.host,
                dtls_port=opts.ports.dtls,
                command_port=opts.ports.command,
                telemetry_dest=(opts.host, self.telemetry_port),
                lock=self.lock,
            )
            stubs = esptool_stub_entries() or None
            loader = _BoardRomLoader(
                _DownloadModeFlash(self.flash, self._ensure_download_mode),
                EfuseBlock(self.mac.octets),
                stub_entries=stubs,
                efuses=self.efuses,
                on_connect=self._rom_connected,
            )
            self.rom = RomServer(
                loader,
                transport="tcp",
                host=opts.host,
                port=opts.ports.rom,
                on_event=self._rom_event,
                on_reset=self._rom_reset,
                on_disconnect=self._rom_disconnected,
                lock=self.lock,
                idle_timeout_s=opts.rom_idle_timeout_s,
            )
            try:
                self.rom.start()
            except OSError as exc:
                raise EmulatorError(
                    f"cannot listen for the ROM loader on {opts.host}:{opts.ports.rom}: "
                    f"{exc.strerror or exc}; pick another --rom-port or 0"
                ) from None
            baud = opts.baud if opts.baud is not None else self.config.uart_baud
            self.uart = PtyUart(self._uart_received, baud=baud, pace=opts.pace, seed=opts.seed)
            try:
                self.api = BenchApiServer(Dispatcher(handlers or {}), opts.host, opts.ports.control)
            except OSError as exc:
                raise EmulatorError(
                    f"cannot listen for the bench API on {opts.host}:{opts.ports.control}: "
                    f"{exc.strerror or exc}; pick another --control-port or 0"
                ) from None
            if isinstance(self.clock, SteppedClock):
                # telemetry and the stack's timers at their exact board time, not whenever
                # the network thread next wakes during an advance
                self.executor.stop_at(self.net.next_deadline_us, self.net.poll_now)
            self.executor.start()
            self.net.start()
            self.uart.start()
            self.api.start()
            for service in self.services:
                self._service_keys.update(service.start(self))
                with self.lock:
                    service.on_boot(self.firmware)
            self._log_boot()
        except NetHostError as exc:
            self.stop()
            raise EmulatorError(str(exc)) from None
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Power off: stop every thread and port, leave the flash flushed and consistent."""
        self._stopping = True
        for service in reversed(self.services):
            try:
                service.stop()
            except Exception:  # one broken service must not keep the flash unflushed
                log.exception("service %s failed to stop", service.name)
        if self.api is not None:
            self.api.stop()
        if self.rom is not None:
            self.rom.stop()
        if self.net is not None:
            self.net.stop()
        self.executor.stop()
        if self.uart is not None:
            self.uart.stop()
        with self.lock:
            if self.firmware is not None:
                self.firmware.shutdown()
                self.firmware = None
            self.sim.stop()
            if not self._flash_closed:
                self._flash_closed = True
                self.flash.close()
        self.state.unlock()

    # -- the ready line ----------------------------------------------------------------------
    def ready(self) -> dict[str, Any]:
        """The ready line's keys (**contract**, docs/emulator.md) plus what else a tool may want."""
        assert self.net is not None and self.rom is not None
        assert self.uart is not None and self.api is not None
        psk = self.settings.robot_psk
        body: dict[str, Any] = {
            "mac": str(self.mac),
            "uart": self.uart.path,
            "rom": self.rom.url,
            "dtls_port": self.net.dtls_port,
            "command_port": self.net.command_port,
            "telemetry_port": self.telemetry_port,
            "control": self.api.address,
            "host": self.options.host,
            "clock": self.options.clock,
            "provisioned": self.settings.provisioned,
            "identity": None if psk is None else psk.identity,
            "firmware_version": FIRMWARE_VERSION,
            "plaintext_ctrl": self.config.allow_plaintext_ctrl,
            "app_sha256": None if self.app is None else self.app.sha256.hex(),
            "uart_baud": self.uart.baud,
            "state_dir": str(self.state.path),
        }
        body.update(self._service_keys)
        return body

    # -- boot / power --------------------------------------------------------------------------
    def _firmware_alive(self, firmware: Firmware) -> bool:
        return firmware is self.firmware and not self.download_mode

    def _mount_settings(self) -> SettingsStore:
        """What the firmware's main does first: nvs_flash_init, then the settings layout."""
        try:
            keys = nvs_security_keys(
                self.flash,
                _FlashDecryption(self.flash, self.efuses)
                if self.efuses.flash_encryption_enabled else None,
                self.efuses,
                self.efuses.find(KeyPurpose.HMAC_UP),
            )
            nvs = nvs_flash_init(self.flash, keys=keys)
        except (PartitionError, NvsError, NvsKeysError) as exc:
            # A board whose NVS cannot be mounted boots with defaults (unprovisioned): safe.
            self.nvs_mount_errors.append(str(exc))
            log.error("NVS cannot be mounted (%s); booting with default settings", exc)
            return MemorySettingsStore()
        return NvsSettingsStore(nvs, relay_fault_limit=self.config.relay_fault_limit)

    def _load_app_locked(self) -> bool:
        """The ROM bootloader's check of the app partition; a bad image is refused (a log
        line, as a real one prints on its console) and the board stays without an app."""
        try:
            self.app = read_app_image(self.flash)
        except ImageError as exc:
            self.app = None
            self.boot_refusals.append(str(exc))
            log.error("boot refused by the ROM bootloader: %s; no app runs (flash a valid "
                      "image through the ROM port)", exc)
            return False
        if self.boots and (self._last_app is None or self._last_app != self.app.sha256):
            # a different build than the last boot ran: say which, as the bootloader's log does
            log.warning("boot %d: new app image: %s", self.boots + 1, self.app.describe())
        self._last_app = self.app.sha256
        self.config = self.app.config
        return True

    def _boot_locked(self) -> Firmware | None:
        with self.lock:
            if not self._load_app_locked():
                if self._stack is not None:
                    self._power_off_locked()
                return None
            self.store = self._mount_settings()
            self.settings = self.store.load()
            firmware = Firmware(self.sim.io, self.scheduler, self.store, self.config)
            self.boots += 1
            boot = self.boots
            firmware.add_transition_listener(lambda t: self._record(boot, t))
            self.firmware = firmware
            self.download_mode = False
            firmware.boot()
            psk_store = self.settings.psk_store() if self.settings.provisioned else None
            self._stack = NetStack(
                self.clock,
                _GuardedTarget(firmware, self._firmware_alive),
                psk_store,
                net_config_for(self.config, self.settings),
            )
            # A reboot (not the first boot, which start() finishes once the ports are open):
            # hand the new stack to the running network host and tell the services.
            if self.net is not None:
                self.net.stack = self._stack
                self.net.telemetry_dest = (self.options.host, self.telemetry_port)
                self._log_boot()
                for service in self.services:
                    service.on_boot(firmware)
            return firmware

    def _log_boot(self) -> None:
        boot = self.boots
        if self.settings.provisioned:
            assert self.settings.robot_psk is not None
            log.warning(
                "boot %d: provisioned as %s (%d operator identities, allow-list %s, "
                "speed limit %.2f m/s); DTLS on",
                boot,
                self.settings.robot_psk.identity,
                len(self.settings.operator_psks),
                "off" if self.settings.allowlist is None else len(self.settings.allowlist),
                self.settings.speed_limit_mps,
            )
        elif self.settings.provisioning_interrupted:
            log.error(
                "boot %d: provisioning was interrupted (the NVS keys do not match their "
                "commit record): not provisioned, no DTLS; run provision-keys --port <rom> "
                "again",
                boot,
            )
        else:
            log.warning(
                "boot %d: this board was never provisioned: no PSK in NVS, so it serves no "
                "DTLS; run provision-keys --port <rom>",
                boot,
            )

    def _power_off_locked(self) -> None:
        """Firmware off (motors stopped, relay coils off); the network answers nothing."""
        with self.lock:
            if self.firmware is not None:
                self.firmware.shutdown()
            self.firmware = None
            self.download_mode = True
            # the radio is down while the chip is held in reset / download mode
            assert self._stack is not None
            self._stack = NetStack(
                self.clock,
                _DeadTarget(self._stack.dispatcher.target.status()),
                None,
                NetConfig(),
            )
            if self.net is not None:
                self.net.stack = self._stack
                self.net.telemetry_dest = None
            # the chips reset with the board's supply
            self.sim.mcp.power_on_reset()
            self.sim.ina.reset()
            self.sim.imu.power_on()

    def power_off(self) -> None:
        """The board's supply cut (a bench's supply switch): firmware off, radio down, until
        :meth:`power_on`."""
        with self.lock:
            self._power_off_locked()
            self.flash.flush()

    def power_on(self) -> Firmware | None:
        """Supply back: boot from flash, as after a power cycle."""
        with self.lock:
            return self._boot_locked()

    def power_cycle(self) -> Firmware | None:
        """Cut power and boot again from the flash (NVS is read afresh; injected physical
        faults such as a welded relay survive, as on the bench)."""
        with self.lock:
            self._power_off_locked()
            self.flash.flush()
            return self._boot_locked()

    # -- the ROM port --------------------------------------------------------------------------
    def _rom_connected(self) -> None:
        # called by the loader under the board lock, before any command is read
        self.rom_sessions += 1
        self._ensure_download_mode()

    def _ensure_download_mode(self) -> None:
        if not self.download_mode:
            log.warning("ROM loader active: board held in download mode (firmware stopped)")
            self._power_off_locked()

    def _rom_event(self, event: Event) -> None:
        if isinstance(event, FlashWritten | FlashErased):
            self.rom_flash_writes += 1

    def _rom_reset(self, event: Event) -> None:
        log.warning("ROM loader reset (%s): booting the firmware", event)
        self._request_reboot()

    def _rom_disconnected(self) -> None:
        with self.lock:
            if not self._flash_closed:
                self.flash.flush()
            session = self.rom_sessions
        # esptool's default --after is hard-reset (handled by _rom_reset); provision-keys
        # uses no-reset, after which the bench's operator would press EN: the emulator does
        # that when the client goes away, unless the next client has already opened the port
        # by the time the reboot runs (it is queued): booting then would run the firmware,
        # and its NVS cache, under the new client's flash writes.
        self._request_reboot(unless_new_session_after=session)

    def _request_reboot(self, unless_new_session_after: int | None = None) -> None:
        if self._stopping:
            return
        with contextlib.suppress(ExecutorStopped):
            self.executor.submit(lambda: self._reboot_from_download(unless_new_session_after))

    def _reboot_from_download(self, unless_new_session_after: int | None = None) -> None:
        with self.lock:
            if (unless_new_session_after is not None
                    and self.rom_sessions != unless_new_session_after):
                log.info("a new ROM client opened the port: the board stays in download mode")
                return
            if self.download_mode and self._started and not self._stopping:
                log.warning("leaving download mode: booting the firmware from flash")
                self.flash.flush()
                self._boot_locked()

    # -- the UART ------------------------------------------------------------------------------
    def _uart_received(self, data: bytes) -> None:
        self.uart_rx_bytes += len(data)
        if self.uart_rx_handlers and self.executor.running:
            handlers = list(self.uart_rx_handlers)

            def deliver() -> None:
                for handler in handlers:
                    handler(data)

            self.executor.submit(deliver)

    def uart_write(self, data: bytes) -> None:
        """Bytes from the firmware's UART toward the host (the micro-ROS node writes here)."""
        if self.uart is not None:
            self.uart.write(data)

    # -- events --------------------------------------------------------------------------------
    def _record(self, boot: int, t: Transition) -> None:
        self._event_seq += 1
        self.events.append(
            SafetyEvent(
                seq=self._event_seq,
                boot=boot,
                t_us=t.t_us,
                from_state=t.from_state.value,
                to_state=t.to_state.value,
                reason=t.reason.value,
                source=t.source,
                detail=t.detail,
            )
        )
        log.info("safety: %s", t.describe())
        with self.transitions:
            self.transitions.notify_all()

    @property
    def event_seq(self) -> int:
        """The newest safety transition's sequence number (0: none yet)."""
        return self._event_seq

    def events_since(self, seq: int) -> list[dict[str, Any]]:
        return [e.to_json() for e in self.events if e.seq > seq]


class _DeadTarget:
    """The control target while the board is off: refuses everything, reports the last state."""

    def __init__(self, last: TargetStatus) -> None:
        self._last = last

    def cmd_vel(self, source: str, vx_mps: float, vy_mps: float, wz_radps: float) -> ResultCode:
        return ResultCode.NOT_NORMAL

    def request_reset(self, source: str) -> ResultCode:
        return ResultCode.NOT_NORMAL

    def confirm_reset(self, source: str) -> ResultCode:
        return ResultCode.NOT_NORMAL

    def set_speed_limit(self, source: str, speed_limit_mps: float) -> ResultCode:
        return ResultCode.NOT_NORMAL

    def soft_stop(self, source: str) -> ResultCode:
        return ResultCode.NOT_NORMAL

    def status(self) -> TargetStatus:
        return self._last
