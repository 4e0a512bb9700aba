"""Holding labgrid places: acquire through the coordinator, always release.

Shared by ``provision-keys`` and the ``rig`` commands (``rig`` may import provisioning, never
the reverse), so every tool that takes ``labgrid:PLACE`` holds places one way. Locks go through
``labgrid-client acquire`` / ``release`` (labgrid's own checks and messages, never ``--kick``:
a place someone else holds is waited for or refused, never stolen). A command holds its places
for the life of its click context (released when the command ends, on Ctrl-C, SIGTERM, SIGHUP
and an exception), or until the process exits outside click.
"""

from __future__ import annotations

import atexit
import contextlib
import fnmatch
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
from typing import Any, TypeVar

import click
import yaml

from provisioning.errors import UsageError, UserError

DEFAULT_COORDINATOR = "127.0.0.1:20408"  # labgrid's own default
CLIENT_TIMEOUT_S = 60.0
# pyserial's RFC 2217 client waits for an answer to every modem-line change; ser2net on a
# pty (and labgrid's own serial driver) does not give one, so the rig asks it not to wait
RFC2217_OPTIONS = "?ign_set_control"


class LabError(UserError):
    """The coordinator could not be reached, or a place is unknown or incomplete."""


class PlaceBusy(LabError):
    """The place is acquired by someone else (or by an earlier run of ours)."""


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
        # a line is the name, then its aliases and comment
        return [line.split()[0] for line in self.check("places").splitlines() if line.strip()]

    def holders(self) -> dict[str, str | None]:
        """Every place with who holds it (``host/user``) or None, in one call."""
        out: dict[str, str | None] = {}
        current = None
        for line in self.check("-v", "places").splitlines():
            if line.startswith("Place '") and line.rstrip().endswith("':"):
                current = line.rstrip()[len("Place '"):-2]
                out[current] = None
            elif current is not None and line.strip().startswith("acquired:"):
                value = line.strip().removeprefix("acquired:").strip()
                out[current] = None if value in ("", "None") else value
        return out

    def place_tags(self) -> dict[str, dict[str, str]]:
        """Every place with its tags (``labgrid-client -v places``, one call)."""
        out: dict[str, dict[str, str]] = {}
        current: dict[str, str] | None = None
        for line in self.check("-v", "places").splitlines():
            if line.startswith("Place '") and line.rstrip().endswith("':"):
                current = out.setdefault(line.rstrip()[len("Place '"):-2], {})
            elif current is not None and line.strip().startswith("tags:"):
                # labgrid's tag keys and values are [a-z0-9_] (TAG_KEY / TAG_VAL)
                for pair in line.strip().removeprefix("tags:").split(","):
                    key, _, value = pair.strip().partition("=")
                    if key:
                        current[key] = value
        return out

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
    return network_serial_url(str(resource.name), str(resource.host), int(resource.port),
                              str(resource.protocol))


def network_serial_url(name: str, host: str, port: int, protocol: str = "rfc2217") -> str:
    """A NetworkSerialPort's attributes (labgrid's default protocol: rfc2217) as a URL."""
    if protocol == "rfc2217":
        return f"rfc2217://{host}:{port}{RFC2217_OPTIONS}"
    if protocol == "raw":
        return f"socket://{host}:{port}"
    raise LabError(f"serial port {name}: labgrid protocol {protocol!r} is neither rfc2217 "
                   "nor raw")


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
            except LabError as err:
                errors.append(str(err))
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        if errors:
            raise LabError("; ".join(errors))


def _exit_on_signal(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


# -- place patterns and tags -----------------------------------------------------------------

def is_pattern(spec: str) -> bool:
    """``bench-*`` (fnmatch over the coordinator's places) or ``tag=KEY=VALUE[,KEY=VALUE]``."""
    return spec.startswith("tag=") or any(c in spec for c in "*?[")


def parse_tags(spec: str) -> dict[str, str]:
    """``tag=KEY=VALUE[,KEY=VALUE...]`` -> the tags a place must carry (all of them)."""
    tags: dict[str, str] = {}
    for pair in spec.removeprefix("tag=").split(","):
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"labgrid:{spec}: a tag is KEY=VALUE (labgrid-client set-tags), "
                             f"not {pair!r}")
        tags[key] = value
    return tags


def match_places(spec: str, places: Mapping[str, Mapping[str, str]]) -> list[str]:
    """The places (name -> tags) a pattern or tag match names, sorted; none is an error."""
    if spec.startswith("tag="):
        want = parse_tags(spec)
        found = [name for name, tags in places.items()
                 if all(tags.get(k) == v for k, v in want.items())]
    else:
        found = [name for name in places if fnmatch.fnmatchcase(name, spec)]
    if not found:
        raise LabError(f"labgrid:{spec} matches no place of the coordinator (it has: "
                       f"{', '.join(sorted(places)) or 'none'})")
    return sorted(found)


def expand_places(client: LabClient, specs: list[str]) -> list[str]:
    """Place names, patterns and tag matches -> place names in order, each once."""
    listed: dict[str, dict[str, str]] | None = None
    out: list[str] = []
    for spec in specs:
        if not spec:
            raise UsageError("labgrid: needs a place: labgrid:PLACE, labgrid:'bench-*' or "
                             "labgrid:tag=KEY=VALUE")
        if is_pattern(spec):
            if listed is None:
                listed = client.place_tags()
            out.extend(match_places(spec, listed))
        else:
            out.append(spec)
    return list(dict.fromkeys(out))


# -- one context manager for every command ---------------------------------------------------

META_KEY = "labgrid.options"


@dataclass(frozen=True)
class LabOptions:
    """Where the coordinator is and how long to wait for a held place (a command's options)."""

    coordinator: str | None = None
    lg_env: str | None = None
    wait_s: float = 0.0


def _store(name: str) -> Callable[[click.Context, click.Parameter, Any], Any]:
    def callback(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        if value is not None:
            ctx.meta[f"{META_KEY}.{name}"] = value
        return value
    return callback


F = TypeVar("F", bound=Callable[..., Any])


def lab_options(fn: F) -> F:
    """``--coordinator``, ``--lg-env`` and ``--place-wait`` for a command that takes a
    ``labgrid:PLACE`` target; they go to the click context, not the command's arguments."""
    for decorator in (
        click.option("--place-wait", type=click.FloatRange(0, 86400), default=None,
                     expose_value=False, callback=_store("wait_s"), metavar="S",
                     help="labgrid: seconds to wait for a place someone else holds "
                     "(default 0: refused at once)."),
        click.option("--lg-env", default=None, expose_value=False, callback=_store("lg_env"),
                     metavar="FILE", help="labgrid environment file (default $LG_ENV)."),
        click.option("--coordinator", default=None, expose_value=False,
                     callback=_store("coordinator"), metavar="HOST:PORT",
                     help="labgrid coordinator (default: --lg-env's coordinator_address, "
                     "$LG_COORDINATOR, 127.0.0.1:20408)."),
    ):
        fn = decorator(fn)
    return fn


def current_options() -> LabOptions:
    ctx = click.get_current_context(silent=True)
    meta = ctx.meta if ctx is not None else {}
    return LabOptions(meta.get(f"{META_KEY}.coordinator"), meta.get(f"{META_KEY}.lg_env"),
                      float(meta.get(f"{META_KEY}.wait_s") or 0.0))


@contextlib.contextmanager
def holding(specs: list[str], options: LabOptions | None = None, on_busy: str = "fail",
            one: bool = False,
            client: LabClient | None = None) -> Iterator[tuple[LabClient, HeldPlaces]]:
    """The places named (names, patterns, tag matches) acquired for the ``with``, released
    on every way out. Yields the client and the held places. ``one``: the specs must name
    exactly one place (a command that drives one board), checked before any is acquired."""
    options = options or current_options()
    if client is None:
        client = LabClient(coordinator_address(options.coordinator, options.lg_env))
    places = expand_places(client, specs)
    if one and len(places) != 1:
        raise UsageError(f"labgrid:{','.join(specs)} names {len(places)} places "
                         f"({', '.join(places)}); this command takes one board")
    with HeldPlaces(client, places, options.wait_s, on_busy) as held:
        yield client, held


def hold_for_command(specs: list[str], one: bool = False,
                     client: LabClient | None = None) -> tuple[LabClient, HeldPlaces]:
    """:func:`holding` for the rest of the running click command (``ctx.with_resource``:
    released when the command returns or raises, Ctrl-C included); outside click, until the
    process exits (atexit)."""
    manager = holding(specs, one=one, client=client)
    ctx = click.get_current_context(silent=True)
    if ctx is not None:
        return ctx.with_resource(manager)
    got = manager.__enter__()
    atexit.register(manager.__exit__, None, None, None)
    return got


def env_entries(client: LabClient, place: str) -> dict[str, tuple[str, dict[str, Any]]]:
    """The acquired place's resources as ``labgrid-client env`` lists them:
    name -> (class, attributes)."""
    out: dict[str, tuple[str, dict[str, Any]]] = {}
    for entry in client.target_config(place):
        if not isinstance(entry, dict) or len(entry) != 1:
            raise LabError(f"place {place}: labgrid-client env gave a resource entry {entry!r}")
        ((cls, args),) = entry.items()
        args = dict(args or {})
        out[str(args.pop("name", cls))] = (str(cls), args)
    return out
