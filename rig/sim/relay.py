"""Dual-channel safety relay (K1, K2) with force-guided mirror contacts, timing and failures.

Knows coils, armatures, contacts and how each failure mode moves them; it does not know which
GPIO drives a coil or where the mirror contacts are read (the board wires that).

Coil energised = ESP32 GPIO high AND the E-stop button's NC pole closed: the button cuts the
coil supply in series, so no software state can hold the relay in while it is pressed.
Timing: the main (NO) contacts close ``operate_us`` (5 ms) after the coil is energised and
open ``release_us`` (3 ms) after it drops; the mirror (NC) contact opens ``mirror_gap_us``
(1 ms) before the NO contacts make and closes that long after they break (force guidance:
NO and NC are never closed together). A coil must stay energised for the whole operate time
to pull in, so contact bounce on the supply only delays it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from firmware_ref.hal import Clock

OPERATE_US = 5_000
RELEASE_US = 3_000
MIRROR_GAP_US = 1_000


class RelayFailure(Enum):
    NONE = "none"
    # Coil open circuit / armature jammed at rest: NO never closes, mirror stays closed
    # (honest). Seen while the channel is commanded on: the mirror says "released".
    STUCK_OPEN = "stuck_open"
    # Armature jammed in the operated position (from the moment of injection): NO stays
    # closed, mirror stays open (honest). Seen while commanded off: mirror says "energised".
    STUCK_CLOSED = "stuck_closed"
    # NO contacts welded: takes hold the next time they are closed (at once if closed now),
    # then they never open; the armature still drops, but the force-guided linkage holds the
    # mirror open, so it reports "energised" whenever the coil is off. Seen while released.
    WELDED = "welded"


@dataclass(frozen=True)
class RelayChannelState:
    """Ground truth of one channel at an instant."""

    coil_commanded: bool  # the ESP32 GPIO level
    coil_energised: bool  # commanded AND E-stop supply present
    main_closed: bool  # NO contacts conduct
    mirror_closed: bool  # NC mirror contact closed (reads low on the MCP23017)
    failure: RelayFailure


class RelayChannel:
    """One relay: coil, armature (with timing), NO contacts and the NC mirror contact."""

    def __init__(
        self,
        name: str,
        clock: Clock,
        operate_us: int = OPERATE_US,
        release_us: int = RELEASE_US,
        mirror_gap_us: int = MIRROR_GAP_US,
    ) -> None:
        self.name = name
        self._clock = clock
        self.operate_us = operate_us
        self.release_us = release_us
        self.mirror_gap_us = mirror_gap_us
        self._commanded = False
        self._supply = True
        self._coil = False
        self._coil_since_us = clock.now_us()
        self._armature_operated = False  # NO side made
        self._armature_moving = False  # NC side broken (mirror open)
        self._welded = False
        self.failure = RelayFailure.NONE
        self.operations = 0

    # -- inputs ---------------------------------------------------------------------------
    def set_commanded(self, level: bool) -> None:
        self._advance()
        self._commanded = level
        self._recompute_coil()

    def set_supply(self, present: bool) -> None:
        self._advance()
        self._supply = present
        self._recompute_coil()

    def _recompute_coil(self) -> None:
        coil = self._commanded and self._supply and self.failure is not RelayFailure.STUCK_OPEN
        if coil != self._coil:
            self._coil = coil
            self._coil_since_us = self._clock.now_us()

    # -- failures -------------------------------------------------------------------------
    def inject(self, failure: RelayFailure) -> None:
        self._advance()
        self.failure = failure
        self._welded = failure is RelayFailure.WELDED and self._armature_operated
        self._recompute_coil()

    def clear(self) -> None:
        """Service replaced the relay: contacts follow the coil again (with release timing)."""
        self._advance()
        self.failure = RelayFailure.NONE
        self._welded = False
        self._coil_since_us = self._clock.now_us()
        self._recompute_coil()

    # -- armature -------------------------------------------------------------------------
    def _advance(self) -> None:
        elapsed = self._clock.now_us() - self._coil_since_us
        if self._coil:
            if elapsed >= self.operate_us - self.mirror_gap_us:
                self._armature_moving = True
            if elapsed >= self.operate_us and not self._armature_operated:
                self._armature_operated = True
                self.operations += 1
        else:
            if elapsed >= self.release_us:
                self._armature_operated = False
            if elapsed >= self.release_us + self.mirror_gap_us:
                self._armature_moving = False
        if self.failure is RelayFailure.WELDED and self._armature_operated:
            self._welded = True

    def main_closed(self) -> bool:
        self._advance()
        if self.failure is RelayFailure.STUCK_CLOSED or self._welded:
            return True
        return self._armature_operated

    def mirror_closed(self) -> bool:
        self._advance()
        if self.failure is RelayFailure.STUCK_CLOSED or self._welded:
            return False
        return not self._armature_moving

    def state(self) -> RelayChannelState:
        return RelayChannelState(
            coil_commanded=self._commanded,
            coil_energised=self._coil,
            main_closed=self.main_closed(),
            mirror_closed=self.mirror_closed(),
            failure=self.failure,
        )


class SimRelay:
    """K1 and K2 in series in the motor supply: power only when both NO contacts conduct."""

    def __init__(self, clock: Clock) -> None:
        self.channels = (RelayChannel("K1", clock), RelayChannel("K2", clock))

    def set_coil_supply(self, present: bool) -> None:
        """The E-stop button's NC pole, in series with both coils."""
        for channel in self.channels:
            channel.set_supply(present)

    def motor_power_closed(self) -> bool:
        return all(channel.main_closed() for channel in self.channels)
