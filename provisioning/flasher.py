"""Talks to a board's ROM loader through esptool 5.x (used as a library): MAC, flash read/write.

One connection serves the whole provisioning run (MAC, partition table, NVS read, write,
read-back). Knows nothing of NVS contents, keys or credentials: it moves opaque bytes, and
esptool's own output is captured (never echoed unless asked) so nothing it prints can carry
data it was given.
"""

from __future__ import annotations

import array
import fcntl
import hashlib
import io
import termios
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol

import serial
from esp_pylib.logger import EspLog, EspLogBase
from esptool.cmds import attach_flash, connect_esp, detect_flash_size, run_stub
from esptool.loader import ESPLoader
from esptool.util import FatalError, flash_size_bytes
from serial.urlhandler import protocol_socket

from provisioning.errors import BoardError
from provisioning.identity import MacAddress

CHIP = "esp32s3"
ROM_BAUD = 115200
BEFORE_MODES = ("default-reset", "usb-reset", "no-reset", "no-reset-no-sync")
AFTER_MODES = ("no-reset", "hard-reset", "soft-reset")

KEY_BLOCK_COUNT = 6
FIRST_KEY_BLOCK = 4  # espefuse's block number of BLOCK_KEY0

ProgressFn = Callable[[int, int], None]
"""Called with (bytes done, bytes total) while flashing or reading back."""
LogFn = Callable[[str], None]


class Board(Protocol):
    """What provisioning needs from a board; esptool implements it, tests fake it."""

    @property
    def mac(self) -> MacAddress: ...

    def read_flash(self, offset: int, length: int, progress: ProgressFn | None = None) -> bytes: ...

    def write_flash(self, offset: int, data: bytes, progress: ProgressFn | None = None) -> None: ...

    def flash_md5(self, offset: int, length: int) -> str: ...

    @property
    def flash_size(self) -> int: ...

    def flash_encryption_enabled(self) -> bool: ...

    def write_flash_encrypted(
        self, offset: int, data: bytes, progress: ProgressFn | None = None
    ) -> None:
        """Write through the chip's flash-encryption engine (esptool's ``--encrypt``)."""
        ...

    def efuse_key_blocks(self) -> tuple[KeyBlockState, ...]:
        """The six eFuse key blocks as espefuse reads them."""
        ...

    def burn_hmac_key(self, block: int, key: bytes) -> None:
        """espefuse ``burn-key BLOCK_KEYn KEY HMAC_UP`` (read- and write-protected)."""
        ...


@dataclass(frozen=True)
class KeyBlockState:
    """What espefuse reads of eFuse key block BLOCK_KEY``index`` (never its bits)."""

    index: int
    purpose: str  # espefuse's name: USER, HMAC_UP, XTS_AES_128_KEY, ...
    unused: bool  # purpose USER, no bit set, neither read- nor write-protected
    read_protected: bool
    reads_as_zeros: bool


class _CaptureLog(EspLogBase):
    """esptool's logger while we drive it: lines go to ``sink`` (verbose mode) or nowhere."""

    def __init__(self, sink: LogFn | None) -> None:
        self.sink = sink

    def _emit(self, prefix: str, args: tuple[Any, ...]) -> None:
        if self.sink is not None:
            text = " ".join(str(a) for a in args).strip()
            if text:
                self.sink(f"esptool: {prefix}{text}")

    def print(self, *args: Any, **kwargs: Any) -> None:
        self._emit("", args)

    def err(self, *args: Any, suggestion: str | None = None) -> None:
        self._emit("error: ", args)

    def warn(self, *args: Any, suggestion: str | None = None) -> None:
        self._emit("warning: ", args)

    def note(self, *args: Any) -> None:
        self._emit("note: ", args)

    def hint(self, *args: Any) -> None:
        self._emit("hint: ", args)

    def debug(self, *args: Any) -> None:
        pass

    def set_verbosity(self, mode: int | str) -> None:
        pass

    def progress_bar(
        self,
        cur_iter: int,
        total_iters: int,
        prefix: str = "",
        suffix: str = "",
        bar_length: int = 30,
    ) -> None:
        pass


@contextmanager
def captured_esptool_log(sink: LogFn | None) -> Iterator[None]:
    previous = EspLog.instance
    EspLog.set_logger(_CaptureLog(sink))
    try:
        yield
    finally:
        EspLog.instance = previous


class _SocketPort(protocol_socket.Serial):
    """pyserial's ``socket://`` port, but ``in_waiting`` counts the bytes queued (FIONREAD).

    pyserial's own answers 1 whenever anything is there, so esptool's SLIP reader takes a
    reply a byte per call: reading 24 KiB of flash cost seconds of host CPU."""

    @property
    def in_waiting(self) -> int:
        sock = getattr(self, "_socket", None)
        if sock is None:
            return 0
        queued = array.array("i", [0])
        try:
            fcntl.ioctl(sock.fileno(), termios.FIONREAD, queued)
        except OSError:
            return int(super().in_waiting)
        return int(queued[0])


@dataclass(frozen=True)
class BoardInfo:
    mac: MacAddress
    chip: str
    stub: bool
    flash_size: int


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0].rstrip(".") if text else type(exc).__name__


class EsptoolBoard:
    """An ESP32-S3 in download mode on ``port`` (device path or pyserial URL).

    Use as a context manager. ``stub=True`` uploads esptool's flasher stub and falls back to
    the bare ROM loader if the stub does not start.
    """

    def __init__(
        self,
        port: str,
        baud: int | None = None,
        *,
        stub: bool = True,
        before: str = "no-reset",
        after: str = "no-reset",
        log: LogFn | None = None,
    ) -> None:
        if before not in BEFORE_MODES:
            raise ValueError(f"before must be one of {BEFORE_MODES}")
        if after not in AFTER_MODES:
            raise ValueError(f"after must be one of {AFTER_MODES}")
        self.port = port
        self.baud = baud
        self.want_stub = stub
        self.before = before
        self.after = after
        self.log = log
        self._esp: ESPLoader | None = None
        self._info: BoardInfo | None = None
        self._log_cm: Any = None

    # -- connection ---------------------------------------------------------------

    def __enter__(self) -> EsptoolBoard:
        self._log_cm = captured_esptool_log(self.log)
        self._log_cm.__enter__()
        try:
            self._connect()
        except BaseException:
            self._close_port()
            self._log_cm.__exit__(None, None, None)
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc is None:
                self._reset_after()
        finally:
            self._close_port()
            self._log_cm.__exit__(None, None, None)

    def _open(self) -> ESPLoader:
        try:
            esp: ESPLoader = connect_esp(
                port=self.port, chip=CHIP, initial_baud=ROM_BAUD, before=self.before
            )
        except (FatalError, serial.SerialException, OSError) as exc:
            raise BoardError(
                f"cannot connect to an ESP32-S3 ROM loader on {self.port}: {_describe(exc)}; "
                "check the port and that the board is in download mode"
            ) from None
        if type(esp._port) is protocol_socket.Serial:
            esp._port.__class__ = _SocketPort
        return esp

    def _connect(self) -> None:
        esp = self._open()
        stub = False
        if esp.sync_stub_detected and esp.STUB_CLASS is not None:
            # An earlier session left esptool's stub running (no reset since): the board no
            # longer speaks the bare ROM protocol, whatever --no-stub asked for.
            if self.log:
                self.log("flasher stub already running on the board (no reset since last use)")
            esp = esp.STUB_CLASS(esp)
            stub = True
        elif self.want_stub:
            try:
                esp = run_stub(esp)
                stub = bool(esp.IS_STUB)
            except (FatalError, serial.SerialException, OSError) as exc:
                if self.log:
                    self.log(f"flasher stub did not start ({_describe(exc)}); using the ROM loader")
                self._esp = esp
                self._close_port()
                esp = self._open()
        self._esp = esp
        try:
            if self.baud and self.baud != ROM_BAUD:
                esp.change_baud(self.baud)
            attach_flash(esp)
            size_name = detect_flash_size(esp) or "4MB"
            flash_size = flash_size_bytes(size_name)
            esp.flash_set_parameters(flash_size)
            mac = MacAddress(bytes(esp.read_mac()))
        except (FatalError, serial.SerialException, OSError, ValueError) as exc:
            raise BoardError(
                f"the board on {self.port} stopped answering: {_describe(exc)}"
            ) from None
        self._info = BoardInfo(mac=mac, chip=str(esp.CHIP_NAME), stub=stub, flash_size=flash_size)

    def _reset_after(self) -> None:
        esp = self._esp
        if esp is None or self.after == "no-reset":
            return
        try:
            if self.after == "hard-reset":
                esp.hard_reset()
            else:
                if esp.IS_STUB:
                    esp.soft_reset(False)
                else:
                    esp.run()
        except (FatalError, serial.SerialException, OSError) as exc:
            if self.log:
                self.log(f"reset after provisioning failed ({_describe(exc)}); reset the board")

    def _close_port(self) -> None:
        esp = self._esp
        self._esp = None
        if esp is not None and esp._port is not None:
            with suppress(serial.SerialException, OSError):
                esp._port.close()

    # -- Board protocol -----------------------------------------------------------

    @property
    def info(self) -> BoardInfo:
        if self._info is None:
            raise RuntimeError("EsptoolBoard is used outside its `with` block")
        return self._info

    @property
    def mac(self) -> MacAddress:
        return self.info.mac

    def _loader(self) -> ESPLoader:
        if self._esp is None:
            raise RuntimeError("EsptoolBoard is used outside its `with` block")
        return self._esp

    def read_flash(self, offset: int, length: int, progress: ProgressFn | None = None) -> bytes:
        esp = self._loader()

        def report(done: int, total: int, _offset: int) -> None:
            if progress is not None:
                progress(done, total)

        data: bytes = esp.read_flash(offset, length, report)
        if len(data) != length:
            raise FatalError(f"read {len(data)} bytes instead of {length}")
        return data

    @property
    def flash_size(self) -> int:
        return self.info.flash_size

    def flash_encryption_enabled(self) -> bool:
        return bool(self._loader().get_flash_encryption_enabled())

    def write_flash_encrypted(
        self, offset: int, data: bytes, progress: ProgressFn | None = None
    ) -> None:
        """The chip encrypts ``data`` with its eFuse key as it writes (esptool ``--encrypt``)."""
        if len(data) % 16 or offset % 16:
            raise FatalError("encrypted writes are 16-byte aligned")
        self.write_flash(offset, data, progress, encrypted=True)

    def write_flash(
        self,
        offset: int,
        data: bytes,
        progress: ProgressFn | None = None,
        encrypted: bool = False,
    ) -> None:
        """Erase and write ``data`` at ``offset`` (compressed when the stub runs)."""
        esp = self._loader()
        block = esp.FLASH_WRITE_SIZE
        total = len(data)
        if esp.IS_STUB:
            packed = zlib.compress(data, 9)
            blocks = esp.flash_defl_begin(total, len(packed), offset, encrypted_write=encrypted)
            inflater = zlib.decompressobj()
            done = 0
            for seq in range(blocks):
                chunk = packed[seq * block : (seq + 1) * block]
                done += len(inflater.decompress(chunk))
                esp.flash_defl_block(chunk, seq)
                if progress is not None:
                    progress(min(done, total), total)
            # The stub acknowledges the end only after the last block reached the flash.
            esp.flash_defl_finish(reboot=False)
        else:
            blocks = esp.flash_begin(total, offset, encrypted_write=encrypted)
            for seq in range(blocks):
                chunk = data[seq * block : (seq + 1) * block]
                esp.flash_block(chunk + b"\xff" * (block - len(chunk)), seq)
                if progress is not None:
                    progress(min((seq + 1) * block, total), total)

    def flash_md5(self, offset: int, length: int) -> str:
        return str(self._loader().flash_md5sum(offset, length)).lower()

    def _efuse_commands(self) -> Any:
        """espefuse's commands on this connection (it reads every eFuse block first)."""
        from espefuse import init_commands  # imported only when eFuses are needed

        return init_commands(esp=self._loader(), do_not_confirm=True)

    def efuse_key_blocks(self) -> tuple[KeyBlockState, ...]:
        efuses = self._efuse_commands().efuses
        out = []
        for n in range(KEY_BLOCK_COUNT):
            block = efuses.blocks[FIRST_KEY_BLOCK + n]
            purpose = efuses[f"KEY_PURPOSE_{n}"]
            zeros = bool(block.get_bitstring().all(False))
            readable = bool(block.is_readable())
            name = str(purpose.get())
            out.append(KeyBlockState(
                index=n,
                purpose=name,
                unused=name == "USER" and zeros and readable and bool(block.is_writeable())
                and bool(purpose.is_writeable()),
                read_protected=not readable,
                reads_as_zeros=zeros,
            ))  # fmt: skip
        return tuple(out)

    def burn_hmac_key(self, block: int, key: bytes) -> None:
        # espefuse prints "??" for every key byte unless asked to show it; its output is
        # captured anyway
        self._efuse_commands().burn_key(
            [f"BLOCK_KEY{block}"], [io.BytesIO(key)], ["HMAC_UP"], show_sensitive_info=False
        )


def md5_hex(data: bytes) -> str:
    return hashlib.md5(data).hexdigest()


BOARD_ERRORS: tuple[type[BaseException], ...] = (FatalError, serial.SerialException, OSError)
"""What a dropped link or a refusing loader raises while a run is under way."""
