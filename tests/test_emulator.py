"""Five-bar kinematics of the ground emulator."""

import math

import casadi as ca
import numpy as np
import pytest

from identification.emulator import FiveBar


@pytest.fixture
def bar():
    return FiveBar(0.08, 0.15)


def test_r_g_matches_paper_formula(bar):
    th = np.linspace(-1.2, 1.2, 7)
    root = np.sqrt(-(0.08**2) / 2 + 0.15**2 + (0.08**2 / 2) * np.cos(2 * th))
    expected = -0.08 * np.cos(th) + root
    np.testing.assert_allclose(bar.r_g(th), expected, rtol=1e-14)
    # at theta = 0 the crank points down along the rail: r_g = l2 - l1
    assert bar.r_g(0.0) == pytest.approx(0.15 - 0.08)
    assert bar.r_g(math.pi) == pytest.approx(0.15 + 0.08)


def test_jacobian_vs_finite_differences(bar):
    th = np.linspace(-2.5, 2.5, 41)
    h = 1e-6
    fd = (bar.r_g(th + h) - bar.r_g(th - h)) / (2 * h)
    np.testing.assert_allclose(bar.dr_dtheta(th), fd, rtol=1e-7, atol=1e-10)


def test_jacobian_vs_casadi(bar):
    x = ca.SX.sym("th")
    r = -bar.l1 * ca.cos(x) + ca.sqrt(-(bar.l1**2) / 2 + bar.l2**2 + bar.l1**2 / 2 * ca.cos(2 * x))
    f = ca.Function("j", [x], [ca.jacobian(r, x)])
    for th in (-1.0, 0.3, 2.0):
        assert bar.dr_dtheta(th) == pytest.approx(float(f(th)), rel=1e-12)


def test_motor_torque_is_pd_force_times_jacobian(bar):
    th, dr, dr_dot = 0.7, -0.004, 0.12
    tau = bar.motor_torque(th, dr, dr_dot, K_p=3000.0, K_d=25.0)
    assert tau == pytest.approx((3000.0 * dr + 25.0 * dr_dot) * bar.dr_dtheta(th))
    taus = bar.motor_torque(np.array([0.1, 0.2]), dr, dr_dot, 3000.0, 25.0)
    assert taus.shape == (2,)


@pytest.mark.parametrize("l1, l2", [(0.0, 0.1), (-0.1, 0.2), (0.1, float("nan")), (0.1, -1)])
def test_bad_link_lengths(l1, l2):
    with pytest.raises(ValueError, match="link length"):
        FiveBar(l1, l2)


def test_outside_workspace():
    bar = FiveBar(0.2, 0.1)  # the coupler is shorter than the crank
    assert bar.r_g(0.1) > -1  # reachable near theta = 0
    with pytest.raises(ValueError, match="outside the workspace"):
        bar.r_g(math.pi / 2)
    with pytest.raises(ValueError, match="outside the workspace"):
        bar.dr_dtheta([0.0, math.pi / 2])
