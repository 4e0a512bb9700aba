"""Runs the firmware port on the simulated board: one scheduler, a stepped or a real clock.

The single-threaded driver the sim demo and the firmware tests use (the emulator has its own
threaded executor); it knows the SimBoard and the Firmware's public API, nothing of channels.
"""

from __future__ import annotations

import time
from typing import Literal

from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.firmware import Firmware
from firmware_ref.hal import Clock, SteppedClock, ms
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.nvs.storage import Nvs
from firmware_ref.partitions import DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE, PartitionFlash
from firmware_ref.scheduler import Scheduler, advance_to
from firmware_ref.settings import MemorySettingsStore, SettingsStore
from rig.emulator.clocks import MonotonicClock
from rig.sim.board import SimBoard
from rig.sim.stall import stall_control_loop

ClockKind = Literal["stepped", "real"]


class SimRunner:
    """A SimBoard and the Firmware on it, advanced together.

    ``stepped``: time moves only in :meth:`run_for_us`, every event at its exact deadline.
    ``real``: :meth:`run_for_us` sleeps between deadlines on the OS monotonic clock.
    ``nvs=True`` keeps the settings in real NVS pages on the board's emulated flash, so a
    :meth:`power_cycle` reads back exactly what the firmware wrote.
    """

    def __init__(
        self,
        clock: ClockKind = "stepped",
        config: FirmwareConfig = DEFAULT_CONFIG,
        settings_store: SettingsStore | None = None,
        seed: int = 0,
        button_bounce: bool = True,
        nvs: bool = False,
    ) -> None:
        self.clock_kind = clock
        self.clock: Clock = SteppedClock() if clock == "stepped" else MonotonicClock()
        self.scheduler = Scheduler(self.clock)
        self.config = config
        self.board = SimBoard(self.clock, self.scheduler, seed=seed, button_bounce=button_bounce)
        self.nvs = nvs
        if nvs and settings_store is not None:
            raise ValueError("give either settings_store or nvs=True, not both")
        self.store: SettingsStore = (
            self._mount_nvs() if nvs else settings_store or MemorySettingsStore()
        )
        self.firmware = Firmware(self.board.io, self.scheduler, self.store, config)
        self.power_cycles = 0

    @property
    def now_us(self) -> int:
        return self.clock.now_us()

    def boot(self) -> Firmware:
        self.firmware.boot()
        return self.firmware

    def power_cycle(self) -> Firmware:
        """Cut power and boot a fresh Firmware on the same board and settings store.

        Injected physical faults (a welded relay) survive, as they would on the bench; the
        I2C chips come back at their power-on defaults.
        """
        self.firmware.shutdown()
        self.board.mcp.power_on_reset()
        self.board.ina.reset()
        self.board.imu.power_on()
        if self.nvs:
            self.store = self._mount_nvs()  # what nvs_flash_init does at the next boot
        self.firmware = Firmware(self.board.io, self.scheduler, self.store, self.config)
        self.power_cycles += 1
        return self.boot()

    def stall_control_loop(self, duration_ms: float) -> None:
        """The board's "stall" fault: see :func:`rig.sim.stall.stall_control_loop`."""
        stall_control_loop(self.firmware, duration_ms)

    def _mount_nvs(self) -> SettingsStore:
        """The settings in the emulated flash's NVS partition (default partition table)."""
        window = PartitionFlash(self.board.flash, (DEFAULT_NVS_OFFSET, DEFAULT_NVS_SIZE))
        return NvsSettingsStore(Nvs(window), relay_fault_limit=self.config.relay_fault_limit)

    def run_until_us(self, t_us: int) -> None:
        if isinstance(self.clock, SteppedClock):
            advance_to(self.clock, self.scheduler, t_us)
            return
        while True:
            now = self.clock.now_us()
            if now >= t_us:
                self.scheduler.run_due()
                return
            deadline = self.scheduler.next_deadline_us()
            wake = t_us if deadline is None else min(deadline, t_us)
            if wake > now:
                time.sleep((wake - now) / 1e6)
            self.scheduler.run_due()

    def run_for_us(self, delta_us: int) -> None:
        self.run_until_us(self.clock.now_us() + delta_us)

    def run_for_ms(self, delta_ms: float) -> None:
        self.run_for_us(ms(delta_ms))
