"""Targets a scenario runs on beside the shadow.

``emu``: the firmware port of this checkout on the simulated board in a worker process
(rig.oracle.worker), built from the Kconfig defaults or ``--sdkconfig``.
``emu-tree:DIR``: the same, with the project tree at DIR first on the import path: a copy of
the project with a changed firmware (the mutation check's broken copies) is the target while
the shadow stays this checkout's firmware.

Real boards and attached emulators run on the wall clock and take commands only over DTLS;
a scenario needs a stepped clock and bench inputs at exact board times, so they are refused
with a clear error (a shadow beside them during ``rig bench`` is not built yet).
"""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Protocol

from rig.errors import UserError
from rig.oracle.model import Observation, Step

# one scenario is bounded in board time; this is a generous wall-clock bound for a busy runner
SCENARIO_TIMEOUT_S = 300.0


class ScenarioTargetError(UserError):
    """The scenario target cannot be started or stopped answering."""


class ScenarioTarget(Protocol):
    name: str

    def submit(self, steps: list[Step]) -> None: ...

    def collect(self) -> Observation: ...

    def close(self) -> None: ...


class WorkerTarget:
    """A worker process running one project tree's firmware port, a fresh board a scenario."""

    def __init__(self, tree: Path | None = None, sdkconfig: Path | None = None,
                 name: str = "emu") -> None:
        self.name = name
        self.scenarios = 0
        env = dict(os.environ)
        if tree is not None:
            if not (tree / "firmware_ref").is_dir() or not (tree / "rig").is_dir():
                raise ScenarioTargetError(
                    f"{tree} is not a project tree (it needs firmware_ref/ and rig/)")
            env["PYTHONPATH"] = str(tree.resolve())
        cmd = [sys.executable, "-m", "rig.oracle.worker"]
        if sdkconfig is not None:
            cmd += ["--sdkconfig", str(sdkconfig)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env,
                                     cwd=str(tree) if tree is not None else None)
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)

    def run(self, steps: list[Step]) -> Observation:
        self.submit(steps)
        return self.collect()

    def submit(self, steps: list[Step]) -> None:
        """Start ``steps`` on the target (it runs while the caller runs the shadow)."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps({"steps": steps}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            raise ScenarioTargetError(f"the {self.name} target exited: {self._stderr()}") from None

    def collect(self) -> Observation:
        """What the target showed for the scenario last submitted."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + SCENARIO_TIMEOUT_S
        while not self._sel.select(timeout=max(0.0, deadline - time.monotonic())):
            if time.monotonic() >= deadline:
                self.close()
                raise ScenarioTargetError(
                    f"the {self.name} target gave no answer within {SCENARIO_TIMEOUT_S:.0f} s")
        line = self.proc.stdout.readline()
        if not line:
            raise ScenarioTargetError(f"the {self.name} target exited: {self._stderr()}")
        answer = json.loads(line)
        if "error" in answer:
            raise ScenarioTargetError(f"the {self.name} target refused a scenario: "
                                      f"{answer['error']}")
        self.scenarios += 1
        return Observation.from_json(answer["observation"])

    def _stderr(self) -> str:
        self.close()
        err = self.proc.stderr.read() if self.proc.stderr is not None else ""
        lines = [line for line in err.strip().splitlines() if line.strip()]
        return lines[-1] if lines else f"exit status {self.proc.returncode}"

    def close(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            try:
                self.proc.stdin.write("\n")
                self.proc.stdin.close()
                self.proc.wait(10)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._sel.close()
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def open_target(spec: str, sdkconfig: Path | None = None) -> WorkerTarget:
    """The scenario target named by ``--target``."""
    if spec in ("emu", "auto"):
        return WorkerTarget(None, sdkconfig, name="emu")
    if spec.startswith("emu-tree:"):
        tree = Path(spec.removeprefix("emu-tree:"))
        if not tree.is_dir():
            raise ScenarioTargetError(f"--target {spec}: {tree} is not a directory")
        return WorkerTarget(tree, sdkconfig, name=spec)
    raise ScenarioTargetError(
        f"--target {spec}: scenarios need a target on a stepped clock with bench inputs "
        "(emu, or emu-tree:DIR); real boards and attached emulators are not supported yet")
