"""A live shadow (``rig console --shadow``): the reference firmware on its own stepped clock
follows an emulator running on the real clock, input by input, and says the moment the
target's safety transitions or replies leave the reference's.

The inputs are taken at the same boundary as a suite's shadow run (rig.oracle.recording:
the bench client's ops and the DTLS clients' requests). Each is stamped with the emulator's
board time, estimated from its last ``status`` (``now_us``) plus the monotonic time since, so
a stamp is off by the bench API's round trip (a few ms): the timing tolerance is the
catalogue's plus one control period. The reference is advanced to the target's board time at
every poll and compared on what has settled (transitions older than the tolerance); the first
divergence is kept until the next boot the console did not cause, when the shadow starts
again from that boot.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import US_PER_MS
from rig.oracle.compare import (
    REASON_REQUIREMENTS,
    Divergence,
    timing_tolerance_us,
    value_tolerance,
)
from rig.oracle.model import ReferenceBoard, StepError
from rig.oracle.recording import ShadowRecorder
from rig.oracle.steps import Step


class LiveShadow(ShadowRecorder):
    """The reference following a real-clock emulator (see the module doc)."""

    def __init__(self, target: Any, config: FirmwareConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(target, "console")
        self.config = config
        self._clock = clock
        self._seen_us = 0  # the board time of the last status, and when it was read
        self._seen_at = 0.0
        self.board: ReferenceBoard | None = None
        self.target_transitions: list[tuple[int, str, str, str]] = []
        self.divergence: Divergence | None = None
        self._checked = 0
        self._expect_boot = False
        self._boot_no = 0
        self._count = 0

    # -- attaching: the bench client's and DTLS clients' inputs come to _input --------------
    def start(self, patch: Callable[[Any, str, Any], None]) -> None:
        from rig.target import FIRMWARE_INTERNALS

        if FIRMWARE_INTERNALS not in self.target.capabilities:
            self.mark(f"the {self.target.kind} target has no safety event log to compare")
            return
        client = self.target.bench()
        self._raw_call = client.call
        patch(client, "call", self._call)
        plain_client = self.target.dtls_client

        def dtls_client(credentials: Any, identity: str | None = None,
                        role: str | None = None, timeout_s: float = 5.0) -> Any:
            made = plain_client(credentials, identity=identity, role=role, timeout_s=timeout_s)
            self._wrap_client(made, credentials, identity, role)
            return made

        patch(self.target, "dtls_client", dtls_client)

    def _sync_now(self) -> None:
        """On the real clock the next status says the board time."""

    def _sample(self) -> None:
        """Motors are not compared live (the screen shows them); transitions and replies are."""

    def _board_now(self) -> int:
        if self.target.stepped:  # time moved only by the advances seen (now_us)
            return max(self.now_us, self._seen_us)
        return self._seen_us + round((self._clock() - self._seen_at) * 1e6)

    def _rel(self, t_us: int) -> int:
        return t_us - self.boot_us

    def _advance(self, t_us: int) -> None:
        assert self.board is not None
        ahead = self._rel(t_us) - self.board.runner.now_us
        if ahead > 0:
            self.board.apply(self._count, {"op": "wait", "ms": ahead / US_PER_MS})
            self._count += 1

    def _input(self, step: Step, reply: tuple[str, str, float, bool] | None = None) -> None:
        if self.board is None or self.divergence is not None or self.not_shadowed:
            return
        try:
            self._follow(step, reply)
        except Exception as exc:  # the shadow must never break the console's own action
            self.mark(f"the shadow failed on {step['op']}: {type(exc).__name__}: {exc}")

    def _follow(self, step: Step, reply: tuple[str, str, float, bool] | None) -> None:
        assert self.board is not None
        t_us = self._board_now()
        self._advance(t_us)
        if step["op"] == "relay_clear_all":
            steps: list[Step] = [{"op": "relay_clear", "channel": 0},
                                 {"op": "relay_clear", "channel": 1}]
        else:
            steps = [step]
        try:
            for one in steps:
                self.board.apply(self._count, one)
                self._count += 1
        except (StepError, ValueError) as exc:
            self.mark(f"the shadow refused {step['op']}: {exc}")
            return
        if step["op"] == "power_cycle":
            self._expect_boot = True
        if reply is not None and self.board.obs.replies:
            _, at, result, state, limit, holds = self.board.obs.replies[-1]
            got_result, got_state, got_limit, got_holds = reply
            if ((result, state, holds) != (got_result, got_state, got_holds)
                    or abs(limit - got_limit) > value_tolerance()):
                reqs = (["NET-AUTH"] if holds != got_holds else
                        ["SAFE-CLAMP"] if {result, got_result} <= {"ACCEPTED", "CLAMPED"}
                        else ["SAFE-ESTOP"])
                self._diverged(Divergence(
                    "reply", at, reqs,
                    f"reply to {step['op']}: shadow {result} {state} limit={limit:.3f}, "
                    f"target {got_result} {got_state} limit={got_limit:.3f}"))

    # -- polling ----------------------------------------------------------------------------
    def poll(self, now_us: int, events: list[dict[str, Any]]) -> str:
        """Feed one status's board time and the events since the last poll; the line the
        console shows."""
        self._seen_us, self._seen_at = int(now_us), self._clock()
        if self.not_shadowed:
            return f"off: {self.not_shadowed}"
        for e in events:
            boot = int(e.get("boot", 0))
            if boot != self._boot_no:  # the first event of a boot
                self._boot_no = boot
                if self._expect_boot and self.board is not None:
                    self._expect_boot = False  # the console's power cycle: the shadow made it
                elif e.get("reason") == "boot":
                    self._restart(int(e["t_us"]))  # a boot the console did not make
                    continue
                else:  # booted with the E-stop held: the shadow cannot know since when
                    self.board = None
            if self.board is not None:
                self.target_transitions.append((self._rel(int(e["t_us"])), str(e["from"]),
                                                str(e["to"]), str(e["reason"])))
        if self.board is None:
            return "waiting for a boot to follow"
        if self.divergence is None:
            self._advance(self._seen_us)
            self._check()
        if self.divergence is not None:
            d = self.divergence
            return (f"DIVERGED at {d.t_us / 1000:.1f} ms ({', '.join(d.requirements)}): "
                    f"{d.summary}")
        return f"in step ({self._checked} transitions agree)"

    def _restart(self, boot_us: int) -> None:
        self.boot_us = boot_us
        self.board = ReferenceBoard(self.config)
        self.target_transitions = [(0, "SAFETY_ESTOPPED", "SAFETY_SELF_TEST", "boot")]
        self.divergence = None
        self._checked = 0
        self._count = 0

    def _diverged(self, divergence: Divergence) -> None:
        if self.divergence is None:
            self.divergence = divergence

    def _check(self) -> None:
        assert self.board is not None
        shadow = self.board.obs.transitions
        slack = self.config.control_period_us  # the stamps' real-clock jitter
        settled = self.board.runner.now_us - 2 * max(
            timing_tolerance_us(r, self.config) for rs in REASON_REQUIREMENTS.values()
            for r in rs) - slack
        while True:
            i = self._checked
            a = shadow[i] if i < len(shadow) else None
            b = self.target_transitions[i] if i < len(self.target_transitions) else None
            if a is None and b is None:
                return
            reqs: list[str] = []
            for side in sorted((x for x in (b, a) if x is not None), key=lambda x: x[0]):
                if side is not None:
                    reqs += [r for r in REASON_REQUIREMENTS.get(side[3], ()) if r not in reqs]
            if a is not None and b is not None:
                tol = min((timing_tolerance_us(r, self.config) for r in reqs),
                          default=self.config.control_period_us) + slack
                if a[1:] != b[1:]:
                    self._diverged(Divergence("transition", min(a[0], b[0]), reqs,
                                              f"transition #{i}: shadow {a[2]} ({a[3]}), "
                                              f"target {b[2]} ({b[3]})"))
                    return
                if abs(a[0] - b[0]) > tol:
                    self._diverged(Divergence(
                        "transition", min(a[0], b[0]), reqs,
                        f"transition #{i} to {a[2]} at {a[0] / 1000:.1f} ms on the shadow, "
                        f"{b[0] / 1000:.1f} ms on the target (tolerance {tol / 1000:g} ms)"))
                    return
                self._checked += 1
                continue
            seen = a if a is not None else b
            assert seen is not None
            if seen[0] > settled:
                return  # the other side may still make it within the tolerance
            who = "target" if b is None else "shadow"
            self._diverged(Divergence("transition", seen[0], reqs,
                                      f"the {who} never made transition #{i}: "
                                      f"{seen[1]} -> {seen[2]} ({seen[3]})"))
            return
