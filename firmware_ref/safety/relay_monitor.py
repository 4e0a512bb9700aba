"""SAFE-RELAY detection: the boot self-test sequence and the per-cycle coil vs mirror comparison.

Decides when a reading counts as a mismatch (after the settle window, one event per episode);
counting, persisting and escalating the faults is the core's job. Knows nothing of I2C or GPIO.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

Pair = tuple[bool, bool]

# each channel alone, both off between, then both on: a stuck, welded or cross-wired channel
# shows in at least one step (docs/safety.md)
SELF_TEST_PATTERNS: tuple[Pair, ...] = (
    (False, False),
    (True, False),
    (False, False),
    (False, True),
    (True, True),
)


class SelfTestOutcome(Enum):
    PASSED = "passed"
    FAILED = "failed"


@dataclass(frozen=True)
class RelayMismatch:
    expected: Pair
    seen: Pair

    def describe(self) -> str:
        names = ("K1", "K2")
        parts = [
            f"{n} expected {'closed' if e else 'open'}, mirror says {'closed' if s else 'open'}"
            for n, e, s in zip(names, self.expected, self.seen, strict=True)
            if e != s
        ]
        return "; ".join(parts)


class RelayMonitor:
    """Tracks the coil command and judges mirror readings against it.

    The expected contact state is "coil commanded AND E-stop button not pressed", since the
    button cuts the coil supply in hardware; any change of either starts a settle window in
    which readings are not judged.
    """

    def __init__(self, settle_us: int) -> None:
        self.settle_us = settle_us
        self.commanded: Pair = (False, False)
        self.button_pressed = False
        self._settle_from_us = 0
        self.latest: Pair | None = None
        self.agreeing = False  # last judged reading matched
        self._in_event = False
        self.mismatch_events = 0
        self.self_test_step: int | None = None
        self.self_test_detail = ""

    # inputs -------------------------------------------------------------------------------
    def command(self, coils: Pair, now_us: int) -> None:
        if coils != self.commanded:
            self.commanded = coils
            self._settle_from_us = now_us
            self.agreeing = False  # must be confirmed afresh after the change

    def button_edge(self, pressed: bool, now_us: int) -> None:
        self.button_pressed = pressed
        self._settle_from_us = now_us
        self.agreeing = False

    @property
    def expected(self) -> Pair:
        return (
            self.commanded[0] and not self.button_pressed,
            self.commanded[1] and not self.button_pressed,
        )

    def settled(self, now_us: int) -> bool:
        return now_us - self._settle_from_us >= self.settle_us

    # continuous check ---------------------------------------------------------------------
    def check(self, now_us: int, mirrors: Pair | None) -> RelayMismatch | None:
        """Judge one cycle's reading; return a mismatch only when a new fault episode starts.

        An unreadable MCP23017 (``None``) is not judged here: the nFAULT path already treats
        it as a fault reading and stops the motors, and a bus glitch must not count toward
        the permanent relay latch.
        """
        self.latest = mirrors
        if mirrors is None or not self.settled(now_us):
            return None
        if mirrors == self.expected:
            self.agreeing = True
            self._in_event = False
            return None
        self.agreeing = False
        if self._in_event:
            return None
        self._in_event = True
        self.mismatch_events += 1
        return RelayMismatch(self.expected, mirrors)

    # boot self-test -----------------------------------------------------------------------
    def start_self_test(self, now_us: int) -> Pair:
        """Begin the sequence; returns the first coil pattern to command."""
        self.self_test_step = 0
        self.self_test_detail = ""
        self._in_event = False
        self._settle_from_us = now_us
        self.command(SELF_TEST_PATTERNS[0], now_us)
        return SELF_TEST_PATTERNS[0]

    def abort_self_test(self) -> None:
        self.self_test_step = None

    def self_test_tick(self, now_us: int, mirrors: Pair | None) -> SelfTestOutcome | None:
        """Advance the self-test by one cycle; the caller commands ``self.commanded`` after it."""
        self.latest = mirrors
        step = self.self_test_step
        if step is None:
            return None
        if self.button_pressed:
            # coils are cut by the button: nothing can be learnt, wait for release
            self._settle_from_us = now_us
            return None
        if mirrors is None or not self.settled(now_us):
            return None
        expected = SELF_TEST_PATTERNS[step]
        if mirrors != expected:
            self.self_test_step = None
            self.agreeing = False
            self._in_event = True  # the continuous check must not count this episode again
            self.mismatch_events += 1
            self.self_test_detail = f"step {step}: {RelayMismatch(expected, mirrors).describe()}"
            return SelfTestOutcome.FAILED
        self.agreeing = True
        if step + 1 == len(SELF_TEST_PATTERNS):
            self.self_test_step = None
            return SelfTestOutcome.PASSED
        self.self_test_step = step + 1
        self.command(SELF_TEST_PATTERNS[step + 1], now_us)
        return None
