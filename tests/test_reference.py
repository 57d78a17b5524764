"""Tests of the independent reference simulator (hasta_ctrl.sim.reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.reference import (
    FLIGHT,
    STANCE,
    energy,
    periodic_status,
    reference_run,
    reference_trajectory,
)

MODEL_MD = dict(k_l=4300, d_l=35, k_g=4400, d_g=35, E_in=1.5, h0=0.05)
# Soft, heavily damped ground with a stiff leg and little energy: never lifts off.
FAILING = dict(k_l=5000, d_l=35, k_g=2400, d_g=75, E_in=1.0)


@pytest.fixture(scope="module")
def model_md_run():
    return reference_run(HopParams.from_values(**MODEL_MD))


def _segments(tr):
    m = tr["mode"]
    z = np.vstack([tr[k] for k in ("x_b", "v_b", "x_t", "v_t")])
    starts = np.flatnonzero(np.diff(m)) + 1
    return [(int(m[s[0]]), z[:, s], tr["t"][s]) for s in np.split(np.arange(m.size), starts)]


def test_model_md_number(model_md_run):
    r = model_md_run
    assert r.status == "ok"
    assert abs(r.apex_m * 1e3 - 11.6149) < 5e-4
    assert 20 <= r.hops <= 35
    assert r.apex_std_m < 1e-9
    assert r.apexes_m.shape == r.toe_clearance_m.shape == (r.hops,)
    tail = r.apexes_m[-10:]
    assert np.ptp(tail) <= 1e-9
    assert r.apex_m == pytest.approx(tail.mean(), abs=1e-15)
    # every counted hop has its lift-off and the touchdown ending its flight
    assert r.touchdown_times_s.size == r.hops + 1
    assert r.liftoff_times_s.size == r.hops
    assert np.all(
        np.diff(np.ravel(np.column_stack([r.touchdown_times_s[:-1], r.liftoff_times_s]))) > 0
    )
    assert np.all(r.toe_clearance_m > 0)


def test_release_flight(model_md_run):
    p = HopParams.from_values(**MODEL_MD)
    # released from rest the leg keeps its rest length: the body's max is the start point
    assert model_md_run.release_apex_m == pytest.approx(p.h0 - p.precompression_m, abs=1e-12)
    # free fall of h0
    assert model_md_run.touchdown_times_s[0] == pytest.approx(
        math.sqrt(2 * p.h0 / p.robot.g), abs=1e-9
    )


def test_energy_conserved_without_damping():
    p = HopParams.from_values(**{**MODEL_MD, "d_l": 0.0, "d_g": 0.0})
    segs = _segments(reference_trajectory(p, 0.8))
    modes = [m for m, _, _ in segs]
    assert FLIGHT in modes and STANCE in modes
    assert modes == [i % 2 for i in range(len(modes))]
    for mode, z, _ in segs:
        e = energy(z, p, mode)
        assert abs(e[-1] - e[0]) < 1e-9
        assert np.ptp(e) < 1e-9


def test_touchdown_adds_e_in():
    p = HopParams.from_values(**MODEL_MD)
    segs = _segments(reference_trajectory(p, 0.15))
    (m0, z0, _), (m1, z1, _) = segs[0], segs[1]
    assert (m0, m1) == (FLIGHT, STANCE)
    assert abs(z0[2, -1]) < 1e-12  # toe on the ground at touchdown
    jump = energy(z1[:, 0], p, STANCE) - energy(z0[:, -1], p, FLIGHT)
    assert jump == pytest.approx(p.E_in, abs=1e-9)


def test_no_liftoff_failure():
    r = reference_run(HopParams.from_values(**FAILING))
    assert r.status == "no_liftoff"
    assert math.isnan(r.apex_m) and math.isnan(r.apex_std_m)
    assert r.hops == 0
    assert r.touchdown_times_s.size == 1 and r.liftoff_times_s.size == 0


def test_robot_guards_fixed_stance():
    r = reference_run(HopParams.from_values(**MODEL_MD), robot_guards=True, fixed_hops=5)
    assert r.status == "ok" and r.hops == 5
    n = r.liftoff_times_s.size
    assert n == 6
    stance = r.liftoff_times_s - r.touchdown_times_s[:n]
    np.testing.assert_allclose(stance, 0.150, rtol=0, atol=1e-12)


def test_fixed_hops_matches_converging_run(model_md_run):
    r = reference_run(HopParams.from_values(**MODEL_MD), fixed_hops=5)
    assert r.status == "ok" and r.hops == 5 and math.isnan(r.apex_m)
    assert r.touchdown_times_s.size == 6 and r.liftoff_times_s.size == 6
    np.testing.assert_allclose(r.apexes_m, model_md_run.apexes_m[:5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        r.touchdown_times_s, model_md_run.touchdown_times_s[:6], rtol=0, atol=1e-12
    )


def test_hop_limit_not_converged():
    r = reference_run(HopParams.from_values(**MODEL_MD), max_hops=5)
    assert r.status == "not_converged" and r.hops == 5 and math.isnan(r.apex_m)


def test_periodic_status():
    a2 = [0.01, 0.02] * 15
    assert periodic_status(a2, 10, 1e-9) == "period_2"
    a3 = [0.01, 0.02, 0.03] * 12
    assert periodic_status(a3, 10, 1e-9) == "period_3"
    assert periodic_status(list(np.linspace(0, 1, 100)), 10, 1e-9) == "not_converged"
