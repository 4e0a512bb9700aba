"""The rig's pytest plugin (entry point ``pytest11``): target options, fixtures, requirement
markers and the per-test records the report is built from.

It drives targets through rig.target and the links only; it never imports the firmware, so the
same suites run on the loopback emulator and on a real bench.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from rig.pytest_plugin.recorder import (
    Measurement,
    RunPart,
    TestRecord,
    Timeline,
    junit_properties,
)
from rig.pytest_plugin.requirements import Catalogue, CatalogueError, load

RECORD_KEY = pytest.StashKey[TestRecord]()
PART_KEY = pytest.StashKey[RunPart]()
CATALOGUE_KEY = pytest.StashKey[Catalogue]()
STARTED_KEY = pytest.StashKey[float]()
DEFAULT_OPERATORS = ("alice", "bob")
PROVISIONED_DEADLINE_S = 60.0


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("rig", "bench rig targets and reports")
    group.addoption("--rig-target", dest="rig_target", default="emu",
                    help="emu (default: start own emulators) | emu-attach:READY_FILE | "
                    "board:uart=/dev/ttyUSB0,host=IP[,rom=PORT][,faults=i2c-1]")
    group.addoption("--rig-clock", dest="rig_clock", choices=("stepped", "real"), default="stepped",
                    help="clock of the emulators the plugin starts (default stepped)")
    group.addoption("--rig-credentials", dest="rig_credentials", default=None,
                    help="provision-keys credentials JSON for emu-attach/board targets")
    group.addoption("--rig-targets-file", dest="rig_targets_file", default=None,
                    help="JSON list of {place, spec, credentials}: xdist worker gwN takes entry "
                    "N (rig bench --target labgrid:A --target labgrid:B writes it)")
    group.addoption("--rig-report-dir", dest="rig_report_dir", default=None,
                    help="write per-test records here and render the report at the end")
    group.addoption("--rig-req", dest="rig_req", action="append", default=[], metavar="ID",
                    help="run only the tests tagged @pytest.mark.req(ID) (repeatable)")
    group.addoption("--rig-requirements", dest="rig_requirements", action="append", default=[],
                    metavar="FILE", help="a team's requirement catalogue (TOML, same shape as "
                    "the built-in one) added to the known ids (repeatable)")
    group.addoption("--require-all", dest="rig_require_all", action="store_true", default=False,
                    help="a requirement no test ran (NOT RUN) fails the report's verdict")
    group.addoption("--rig-shadow", dest="rig_shadow", action="store_true", default=False,
                    help="shadow run: replay each test's inputs on the reference firmware and "
                    "report where the target diverged from it (docs/oracle.md)")
    parser.addini("rig_requirements", type="paths", default=[],
                  help="requirement catalogue files added to the built-in one")


def pytest_configure(config: pytest.Config) -> None:
    config.stash[STARTED_KEY] = time.time()
    config.addinivalue_line("markers", "req(id): the catalogue requirement id this test proves")
    config.addinivalue_line(
        "markers", "needs(*capabilities): target capabilities the test cannot run without "
        "(rig.target names, or fault:KIND); skipped naming the missing ones on a target that "
        "lacks them"
    )
    spec = str(config.getoption("rig_target", "emu"))
    kind = spec.partition(":")[0]
    if kind not in ("emu", "emu-attach", "board"):
        raise pytest.UsageError(
            f"--rig-target {spec!r}: use emu, emu-attach:READY_FILE or board:uart=...,host=..."
        )
    config.stash[PART_KEY] = RunPart(worker=_xdist_worker(config))
    files = [Path(str(f)) for f in config.getini("rig_requirements")]
    files += [Path(str(f)) for f in config.getoption("rig_requirements", [])]
    try:
        config.stash[CATALOGUE_KEY] = load(files)
    except CatalogueError as exc:
        raise pytest.UsageError(f"requirement catalogue: {exc}") from None


def _xdist_worker(config: pytest.Config) -> str:
    """This process's xdist worker id, or "main". Read from the config xdist gives its workers,
    not from PYTEST_XDIST_WORKER: that variable leaks into any pytest a test runs itself."""
    workerinput = getattr(config, "workerinput", None)
    return str(workerinput["workerid"]) if isinstance(workerinput, dict) else "main"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    bad: list[str] = []
    wanted = [str(w) for w in config.getoption("rig_req", [])]
    catalogue = config.stash[CATALOGUE_KEY]
    for missing in catalogue.unknown(wanted):
        bad.append(f"--rig-req: {missing}")
    keep: list[pytest.Item] = []
    dropped: list[pytest.Item] = []
    for item in items:
        ids = [str(a) for m in item.iter_markers("req") for a in m.args]
        for missing in catalogue.unknown(ids):
            bad.append(f"{item.nodeid}: {missing}")
        # the ids go into the JUnit XML too, so a reader sees which rule a failure proves
        for rid in ids:
            if ("req", rid) not in item.user_properties:
                item.user_properties.append(("req", rid))
        (keep if not wanted or set(ids) & set(wanted) else dropped).append(item)
    if bad:
        raise pytest.UsageError(
            "unknown requirement id(s) in @pytest.mark.req: " + "; ".join(bad)
            + f". Known ids: {', '.join(catalogue.ids)} (add one to a file named with "
            "--rig-requirements)"
        )
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = keep


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    record = _record_of(item)
    record.duration_s += report.duration
    if report.skipped:
        record.outcome = "skipped"
        if isinstance(report.longrepr, tuple):
            record.skip_reason = str(report.longrepr[2])
    elif report.failed:
        record.outcome = "failed" if report.when == "call" else "error"
        record.longrepr = str(report.longreprtext)[-4000:]
    return report


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    """Per-test logs (rig.pytest_plugin.testlogs) around the test's call, when a report
    folder is asked for and the test uses the board fixture."""
    folder = item.config.getoption("rig_report_dir")
    funcargs: dict[str, Any] = getattr(item, "funcargs", {})
    target = funcargs.get("board")
    if not folder or target is None:
        return (yield)
    from rig.pytest_plugin.testlogs import Capture

    log_file = getattr(target, "log_file", None)
    emulator_log = Path(log_file.name) if log_file is not None else None
    # a board that is dead before or after the test must not hide the test's own outcome
    try:
        capture: Capture | None = Capture.start(target, funcargs.get("telemetry"), emulator_log)
    except Exception as exc:
        capture = None
        item.add_report_section("call", "rig logs", f"per-test logs not started: {exc!r}")
    try:
        return (yield)
    finally:
        if capture is not None:
            try:
                _record_of(item).logs = capture.stop(Path(folder), item.nodeid)
            except Exception as exc:
                item.add_report_section("call", "rig logs", f"per-test logs not saved: {exc!r}")


def _record_of(item: pytest.Item) -> TestRecord:
    record = item.stash.get(RECORD_KEY, None)
    if record is None:
        record = TestRecord(
            nodeid=item.nodeid, reqs=[str(a) for m in item.iter_markers("req") for a in m.args]
        )
        item.stash[RECORD_KEY] = record
    return record


def pytest_runtest_teardown(item: pytest.Item) -> None:
    record = item.stash.get(RECORD_KEY, None)
    if record is not None and item.config.getoption("rig_report_dir"):
        item.config.stash[PART_KEY].records.append(record)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    folder = session.config.getoption("rig_report_dir")
    if not folder:
        return
    part = session.config.stash[PART_KEY]
    # records of tests whose teardown never ran are still in their items' stash
    seen = {r.nodeid for r in part.records}
    for item in session.items:
        record = item.stash.get(RECORD_KEY, None)
        if record is not None and record.nodeid not in seen:
            part.records.append(record)
    finish_shadow(session.config, Path(folder))
    part.write(Path(folder) / "parts")
    if part.worker == "main":  # the controller (or a plain run) renders; workers only record
        from rig.report import render_run

        write_session(session.config, Path(folder))
        summary = render_run(Path(folder))
        if session.config.getoption("rig_require_all") and summary.not_run and not exitstatus:
            # every rule must be proven: a clean run that left some unproven did not pass
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


def write_session(config: pytest.Config, folder: Path) -> None:
    """The run's one wall time (this controller's configure to its sessionfinish: collection,
    every worker and every test included), its catalogue, --require-all and provenance."""
    from rig.report.provenance import collect

    config.stash[CATALOGUE_KEY].write(folder / "requirements.json")
    doc = {
        "wall_time_s": round(time.time() - config.stash[STARTED_KEY], 2),
        "require_all": bool(config.getoption("rig_require_all")),
        "provenance": collect(Path(str(config.rootpath)),
                              ["pytest", *map(str, config.invocation_params.args)]),
    }
    (folder / "session.json").write_text(json.dumps(doc, indent=1))


# -- targets -----------------------------------------------------------------------------------


def provision_emulator(target: Any, credentials_out: Path,
                       operators: tuple[str, ...] = DEFAULT_OPERATORS) -> float:
    """Provision a spawned emulator with the real provision-keys over its ROM port; returns
    the wall time it took (the board reboots into the new settings by itself)."""
    tool = Path(sys.executable).parent / "provision-keys"
    cmd = [str(tool) if tool.exists() else "provision-keys", "--port", target.info.rom,
           "--credentials-out", str(credentials_out), "--force", "--host", "127.0.0.1",
           "--dtls-port", str(target.info.dtls_port), "-q"]
    for name in operators:
        cmd += ["--operator", name]
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        from rig.target import TargetError

        raise TargetError(f"provision-keys failed on the emulator: {proc.stderr.strip()[-300:]}")
    # the board reboots into the new settings on its own threads: on a loaded host that can
    # take seconds, so wait for it with a generous deadline, and say so if it never happens
    deadline = time.monotonic() + PROVISIONED_DEADLINE_S
    while not target.actions.hello()["provisioned"]:
        if time.monotonic() > deadline:
            from rig.target import TargetError

            raise TargetError(f"the emulator did not boot provisioned within "
                              f"{PROVISIONED_DEADLINE_S:g} s of provision-keys")
        time.sleep(0.02)
    return time.monotonic() - start


def spawn_emulator(config: pytest.Config, tmp: Path, sdkconfig_lines: list[str] | None = None,
                   provision: bool = True, operators: tuple[str, ...] = DEFAULT_OPERATORS) -> Any:
    """An emulator of this run (own ports, own state dir), provisioned and booted."""
    from rig.target import SpawnedEmulator

    extra: list[str] = []
    if sdkconfig_lines:
        sdk = tmp / "sdkconfig"
        sdk.write_text("\n".join(sdkconfig_lines) + "\n")
        extra += ["--sdkconfig", str(sdk)]
    tmp.mkdir(parents=True, exist_ok=True)
    log = (tmp / "emulator.log").open("w")
    emu = SpawnedEmulator.start(tmp / "board", clock=str(config.getoption("rig_clock")),
                                extra_args=[*extra, "--no-pace"], stderr=log)
    emu.log_file = log  # type: ignore[attr-defined]
    if provision:
        provision_emulator(emu, tmp / "credentials.json", operators)
        emu.wait(300)
    return emu


@pytest.fixture(scope="session")
def rig_workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="rig-suite-") as tmp:
        yield Path(tmp)


@pytest.fixture(scope="session")
def rig_target(request: pytest.FixtureRequest, rig_workdir: Path) -> Iterator[Any]:
    """The target of this pytest process (each xdist worker starts its own emulator)."""
    from rig.links.dtls_client import load_credentials
    from rig.target import AttachedEmulator, BoardTarget, parse_board_spec

    config = request.config
    spec = str(config.getoption("rig_target"))
    pooled = pooled_target(config)
    if pooled is not None:
        spec = str(pooled["spec"])
    kind, _, rest = spec.partition(":")
    if kind == "emu":
        target = spawn_emulator(config, rig_workdir / "emu")
    elif kind == "emu-attach":
        target = AttachedEmulator.from_file(rest)
    else:
        path = target_credentials(config)
        target = BoardTarget(parse_board_spec(rest),
                             credentials=load_credentials(path) if path else None)
    part = config.stash[PART_KEY]
    part.target = describe_target(target, spec)
    if pooled is not None:
        part.target["place"] = str(pooled["place"])
    try:
        yield target
    finally:
        if getattr(target, "stepped", False):
            # the simulated board time the suites stepped this target through (the report
            # shows it beside the real-clock wall time)
            try:
                part.target["board_time_s"] = round(target.actions.advance_ms(0) / 1e6, 3)
            except Exception as exc:  # a dead emulator still gets its report
                part.target["board_time_error"] = f"{type(exc).__name__}: {exc}"[:200]
        target.close()
        log = getattr(target, "log_file", None)
        if log is not None:
            log.close()


def pooled_target(config: pytest.Config) -> dict[str, Any] | None:
    """This worker's entry of --rig-targets-file (one labgrid place per xdist worker)."""
    path = config.getoption("rig_targets_file")
    if not path:
        return None
    entries = json.loads(Path(path).read_text())
    worker = _xdist_worker(config)
    index = int(worker.removeprefix("gw")) if worker.startswith("gw") else 0
    if index >= len(entries):
        raise pytest.UsageError(f"--rig-targets-file {path} has {len(entries)} targets, not one "
                                f"for worker {worker}: run with -n {len(entries)} at most")
    entry: dict[str, Any] = entries[index]
    return entry


def target_credentials(config: pytest.Config) -> str | None:
    """The credentials file of this process's target: its pool entry's, else the option."""
    pooled = pooled_target(config)
    if pooled is not None and pooled.get("credentials"):
        return str(pooled["credentials"])
    path = config.getoption("rig_credentials")
    return None if path is None else str(path)


def describe_target(target: Any, spec: str) -> dict[str, Any]:
    """The report's target section: kind, board mode, capabilities and resources
    (target.describe()) beside the firmware's own facts."""
    info = target.info
    desc: dict[str, Any] = {"kind": target.kind, "spec": spec.split(":")[0], "mac": info.mac,
                            "host": info.host}
    try:
        desc.update(target.describe())
    except Exception as exc:  # an unreachable bench still gets a report
        desc["describe_error"] = f"{type(exc).__name__}: {exc}"[:200]
    for key in ("firmware_version", "clock", "plaintext_ctrl", "uart_baud", "uros_node"):
        if key in info.extra:
            desc[key] = info.extra[key]
    return desc


@pytest.fixture(scope="session")
def credentials(request: pytest.FixtureRequest, rig_target: Any, rig_workdir: Path) -> Any:
    """The provisioned identities (robot, operators) of the target; never printed."""
    from rig.links.dtls_client import load_credentials

    named = target_credentials(request.config)
    path = Path(named) if named is not None else rig_workdir / "emu" / "credentials.json"
    if named is None and not path.exists():
        pytest.skip("no credentials: pass --rig-credentials FILE for this target")
    return load_credentials(path)


def needed_capabilities(item: pytest.Item) -> list[str]:
    """The capabilities a test's @pytest.mark.needs markers (its own, its module's) ask for."""
    return [str(a) for m in item.iter_markers("needs") for a in m.args]


def missing_capabilities(target: Any, needed: list[str]) -> list[str]:
    """Which of ``needed`` the target lacks: a ``fault:KIND`` is one of its fault kinds,
    anything else one of its capabilities."""
    caps = target.capabilities
    kinds = target.fault_kinds if any(n.startswith("fault:") for n in needed) else frozenset()
    return [n for n in dict.fromkeys(needed)
            if (n.removeprefix("fault:") not in kinds if n.startswith("fault:")
                else n not in caps)]


@pytest.fixture(autouse=True)
def _rig_needs(request: pytest.FixtureRequest) -> None:
    """Skip a test whose ``needs`` the target cannot meet, naming each missing capability."""
    needed = needed_capabilities(request.node)
    if not needed:
        return
    target = request.getfixturevalue("rig_target")
    missing = missing_capabilities(target, needed)
    if missing:
        pytest.skip(f"needs {', '.join(repr(m) for m in missing)}: the {target.kind} target "
                    f"lacks {'it' if len(missing) == 1 else 'them'}")


# -- shadow runs (rig bench --shadow, docs/oracle.md) -------------------------------------------
SHADOW_KEY = pytest.StashKey[Any]()
SHADOW_RESULTS_KEY = pytest.StashKey[list[dict[str, Any]]]()
# fixtures whose inputs reach the target around the recorder: a test using one is not shadowed
SHADOW_BLIND_FIXTURES = {
    "uros": "micro-ROS commands over the UART are not fed to the shadow",
    "bridge": "rosbridge commands are not fed to the shadow",
    "plain": "plaintext UDP commands are not fed to the shadow",
    "fresh_emulator": "an unprovisioned emulator of the test's own",
    "fresh_board": "an unprovisioned board (its NVS erased through the ROM port)",
}


def shadow_worker(config: pytest.Config) -> Any:
    """This process's shadow (one reference worker for the session, started on first use)."""
    worker = config.stash.get(SHADOW_KEY, None)
    if worker is None:
        from rig.oracle.recording import ShadowWorker

        worker = config.stash[SHADOW_KEY] = ShadowWorker()
    return worker


def finish_shadow(config: pytest.Config, folder: Path | None) -> list[dict[str, Any]]:
    """Collect the shadow's answers; written to ``folder/shadow/<worker>.json``."""
    worker = config.stash.get(SHADOW_KEY, None)
    if worker is None:
        return []
    results: list[dict[str, Any]] = worker.close()
    config.stash[SHADOW_RESULTS_KEY] = results
    del config.stash[SHADOW_KEY]
    if folder is not None:
        (folder / "shadow").mkdir(parents=True, exist_ok=True)
        name = config.stash[PART_KEY].worker
        (folder / "shadow" / f"{name}.json").write_text(json.dumps(results, indent=1))
    return results


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    if not config.getoption("rig_shadow", False):
        return
    folder = config.getoption("rig_report_dir")
    if folder and _xdist_worker(config) == "main":
        from rig.report.shadow import load_shadow

        results = load_shadow(Path(folder)).results  # every worker's, merged
    else:
        results = config.stash.get(SHADOW_RESULTS_KEY, []) or finish_shadow(config, None)
    diverged = [r for r in results if r.get("divergence")]
    terminalreporter.write_line(
        f"shadow: {len(diverged)} of {len(results)} tests diverged from the reference, "
        f"{sum(1 for r in results if r.get('not_shadowed'))} not shadowed")
    for r in diverged:
        terminalreporter.write_line(f"{r['nodeid']}\n{r['divergence']['side_by_side']}")


# DTLS clients of the running test: drained while board time passes, since the robot keeps
# sending telemetry (20 Hz) and a socket nobody reads overflows and then drops the next reply.
_LIVE_CLIENTS: list[Any] = []
DRAIN_EVERY_MS = 500.0


def drain_clients() -> None:
    from rig.links.dtls_client import DtlsLinkError, DtlsTimeout

    for client in list(_LIVE_CLIENTS):
        if not client.connected:
            continue
        try:
            while True:
                client.receive_telemetry(timeout_s=0.0)
        except DtlsTimeout:
            pass
        except DtlsLinkError:
            continue


@pytest.fixture
def board(rig_target: Any, credentials: Any, monkeypatch: pytest.MonkeyPatch,
          request: pytest.FixtureRequest) -> Iterator[Any]:
    """The target (named ``board``, not ``target``: pytest-embedded owns that fixture),
    brought to a known state by its strategy before the test (fresh boot, no faults); its
    ``wait(ms)`` keeps the test's DTLS clients drained. With ``--rig-shadow`` the test's
    inputs and outputs are recorded for the shadow (rig.oracle.recording)."""
    rig_target.strategy().to_normal(credentials)
    plain_wait = type(rig_target).wait

    def wait(ms: float) -> None:
        left = ms
        while left > 0:
            chunk = min(left, DRAIN_EVERY_MS)
            plain_wait(rig_target, chunk)
            left -= chunk
            if _LIVE_CLIENTS:
                drain_clients()

    monkeypatch.setattr(rig_target, "wait", wait)
    if not request.config.getoption("rig_shadow", False):
        yield rig_target
        return
    from rig.oracle.recording import ShadowRecorder

    recorder = ShadowRecorder(rig_target, request.node.nodeid)
    blind = sorted(set(request.fixturenames) & set(SHADOW_BLIND_FIXTURES))
    if blind:
        recorder.mark(SHADOW_BLIND_FIXTURES[blind[0]])
    else:
        recorder.start(monkeypatch.setattr)
    yield rig_target
    shadow_worker(request.config).submit(recorder.finish())


@pytest.fixture
def faults(board: Any) -> Any:
    """The fault injector: the emulator's bench API, or on a board target the bench host's
    fault board (``bench=HOST:PORT`` or a local ``faults=i2c-N``) and the firmware's test hook.
    What a fault is cleared to after the test is the next test's strategy's job."""
    from rig.target import FAULTS

    if not board.is_emulator and not board.bench_configured:
        pytest.skip(f"needs {FAULTS!r}: this board target has no bench (add bench=HOST:PORT or "
                    "faults=i2c-N to it)")
    return board.faults


@pytest.fixture
def dtls(board: Any, credentials: Any) -> Iterator[Callable[..., Any]]:
    """``dtls(identity=None, role=None)``: a connected DTLS control client; closed after."""
    clients: list[Any] = []

    def connect(identity: str | None = None, role: str | None = None) -> Any:
        client = board.dtls_client(credentials, identity=identity, role=role, timeout_s=3.0)
        clients.append(client)
        _LIVE_CLIENTS.append(client)
        client.connect()
        return client

    yield connect
    for client in clients:
        _LIVE_CLIENTS.remove(client)
        client.close()


@pytest.fixture
def operator(dtls: Callable[..., Any]) -> Any:
    """The first provisioned operator (op-alice), connected."""
    return dtls(identity="op-alice")


@pytest.fixture
def operator2(dtls: Callable[..., Any]) -> Any:
    return dtls(identity="op-bob")


@pytest.fixture
def unlisted(dtls: Callable[..., Any]) -> Any:
    """An authenticated identity that is not on the operator allow-list (the robot's own)."""
    return dtls(role="robot")


@pytest.fixture
def uros(board: Any) -> Iterator[Any]:
    """A fresh micro-ROS agent on the target's UART (so no session of an earlier boot lingers),
    with the node's graph up."""
    from rig.pytest_plugin.links import UrosLink

    link = UrosLink.open(board)
    try:
        link.wait_graph()
        yield link
    finally:
        link.close()


@pytest.fixture(scope="session")
def _telemetry_session(rig_target: Any) -> Iterator[Any]:
    listener = rig_target.telemetry_listener()
    try:
        yield listener
    finally:
        listener.close()


@pytest.fixture
def telemetry(board: Any, _telemetry_session: Any) -> Any:
    """The UDP telemetry listener (port 9999 or the emulator's), drained of older datagrams."""
    _telemetry_session.drain()
    return _telemetry_session


@pytest.fixture
def record(request: pytest.FixtureRequest) -> TestRecord:
    node: pytest.Item = request.node
    return _record_of(node)


@pytest.fixture
def measure(record: TestRecord, request: pytest.FixtureRequest) -> Callable[..., Measurement]:
    """``measure(name, value, spec, unit, tolerance=None, req=None)``: record a figure for the
    report and the JUnit XML (and return it); the test still asserts on it."""
    node: pytest.Item = request.node

    def add(name: str, value: float, spec: float | None, unit: str,
            tolerance: float | None = None, req: str | None = None) -> Measurement:
        m = Measurement(name, float(value), spec, unit, tolerance,
                        req or (record.reqs[0] if record.reqs else None))
        record.measurements.append(m)
        node.user_properties.extend(junit_properties(m, len(record.measurements)))
        return m

    return add


@pytest.fixture
def timeline(record: TestRecord) -> Callable[..., Timeline]:
    """``timeline(title, req=None)``: an empty :class:`Timeline` the test fills with what it
    observed (board time, the state the board reported, the motors' drive as the bench saw
    it) and a mark at the stimulus; it is plotted in the report on any target."""

    def make(title: str, req: str | None = None) -> Timeline:
        tl = Timeline(title, req or (record.reqs[0] if record.reqs else None))
        record.timelines.append(tl)
        return tl

    return make


@pytest.fixture
def probe(board: Any, record: TestRecord) -> Callable[..., Any]:
    """``probe(title)``: a :class:`~rig.pytest_plugin.links.Probe` whose timeline (motor drive
    and safety state against board time) goes into the report."""
    from rig.pytest_plugin.links import Probe
    from rig.target import GROUND_TRUTH

    if GROUND_TRUTH not in board.capabilities:
        pytest.skip(f"needs {GROUND_TRUTH!r}: a timeline plots the simulation's motor drive "
                    f"and safety state, which the {board.kind} target lacks")

    def make(title: str, req: str | None = None) -> Probe:
        tl = Timeline(title, req or (record.reqs[0] if record.reqs else None))
        record.timelines.append(tl)
        made = Probe(board, tl)
        made.on_idle = drain_clients  # type: ignore[method-assign]
        return made

    return make


@pytest.fixture
def fresh_board(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Any]:
    """An unprovisioned board for the test (provisioning tests): with ``--rig-target emu`` an
    emulator of its own, never provisioned; on any other target with a ROM port the target
    itself, its NVS partition snapshotted and erased through the ROM port and, after the
    test, written back and the target brought to NORMAL with the run's credentials again
    (rig/pytest_plugin/rom.py)."""
    from rig.target import PROVISIONING

    if str(request.config.getoption("rig_target")) == "emu" and not pooled_target(request.config):
        emu = spawn_emulator(request.config, tmp_path, provision=False)
        try:
            yield emu
        finally:
            emu.close()
            emu.log_file.close()
        return
    from rig.pytest_plugin import rom

    target = request.getfixturevalue("rig_target")
    if PROVISIONING not in target.capabilities:
        pytest.skip(f"needs {PROVISIONING!r}: an unprovisioned board is made by erasing its "
                    f"NVS through the ROM port, which the {target.kind} target lacks")
    credentials = request.getfixturevalue("credentials")
    target.strategy().to_normal(credentials)
    with rom.fresh_board(target):
        yield target
    target.strategy().to_normal(credentials)


@pytest.fixture
def fresh_emulator(fresh_board: Any) -> Any:
    """The older name of :func:`fresh_board`."""
    return fresh_board


def load_json(path: Path) -> Any:
    return json.loads(path.read_text())
