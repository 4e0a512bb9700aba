"""A two-board labgrid lab on this machine (``rig lab demo``), the suites spread over both
places by ``rig bench`` (a place pattern), labgrid refusing a second client, and every place
released after the run and after a run killed with SIGINT; provision-keys, ``rig send`` and
``rig telemetry`` through a place (the ROM port over RFC 2217, through ser2net), provision-keys
batch over a tag match; the lab stops on SIGTERM with status 0, leaving nothing running. Real
processes and the real clock: one test, so one lab."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import serial

from rig.lab.client import LabClient, held_place
from rig.lab.demo import ser2net_binary

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PLACES = ["board-1", "board-2"]
# board-observable suite tests that are not timing figures (a loaded CI host keeps them green;
# the micro-ROS graph's 10 s deadline through ser2net is not, so the UART is opened below)
SUBSET = "dtls_handshake or dtls_non_gcm or explicit_release or unknown_identity"
# the run that is killed: one test that holds a real-clock board for 30 s, so that the run is
# still in it when SIGINT comes (SUBSET now ends within seconds, and a run that had finished
# before the kill exited 0 and failed this test)
LONG_SUBSET = "authority_is_released_after_30_s_idle"


def wait_for(what: str, done: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"{what} within {timeout_s:g} s"
        time.sleep(0.5)


def ready_line(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, object]:
    got: list[str] = []
    assert proc.stdout is not None
    stdout = proc.stdout
    thread = threading.Thread(target=lambda: got.append(stdout.readline()), daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert got and got[0].startswith("{"), f"no ready line: {got!r}"
    doc: dict[str, object] = json.loads(got[0])
    return doc


def leftovers(marks: list[str]) -> list[str]:
    """Command lines of processes that still name the lab's state dir or its ptys."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if any(m in cmd for m in marks):
            found.append(cmd)
    return found


def interruptible() -> None:
    """Popen preexec: SIGINT back to its default in a child this test stops with Ctrl-C.
    A CI job started in the background of a non-interactive shell inherits SIGINT ignored,
    and Python then installs no KeyboardInterrupt handler: the "interrupted" run went on to
    pass and exit 0."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def bench(coordinator: str, creds: list[str], targets: list[str],
          reports: Path, subset: str = SUBSET) -> subprocess.Popen[str]:
    cmd = [str(BIN / "rig"), "bench", "--coordinator", coordinator, "--reports", str(reports),
           "-k", subset, "--quiet"]
    for target in targets:
        cmd += ["--target", f"labgrid:{target}"]
    for cred in creds:
        cmd += ["--credentials", cred]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, preexec_fn=interruptible)


@pytest.mark.slow
@pytest.mark.timeout(900)  # real processes; each labgrid-client call is seconds on a busy host
def test_a_demo_lab_runs_the_suites_over_two_places_and_releases_every_lock(
        tmp_path: Path) -> None:
    if ser2net_binary() is None:
        pytest.skip("needs Debian's ser2net (apt-get install ser2net; .ci/run installs it)")
    state = tmp_path / "lab"
    lab = subprocess.Popen([str(BIN / "rig"), "lab", "demo", "--boards", "2", "--state-dir",
                            str(state)], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=(tmp_path / "lab.err").open("w"), text=True,
                           start_new_session=True)
    # the lab's clients, stopped (Ctrl-C) if an assertion fails while they run
    prov: subprocess.Popen[str] | None = None
    watch: subprocess.Popen[str] | None = None
    try:
        info = ready_line(lab, 300)
        assert info["places"] == PLACES
        coordinator = str(info["coordinator"])
        assert coordinator.startswith("127.0.0.1:")
        creds = dict(info["credentials"])  # type: ignore[call-overload]
        client = LabClient(coordinator)
        intruder = LabClient(coordinator, env={**os.environ, "LG_USERNAME": "intruder"})

        # the suites over both places by a pattern, one worker each (each board takes the
        # credentials file of its MAC)
        run = bench(coordinator, [creds[p] for p in reversed(PLACES)], ["board-*"],
                    tmp_path / "reports")
        wait_for("rig bench acquired both places",
                 lambda: run.poll() is not None
                 or all(client.acquired_by(p) for p in PLACES), 180)
        assert run.poll() is None, run.communicate()[0][-3000:]
        # a second client is refused by labgrid itself while the run holds the place
        refused = intruder.run("acquire", place="board-1")
        assert refused.returncode != 0
        assert "already acquired" in refused.stderr + refused.stdout
        out = run.communicate(timeout=600)[0]
        summary = json.loads((tmp_path / "reports" / "latest" / "summary.json").read_text())
        counts = summary["counts"]
        assert counts.get("passed", 0) >= 4 and not counts.get("failed") \
            and not counts.get("error"), out[-3000:]
        boards = {b["place"]: b for b in summary["boards"]}
        assert sorted(boards) == PLACES, out[-2000:]
        assert all(b["tests"] for b in boards.values()), boards
        html = (tmp_path / "reports" / "latest" / "report.html").read_text()
        assert 'id="board-board-1"' in html and 'id="board-board-2"' in html
        assert client.holders() == {p: None for p in PLACES}

        # provision-keys through board-1 while a run on board-2 is killed (in parallel: the
        # lab test is slow enough): the ROM port over RFC 2217 through ser2net, esptool's
        # default-reset, the robot's host and DTLS port from the place's RigBoardNetwork
        fresh = tmp_path / "board-1.json"
        prov = subprocess.Popen(
            [str(BIN / "provision-keys"), "--coordinator", coordinator, "--target",
             "labgrid:board-1", "--before", "default-reset", "--operator", "alice",
             "--credentials-out", str(fresh)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=interruptible)

        # a run killed with SIGINT (Ctrl-C to its process group) releases its place; the
        # place named by a labgrid tag
        assert client.run("set-tags", "role=spare", place="board-2").returncode == 0
        run = bench(coordinator, [creds["board-2"]], ["tag=role=spare"], tmp_path / "reports-int",
                    LONG_SUBSET)
        wait_for("rig bench acquired board-2",
                 lambda: run.poll() is not None or client.acquired_by("board-2") is not None,
                 180)
        assert run.poll() is None, run.communicate()[0][-3000:]
        os.killpg(run.pid, signal.SIGINT)
        run.communicate(timeout=120)
        assert run.returncode != 0
        assert client.acquired_by("board-2") is None

        done = prov.communicate(timeout=300)[0]
        assert prov.returncode == 0, done[-3000:]
        assert "connected: ESP32-S3" in done
        assert fresh.stat().st_mode & 0o777 == 0o600
        assert json.loads(fresh.read_text())["host"] == "127.0.0.1"

        # --target labgrid:PLACE resolved: the UART and the ROM port through labgrid's ser2net
        # as RFC 2217 (pyserial opens the UART as the rig does; esptool opened the ROM port)
        with held_place("board-1", coordinator) as board:
            assert board.uart.startswith("rfc2217://127.0.0.1:")
            serial.serial_for_url(board.uart, baudrate=921600, timeout=1).close()
            assert board.rom is not None and board.rom.startswith("rfc2217://127.0.0.1:")
            assert client.acquired_by("board-1") is not None
        assert client.holders() == {p: None for p in PLACES}

        # rig telemetry through the place until Ctrl-C: telemetry flows again (the board left
        # download mode when provision-keys let go of the ROM port), and SIGINT releases it
        watch = subprocess.Popen([str(BIN / "rig"), "telemetry", "--coordinator", coordinator,
                                  "--target", "labgrid:board-1", "--json", "--timeout", "60"],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, start_new_session=True, preexec_fn=interruptible)
        assert watch.stdout is not None
        first = watch.stdout.readline()  # blocks until a datagram arrived (or it exited)
        assert first.startswith("{"), watch.communicate(timeout=60)[1][-2000:]
        assert client.acquired_by("board-1") is not None
        os.killpg(watch.pid, signal.SIGINT)
        watch.communicate(timeout=120)
        assert client.holders() == {p: None for p in PLACES}
    finally:
        for proc in (prov, watch):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                proc.communicate(timeout=120)
        if lab.poll() is None:
            lab.send_signal(signal.SIGTERM)
        status = lab.wait(120)
        if lab.stdout is not None:
            lab.stdout.close()
    assert status == 0, (tmp_path / "lab.err").read_text()[-3000:]
    ptys = [line.split()[-1] for f in state.glob("board-*/exporter.yaml")
            for line in f.read_text().splitlines() if "/dev/pts/" in line]
    assert ptys
    assert leftovers([str(state), *(f"{pty}," for pty in ptys)]) == []
