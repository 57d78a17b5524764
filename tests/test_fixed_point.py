"""Steady hopping as fixed points of the return map: against long simulations and the reference,
Floquet multipliers against the measured convergence, statuses against the simulation, unstable
and period-2 orbits, and the exact apex sensitivities against central differences."""

import numpy as np
import pytest
from conftest import MODEL_MD_APEX_MM, MODEL_MD_CASE, random_params
from test_return_map import PERIOD_TWO, _reference_hop

from hasta_ctrl.model import PARAM_NAMES
from hasta_ctrl.params import RUN_FIELDS, HopParams, ParamBatch
from hasta_ctrl.sim.return_map import HopMap
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study.fixed_point import FixedPointOptions, _joined, find_orbits
from hasta_ctrl.study.sweep import grid_batch

#: Found with a random search (random_params(7, 400)): settles slowly (mu = 0.72), settles
#: oscillating (mu = -0.58), and never lifts off in simulation although an unstable
#: (flip, mu = -1.79) period-1 orbit exists.
SLOW = dict(m_b=2.671765, m_t=0.260084, k_l=4041.097135, d_l=14.582558, k_g=3609.993192,
            d_g=12.252807, E_in=2.348525, h0=0.02935)  # fmt: skip
OSCILLATING = dict(m_b=2.797458, m_t=0.262744, k_l=5489.03175, d_l=7.028386, k_g=3354.640334,
                   d_g=28.85024, E_in=0.980347, h0=0.066395)  # fmt: skip
UNSTABLE = dict(m_b=2.735062, m_t=0.334634, k_l=5480.800108, d_l=5.130227, k_g=5143.914402,
                d_g=55.05735, E_in=0.830426, h0=0.016259)  # fmt: skip


def _batch(*cases):
    return ParamBatch.from_params([HopParams.from_values(**c) for c in cases])


def test_fixed_points_are_the_limits_of_long_simulations():
    batch = ParamBatch.from_params(
        [HopParams.from_values(**c) for c in (MODEL_MD_CASE, SLOW, OSCILLATING)]
        + random_params(11, 6)
    )
    orbits = find_orbits(batch)
    long = simulate(batch, SimOptions(fixed_hops=150))
    stable = orbits.orbit == "stable"
    assert stable.sum() >= 6
    last = long.hop["apex_m"][:, 150]
    np.testing.assert_allclose(orbits.fixed_point_apex_m[stable], last[stable], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        orbits.flight_duration_s[stable],
        long.hop["flight_duration_s"][stable, 150],
        rtol=0,
        atol=1e-11,
    )
    # The certified map returns the point to rounding.
    m = HopMap(batch)
    idx = np.flatnonzero(stable)
    h = m.hop(idx, m.embed(idx, orbits.u[idx]))
    np.testing.assert_allclose(m.reduce(h.z_lo), orbits.u[idx], rtol=0, atol=1e-13)
    # And the independent reference confirms the orbit (model.md's number to check against).
    assert orbits.status[0] == "ok"
    assert abs(orbits.apex_m[0] * 1e3 - MODEL_MD_APEX_MM) < 5e-4
    z_ref = _reference_hop(batch.run(0), m.embed(idx[:1], orbits.u[:1])[0])
    np.testing.assert_allclose(m.reduce(z_ref), orbits.u[0], rtol=0, atol=1e-10)


@pytest.mark.parametrize("case", [MODEL_MD_CASE, SLOW, OSCILLATING], ids=["md", "slow", "osc"])
def test_dominant_multiplier_is_the_measured_convergence_rate(case):
    """The simulated apexes approach the orbit's apex as d_{k+1} = mu_1 d_k (the other two
    multipliers are below 1e-5 here)."""
    batch = _batch(case)
    orbit = find_orbits(batch)
    mu = orbit.multipliers[0]
    assert orbit.orbit[0] == "stable" and abs(mu[0].imag) == 0 and abs(mu[1]) < 1e-2
    apexes = simulate(batch, SimOptions(fixed_hops=80)).hop["apex_m"][0, 1:]
    d = apexes - orbit.fixed_point_apex_m[0]
    use = (np.abs(d[:-1]) > 1e-11) & (np.abs(d[:-1]) < 1e-5)
    assert use.sum() >= 5
    ratios = d[1:][use] / d[:-1][use]
    np.testing.assert_allclose(ratios, mu[0].real, rtol=0, atol=2e-3)
    assert abs(np.median(ratios) - mu[0].real) < 2e-4


def test_statuses_and_apexes_agree_with_the_simulation():
    grid = {
        "k_l": [3000, 5000],
        "d_l": [35],
        "E_in": [1.0, 2.25],
        "k_g": [2400, 5400],
        "d_g": [15, 75],
    }
    batch = grid_batch(grid)
    runs = [batch.run(i) for i in range(len(batch))]
    runs += [HopParams.from_values(**c) for c in (PERIOD_TWO, UNSTABLE, SLOW)]
    batch = ParamBatch.from_params(runs + random_params(12, 8))
    options = SimOptions(toe_clearance=False)
    orbits = find_orbits(batch, options)
    sim = simulate(batch, options)
    np.testing.assert_array_equal(orbits.status, sim.status)
    assert {"ok", "no_liftoff", "period_2"} <= set(sim.status)
    both = (orbits.status == "ok") & (sim.status == "ok")
    assert np.abs(orbits.apex_m[both] - sim.apex_m[both]).max() <= 1e-9
    by_fp = both & (orbits.decided_by == "fixed_point")
    assert by_fp.sum() >= 10
    # The predicted hop of the steady state is the simulation's, give or take one.
    assert np.abs(orbits.hops[by_fp] - sim.hops[by_fp]).max() <= 1
    assert (orbits.orbit[orbits.status == "ok"] == "stable").all()
    assert (orbits.apex_std_m[by_fp] == 0).all()


def test_period_two_orbit_and_the_unstable_fixed_point_beside_it():
    batch = _batch(PERIOD_TWO)
    orbits = find_orbits(batch)
    sim = simulate(batch)
    assert orbits.status[0] == sim.status[0] == "period_2"
    assert orbits.orbit[0] == "period_2" and orbits.orbit_period[0] == 2
    np.testing.assert_allclose(orbits.orbit_cycle_apexes[0], sim.cycle_apexes(0), atol=1e-9)
    assert orbits.orbit_mu_abs_max[0] < 1
    # The period-1 orbit exists but has flipped (mu < -1): the simulation cannot settle on it.
    mu = orbits.multipliers[0, 0]
    assert mu.real < -1 and mu.imag == 0
    assert min(orbits.cycle_apexes[0]) < orbits.fixed_point_apex_m[0] < max(orbits.cycle_apexes[0])


def test_unstable_orbit_the_simulation_cannot_find():
    batch = _batch(UNSTABLE)
    orbits = find_orbits(batch)
    assert simulate(batch).status[0] == orbits.status[0] == "no_liftoff"
    assert orbits.orbit[0] == "unstable" and orbits.multipliers[0, 0].real < -1
    # A genuine orbit: the map and the independent reference return its point.
    m = HopMap(batch)
    one = np.array([0])
    z = m.embed(one, orbits.u[:1])
    np.testing.assert_allclose(m.reduce(m.hop(one, z).z_lo), orbits.u[:1], atol=1e-13)
    np.testing.assert_allclose(
        m.reduce(_reference_hop(batch.run(0), z[0])), orbits.u[0], atol=1e-10
    )


def test_apex_sensitivities_match_central_differences_of_the_fixed_point():
    batch = _batch(MODEL_MD_CASE, SLOW, OSCILLATING)
    orbits = find_orbits(batch, sensitivities=True)
    S = orbits.sensitivity
    assert np.isfinite(S).all()
    for j, name in enumerate(PARAM_NAMES):
        base = batch[name]
        est = []
        for step in (1e-5 * base, 0.5e-5 * base):
            apex = []
            for sign in (1, -1):
                values = {k: batch[k].copy() for k in RUN_FIELDS}
                values[name] = base + sign * step
                apex.append(find_orbits(ParamBatch.from_arrays(**values)).fixed_point_apex_m)
            est.append((apex[0] - apex[1]) / (2 * step))
        fd = (4 * est[1] - est[0]) / 3
        if name == "l":
            np.testing.assert_allclose(S[:, j], 0.0, atol=1e-12)
            continue
        assert (np.abs(S[:, j] - fd) / np.abs(S[:, j])).max() <= 1e-6, name
    frame = orbits.to_frame()
    assert "dapex_dk_l" in frame.columns and "dapex_dE_in" in frame.columns


def test_options_are_validated():
    with pytest.raises(ValueError, match="warmup_hops must be a non-negative integer"):
        FixedPointOptions(warmup_hops=-1)
    with pytest.raises(ValueError, match="newton_tol must be a positive number"):
        FixedPointOptions(newton_tol=float("nan"))
    with pytest.raises(ValueError, match="fixed_hops"):
        find_orbits(_batch(MODEL_MD_CASE), SimOptions(fixed_hops=3))
    with pytest.raises(ValueError, match="paper's guards"):
        find_orbits(_batch(MODEL_MD_CASE), SimOptions(robot_guards=True))


def test_cycle_texts_are_the_simulations_format():
    """``cycle_apexes_m`` texts (formatted once, shared between columns) are ``.12g`` joins."""
    cycles = [[], [np.float64(0.123456789012345)], [0.0], [-0.0], [np.nan], [0.1, -0.0, np.inf]]
    cycles += [[np.float64(a)] for a in np.random.default_rng(5).random(50)]
    want = [";".join(f"{a:.12g}" for a in c) for c in cycles]
    memo: dict = {}
    assert _joined(cycles) == want
    assert _joined(cycles, memo) == want
    assert _joined(cycles[::-1], memo) == want[::-1]  # from the memo
    assert _joined([[-0.0], [0.0]], memo) == ["-0", "0"]


@pytest.mark.parametrize(
    "options",
    [SimOptions(), SimOptions(max_hops=25, toe_clearance=False)],
    ids=["default", "hop-limit"],
)
def test_runs_left_to_the_simulation_get_its_own_answer(options):
    """With no hops to spare and no linear neighbourhood accepted, every run that hops is left
    to the simulation (its hops so far re-evaluated, then more): status, reason, hops, steady
    apex and spread and cycle are ``simulate``'s bit for bit (ok, no_liftoff, period_2 and, at
    a hop limit of 25, not_converged)."""
    grid = grid_batch({"k_l": [3000, 5000], "d_l": [20, 40], "E_in": [1.0, 2.25],
                       "k_g": [2400, 5400], "d_g": [15, 75]})  # fmt: skip
    runs = [grid.run(i) for i in range(len(grid))]
    runs += [HopParams.from_values(**c) for c in (PERIOD_TWO, UNSTABLE, SLOW)]
    batch = ParamBatch.from_params(runs + random_params(5, 12))
    orbits = find_orbits(batch, options, FixedPointOptions(extra_hops=0, linear_tol=1e-30))
    sim = simulate(batch, options)
    by_sim = orbits.decided_by == "simulation"
    assert by_sim.sum() >= 20
    expected = {"ok", "period_2"} if options.max_hops == 300 else {"ok", "not_converged"}
    assert expected <= set(sim.status[by_sim])
    np.testing.assert_array_equal(orbits.status, sim.status)
    for name in ("reason", "hops", "apex_m", "apex_std_m"):
        np.testing.assert_array_equal(getattr(orbits, name)[by_sim], getattr(sim, name)[by_sim])
    for i in np.flatnonzero(by_sim):
        np.testing.assert_array_equal(orbits.cycle_apexes[i], sim.cycle_apexes(i))


def test_runs_settled_among_the_hops_made_get_the_simulations_hop_count():
    """Five paper-grid runs (multipliers 0.005-0.08) enter their orbit's linear neighbourhood
    only after their apexes already agree: the hops made are judged too, so they are decided
    without simulating, with the simulation's status and hop count and the orbit's apex."""
    runs = [
        dict(k_l=3000, d_l=40, k_g=4000, d_g=50, E_in=1.0),
        dict(k_l=3000, d_l=40, k_g=4200, d_g=55, E_in=1.0),
        dict(k_l=4000, d_l=30, k_g=3000, d_g=75, E_in=2.25),
        dict(k_l=5000, d_l=30, k_g=3600, d_g=65, E_in=1.56),
        dict(k_l=5000, d_l=30, k_g=3000, d_g=60, E_in=2.25),
    ]
    batch = _batch(*runs)
    orbits = find_orbits(batch)
    sim = simulate(batch)
    assert list(orbits.decided_by) == ["fixed_point"] * 5
    np.testing.assert_array_equal(orbits.status, sim.status)
    np.testing.assert_array_equal(orbits.hops, sim.hops)
    np.testing.assert_allclose(orbits.apex_m, sim.apex_m, rtol=0, atol=1e-9)
    assert (sim.hops >= 15).all()


def test_newton_step_solve_is_lapacks_to_rounding():
    """The adjugate solve of Newton's 3 x 3 systems against LAPACK; NaN where singular."""
    from hasta_ctrl.study.fixed_point import _solve

    rng = np.random.default_rng(3)
    A = rng.normal(size=(500, 3, 3)) - 2 * np.eye(3)  # like J - I
    b = rng.normal(size=(500, 3))
    x = _solve(A, b)
    ref = np.linalg.solve(A, b[..., None])[..., 0]
    cond = np.linalg.cond(A)
    assert (np.abs(x - ref).max(axis=1) <= 1e-14 * cond * np.abs(ref).max(axis=1)).all()
    bad = A[:3].copy()
    bad[0] = 0.0
    bad[1, 2] = bad[1, 0]  # two equal rows
    bad[2, 1, 1] = np.nan
    assert np.isnan(_solve(bad, b[:3])).all()


def test_newtons_predicted_error_stop_keeps_the_fixed_point():
    """Stopping on the predicted error (quadratic rate) moves the fixed points by less than
    the bound it promises, with fewer map evaluations than stopping on the step alone."""
    batch = ParamBatch.from_params(
        [HopParams.from_values(**c) for c in (MODEL_MD_CASE, SLOW, OSCILLATING)]
        + random_params(11, 12)
    )
    strict = find_orbits(batch, fp=FixedPointOptions(newton_error_tol=1e-300))
    quick = find_orbits(batch)
    both = (strict.orbit == "stable") & (quick.orbit == "stable")
    assert both.sum() >= 8
    scale = np.array([1e-2, 1.0, 1.0])
    err = np.abs((quick.u - strict.u) / scale)[both].max()
    assert err <= 1e-11
    np.testing.assert_allclose(
        quick.fixed_point_apex_m[both], strict.fixed_point_apex_m[both], rtol=0, atol=1e-12
    )
    assert quick.iterations[both].sum() < strict.iterations[both].sum()


#: Found in random_params(101, 6000): its hops 0-2 obey the orbit's linearisation to 9 %, but
#: the map's Jacobian at the start of hop 2 is 55 % off the orbit's and the apexes then stall
#: (a nonlinear transient): the simulation settles at hop 45, a one-step test predicted 38.
TRANSIENT = dict(m_b=2.852596, m_t=0.337411, k_l=5255.55469, d_l=9.763577, k_g=3208.93259,
                 d_g=14.968113, E_in=2.215739, h0=0.018575)  # fmt: skip


@pytest.mark.parametrize("max_hops", [300, 40])
def test_a_nonlinear_transient_is_not_taken_for_the_linear_neighbourhood(max_hops):
    """The linear neighbourhood needs the map's Jacobian near the orbit's too: the run's hop
    count, and at a hop limit of 40 its status (not_converged), are the simulation's."""
    options = SimOptions(max_hops=max_hops)
    batch = _batch(TRANSIENT)
    orbits = find_orbits(batch, options)
    sim = simulate(batch, options)
    assert sim.status[0] == ("ok" if max_hops == 300 else "not_converged")
    assert orbits.status[0] == sim.status[0]
    if max_hops == 300:
        assert sim.hops[0] >= 44
        assert orbits.hops[0] == sim.hops[0]
        assert orbits.decided_by[0] == "fixed_point"


def test_newtons_predicted_error_stop_needs_an_observed_rate():
    """A first step below 100 newton_tol is not taken as converged: the quadratic-rate stop
    needs a previous step to estimate the rate from (a second step, near rounding, follows)."""
    from hasta_ctrl.study.fixed_point import newton

    batch = _batch(MODEL_MD_CASE)
    orbits = find_orbits(batch)
    m = HopMap(batch)
    idx = np.array([0])
    start = orbits.u[:1] + np.array([[1e-8, 0.0, 0.0]])  # 1e-6 in Newton's scaled units
    res = newton(m, idx, start, tol=1e-7, error_tol=1e-12)
    assert res.converged[0] and res.iterations[0] == 2
    np.testing.assert_allclose(res.u[0], orbits.u[0], rtol=0, atol=1e-13)
