"""SAFE-NFAULT: the 3-consecutive-cycle debounce of the two DRV8833 nFAULT lines.

Fed one reading per control cycle (None = the MCP23017 read failed, counted as a fault on
both lines: fail safe). Knows nothing of I2C or of what a debounced fault does.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NFaultMonitor:
    debounce_cycles: int = 3
    consecutive: tuple[int, int] = (0, 0)
    latest: tuple[bool, bool] | None = None  # last reading; None = read failed
    events: int = 0
    glitches_ignored: int = 0
    _reported: tuple[bool, bool] = (False, False)

    def update(self, reading: tuple[bool, bool] | None) -> int | None:
        """Take one cycle's reading; return the driver index whose fault just became debounced."""
        self.latest = reading
        lines = (True, True) if reading is None else reading
        fired: int | None = None
        counts = list(self.consecutive)
        reported = list(self._reported)
        for i, active in enumerate(lines):
            if active:
                counts[i] += 1
                if counts[i] >= self.debounce_cycles and not reported[i]:
                    reported[i] = True
                    self.events += 1
                    fired = i if fired is None else fired
            else:
                if 0 < counts[i] < self.debounce_cycles:
                    self.glitches_ignored += 1
                counts[i] = 0
                reported[i] = False
        self.consecutive = (counts[0], counts[1])
        self._reported = (reported[0], reported[1])
        return fired

    @property
    def clear(self) -> bool:
        """Both lines read inactive on the last cycle (a reset may proceed)."""
        return self.latest is not None and not any(self.latest)
