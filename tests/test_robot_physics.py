"""The robot physics (contact and actuation as separate modes) against its independent solve_ivp
reference, its energy account, the plate guard, kernels and batch isolation."""

import math
import os
from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hasta_ctrl.model import ROBOT_MODES, robot_model, robot_terms, robot_theta
from hasta_ctrl.params import HopParams, ParamBatch
from hasta_ctrl.sim.reference_robot import reference_robot_run
from hasta_ctrl.sim.robot import ROBOT_HOP_FIELDS
from hasta_ctrl.sim.simulate import SimOptions, simulate

ROBOT = SimOptions(physics="robot")


def _random_batch(seed: int, n: int) -> ParamBatch:
    rng = np.random.default_rng(seed)
    return ParamBatch.from_arrays(
        k_l=rng.uniform(2500, 6000, n),
        d_l=rng.uniform(2, 45, n),
        k_g=rng.uniform(2000, 6000, n),
        d_g=rng.uniform(2, 80, n),
        E_in=rng.uniform(0.6, 2.4, n),
        h0=rng.uniform(0.01, 0.1, n),
    )


def _pick(result, n_each=2):
    """Runs with a retraction during contact, with a bounce, and plain ones."""
    nc = np.nanmax(result.hop["n_contacts"][:, 1:], axis=1)
    ric = np.nanmax(result.hop["retracted_in_contact"][:, 1:], axis=1)
    bounce = np.flatnonzero(nc > 1)[:n_each]
    retract = np.flatnonzero((ric == 1) & (nc == 1))[:n_each]
    plain = np.flatnonzero((ric == 0) & (nc == 1))[:n_each]
    return bounce, retract, plain


@pytest.mark.parametrize("plate_mass", [0.0, 0.5])
def test_against_the_reference_per_hop(plate_mass):
    """Every contact start and end, retraction and apex of random runs, including retractions
    during contact and several contacts in one hop, against solve_ivp."""
    batch = _random_batch(0, 160)
    hops = 6
    r = simulate(batch, SimOptions(physics="robot", plate_mass_kg=plate_mass, fixed_hops=hops))
    assert set(r.status) == {"ok"}
    bounce, retract, plain = _pick(r)
    assert len(bounce) == len(retract) == len(plain) == 2
    worst_t = worst_apex = 0.0
    for i in np.concatenate([bounce, retract, plain]):
        ref = reference_robot_run(batch.run(int(i)), plate_mass_kg=plate_mass, fixed_hops=hops)
        assert ref.status == "ok"
        np.testing.assert_array_equal(r.hop["n_contacts"][i, 1 : hops + 1], ref.n_contacts)
        td = r.hop["t_touchdown_s"][i, : hops + 1]
        worst_t = max(worst_t, np.abs(td - ref.touchdown_times_s).max())
        worst_apex = max(worst_apex, np.abs(r.hop["apex_m"][i, 1 : hops + 1] - ref.apexes_m).max())
        # every contact end: the first lift-off of each hop; the retraction times
        lo = r.hop["t_liftoff_s"][i, 1 : hops + 1]
        firsts = [ref.contact_ends_s[ref.contact_ends_s > t][0] for t in td[:-1]]
        worst_t = max(worst_t, np.abs(lo - firsts).max())
        rt = r.hop["t_retract_s"][i, 1 : hops + 1]
        worst_t = max(worst_t, np.abs(rt - ref.retract_times_s[:hops]).max())
        # the dampers' dissipation (integrated by the reference as extra states)
        for name, want in (
            ("E_leg_damper_J", ref.E_leg_damper_J),
            ("E_ground_damper_J", ref.E_ground_damper_J),
            ("E_impact_J", ref.E_impact_J),
        ):
            np.testing.assert_allclose(r.hop[name][i, 1 : hops + 1], want, rtol=0, atol=1e-9)
    assert worst_t <= 1e-9
    assert worst_apex <= 1e-9


def test_steady_state_and_statuses_match_the_reference():
    hp = HopParams.from_values(k_l=4279.0, d_l=35.0, k_g=4420.0, d_g=35.2, E_in=0.97)
    r = simulate(hp, ROBOT)
    ref = reference_robot_run(hp)
    assert r.status[0] == ref.status == "ok"
    assert r.hops[0] == ref.hops
    assert abs(r.apex_m[0] - ref.apex_m) < 1e-12
    # no lift-off: little energy on a soft plate, dropped from 5 mm: the retraction cannot pull
    # the toe off the plate, which holds the robot's weight (the plate never lets go in 1 s)
    stuck = HopParams.from_values(k_l=5000.0, d_l=45.0, k_g=2000.0, d_g=40.0, E_in=0.2, h0=0.005)
    r = simulate(stuck, ROBOT)
    ref = reference_robot_run(stuck)
    assert r.status[0] == ref.status == "no_liftoff"
    assert r.hops[0] == ref.hops
    assert np.isnan(r.apex_m[0])


def test_energy_account_closes_every_hop():
    batch = _random_batch(3, 40)
    for m_p in (0.0, 0.4):
        r = simulate(batch, SimOptions(physics="robot", plate_mass_kg=m_p, fixed_hops=12))
        h = r.hop
        e = h["E_mech_start_J"]
        work = h["E_tendon_release_J"] + h["E_tendon_retract_J"]
        loss = h["E_impact_J"] + h["E_leg_damper_J"] + h["E_ground_damper_J"]
        residual = np.diff(e, axis=1) - (work - loss)[:, :-1]
        assert np.abs(residual[:, 1:]).max() < 1e-10  # hops 1..: the release interval too
        assert np.abs(residual[:, 0]).max() < 1e-10
        # the energy left in the plate at a hop's end is part of the next hop's start
        assert (h["E_plate_end_J"][:, 1:] >= 0).all()
        if m_p > 0:
            assert (h["E_impact_J"][:, 1:] > 0).all()  # plastic impacts lose energy
        else:
            assert np.abs(h["E_impact_J"]).max() < 1e-13  # rounding of two ~3 J energies


@st.composite
def _run(draw):
    return (
        HopParams.from_values(
            k_l=draw(st.floats(2500, 6000)),
            d_l=draw(st.floats(1, 45)),
            k_g=draw(st.floats(2000, 6000)),
            d_g=draw(st.floats(1, 90)),
            E_in=draw(st.floats(0.5, 2.4)),
            h0=draw(st.floats(0.005, 0.1)),
        ),
        draw(st.sampled_from([0.0, 0.0, 0.2, 0.8])),
    )


@settings(
    max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(_run())
def test_the_toe_never_goes_below_the_plate_when_free(case):
    """Property: in every contact-free phase the toe stays above the plate (to rounding), and in
    contact the plate follows the toe; sampled densely, every phase of 8 hops."""
    hp, m_p = case
    worst = [0.0]
    n_free = [0]

    def on_phase(idx, mode, t0, phase, duration):
        s = np.linspace(0.0, 1.0, 400)[None, :] * duration[:, None]
        z = phase.states(s)
        gap = z[..., 2] - z[..., 4]
        if ROBOT_MODES[mode].startswith("free"):
            n_free[0] += len(idx)
            worst[0] = min(worst[0], gap.min())
        else:
            assert np.abs(gap).max() == 0.0

    r = simulate(
        hp,
        SimOptions(physics="robot", plate_mass_kg=m_p, fixed_hops=8),
        on_phase=on_phase,
    )
    assert r.status[0] in ("ok", "no_liftoff")
    assert n_free[0] >= 1
    # A free phase ends at the contact start, located to ~1e-14 s: at ~0.1-1 m/s of relative
    # speed the gap there is +-1e-15 m; a missed contact would be millimetres below the plate.
    assert worst[0] > -1e-12


def test_the_four_modes_come_from_the_one_casadi_model():
    """The model's matrices against the hand-typed equations (docs/model.md), both plates."""
    hp = HopParams.from_values(k_l=4000.0, d_l=30.0, k_g=3000.0, d_g=40.0, E_in=1.2)
    m_b, m_t, l, g = 2.5, 0.3, 0.0975, 9.81
    k_l, d_l, k_g, d_g = 4000.0, 30.0, 3000.0, 40.0
    p = math.sqrt(2 * 1.2 / k_l)
    z = np.array([0.09, -0.3, -0.004, 0.2, -0.004, 0.2])
    for m_p in (0.0, 0.6):
        f = robot_model().f
        th = robot_theta(hp, m_p)[0]
        for mode, fn in zip(ROBOT_MODES, f, strict=True):
            rest = l if mode.endswith("released") else l - p
            x_b, v_b, x_t, v_t, r, v_r = z
            F_l = k_l * (rest - (x_b - x_t)) - d_l * (v_b - v_t)
            if mode.startswith("free"):
                if m_p:
                    plate = [v_r, (-k_g * r - d_g * v_r) / m_p]
                else:
                    plate = [-k_g / d_g * r, -k_g / d_g * v_r]
                want = [v_b, F_l / m_b - g, v_t, -F_l / m_t - g, *plate]
            else:
                a_t = (-F_l - k_g * x_t - d_g * v_t - m_t * g) / (m_t + m_p)
                want = [v_b, F_l / m_b - g, v_t, a_t, v_t, a_t]
            np.testing.assert_allclose(np.asarray(fn(z, th)).ravel(), want, rtol=1e-12)
    terms = robot_terms(robot_theta(hp, 0.0))
    # a massless plate's force on the toe is the ground force
    np.testing.assert_allclose(
        terms["contact_force_released_w"][0], [0, 0, -k_g, -d_g, 0, 0], rtol=0, atol=0
    )


@contextmanager
def _numpy_kernels():
    import hasta_ctrl.sim._compiled as compiled

    os.environ["HASTA_NUMPY_KERNELS"] = "1"
    compiled.kernels.cache_clear()
    try:
        assert compiled.kernels() is None
        yield
    finally:
        del os.environ["HASTA_NUMPY_KERNELS"]
        compiled.kernels.cache_clear()


def test_numpy_and_compiled_kernels_agree():
    batch = _random_batch(8, 30)
    opts = SimOptions(physics="robot", plate_mass_kg=0.3, max_hops=60)
    fast = simulate(batch, opts)
    with _numpy_kernels():
        slow = simulate(batch, opts)
    np.testing.assert_array_equal(fast.status, slow.status)
    np.testing.assert_array_equal(fast.hops, slow.hops)
    np.testing.assert_allclose(fast.apex_m, slow.apex_m, rtol=0, atol=1e-12)
    for name in ("t_touchdown_s", "t_liftoff_s", "apex_m", "E_leg_damper_J", "E_ground_damper_J"):
        np.testing.assert_allclose(fast.hop[name], slow.hop[name], rtol=0, atol=1e-11)


def _bitwise(a, i, b, j):
    assert a.status[i] == b.status[j] and a.reason[i] == b.reason[j]
    for name in ("apex_m", "apex_std_m", "hops", "period"):
        np.testing.assert_array_equal(getattr(a, name)[i], getattr(b, name)[j], err_msg=name)
    cols = min(a.hop["apex_m"].shape[1], b.hop["apex_m"].shape[1])
    for name in ROBOT_HOP_FIELDS:
        np.testing.assert_array_equal(a.hop[name][i, :cols], b.hop[name][j, :cols], name)


@pytest.mark.parametrize("kernels", ["compiled", "numpy"])
def test_normal_runs_are_bit_identical_to_running_them_alone(kernels):
    """A batch mixing normal runs, extreme ones (numerical), bouncing ones and plate masses
    of different sizes: each normal run gives exactly the numbers it gives alone."""
    batch = _random_batch(0, 120)
    pick = [52, 99, 2, 5]  # bounces (52, 99), retraction in contact (2), plain (5)
    values = {k: list(batch[k][pick]) for k in batch.values}
    for field, extreme in (("k_l", 1e20), ("d_l", 1e16), ("k_g", 1e-14), ("m_b", 1e300)):
        for k in values:
            values[k].append(values[k][0])
        values[field][-1] = extreme
    mixed = ParamBatch.from_arrays(**values)
    opts = SimOptions(physics="robot", max_hops=40)

    def run():
        r = simulate(mixed, opts)
        assert (r.status[4:] == "numerical").all(), r.reason
        assert all(r.reason[4:])
        for j in range(4):
            _bitwise(r, j, simulate(mixed.run(j), opts), 0)

    if kernels == "numpy":
        with _numpy_kernels():
            run()
    else:
        run()


def test_options_and_frames():
    with pytest.raises(ValueError, match="physics must be one of paper, robot"):
        SimOptions(physics="real")
    with pytest.raises(ValueError, match="plate_mass_kg applies to the robot physics only"):
        SimOptions(plate_mass_kg=0.5)
    with pytest.raises(ValueError, match="non-negative"):
        SimOptions(physics="robot", plate_mass_kg=-1.0)
    with pytest.raises(ValueError, match="robot_guards applies to the paper physics only"):
        SimOptions(physics="robot", robot_guards=True)
    hp = HopParams.from_values(k_l=4279.0, d_l=35.0, k_g=4420.0, d_g=35.2, E_in=0.97)
    r = simulate([hp, hp], ROBOT)
    frame = r.to_frame()
    assert list(frame.columns[:9]) == [
        "k_l",
        "d_l",
        "E_in",
        "k_g",
        "d_g",
        "apex_m",
        "apex_std_m",
        "hops",
        "status",
    ]
    for name in ("last_contact_duration_s", "last_E_tendon_release_J", "last_E_plate_end_J"):
        assert name in frame.columns
    hops = r.hop_frame()
    assert set(ROBOT_HOP_FIELDS) <= set(hops.columns)
    assert len(hops) == 2 * (r.hops[0] + 1)


def test_paper_grid_with_robot_physics_has_no_numerical_failures():
    """The 5616-run grid in one batch (large enough for the compiled kernels' temporaries to
    matter): no numerical failures, and sampled runs are bit-identical to running alone."""
    from hasta_ctrl.study.sweep import default_grid, grid_batch

    batch = grid_batch(default_grid())
    opts = SimOptions(physics="robot", toe_clearance=False)
    r = simulate(batch, opts)
    assert "numerical" not in set(r.status), set(r.reason)
    assert (r.status == "ok").sum() > 5000
    for i in np.random.default_rng(1).choice(len(batch), 3, replace=False):
        _bitwise(r, int(i), simulate(batch.run(int(i)), opts), 0)


def test_sweep_command_with_the_robot_physics(tmp_path, capsys):
    import pandas as pd

    from hasta_ctrl.cli import main

    out = tmp_path / "robot.csv"
    grid = ["--k-l", "3351,5341", "--k-g", "2401.7,4420", "--d-g", "17.1,71.4"]
    args = ["sweep", *grid, "--d-l", "35", "--E-in", "0.97", "--no-progress"]
    assert main([*args, "--physics", "robot", "--plate-mass", "0.2", "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert len(table) == 8 and set(table["status"]) <= {"ok", "no_liftoff"}
    assert "last_E_tendon_release_J" in table.columns
    hp = HopParams.from_values(k_l=3351.0, d_l=35.0, k_g=2401.7, d_g=17.1, E_in=0.97)
    alone = simulate(hp, SimOptions(physics="robot", plate_mass_kg=0.2, toe_clearance=False))
    assert table["apex_m"][0] == pytest.approx(alone.apex_m[0], abs=1e-15)
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    assert main([*args, "--physics", "robot", "--robot-guards", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot_guards applies to the paper physics only" in err[0]
    assert main([*args, "--plate-mass", "0.2", "--out", str(bad)]) == 2
    assert "plate_mass_kg applies to the robot physics only" in capsys.readouterr().err
    assert not bad.exists()
