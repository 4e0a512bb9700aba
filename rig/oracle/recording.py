"""Shadow runs of the suites (``rig bench --shadow``): what a test sends to a target and what
the target shows, recorded at the target boundary, as a scenario the reference can replay.

A :class:`ShadowRecorder` is attached to the target of one test (the plugin's ``board``
fixture, after its strategy has brought the board to a fresh boot). It sees every input as it
goes out, stamped with the board time it happened at: DTLS control requests (and their
replies), the E-stop actuator, power cycles, the service action and bench faults, and time
passing (``advance``, ``wait_state``). It samples the motor outputs through the target's
instruments after each input and each advance, and reads the safety transitions the target
made from its event log when the test ends. :meth:`ShadowRecorder.finish` turns that into a
:class:`ShadowCase`: the steps of a scenario that starts at the target's boot (the shadow
boots at board time 0) and the target's observation on the same time base, which
rig.oracle.worker replays on the reference and compares (rig.oracle.compare.compare_shadow).

An input the shadow cannot reproduce (a raw datagram, a micro-ROS command, a fault kind the
reference has no step for, an identity outside the operators) marks the test "not shadowed"
with the reason, so it never shows as a false divergence.

This module imports no firmware: the pytest plugin uses it, and the reference runs in the
worker process.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rig.oracle.steps import MAX_WAIT_MS, OPERATORS, Step

# motor names in the order the reference reports its duties
MOTOR_ORDER = ("fl", "fr", "rl", "rr")
# bench ops that only read: they are not inputs
READ_ONLY_OPS = frozenset({"hello", "status", "ground_truth", "motors", "events", "counters",
                           "dtls_sessions", "wifi_status", "wifi_aps", "senses", "supply",
                           "duty"})
# bench ops that change nothing the safety rules see
NEUTRAL_OPS = frozenset({"wifi_ap_set", "wifi_ap_remove"})


@dataclass
class ShadowCase:
    """One test's inputs and what the target showed, ready for the shadow."""

    nodeid: str
    steps: list[Step] = field(default_factory=list)
    target: dict[str, Any] = field(default_factory=dict)  # an Observation's JSON
    samples: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    duty_tolerance: float = 1e-3
    not_shadowed: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"nodeid": self.nodeid, "steps": self.steps, "target": self.target,
                "samples": [[t, list(d)] for t, d in self.samples],
                "duty_tolerance": self.duty_tolerance, "not_shadowed": self.not_shadowed}


def _channel(value: Any) -> int | None:
    if value in (0, 1):
        return int(value)
    return {"K1": 0, "K2": 1}.get(str(value).upper())


def _driver(value: Any) -> int | None:
    if value in (0, 1):
        return int(value)
    return {"front": 0, "rear": 1}.get(str(value).lower())


class ShadowRecorder:
    """Records one test's inputs and outputs on a stepped emulator (see the module doc)."""

    def __init__(self, target: Any, nodeid: str) -> None:
        self.target = target
        self.nodeid = nodeid
        self.inputs: list[tuple[int, Step]] = []  # (board time us, step)
        self.replies: dict[int, tuple[int, str, str, float, bool]] = {}  # input index ->
        self.samples: list[tuple[int, tuple[float, ...]]] = []
        self.not_shadowed: str | None = None
        self.duty_tolerance = 1e-3
        self.now_us = 0
        self.boot_us = 0
        self._since = 0
        self._whos: dict[str, str] = {}
        self._injected: set[str] = set()
        self._raw_call: Callable[..., Any] | None = None
        self._uart_rx = (0, 0)
        self._in_request = False

    # -- attaching --------------------------------------------------------------------------
    def start(self, patch: Callable[[Any, str, Any], None]) -> None:
        """Hook the target's bench client and DTLS clients (``patch(obj, name, value)`` is a
        monkeypatch's setattr, undone after the test)."""
        from rig.target import FIRMWARE_INTERNALS, INSTRUMENTS, STEPPED_CLOCK

        caps = self.target.capabilities
        missing = [c for c in (STEPPED_CLOCK, FIRMWARE_INTERNALS, INSTRUMENTS) if c not in caps]
        if missing:
            self.mark(f"the {self.target.kind} target lacks {', '.join(missing)}: a shadow "
                      "needs exact board times and the safety event log (a stepped emulator)")
            return
        client = self.target.bench()
        raw: Callable[..., Any] = client.call
        self._raw_call = raw
        self.now_us = int(raw("advance", ms=0)["now_us"])
        events = raw("events", since=0)["events"]
        current = [e for e in events if events and e.get("boot") == events[-1].get("boot")]
        if not current or current[0].get("reason") != "boot":
            self.mark("the target's event log does not start its current boot with a plain "
                      "boot (the E-stop held at boot, or more than the 4096 events it keeps)")
            return
        self.boot_us = int(current[0]["t_us"])
        self._since = int(current[0]["seq"]) - 1
        self._uart_rx = self._uart_bytes()
        patch(client, "call", self._call)
        plain_client = self.target.dtls_client

        def dtls_client(credentials: Any, identity: str | None = None,
                        role: str | None = None, timeout_s: float = 5.0) -> Any:
            made = plain_client(credentials, identity=identity, role=role, timeout_s=timeout_s)
            self._wrap_client(made, credentials, identity, role)
            return made

        patch(self.target, "dtls_client", dtls_client)
        self._sample()

    def mark(self, reason: str) -> None:
        """This test cannot be shadowed (the first reason is kept)."""
        if self.not_shadowed is None:
            self.not_shadowed = reason

    # -- the bench boundary -----------------------------------------------------------------
    def _call(self, op: str, **args: Any) -> Any:
        assert self._raw_call is not None
        if op in READ_ONLY_OPS or op in NEUTRAL_OPS:
            return self._raw_call(op, **args)
        step = None if self.not_shadowed else self._bench_step(op, args)
        result = self._raw_call(op, **args)
        if op == "advance":
            self.now_us = int(result["now_us"])
        elif op == "wait_state":
            self._sync_now()
        elif step is not None:
            self._input(step)
        self._sample()
        return result

    def _uart_bytes(self) -> tuple[int, int]:
        """The board's inputs the recorder does not see, counted: micro-ROS bytes on the UART
        and ROM loader sessions (provisioning, the relay service through the ROM port)."""
        assert self._raw_call is not None
        counters = self._raw_call("counters")
        return int(counters.get("uart_rx_bytes", 0)), int(counters.get("rom_sessions", 0))

    def _sync_now(self) -> None:
        """Board time moved by an amount the op does not say: ask the stepped clock."""
        assert self._raw_call is not None
        self.now_us = int(self._raw_call("advance", ms=0)["now_us"])

    def _input(self, step: Step, reply: tuple[str, str, float, bool] | None = None) -> None:
        """One input at the current board time (with its reply, for a request)."""
        self.inputs.append((self.now_us, step))
        if reply is not None:
            self.replies[len(self.inputs) - 1] = (self.now_us, *reply)

    def _bench_step(self, op: str, args: dict[str, Any]) -> Step | None:
        """The scenario step of a bench op, or None (marking the test) if there is none."""
        if op in ("advance", "wait_state"):
            return None
        if op == "estop" and args.get("action") in ("press", "release"):
            return {"op": str(args["action"])}
        if op == "power_cycle":
            return {"op": "power_cycle"}
        if op == "service_relay":
            return {"op": "service"}
        if op == "fault":
            return self._fault_step(args)
        if op == "fault_clear":
            return self._clear_step(args)
        self.mark(f"bench op {op!r} has no shadow step")
        return None

    def _fault_step(self, args: dict[str, Any]) -> Step | None:
        kind = str(args.get("kind"))
        step: Step | None = None
        if kind == "relay" and _channel(args.get("channel")) is not None:
            step = {"op": "relay", "channel": _channel(args["channel"]), "mode": args["mode"]}
        elif (kind == "nfault" and _driver(args.get("driver")) is not None
              and isinstance(args.get("cycles"), int) and args.get("ms") is None):
            step = {"op": "nfault", "driver": _driver(args["driver"]), "cycles": args["cycles"]}
        elif (kind == "current" and isinstance(args.get("amps"), int | float)
              and args.get("ms") is None):
            step = {"op": "current", "amps": float(args["amps"])}
        elif kind == "stall" and isinstance(args.get("ms"), int | float):
            step = {"op": "stall", "ms": float(args["ms"])}
        if step is None:
            self.mark(f"fault {kind} {sorted(args)} has no shadow step")
        else:
            self._injected.add(kind)
        return step

    def _clear_step(self, args: dict[str, Any]) -> Step | None:
        kind = str(args.get("kind"))
        if kind not in self._injected:
            return None  # healing what was never broken in this test changes nothing
        if kind == "relay":
            channel = _channel(args.get("channel"))
            if args.get("channel") is None:
                return {"op": "relay_clear_all"}
            if channel is not None:
                return {"op": "relay_clear", "channel": channel}
        if kind == "current":
            return {"op": "current", "amps": 0.0}
        self.mark(f"clearing a {kind} fault has no shadow step")
        return None

    # -- the DTLS boundary ------------------------------------------------------------------
    def _wrap_client(self, client: Any, credentials: Any, identity: str | None,
                     role: str | None) -> None:
        try:
            chosen = credentials.choose(identity, role)
            who_role = str(chosen.role)
        except (AttributeError, ValueError, LookupError):
            who_role = "unknown"
        plain_request, plain_send = client.request, client.send_raw

        def request(message: Any, timeout_s: float | None = None) -> Any:
            step = self._request_step(client.identity, who_role, message)
            self._in_request = True
            try:
                reply = plain_request(message, timeout_s)
            except Exception:
                if step is not None:
                    self.mark(f"a {type(message).__name__} request got no reply")
                raise
            finally:
                self._in_request = False
            if step is not None and not self.not_shadowed:
                self._input(step, (reply.result.name, reply.state.name,
                                   float(reply.speed_limit_mps), bool(reply.flags & 1)))
                self._sample()
            return reply

        def send_raw(payload: bytes) -> None:
            if not self._in_request:
                self.mark("a raw datagram was sent (the shadow takes whole requests only)")
            plain_send(payload)

        client.request = request
        client.send_raw = send_raw

    def _request_step(self, identity: str, role: str, message: Any) -> Step | None:
        kind = type(message).__name__
        if kind == "Ping":
            return None  # changes nothing; its reply is not a safety output
        if role != "operator":
            self.mark(f"a request from {role} identity (the shadow has operators only)")
            return None
        if identity not in self._whos:
            if len(self._whos) >= len(OPERATORS):
                self.mark(f"more than {len(OPERATORS)} operators")
                return None
            self._whos[identity] = OPERATORS[len(self._whos)]
        who = self._whos[identity]
        if kind == "Velocity":
            return {"op": "cmd", "who": who, "vx": float(message.vx_mps),
                    "vy": float(message.vy_mps), "wz": float(message.wz_radps)}
        ops = {"SetSpeedLimit": "limit", "RecoveryRequest": "reset",
               "RecoveryConfirm": "confirm", "SoftStop": "soft_stop", "Release": "release_auth"}
        if kind not in ops:
            self.mark(f"a {kind} request has no shadow step")
            return None
        step: Step = {"op": ops[kind], "who": who}
        if kind == "SetSpeedLimit":
            step["mps"] = float(message.speed_limit_mps)
        return step

    # -- outputs ----------------------------------------------------------------------------
    def _sample(self) -> None:
        if self.not_shadowed:
            return
        reading = self.target.instruments().duty()
        self.duty_tolerance = max(1e-3, float(reading.get("resolution") or 0.0))
        duty = reading["duty"]
        names = [n for n in MOTOR_ORDER if n in duty] or list(duty)
        sample = (self.now_us - self.boot_us, tuple(float(duty[n]) for n in names))
        if not self.samples or self.samples[-1] != sample:
            self.samples.append(sample)

    def finish(self) -> ShadowCase:
        """The scenario and the target's observation (call after the test, before the next
        test's strategy resets the target)."""
        case = ShadowCase(self.nodeid, duty_tolerance=self.duty_tolerance,
                          not_shadowed=self.not_shadowed)
        if self._raw_call is not None and not self.not_shadowed:
            uart, rom = self._uart_bytes()
            # micro-ROS traffic (an agent, a companion's bridge) or the ROM loader reached the
            # board around the recorder
            if uart != self._uart_rx[0]:
                self.mark("the micro-ROS UART carried traffic (its commands are not fed to "
                          "the shadow)")
            elif rom != self._uart_rx[1]:
                self.mark("the ROM loader port was used (provisioning or the relay service "
                          "through it are not fed to the shadow)")
        case.not_shadowed = self.not_shadowed
        if self.not_shadowed or self._raw_call is None:
            return case
        end_us = int(self._raw_call("advance", ms=0)["now_us"])
        events = self._raw_call("events", since=self._since)["events"]
        transitions = [[int(e["t_us"]) - self.boot_us, str(e["from"]), str(e["to"]),
                        str(e["reason"])] for e in events if int(e["seq"]) > self._since]
        steps: list[Step] = []
        step_times: list[int] = []
        replies: list[list[Any]] = []
        cursor = self.boot_us

        def wait_until(t_us: int) -> None:
            nonlocal cursor
            while t_us > cursor:
                chunk = min(t_us - cursor, int(MAX_WAIT_MS * 1000))
                step_times.append(cursor - self.boot_us)
                steps.append({"op": "wait", "ms": chunk / 1000})
                cursor += chunk

        for index, (t_us, step) in enumerate(self.inputs):
            wait_until(t_us)
            if index in self.replies:
                t, result, state, limit, holds = self.replies[index]
                replies.append([len(steps), t - self.boot_us, result, state, limit, holds])
            step_times.append(cursor - self.boot_us)
            if step["op"] == "relay_clear_all":
                steps += [{"op": "relay_clear", "channel": 0}, {"op": "relay_clear", "channel": 1}]
                step_times.append(cursor - self.boot_us)
            else:
                steps.append(step)
        wait_until(end_us)
        case.steps = steps
        case.samples = self.samples
        case.target = {"transitions": transitions, "motors": [], "replies": replies,
                       "step_times": step_times, "end_us": end_us - self.boot_us}
        return case


class ShadowWorker:
    """The reference, in its own process (rig.oracle.worker, this checkout's firmware port on
    its own stepped clock), taking the suites' cases as they come and answering each with its
    first divergence. Answers are read as they arrive, so a long run never fills a pipe."""

    def __init__(self) -> None:
        import os
        import subprocess
        import sys
        from pathlib import Path

        import rig

        env = dict(os.environ)
        # the shadow is this checkout's firmware port, whatever the target runs
        env["PYTHONPATH"] = str(Path(rig.__file__).resolve().parents[1])
        self.proc = subprocess.Popen([sys.executable, "-m", "rig.oracle.worker"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, env=env)
        self.pending: list[str] = []
        self.results: list[dict[str, Any]] = []

    def submit(self, case: ShadowCase) -> None:
        if case.not_shadowed is not None:
            self.results.append({"nodeid": case.nodeid, "not_shadowed": case.not_shadowed})
            return
        self._read(block=False)
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps({"shadow": case.to_json()}) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            self.results.append({"nodeid": case.nodeid, "error": "the shadow worker exited"})
            return
        self.pending.append(case.nodeid)

    def _read(self, block: bool, timeout_s: float = 600.0) -> None:
        import select
        import time

        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while self.pending:
            left = max(0.0, deadline - time.monotonic()) if block else 0.0
            ready, _, _ = select.select([self.proc.stdout], [], [], left)
            if not ready:
                if block:
                    for nodeid in self.pending:
                        self.results.append({"nodeid": nodeid,
                                             "error": f"no answer within {timeout_s:.0f} s"})
                    self.pending.clear()
                return
            line = self.proc.stdout.readline()
            if not line:
                for nodeid in self.pending:
                    self.results.append({"nodeid": nodeid, "error": "the shadow worker exited"})
                self.pending.clear()
                return
            answer = json.loads(line)
            self.pending.remove(str(answer.get("nodeid")))
            self.results.append(answer)

    def close(self) -> list[dict[str, Any]]:
        """Every answer (waiting for the ones still running), then the worker is stopped."""
        self._read(block=True)
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            try:
                self.proc.stdin.write("\n")
                self.proc.stdin.close()
                self.proc.wait(30)
            except (BrokenPipeError, OSError):
                pass
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.results
