import math

from hypothesis import given
from hypothesis import strategies as st

from firmware_ref.motion.mecanum import forward_kinematics, inverse_kinematics

finite = st.floats(min_value=-5, max_value=5, allow_nan=False)


def test_pure_forward_drives_all_wheels_equally() -> None:
    w = inverse_kinematics(0.3, 0.0, 0.0)
    assert w.fl == w.fr == w.rl == w.rr == 10.0


def test_strafe_left_spins_diagonals_opposite() -> None:
    w = inverse_kinematics(0.0, 0.3, 0.0)
    assert w.fl == w.rr == -10.0
    assert w.fr == w.rl == 10.0


@given(finite, finite, finite)
def test_forward_inverts_inverse(vx: float, vy: float, wz: float) -> None:
    back = forward_kinematics(inverse_kinematics(vx, vy, wz))
    assert math.isclose(back.vx_mps, vx, abs_tol=1e-9)
    assert math.isclose(back.vy_mps, vy, abs_tol=1e-9)
    assert math.isclose(back.wz_radps, wz, abs_tol=1e-9)
