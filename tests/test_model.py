"""The CasADi model's matrices against a hand derivation of the paper's equations."""

import casadi as ca
import numpy as np
import pytest

from hasta_ctrl.model import (
    PARAM_NAMES,
    affine_matrices,
    batch_terms,
    evaluate,
    hopper_model,
    theta_from_params,
)
from hasta_ctrl.params import HopParams


def hand_matrices(m_b, m_t, l, g, k_l, d_l, k_g, d_g, E_in):
    """z' = A z + b, derived by hand from the flight and stance equations."""
    p = np.sqrt(2 * E_in / k_l)
    A_f = np.array(
        [
            [0, 1, 0, 0],
            [-k_l / m_b, -d_l / m_b, k_l / m_b, d_l / m_b],
            [0, 0, 0, 1],
            [k_l / m_t, d_l / m_t, -k_l / m_t, -d_l / m_t],
        ]
    )
    b_f = np.array([0, k_l * (l - p) / m_b - g, 0, -k_l * (l - p) / m_t - g])
    A_s = A_f.copy()
    A_s[3, 2] -= k_g / m_t
    A_s[3, 3] -= d_g / m_t
    b_s = np.array([0, k_l * l / m_b - g, 0, -k_l * l / m_t - g])
    return A_f, b_f, A_s, b_s


@pytest.mark.parametrize(
    "values",
    [
        {},
        {"k_l": 3000, "d_l": 30, "k_g": 2400, "d_g": 75, "E_in": 2.25},
        {"k_l": 5341, "d_l": 0.0, "k_g": 4420, "d_g": 0.0, "m_b": 1.7, "m_t": 0.45, "l": 0.12},
    ],
)
def test_affine_matrices_equal_hand_derivation(values):
    hp = HopParams.from_values(**values)
    theta = theta_from_params(hp)
    got = affine_matrices(theta[None, :])
    want = hand_matrices(*theta)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g[0], w, rtol=1e-14, atol=1e-12)


def test_vector_fields_are_affine_and_consistent():
    m = hopper_model()
    assert ca.is_linear(m.f_flight_expr, m.z) and ca.is_linear(m.f_stance_expr, m.z)
    theta = theta_from_params(HopParams())
    z = np.array([0.11, -0.3, 0.01, 0.2])
    A_f, b_f, A_s, b_s = (x[0] for x in affine_matrices(theta[None, :]))
    np.testing.assert_allclose(np.asarray(m.f_flight(z, theta)).ravel(), A_f @ z + b_f)
    np.testing.assert_allclose(np.asarray(m.f_stance(z, theta)).ravel(), A_s @ z + b_s)
    np.testing.assert_allclose(np.asarray(m.jac_stance(z, theta)), A_s)


def test_guards_energies_and_terms():
    hp = HopParams()
    theta = theta_from_params(hp)[None, :]
    z = np.array([[0.12, 0.5, -0.004, -0.2]])
    assert evaluate(hopper_model().guard_touchdown, theta, z)[0, 0] == pytest.approx(-0.004)
    assert evaluate(hopper_model().guard_liftoff, theta, z)[0, 0] == pytest.approx(
        0.124 - hp.robot.l
    )
    p = hp.precompression_m
    r, leg, gr = hp.robot, hp.leg, hp.ground
    kinetic = 0.5 * r.m_b * 0.5**2 + 0.5 * r.m_t * 0.2**2
    gravity = r.g * (r.m_b * 0.12 + r.m_t * -0.004)
    e_f = kinetic + gravity + 0.5 * leg.k_l * (r.l - p - 0.124) ** 2
    e_s = kinetic + gravity + 0.5 * leg.k_l * (r.l - 0.124) ** 2 + 0.5 * gr.k_g * 0.004**2
    assert evaluate(hopper_model().energy_flight, theta, z)[0, 0] == pytest.approx(e_f, rel=1e-14)
    assert evaluate(hopper_model().energy_stance, theta, z)[0, 0] == pytest.approx(e_s, rel=1e-14)
    terms = batch_terms(theta)
    zz = z[0]
    quad = 0.5 * zz @ terms["energy_stance_H"][0] @ zz + terms["energy_stance_h"][0] @ zz
    assert quad + terms["energy_stance_e0"][0] == pytest.approx(e_s, rel=1e-13)
    np.testing.assert_allclose(terms["liftoff_w"][0], [1, 0, -1, 0])
    assert terms["liftoff_w0"][0] == -r.l
    np.testing.assert_allclose(terms["leg_rate_w"][0], [0, 1, 0, -1])
    assert terms["leg_damping"][0] == leg.d_l and terms["ground_damping"][0] == gr.d_g
    assert len(PARAM_NAMES) == theta.shape[1]
