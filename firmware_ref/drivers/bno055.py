"""BNO055 IMU driver: chip check and NDOF fusion mode via a clocked init state machine, then
Euler angles, quaternion, linear acceleration, gyro rate and calibration status.

Knows the page-0 registers, the mode-switch times and the data scaling; it never sleeps (the
init waits are yielded to the caller's scheduler) and knows nothing of what the data drives.

Units as configured at init (UNIT_SEL = 0x00): m/s^2, degrees per second, degrees, Celsius,
Windows orientation. Scaling (datasheet 3.6.4): Euler 16 LSB/deg, gyro 16 LSB/dps, linear
acceleration 100 LSB/(m/s^2), quaternion 2^14 LSB per unit. The BNO055 heading turns
clockwise seen from above; :func:`heading_to_yaw_rad` gives the REP-103 (counter-clockwise)
yaw.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

from firmware_ref.board import BNO055_ADDR
from firmware_ref.hal import Clock, I2CBus
from firmware_ref.scheduler import Scheduler

REG_CHIP_ID = 0x00
REG_PAGE_ID = 0x07
REG_GYR_DATA = 0x14
REG_EUL_DATA = 0x1A
REG_QUA_DATA = 0x20
REG_LIA_DATA = 0x28
REG_CALIB_STAT = 0x35
REG_SYS_STATUS = 0x39
REG_SYS_ERR = 0x3A
REG_UNIT_SEL = 0x3B
REG_OPR_MODE = 0x3D
REG_PWR_MODE = 0x3E

CHIP_ID = 0xA0
OPR_MODE_CONFIG = 0x00
OPR_MODE_NDOF = 0x0C
PWR_MODE_NORMAL = 0x00
UNIT_SEL_VALUE = 0x00

BOOT_TIMEOUT_US = 1_000_000  # POR to CONFIG mode is 650 ms typical; allow margin
BOOT_POLL_US = 10_000
MODE_SWITCH_TO_CONFIG_US = 19_000  # any operation mode -> CONFIGMODE
MODE_SWITCH_FROM_CONFIG_US = 7_000  # CONFIGMODE -> any operation mode

EULER_LSB_PER_DEG = 16.0
GYRO_LSB_PER_DPS = 16.0
ACCEL_LSB_PER_MPS2 = 100.0
QUAT_LSB = float(1 << 14)


class Bno055Error(OSError):
    """The IMU did not come up as a BNO055 in NDOF mode."""

    def __init__(self, message: str) -> None:
        super().__init__(errno.ENODEV, message)


class Euler(NamedTuple):
    heading_deg: float
    roll_deg: float
    pitch_deg: float


class Quaternion(NamedTuple):
    w: float
    x: float
    y: float
    z: float


class Vector3(NamedTuple):
    x: float
    y: float
    z: float


@dataclass(frozen=True)
class CalibStatus:
    """CALIB_STAT: each field 0 (uncalibrated) .. 3 (fully calibrated)."""

    sys: int
    gyr: int
    acc: int
    mag: int

    @classmethod
    def from_register(cls, value: int) -> CalibStatus:
        return cls(value >> 6 & 3, value >> 4 & 3, value >> 2 & 3, value & 3)


@dataclass(frozen=True)
class ImuSample:
    gyro_dps: Vector3
    euler: Euler
    quaternion: Quaternion
    linear_accel_mps2: Vector3


class InitState(Enum):
    IDLE = "idle"
    RUNNING = "running"
    READY = "ready"
    FAILED = "failed"


def _s16(lo: int, hi: int) -> int:
    value = lo | hi << 8
    return value - 0x10000 if value & 0x8000 else value


def _vec(raw: list[int], offset: int, count: int, scale: float) -> list[float]:
    return [_s16(raw[offset + 2 * i], raw[offset + 2 * i + 1]) / scale for i in range(count)]


def heading_to_yaw_rad(heading_deg: float) -> float:
    """BNO055 heading (clockwise degrees, 0..360) -> REP-103 yaw in radians (-pi..pi)."""
    yaw = math.radians(-heading_deg)
    return math.atan2(math.sin(yaw), math.cos(yaw))


class Bno055:
    """The IMU at ``address``; call :meth:`start` (or drive :meth:`init_steps`) before reads."""

    def __init__(self, bus: I2CBus, clock: Clock, address: int = BNO055_ADDR) -> None:
        self.bus = bus
        self.clock = clock
        self.address = address
        self.state = InitState.IDLE
        self.error: Bno055Error | None = None

    @property
    def ready(self) -> bool:
        return self.state is InitState.READY

    def init_steps(self) -> Iterator[int]:
        """The init sequence as a generator: each yielded value is how many microseconds
        to wait before resuming it. Raises :class:`Bno055Error` when the chip never answers
        as a BNO055 or refuses NDOF mode; on a clean finish :attr:`ready` is True."""
        self.state = InitState.RUNNING
        started = self.clock.now_us()
        while True:
            try:
                chip_id = self.bus.read_byte_data(self.address, REG_CHIP_ID)
            except OSError:
                chip_id = None  # still booting: the BNO055 does not ACK during POR
            if chip_id == CHIP_ID:
                break
            if self.clock.now_us() - started >= BOOT_TIMEOUT_US:
                seen = "no answer" if chip_id is None else f"CHIP_ID 0x{chip_id:02x}"
                raise self._fail(
                    f"no BNO055 at 0x{self.address:02x} ({seen}, expected CHIP_ID 0xA0); "
                    "check the IMU wiring and address"
                )
            yield BOOT_POLL_US
        self.bus.write_byte_data(self.address, REG_OPR_MODE, OPR_MODE_CONFIG)
        yield MODE_SWITCH_TO_CONFIG_US
        self.bus.write_byte_data(self.address, REG_PAGE_ID, 0)
        self.bus.write_byte_data(self.address, REG_PWR_MODE, PWR_MODE_NORMAL)
        self.bus.write_byte_data(self.address, REG_UNIT_SEL, UNIT_SEL_VALUE)
        self.bus.write_byte_data(self.address, REG_OPR_MODE, OPR_MODE_NDOF)
        yield MODE_SWITCH_FROM_CONFIG_US
        mode = self.bus.read_byte_data(self.address, REG_OPR_MODE) & 0x0F
        if mode != OPR_MODE_NDOF:
            raise self._fail(f"BNO055 stayed in mode 0x{mode:x} after selecting NDOF (0xc)")
        self.state = InitState.READY

    def _fail(self, message: str) -> Bno055Error:
        self.state = InitState.FAILED
        self.error = Bno055Error(message)
        return self.error

    def start(self, scheduler: Scheduler, on_done: Callable[[bool], None] | None = None) -> None:
        """Run :meth:`init_steps` on ``scheduler``; ``on_done(ok)`` fires at the end. A bus
        error after the chip answered fails the init too (the IMU is not safety critical)."""
        steps = self.init_steps()

        def step() -> None:
            try:
                delay = next(steps)
            except StopIteration:
                if on_done is not None:
                    on_done(True)
                return
            except OSError as exc:
                if self.error is None:
                    self._fail(f"BNO055 init failed: {exc}")
                if on_done is not None:
                    on_done(False)
                return
            scheduler.call_later(delay, step, name="bno055_init")

        scheduler.call_later(0, step, name="bno055_init")

    def _block(self, register: int, length: int) -> list[int]:
        return self.bus.read_i2c_block_data(self.address, register, length)

    def read_euler(self) -> Euler:
        return Euler(*_vec(self._block(REG_EUL_DATA, 6), 0, 3, EULER_LSB_PER_DEG))

    def read_quaternion(self) -> Quaternion:
        return Quaternion(*_vec(self._block(REG_QUA_DATA, 8), 0, 4, QUAT_LSB))

    def read_linear_accel(self) -> Vector3:
        return Vector3(*_vec(self._block(REG_LIA_DATA, 6), 0, 3, ACCEL_LSB_PER_MPS2))

    def read_gyro(self) -> Vector3:
        """Angular rate in degrees per second."""
        return Vector3(*_vec(self._block(REG_GYR_DATA, 6), 0, 3, GYRO_LSB_PER_DPS))

    def read_calib_stat(self) -> CalibStatus:
        return CalibStatus.from_register(self.bus.read_byte_data(self.address, REG_CALIB_STAT))

    def read_sys_status(self) -> int:
        return self.bus.read_byte_data(self.address, REG_SYS_STATUS)

    def read_sample(self) -> ImuSample:
        """Gyro, Euler, quaternion and linear acceleration in one 26-byte burst (0x14..0x2D),
        so the four come from the same fusion output."""
        raw = self._block(REG_GYR_DATA, REG_LIA_DATA + 6 - REG_GYR_DATA)
        return ImuSample(
            gyro_dps=Vector3(*_vec(raw, 0, 3, GYRO_LSB_PER_DPS)),
            euler=Euler(*_vec(raw, REG_EUL_DATA - REG_GYR_DATA, 3, EULER_LSB_PER_DEG)),
            quaternion=Quaternion(*_vec(raw, REG_QUA_DATA - REG_GYR_DATA, 4, QUAT_LSB)),
            linear_accel_mps2=Vector3(
                *_vec(raw, REG_LIA_DATA - REG_GYR_DATA, 3, ACCEL_LSB_PER_MPS2)
            ),
        )
