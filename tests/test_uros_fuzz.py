"""Hostile input to the micro-ROS node: random bytes on the UART and random samples to its
reader and repliers never raise, and never move a motor beyond the safety rules."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from uros_harness import UrosBench, make_uros_bench

from firmware_ref.motion.mecanum import wheel_rim_speed_mps
from firmware_ref.safety.state import SafetyState
from firmware_ref.uros.node import SERVICE_NAMES

S = SafetyState


@pytest.fixture(scope="module")
def bench() -> UrosBench:
    b = make_uros_bench(seed=7)
    assert b.run_until(
        lambda: b.node.ready and b.node.firmware.core.state is S.SAFETY_NORMAL, 3_000
    )
    b.run_ms(20)
    return b


def check_safe(bench: UrosBench) -> None:
    fw = bench.node.firmware
    duties = bench.runner.board.motor_drive_duties()
    if fw.core.state is not S.SAFETY_NORMAL:
        assert all(d == 0.0 for d in duties)
    # every wheel within the limit (5 % for the simulated motors' overshoot)
    limit = fw.safety_get_speed_limit()
    rims = [abs(wheel_rim_speed_mps(w)) for w in bench.runner.board.wheel_speeds_radps()]
    assert max(rims) <= limit * 1.05


twist_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@pytest.mark.req("SAFE-CLAMP")
@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    raw=st.binary(max_size=600),
    sample=st.one_of(
        st.binary(max_size=80),
        st.tuples(*[twist_floats] * 6).map(lambda v: struct.pack("<6d", *v)),
    ),
    service=st.sampled_from(SERVICE_NAMES),
    request=st.binary(max_size=40),
)
def test_hostile_bytes_and_samples_keep_the_rules(
    bench: UrosBench, raw: bytes, sample: bytes, service: str, request: bytes
) -> None:
    bench.node.receive_data(raw)  # noise between frames: the decoder resynchronises
    bench.agent.publish("rt/cmd_vel", sample, bench.now_us)
    bench.agent.call_service(service, request, bench.now_us)
    for _ in range(4):
        bench.run_ms(5)
        check_safe(bench)
    assert bench.node.session.established
