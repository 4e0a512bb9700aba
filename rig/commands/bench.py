"""``rig bench``: the main job (``./dev bench``): runs every HIL suite against emulators the
plugin starts (or a given target), writes ``reports/<run-id>/`` and prints the verdicts.

A thin shell over :func:`run_bench`; the suites and the report know nothing of this command.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import click
from rich.console import Console
from rich.table import Table

from rig.errors import UserError
from rig.report import RunSummary, render_run, update_latest


class BenchFailed(UserError):
    """At least one requirement has a failing test (or none that passed)."""


class TooManySkips(UserError):
    """More than MAX_SKIP_SHARE of the suite tests skipped (and --allow-skips was not given)."""


# a run where more of the suite than this skipped proves too little to pass quietly
MAX_SKIP_SHARE = 0.10


@dataclass
class BenchRun:
    run_dir: Path
    summary: RunSummary
    wall_time_s: float
    pytest_status: int


def project_root() -> Path:
    return Path(__file__).resolve().parents[2]


def run_bench(
    reports_dir: Path,
    target: str = "emu",
    clock: str = "stepped",
    workers: int = 0,
    credentials: Path | None = None,
    extra: tuple[str, ...] = (),
    suites: Path | None = None,
    progress: bool = True,
    env: dict[str, str] | None = None,
    require_all: bool = True,
) -> BenchRun:
    """Run the suites in a pytest subprocess (so xdist and emulators stay apart from us)."""
    root = project_root()
    suites = suites or root / "suites"
    if not suites.exists():
        raise UserError(f"no suites at {suites}; run rig bench from the project checkout")
    run_id = datetime.now(UTC).strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    run_dir = reports_dir / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pytest", str(suites), "-p", "no:cacheprovider",
           f"--rig-target={target}", f"--rig-clock={clock}", f"--rig-report-dir={run_dir}",
           f"--junitxml={run_dir / 'junit.xml'}", "-o", "junit_family=xunit2",
           "--rootdir", str(root), "-q", "-rfEs"]
    if require_all:
        cmd += ["--require-all"]
    if credentials is not None:
        cmd += [f"--rig-credentials={credentials}"]
    if workers:
        cmd += ["-n", str(workers)]
    if progress:
        cmd += ["--tb=line"]
    else:
        cmd += ["--tb=short", "-p", "no:terminalprogress"]
    cmd += list(extra)
    start = time.monotonic()
    proc = subprocess.run(cmd, cwd=root, env=env, check=False,
                          stdout=None if progress else subprocess.DEVNULL)
    wall = time.monotonic() - start
    (run_dir / "run.json").write_text(json.dumps(
        {"target": target, "clock": clock, "workers": workers,
         "pytest_exit_status": proc.returncode}, indent=2))
    if not (run_dir / "parts").exists():
        raise UserError(f"pytest wrote no results (exit status {proc.returncode}); run "
                        f"`pytest {suites}` by hand to see why")
    summary = render_run(run_dir)
    update_latest(reports_dir, run_dir)
    # one wall time, the report's (the plugin's session); ours only if pytest wrote none
    return BenchRun(run_dir, summary, summary.wall_time_s or wall, proc.returncode)


# the suites' operators (rig.pytest_plugin.DEFAULT_OPERATORS), the default of --operator
DEFAULT_OPERATORS = ("alice", "bob")
# how long a board may take after provision-keys to answer a DTLS handshake with the new keys
# (it reboots into them: boot, relay self-test, Wi-Fi join), generous for a busy bench
PROVISIONED_DEADLINE_S = 60.0


def provision_board(spec: str, credentials_out: Path,
                    operators: tuple[str, ...] = DEFAULT_OPERATORS,
                    deadline_s: float = PROVISIONED_DEADLINE_S) -> float:
    """Provision a ``board:...`` target through its ROM port with the real provision-keys,
    as the plugin does for the emulators it starts (new robot key, these operators, the
    board's host and DTLS port recorded), writing the credentials file (0600); then wait
    until the board answers a DTLS handshake with the new keys. Returns the wall time."""
    from rig.links.dtls_client import DtlsLinkError, load_credentials
    from rig.target import TargetError, parse_board_spec

    kind, _, rest = spec.partition(":")
    if kind != "board":
        raise UserError(f"--provision is for a board target (board:...), not {spec!r}; the "
                        "emulators the suites start are provisioned anyway")
    info = parse_board_spec(rest)
    if not info.rom:
        raise UserError("--provision goes through the board's ROM loader port: add rom=PORT "
                        "to the board target")
    tool = Path(sys.executable).parent / "provision-keys"
    cmd = [str(tool) if tool.exists() else "provision-keys", "--port", info.rom,
           "--credentials-out", str(credentials_out), "--force", "--host", info.host,
           "--dtls-port", str(info.dtls_port), "-q"]
    for name in operators:
        cmd += ["--operator", name]
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    if proc.returncode != 0:
        # provision-keys never prints a key; its last lines say what went wrong
        raise UserError(f"provision-keys failed on {info.rom} (exit {proc.returncode}): "
                        f"{proc.stderr.strip()[-300:] or proc.stdout.strip()[-300:]}")
    os.chmod(credentials_out, 0o600)
    credentials = load_credentials(credentials_out)
    target_deadline = time.monotonic() + deadline_s
    last = "no attempt"
    from rig.target import BoardTarget

    board = BoardTarget(info, credentials=credentials)
    try:
        while True:
            try:
                with board.dtls_client(credentials, role="operator", timeout_s=2.0) as client:
                    client.connect()
                break
            except (DtlsLinkError, OSError) as exc:
                last = f"{type(exc).__name__}: {exc}"[:200]
            if time.monotonic() > target_deadline:
                raise TargetError(
                    f"the board did not answer a DTLS handshake with the new keys within "
                    f"{deadline_s:g} s of provision-keys ({last}); is it on {info.host}?")
            time.sleep(0.5)
    finally:
        board.close()
    return time.monotonic() - start


def private_credentials_path() -> Path:
    """Where --provision writes the credentials when not told: a fresh 0700 directory."""
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="rig-bench-credentials-"))
    return folder / "credentials.json"


def format_measurement(m: dict[str, Any]) -> str:
    """``54.2 ms (spec 50 +- 10)``: the tolerance beside the spec, units spaced."""
    unit = f" {m['unit']}" if m.get("unit") else ""
    tol = m.get("tolerance")
    window = f"{m['spec']:g}" if tol is None else f"{m['spec']:g} +- {tol:g}"
    return f"{m['value']:.1f}{unit} (spec {window})"


def print_summary(run: BenchRun, console: Console) -> None:
    table = Table(title=f"bench run {run.summary.run_id}")
    table.add_column("requirement")
    table.add_column("verdict")
    table.add_column("tests", justify="right")
    table.add_column("measured vs spec")
    for row in run.summary.requirements:
        colour = {"PASS": "green", "FAIL": "red"}.get(row.verdict, "yellow")
        figures = "; ".join(
            format_measurement(m) for m in row.measurements if m.get("spec") is not None
        )
        passed = sum(t["outcome"] == "passed" for t in row.tests)
        table.add_row(row.id, f"[{colour}]{row.verdict}[/]", f"{passed}/{len(row.tests)}",
                      figures[:90])
    console.print(table)
    counts = ", ".join(f"{v} {k}" for k, v in sorted(run.summary.counts.items()))
    board_time = run.summary.target.get("board_time_s")
    stepped = f"; simulated board time {board_time:.1f} s" if board_time is not None else ""
    console.print(f"tests: {counts}; wall time {run.wall_time_s:.1f} s (real clock){stepped}")
    skips = skipped_tests(run)
    if skips:
        console.print(f"skipped ({len(skips)}):", markup=False)
        for nodeid, reason in skips:
            console.print(f"  {nodeid}: {reason}", markup=False, soft_wrap=True)
    from rig.report.shadow import load_shadow

    shadow = load_shadow(run.run_dir)
    if shadow.ran:  # --shadow
        colour = "red" if shadow.diverged else "green"
        console.print(f"[{colour}]{shadow.line()}[/]")
        for r in shadow.diverged:
            d = r["divergence"]
            console.print(f"  {r['nodeid']}: {d['kind']} at {d['t_us'] / 1000:.1f} ms "
                          f"({', '.join(d['requirements'])}): {d['summary']}", markup=False,
                          soft_wrap=True)
    console.print(f"report: {run.run_dir / 'report.html'}")


def skipped_tests(run: BenchRun) -> list[tuple[str, str]]:
    """(node id, reason) of every skipped suite test of the run."""
    return [(str(r["nodeid"]), str(r.get("skip_reason") or "no reason given"))
            for r in run.summary.records if r.get("outcome") == "skipped"]


def skip_share(run: BenchRun) -> float:
    total = len(run.summary.records)
    return len(skipped_tests(run)) / total if total else 0.0


@click.command("bench")
@click.option("--target", "targets", multiple=True,
              help="auto (default: rig-bench.toml / $RIG_BENCH, else an ESP32-S3 on USB, else "
              "the emulator) | emu | emu-attach:READY_FILE | board:uart=...,host=...[,bench=H:P]"
              " | labgrid:PLACE (repeat it, or a pattern labgrid:'bench-*' / "
              "labgrid:tag=KEY=VALUE: one place per xdist worker, docs/labgrid.md)")
@click.option("--credentials", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              multiple=True, help="provision-keys credentials JSON of an attached/board "
              "target (labgrid: one for all places, or one per --target in order; default: "
              "the ones provision-keys saved for the board's MAC).")
@click.option("--coordinator", default=None, metavar="HOST:PORT",
              help="labgrid coordinator (default: --lg-env's coordinator_address, "
              "$LG_COORDINATOR, 127.0.0.1:20408).")
@click.option("--lg-env", default=None, metavar="FILE",
              help="A labgrid environment file (default $LG_ENV): its imports: and options.")
@click.option("--place-wait", type=click.FloatRange(0, 86400), default=0.0,
              show_default=True, help="Seconds to wait for a labgrid place someone else holds.")
@click.option("--skip-busy", is_flag=True,
              help="Run on the places that are free, skipping those still held after "
              "--place-wait (default: a held place fails the run; it is never taken).")
@click.option("--clock", type=click.Choice(["stepped", "real"]), default="stepped",
              show_default=True, help="Clock of the emulators the suites start (a board "
              "always runs on the real clock).")
@click.option("-n", "workers", type=click.IntRange(0, 16), default=0,
              help="pytest-xdist workers (each starts its own emulator).")
@click.option("--reports", "reports_dir", type=click.Path(file_okay=False, path_type=Path),
              default=None, help="Report folder (default: reports/ of the checkout).")
@click.option("-k", "keyword", default=None, help="Only suite tests matching this expression.")
@click.option("--allow-skips", is_flag=True,
              help=f"Pass even when more than {MAX_SKIP_SHARE:.0%} of the tests skipped.")
@click.option("--quiet", is_flag=True, help="No per-test progress, only the summary.")
@click.option("--shadow", is_flag=True,
              help="Replay each test's inputs on the reference firmware at the same board "
              "times and report where the target diverged (docs/oracle.md).")
@click.option("--provision", is_flag=True,
              help="First provision the board target through its ROM port with provision-keys "
              "(new keys; --operator names), then run the suites with the credentials it wrote.")
@click.option("--operator", "operators", multiple=True, metavar="NAME",
              help="An operator for --provision (repeatable; default: alice and bob, the "
              "suites' two operators).")
@click.option("--credentials-out", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="Where --provision writes the credentials (0600; default: a "
              "new private directory, printed).")
def bench(targets: tuple[str, ...], credentials: tuple[Path, ...], coordinator: str | None,
          lg_env: str | None, place_wait: float, skip_busy: bool, clock: str, workers: int,
          reports_dir: Path | None, keyword: str | None, allow_skips: bool,
          quiet: bool, shadow: bool, provision: bool, operators: tuple[str, ...],
          credentials_out: Path | None) -> None:
    """Run every HIL suite, write reports/<run-id>/ (HTML, JUnit XML, JSON) and print the
    verdict per requirement and every skip with its reason; exits non-zero if any requirement
    fails, or if more than 10% of the tests skipped without --allow-skips."""
    console = Console()
    reports = reports_dir or project_root() / "reports"
    extra: tuple[str, ...] = ("-k", keyword) if keyword else ()
    if shadow:
        extra += ("--rig-shadow",)
    targets = targets or ("auto",)
    if (operators or credentials_out) and not provision:
        raise UserError("--operator and --credentials-out go with --provision")
    if any(t.startswith("labgrid:") for t in targets):
        from rig.lab.client import (
            HeldPlaces,
            LabClient,
            coordinator_address,
            expand_places,
            is_pattern,
        )

        if not all(t.startswith("labgrid:") and t.removeprefix("labgrid:") for t in targets):
            raise UserError("give every --target as labgrid:PLACE, or one non-labgrid target")
        if provision:
            raise UserError("--provision is for one board: target; provision a lab's boards "
                            "before the run (docs/labgrid.md)")
        specs = [t.removeprefix("labgrid:") for t in targets]
        # a pattern (labgrid:'bench-*') or tag match (labgrid:tag=K=V) names several places;
        # with several --credentials each board takes the file of its MAC
        if not any(is_pattern(s) for s in specs) and len(credentials) not in (
                0, 1, len(targets)):
            raise UserError(f"{len(credentials)} --credentials for {len(targets)} places: give "
                            "one for all, or one per --target in order")
        client = LabClient(coordinator_address(coordinator, lg_env))
        places = expand_places(client, specs)
        with HeldPlaces(client, places, place_wait,
                        "skip" if skip_busy else "fail") as held:
            for why in held.skipped.values():
                console.print(f"rig bench: skipped {why}", markup=False)
            if not held.locks:
                raise UserError("every place is held by someone else; nothing ran")
            run = run_on_places(console, reports, held, places, credentials, extra, quiet,
                                require_all=keyword is None)
        judge(run, console, allow_skips, keyword)
        return
    if len(targets) > 1:
        raise UserError("only labgrid:PLACE targets can be given more than once")
    if len(credentials) > 1:
        raise UserError("one --credentials for one target")
    target = targets[0]
    cred = credentials[0] if credentials else None
    if target == "auto":
        from rig.target import resolve_auto

        choice = resolve_auto()
        console.print(f"rig bench: --target auto: {choice.reason}", markup=False)
        target = choice.spec
    if provision:
        if cred is not None:
            raise UserError("give either --credentials FILE or --provision (which writes new "
                            "ones), not both")
        out = credentials_out or private_credentials_path()
        took = provision_board(target, out, operators or DEFAULT_OPERATORS)
        # soft_wrap: a path is not broken across lines (it is copied to --credentials later)
        console.print(f"rig bench: provisioned the board in {took:.1f} s; credentials in "
                      f"{out}", markup=False, soft_wrap=True)
        cred = out
    if target.startswith("board:"):
        clock = "real"  # a board runs on its own wall clock
        if cred is None:
            raise UserError("a board target needs its credentials: pass --credentials FILE "
                            "(the file provision-keys wrote), or --provision")
    console.print(f"rig bench: suites against {target} ({clock} clock"
                  f"{f', {workers} workers' if workers else ''})", markup=False)
    # a -k selection runs some rules by choice: those it leaves out are NOT RUN, said, and
    # not a failure (the full run proves every rule: --require-all)
    run = run_bench(reports, target, clock, workers, cred, extra, progress=not quiet,
                    require_all=keyword is None)
    judge(run, console, allow_skips, keyword)


def run_on_places(console: Console, reports: Path, held: Any, places: list[str],
                  credentials: tuple[Path, ...], extra: tuple[str, ...],
                  quiet: bool, require_all: bool = True) -> BenchRun:
    """The suites spread over the held places: one xdist worker per place (a targets file
    the plugin reads), one merged report."""
    import tempfile

    from rig.commands._target import default_credentials
    from rig.lab.client import board_spec, credential_for, infos

    entries = []
    for place, info in infos(held.client, held).items():
        if len(credentials) == 1:
            cred: Path | None = credentials[0]
        elif credentials:
            cred = credential_for(place, info, credentials,
                                  places.index(place) if len(credentials) == len(places) else None)
        else:
            cred = default_credentials(info)
        if cred is None:
            raise UserError(f"place {place}: no credentials for board {info.mac or '?'}: pass "
                            "--credentials FILE (the file provision-keys wrote)")
        entries.append({"place": place, "spec": board_spec(info), "credentials": str(cred)})
    names = ", ".join(e["place"] for e in entries)
    console.print(f"rig bench: suites over labgrid places {names} (real clock, "
                  f"{len(entries)} worker{'s' if len(entries) > 1 else ''})", markup=False)
    with tempfile.TemporaryDirectory(prefix="rig-lab-") as tmp:
        pool = Path(tmp) / "targets.json"
        pool.write_text(json.dumps(entries))
        return run_bench(reports, entries[0]["spec"], "real",
                         len(entries) if len(entries) > 1 else 0, None,
                         (*extra, f"--rig-targets-file={pool}"), progress=not quiet,
                         require_all=require_all)


def judge(run: BenchRun, console: Console, allow_skips: bool, keyword: str | None) -> None:
    """Print the summary; raise if a requirement failed or too much skipped."""
    print_summary(run, console)
    selected = keyword is not None
    unproven = ("FAIL",) if selected else ("FAIL", "NOT RUN")
    failing = [r.id for r in run.summary.requirements if r.verdict in unproven]
    if selected and run.summary.not_run:
        console.print(f"rig bench: not run by -k {keyword!r}: {', '.join(run.summary.not_run)}",
                      markup=False)
    failed = run.summary.counts.get("failed", 0) + run.summary.counts.get("error", 0)
    if failed or failing:
        raise BenchFailed(
            f"requirements not proven: {', '.join(failing) or 'none'}; failed tests: "
            f"{failed}; see {run.run_dir / 'report.html'}"
        )
    share = skip_share(run)
    partial = [r.id for r in run.summary.requirements if r.verdict not in ("PASS", "NOT RUN")]
    if share > MAX_SKIP_SHARE:
        msg = (f"{share:.0%} of the suite tests skipped (more than {MAX_SKIP_SHARE:.0%}): "
               f"the run proves too little; the reasons are listed above")
        if not allow_skips:
            raise TooManySkips(msg + "; pass --allow-skips to accept it")
        console.print(f"rig bench: {msg} (accepted: --allow-skips)", markup=False)
    if partial:
        console.print(f"rig bench: only partly proven on this target (tests skipped): "
                      f"{', '.join(partial)}", markup=False)
