"""The reference side of the oracle: the firmware port on the simulated board, on a stepped
clock, driven by scenario steps and recording what is visible from outside.

A scenario is a list of steps (plain JSON-able dicts, so they travel to a worker process and
into a generated pytest file unchanged). Commands go in as control-protocol datagrams through
the same authority model and dispatcher the DTLS and UDP channels use, one session per
operator, so replies are what the wire carries (f32 speed limit, result code, state, the
authority flag). Button, faults, stalls and power cycles act on the simulated board exactly as
the emulator's bench API does.

What is recorded (an :class:`Observation`): every safety transition with its board time, the
motor drive duties each time they change (sampled every control cycle and after each step),
and one reply per request step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_ref.config import FirmwareConfig
from firmware_ref.firmware import Firmware
from firmware_ref.hal import ms
from firmware_ref.net import control_proto as cp
from firmware_ref.net.authority import AuthorityManager
from firmware_ref.net.dispatch import ControlDispatcher, ReplayWindow
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.net.stack import NetConfig
from firmware_ref.safety.state import Transition
from rig.oracle.steps import MAX_WAIT_MS, OPERATORS, REQUEST_OPS, Step
from rig.sim.relay import RelayFailure
from rig.sim.runner import SimRunner

__all__ = ["MAX_WAIT_MS", "OPERATORS", "REQUEST_OPS", "Observation", "ReferenceBoard", "Step",
           "StepError", "load_config", "run_reference"]


# a velocity is any f32 the wire carries (a suite sends 1e30 to prove the clamp)
F32_MAX = 3.4028234663852886e38


class StepError(ValueError):
    """A scenario step is malformed (unknown op, missing or out-of-range argument)."""


@dataclass
class Observation:
    """What one run showed from outside, in board time (microseconds since the first boot)."""

    transitions: list[tuple[int, str, str, str]] = field(default_factory=list)
    motors: list[tuple[int, tuple[float, float, float, float]]] = field(default_factory=list)
    replies: list[tuple[int, int, str, str, float, bool]] = field(default_factory=list)
    step_times: list[int] = field(default_factory=list)  # board time each step started at
    end_us: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"transitions": [list(t) for t in self.transitions],
                "motors": [[t, list(d)] for t, d in self.motors],
                "replies": [list(r) for r in self.replies],
                "step_times": self.step_times, "end_us": self.end_us}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Observation:
        return cls(
            transitions=[(int(t), str(a), str(b), str(r)) for t, a, b, r in data["transitions"]],
            motors=[(int(t), (float(d[0]), float(d[1]), float(d[2]), float(d[3])))
                    for t, d in data["motors"]],
            replies=[(int(i), int(t), str(res), str(st), float(lim), bool(h))
                     for i, t, res, st, lim, h in data["replies"]],
            step_times=[int(t) for t in data["step_times"]],
            end_us=int(data["end_us"]),
        )


def load_config(sdkconfig: str | Path | None = None) -> FirmwareConfig:
    """The firmware options the emulator builds with: Kconfig defaults, or an sdkconfig's."""
    from rig.sdkconfig import load_options

    return FirmwareConfig.from_sdkconfig(load_options(sdkconfig))


def _num(step: Step, name: str, lo: float, hi: float) -> float:
    value = step.get(name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise StepError(f"step {step.get('op')!r} needs a number {name!r}")
    number = float(value)
    # non-finite velocities are legal inputs (the firmware treats them as stop); range is not
    if math.isfinite(number) and not lo <= number <= hi:
        raise StepError(f"step {step.get('op')!r}: {name}={number} is outside {lo}..{hi}")
    return number


def _int(step: Step, name: str, lo: int, hi: int) -> int:
    value = step.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise StepError(f"step {step.get('op')!r} needs an integer {name!r} in {lo}..{hi}")
    return value


def _who(step: Step) -> str:
    who = step.get("who", OPERATORS[0])
    if who not in OPERATORS:
        raise StepError(f"step {step.get('op')!r}: operator must be one of {OPERATORS}")
    return str(who)


class ReferenceBoard:
    """One fresh board booted at board time 0; :meth:`run` applies steps and records."""

    def __init__(self, config: FirmwareConfig) -> None:
        self.config = config
        self.obs = Observation()
        self.runner = SimRunner("stepped", config, nvs=True, button_bounce=False)
        self._seq = 0
        self._boot_channels()
        self.runner.boot()

    # -- wiring (again at every power cycle: a new Firmware and a new network stack) ---------
    def _boot_channels(self) -> None:
        fw = self.runner.firmware
        fw.add_transition_listener(self._on_transition)
        fw.add_tick_hook(self._sample_motors)
        authority = NetConfig.from_firmware(self.config).authority
        self.authority = AuthorityManager(self.runner.clock, authority)
        self.dispatcher = ControlDispatcher(FirmwareControlTarget(fw), self.authority)
        self.replay = {who: ReplayWindow() for who in OPERATORS}

    def _on_transition(self, t: Transition) -> None:
        self.obs.transitions.append(
            (t.t_us, t.from_state.value, t.to_state.value, t.reason.value))

    def _sample_motors(self) -> None:
        duties = self.runner.board.motor_drive_duties()
        rounded = (round(duties[0], 6), round(duties[1], 6), round(duties[2], 6),
                   round(duties[3], 6))
        if not self.obs.motors or self.obs.motors[-1][1] != rounded:
            self.obs.motors.append((self.runner.now_us, rounded))

    # -- steps -----------------------------------------------------------------------------
    def run(self, steps: list[Step]) -> Observation:
        for index, step in enumerate(steps):
            self.apply(index, step)
        self.obs.end_us = self.runner.now_us
        return self.obs

    def _request(self, index: int, who: str, request: cp.Request) -> None:
        self.authority.poll()  # the stack polls on its own timer; idle release is due by now
        payload = self.dispatcher.handle_datagram(
            cp.encode(request), session=f"session-{who}", identity=f"operator-{who}",
            replay=self.replay[who], source=f"dtls:operator-{who}")
        reply = cp.decode(payload)
        assert isinstance(reply, cp.Reply)
        self.obs.replies.append((index, self.runner.now_us, reply.result.name, reply.state.name,
                                 reply.speed_limit_mps,
                                 bool(reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY)))

    def apply(self, index: int, step: Step) -> None:
        op = step.get("op")
        board = self.runner.board
        self.obs.step_times.append(self.runner.now_us)
        self._seq += 1
        seq = self._seq
        match op:
            case "wait":
                # in control periods, sampling the motors after each: a stalled control loop
                # runs no tick hook, and the relay still cuts the drive meanwhile
                left = ms(_num(step, "ms", 0.0, MAX_WAIT_MS))
                while left > 0:
                    chunk = min(left, self.config.control_period_us)
                    self.runner.run_for_us(chunk)
                    left -= chunk
                    self._sample_motors()
            case "cmd":
                self._request(index, _who(step), cp.Velocity(
                    seq, _num(step, "vx", -F32_MAX, F32_MAX), _num(step, "vy", -F32_MAX, F32_MAX),
                    _num(step, "wz", -F32_MAX, F32_MAX)))
            case "limit":
                self._request(index, _who(step), cp.SetSpeedLimit(seq, _num(step, "mps", -5, 5)))
            case "reset":
                self._request(index, _who(step), cp.RecoveryRequest(seq))
            case "confirm":
                self._request(index, _who(step), cp.RecoveryConfirm(seq))
            case "soft_stop":
                self._request(index, _who(step), cp.SoftStop(seq))
            case "release_auth":
                self._request(index, _who(step), cp.Release(seq))
            case "press":
                board.press_button()
            case "release":
                board.release_button()
            case "service":
                self.runner.firmware.service_clear_relay_fault("bench")
            case "nfault":
                board.nfault_inject_cycles(_int(step, "driver", 0, 1),
                                           _int(step, "cycles", 1, 1000),
                                           self.config.control_period_us)
            case "relay":
                mode = RelayFailure(str(step.get("mode")))
                if mode is RelayFailure.NONE:
                    raise StepError("relay mode 'none': use relay_clear")
                board.relay_fail(_int(step, "channel", 0, 1), mode)
            case "relay_clear":
                board.relay_clear(_int(step, "channel", 0, 1))
            case "current":
                amps = _num(step, "amps", 0.0, 20.0)
                if amps == 0:
                    board.clear_injected_current()
                else:
                    board.inject_current(amps)
            case "stall":
                self.runner.stall_control_loop(_num(step, "ms", 1.0, MAX_WAIT_MS))
            case "power_cycle":
                self.runner.firmware.shutdown()
                self._sample_motors()
                board.mcp.power_on_reset()
                board.ina.reset()
                board.imu.power_on()
                self.runner.store = self.runner._mount_nvs()  # nvs_flash_init at boot
                self.runner.firmware = Firmware(board.io, self.runner.scheduler,
                                                self.runner.store, self.config)
                self.runner.power_cycles += 1
                self._boot_channels()
                self.runner.boot()
            case _:
                raise StepError(f"unknown step op {op!r}")
        self._sample_motors()


def run_reference(steps: list[Step], config: FirmwareConfig) -> Observation:
    """Run ``steps`` on a fresh reference board and return what it showed."""
    return ReferenceBoard(config).run(steps)
