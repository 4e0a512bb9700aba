"""Targets from labgrid places: acquire a place through the coordinator, turn its resources
into the rig's board target, release it on every way out.

Locks go through ``labgrid-client acquire`` / ``release`` (labgrid's own checks and
messages, never ``--kick``: a place someone else holds is waited for or skipped, never
stolen). The resources come from ``labgrid-client env`` and are built with labgrid's target
factory, so every class (the rig's ``RigBoardNetwork`` included, registered by importing
:mod:`rig.lab.resources`, or by an environment file's ``imports:``) is checked the labgrid way.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import yaml

from rig.errors import UserError
from rig.target import ReadyInfo, TargetError, format_board_spec, parse_board_spec

DEFAULT_COORDINATOR = "127.0.0.1:20408"  # labgrid's own default
CLIENT_TIMEOUT_S = 60.0
# pyserial's RFC 2217 client waits for an answer to every modem-line change; ser2net on a
# pty (and labgrid's own serial driver) does not give one, so the rig asks it not to wait
RFC2217_OPTIONS = "?ign_set_control"


class PlaceBusy(TargetError):
    """The place is acquired by someone else (or by an earlier run of ours)."""


class LabError(TargetError):
    """The coordinator could not be reached, or a place is unknown or incomplete."""


def labgrid_tool(name: str) -> str:
    """A labgrid console script: the one installed beside this Python, else on PATH."""
    beside = Path(sys.executable).parent / name
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise LabError(f"{name} is not installed: pip install 'labgrid>=26'")
    return found


def coordinator_address(coordinator: str | None = None, lg_env: str | None = None,
                        env: Mapping[str, str] | None = None) -> str:
    """labgrid's order: --coordinator, the environment file's ``coordinator_address``
    option, $LG_COORDINATOR, 127.0.0.1:20408."""
    env = os.environ if env is None else env
    if coordinator:
        return coordinator
    lg_env = lg_env or env.get("LG_ENV")
    if lg_env:
        option = load_environment(lg_env).config.get_option("coordinator_address", "")
        if option:
            return str(option)
    return env.get("LG_COORDINATOR") or DEFAULT_COORDINATOR


def load_environment(path: str) -> Any:
    """A user's labgrid environment file (its ``imports:`` run, as labgrid runs them)."""
    from labgrid.environment import Environment

    if not Path(path).is_file():
        raise LabError(f"labgrid environment file {path} does not exist")
    try:
        return Environment(config_file=path)
    except Exception as exc:  # labgrid raises its own config errors, yaml's, ImportError...
        raise LabError(f"labgrid environment file {path}: {exc}") from None


class LabClient:
    """``labgrid-client`` against one coordinator."""

    def __init__(self, coordinator: str, env: Mapping[str, str] | None = None) -> None:
        self.coordinator = coordinator
        base = dict(os.environ if env is None else env)
        # with LG_ENV set, labgrid-client acquires the env file's places instead of -p's
        base.pop("LG_ENV", None)
        base.pop("LG_PLACE", None)
        self.env = base

    def run(self, *args: str, place: str | None = None,
            timeout_s: float = CLIENT_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
        cmd = [labgrid_tool("labgrid-client"), "-x", self.coordinator]
        if place is not None:
            cmd += ["-p", place]
        try:
            return subprocess.run([*cmd, *args], capture_output=True, text=True,
                                  timeout=timeout_s, env=self.env, stdin=subprocess.DEVNULL,
                                  check=False)
        except subprocess.TimeoutExpired:
            raise LabError(f"labgrid-client {' '.join(args)} did not answer within "
                           f"{timeout_s:g} s (coordinator {self.coordinator})") from None

    def check(self, *args: str, place: str | None = None) -> str:
        proc = self.run(*args, place=place)
        if proc.returncode != 0:
            raise LabError(f"labgrid-client {' '.join(args)}"
                           f"{f' (place {place})' if place else ''}: {last_line(proc)}")
        return proc.stdout

    def identity(self) -> str:
        """``host/user`` as labgrid-client reports the holder ($LG_HOSTNAME, $LG_USERNAME)."""
        import getpass
        import socket

        return (f"{self.env.get('LG_HOSTNAME') or socket.gethostname()}/"
                f"{self.env.get('LG_USERNAME') or getpass.getuser()}")

    def places(self) -> list[str]:
        return [line.strip() for line in self.check("places").splitlines() if line.strip()]

    def resources(self) -> list[str]:
        return [line.strip() for line in self.check("resources").splitlines() if line.strip()]

    def try_acquire(self, place: str) -> str | None:
        """Acquire ``place``: None if we hold it now, else why not (labgrid's words)."""
        proc = self.run("acquire", place=place)
        if proc.returncode == 0:
            return None
        why = last_line(proc)
        if "already acquired" in why:
            return why
        raise LabError(f"cannot acquire place {place}: {why}")

    def release(self, place: str) -> None:
        proc = self.run("release", place=place)
        if proc.returncode != 0 and "is not acquired" not in last_line(proc):
            raise LabError(f"cannot release place {place}: {last_line(proc)}")

    def acquired_by(self, place: str) -> str | None:
        """Who holds ``place`` (``host/user``), from ``labgrid-client show``; None: free."""
        for line in self.check("show", place=place).splitlines():
            key, _, value = line.strip().partition(":")
            if key == "acquired":
                value = value.strip()
                return None if value in ("", "None") else value
        return None

    def target_config(self, place: str) -> list[dict[str, Any]]:
        """The acquired place's resources as labgrid's env file lists them."""
        doc = yaml.safe_load(self.check("env", place=place))
        try:
            resources = doc["targets"][place]["resources"]
        except (TypeError, KeyError):
            raise LabError(f"labgrid-client env for place {place} lists no resources") from None
        return list(resources)


def last_line(proc: subprocess.CompletedProcess[str]) -> str:
    lines = [line for line in (proc.stderr + proc.stdout).splitlines() if line.strip()]
    return (lines[-1] if lines else f"exit status {proc.returncode}").removeprefix(
        "labgrid-client: ")


def serial_url(resource: Any) -> str:
    """A labgrid NetworkSerialPort as the pyserial URL esptool and the rig open."""
    host, port = str(resource.host), int(resource.port)
    if resource.protocol == "rfc2217":
        return f"rfc2217://{host}:{port}{RFC2217_OPTIONS}"
    if resource.protocol == "raw":
        return f"socket://{host}:{port}"
    raise LabError(f"serial port {resource.name}: labgrid protocol {resource.protocol!r} is "
                   "neither rfc2217 nor raw")


def board_info(place: str, resources: list[dict[str, Any]]) -> ReadyInfo:
    """A place's resources (labgrid env entries) -> the rig's board ReadyInfo, each built
    and checked by labgrid's target factory."""
    from labgrid.factory import target_factory
    from labgrid.target import Target as LabgridTarget

    from rig.lab.resources import RigBoardNetwork  # importing it registers it with labgrid

    target = LabgridTarget(place)
    built: dict[str, Any] = {}
    for entry in resources:
        ((cls, args),) = entry.items()
        args = dict(args or {})
        name = str(args.pop("name", cls))
        try:
            built[name] = target_factory.make_resource(target, cls, name, args)
        except Exception as exc:  # unknown class, bad attribute (labgrid's errors)
            raise LabError(f"place {place}: resource {name} ({cls}): {exc}") from None
    networks = [r for r in built.values() if isinstance(r, RigBoardNetwork)]
    if len(networks) != 1 or "uart" not in built:
        raise LabError(f"place {place} needs one RigBoardNetwork and a serial port named "
                       f"'uart'; it has {sorted(built)} (docs/labgrid.md)")
    net = networks[0]
    fields: dict[str, object] = {
        "uart": serial_url(built["uart"]),
        "rom": serial_url(built["rom"]) if "rom" in built else None,
        "host": net.host, "dtls_port": net.dtls_port, "command_port": net.command_port,
        "telemetry_port": net.telemetry_port, "bench": net.bench or None,
        "mac": net.mac or None, "hooks": bool(net.hooks),
    }
    info = parse_board_spec(format_board_spec(fields).removeprefix("board:"))
    return ReadyInfo(info.mac, info.uart, info.rom, info.dtls_port, info.command_port,
                     info.telemetry_port, info.control, info.host,
                     {**info.extra, "labgrid_place": place})


@dataclass
class PlaceLock:
    """One place held for a run: acquired once, released on exit, Ctrl-C, SIGTERM or an
    exception (atexit and signal handlers besides the caller's ``with``)."""

    client: LabClient
    place: str
    held: bool = False
    _atexit: Callable[[], None] | None = field(default=None, repr=False)

    def acquire(self, wait_s: float = 0.0, poll_s: float = 1.0,
                sleep: Callable[[float], None] = time.sleep,
                clock: Callable[[], float] = time.monotonic) -> None:
        """Acquire, waiting up to ``wait_s`` while someone else holds it (then PlaceBusy)."""
        deadline = clock() + wait_s
        while True:
            try:
                why = self.client.try_acquire(self.place)
            except BaseException:
                # Ctrl-C (or a timeout) mid-acquire: the coordinator may have given us the
                # place before labgrid-client died; if it is ours, give it back
                with contextlib.suppress(Exception):
                    if self.client.acquired_by(self.place) == self.client.identity():
                        self.client.release(self.place)
                raise
            if why is None:
                self.held = True
                self._atexit = self.release
                atexit.register(self._atexit)
                return
            if clock() >= deadline:
                raise PlaceBusy(f"place {self.place}: {why}"
                                + (f" (waited {wait_s:g} s)" if wait_s else ""))
            sleep(poll_s)

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        if self._atexit is not None:
            atexit.unregister(self._atexit)
            self._atexit = None
        self.client.release(self.place)


class HeldPlaces:
    """The places of one run: acquire each (wait or skip a busy one), release all on exit.
    SIGTERM and SIGHUP become SystemExit while held, so ``finally`` blocks run."""

    def __init__(self, client: LabClient, places: list[str], wait_s: float = 0.0,
                 on_busy: str = "fail") -> None:
        if on_busy not in ("fail", "skip"):
            raise UserError(f"on_busy must be fail or skip, not {on_busy!r}")
        self.client = client
        self.places = places
        self.wait_s = wait_s
        self.on_busy = on_busy
        self.locks: list[PlaceLock] = []
        self.skipped: dict[str, str] = {}
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> HeldPlaces:
        for sig in (signal.SIGTERM, signal.SIGHUP):
            self._previous[sig] = signal.signal(sig, _exit_on_signal)
        try:
            for place in self.places:
                lock = PlaceLock(self.client, place)
                try:
                    lock.acquire(self.wait_s)
                except PlaceBusy as exc:
                    if self.on_busy != "skip":
                        raise
                    self.skipped[place] = str(exc)
                    continue
                self.locks.append(lock)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        errors = []
        for lock in self.locks:
            try:
                lock.release()
            except TargetError as err:
                errors.append(str(err))
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        if errors:
            raise LabError("; ".join(errors))

    def infos(self) -> dict[str, ReadyInfo]:
        return {lock.place: board_info(lock.place, self.client.target_config(lock.place))
                for lock in self.locks}


def _exit_on_signal(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def held_place(place: str, coordinator: str | None = None, lg_env: str | None = None,
               wait_s: float = 0.0) -> Iterator[ReadyInfo]:
    """One place acquired and resolved for the length of the ``with``."""
    client = LabClient(coordinator_address(coordinator, lg_env))
    with HeldPlaces(client, [place], wait_s) as held:
        yield held.infos()[place]


def board_spec(info: ReadyInfo) -> str:
    """The ``board:...`` string of a resolved place (what ``rig bench`` hands pytest)."""
    return format_board_spec({
        "uart": info.uart, "rom": info.rom, "host": info.host, "dtls_port": info.dtls_port,
        "command_port": info.command_port, "telemetry_port": info.telemetry_port,
        "bench": info.extra.get("bench"), "faults": info.extra.get("faults"),
        "mac": info.mac or None, "hooks": bool(info.extra.get("hooks")),
    })


def hold_for_process(place: str, coordinator: str | None = None,
                     lg_env: str | None = None) -> ReadyInfo:
    """Acquire ``place`` until this process exits (commands that take one ``--target``):
    released at exit, on Ctrl-C and SIGTERM (SystemExit, then atexit), and on an error here."""
    client = LabClient(coordinator_address(coordinator, lg_env))
    held = HeldPlaces(client, [place]).__enter__()
    try:
        info = held.infos()[place]
    except BaseException:
        held.__exit__()
        raise
    atexit.register(held.__exit__)
    return info
