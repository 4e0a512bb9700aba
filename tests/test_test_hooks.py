"""The firmware's test hook (CONFIG_ROBOT_TEST_HOOKS): a DTLS TEST_HOOK stalls the control loop
only in a build that has it, only for the authority holder, never over plaintext."""

from __future__ import annotations

from net_fakes import OPERATOR_ID, OTHER_ID, ROBOT_ID, MemoryClient, make_store

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import ms
from firmware_ref.net import control_proto as cp
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.net.stack import NetConfig, NetStack
from firmware_ref.safety import SafetyState
from rig.sim.runner import SimRunner

STALL = cp.TestHookKind.STALL_CONTROL_LOOP


class Robot:
    def __init__(self, hooks: bool) -> None:
        self.runner = SimRunner(config=FirmwareConfig(test_hooks=hooks))
        self.runner.boot()
        self.runner.run_until_us(ms(100))
        assert self.runner.firmware.core.state is SafetyState.SAFETY_NORMAL
        self.store = make_store()
        self.net = NetStack(self.runner.clock, FirmwareControlTarget(self.runner.firmware),
                            self.store, NetConfig(allow_plaintext_ctrl=True))
        self._port = 46000

    def client(self, identity: str = ROBOT_ID) -> MemoryClient:
        assert self.net.dtls is not None
        self._port += 1
        c = MemoryClient(self.net.dtls, identity, self.store[identity], ("127.0.0.1", self._port))
        c.handshake()
        return c

    def hook(self, client: MemoryClient, kind: cp.TestHookKind, arg: int = 0) -> cp.ResultCode:
        return client.request(cp.TestHook(client.next_seq(), kind, arg)).result

    @property
    def state(self) -> SafetyState:
        return self.runner.firmware.core.state


def test_off_by_default_and_refused_with_not_enabled() -> None:
    assert FirmwareConfig().test_hooks is False
    robot = Robot(hooks=False)
    c = robot.client(OPERATOR_ID)
    assert robot.hook(c, cp.TestHookKind.PROBE) is cp.ResultCode.NOT_ENABLED
    assert robot.hook(c, STALL, 1500) is cp.ResultCode.NOT_ENABLED
    robot.runner.run_for_ms(2000)
    assert robot.state is SafetyState.SAFETY_NORMAL  # nothing stalled


def test_a_stall_trips_the_watchdog_when_built_in() -> None:
    robot = Robot(hooks=True)
    c = robot.client(OPERATOR_ID)
    assert robot.hook(c, cp.TestHookKind.PROBE) is cp.ResultCode.ACCEPTED
    assert robot.hook(c, STALL, 0) is cp.ResultCode.INVALID_VALUE
    assert robot.hook(c, STALL, cp.MAX_TEST_HOOK_STALL_MS + 1) is cp.ResultCode.INVALID_VALUE
    assert robot.hook(c, STALL, 1500) is cp.ResultCode.ACCEPTED
    robot.runner.run_for_ms(1100)
    assert robot.state is SafetyState.SAFETY_ESTOPPED  # the watchdog's 1000 ms


def test_only_the_authority_holder_and_never_plaintext() -> None:
    robot = Robot(hooks=True)
    # nobody holds authority yet, so a plaintext peer could claim it: still refused
    (out,) = robot.net.command_datagram(("127.0.0.1", 50000),
                                        cp.encode(cp.TestHook(1, STALL, 1500)))
    reply = cp.decode(out[1])
    assert isinstance(reply, cp.Reply) and reply.result is cp.ResultCode.REFUSED
    holder = robot.client(OPERATOR_ID)
    assert holder.velocity(0.0).result is cp.ResultCode.ACCEPTED  # claims authority
    other = robot.client(OTHER_ID)
    assert robot.hook(other, STALL, 1500) is cp.ResultCode.NOT_AUTHORITY
    robot.runner.run_for_ms(1500)
    assert robot.runner.firmware.status().safety.counters.watchdog_expiries == 0
