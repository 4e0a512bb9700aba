"""The speed limit's path from an f32 on the wire to whole mm/s in NVS and back after a
reboot: every value 0.001..1.2 m/s in 1 mm/s steps comes back as itself (0.35 once came
back as 0.349: the f32 0.3499999940 was floored)."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_ref.net import control_proto as cp
from firmware_ref.net.firmware_adapter import FirmwareControlTarget
from firmware_ref.nvs import Nvs
from firmware_ref.nvs.image import BufferFlash
from firmware_ref.nvs.settings_store import NvsSettingsStore
from firmware_ref.safety import validate_speed_limit
from provisioning.validate import validate_speed_limit as provisioning_mm_s
from rig.emulator.bench_api import BenchClient
from rig.emulator.board import EmulatorOptions, PortPlan
from rig.emulator.faults import BenchActions
from rig.emulator.process import InProcessEmulator

pytestmark = pytest.mark.req("SAFE-CLAMP")


def over_the_wire(mps: float) -> float:
    """What the firmware gets from a SET_SPEED_LIMIT of ``mps`` (an f32 field)."""
    message = cp.decode(cp.encode(cp.SetSpeedLimit(1, mps)))
    assert isinstance(message, cp.SetSpeedLimit)
    return message.speed_limit_mps


def test_every_mm_per_s_survives_the_f32_and_a_reboot() -> None:
    flash = BufferFlash(0x6000)
    store = NvsSettingsStore(Nvs(flash))
    wrong = []
    for mm in range(1, 1201):
        want = mm / 1000
        installed = validate_speed_limit(over_the_wire(want))
        store.save_speed_limit(installed)
        rebooted = NvsSettingsStore(Nvs(BufferFlash(flash.read(0, 0x6000)))).load()
        if (installed, rebooted.speed_limit_mps, provisioning_mm_s(want)) != (want, want, mm):
            wrong.append((want, installed, rebooted.speed_limit_mps))
    assert wrong == []


@pytest.mark.parametrize(("mps", "mm_s"), [(0.35, 350), (0.95, 950), (0.7, 700), (1.2, 1200)])
def test_the_values_that_read_back_one_mm_low(mps: float, mm_s: int) -> None:
    flash = BufferFlash(0x3000)
    NvsSettingsStore(Nvs(flash)).save_speed_limit(validate_speed_limit(over_the_wire(mps)))
    assert Nvs(flash).get_u32("safety", "speed_lim") == mm_s


def test_the_f32_of_the_cap_is_the_cap_and_the_next_f32_is_above_it() -> None:
    assert validate_speed_limit(over_the_wire(1.2)) == 1.2
    above = over_the_wire(1.2000002)  # the next f32 after 1.2
    assert above > over_the_wire(1.2)
    with pytest.raises(ValueError, match=r"above the 1\.2 m/s hard cap"):
        validate_speed_limit(above)


@pytest.mark.parametrize("mps", [0.35, 0.95, 0.7])
def test_set_over_the_dtls_path_reads_the_same_after_a_power_cycle(
    tmp_path: Path, mps: float
) -> None:
    options = EmulatorOptions(
        state_dir=tmp_path / "state", clock="stepped", ports=PortPlan.from_base(0), pace=False
    )
    with InProcessEmulator(options) as emu:
        client = BenchClient(emu.ready["control"])
        actions = BenchActions(client)
        try:
            actions.advance_ms(205)
            fw = emu.board.firmware
            assert fw is not None
            # what the DTLS dispatcher does with a decoded SET_SPEED_LIMIT
            result = emu.board.executor.call(
                lambda: FirmwareControlTarget(fw).set_speed_limit("op", over_the_wire(mps))
            )
            assert result is cp.ResultCode.ACCEPTED
            actions.power_cycle()
            actions.advance_ms(300)
            assert actions.ground_truth()["safety"]["speed_limit_mps"] == mps
        finally:
            client.close()
