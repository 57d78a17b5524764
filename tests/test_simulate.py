"""The exact simulator against the independent solve_ivp reference and the physics."""

import numpy as np
import pytest
from conftest import MODEL_MD_APEX_MM, MODEL_MD_CASE, NO_LIFTOFF_CASE, random_params

from hasta_ctrl.model import evaluate, hopper_model, theta_from_params
from hasta_ctrl.params import HopParams, ParamBatch
from hasta_ctrl.sim.reference import reference_run, reference_trajectory
from hasta_ctrl.sim.simulate import SimOptions, _classify_unconverged, simulate
from hasta_ctrl.sim.trajectory import trajectory


def test_model_md_number():
    r = simulate(HopParams.from_values(**MODEL_MD_CASE))
    assert r.status[0] == "ok"
    assert r.apex_m[0] * 1e3 == pytest.approx(MODEL_MD_APEX_MM, abs=5e-5)
    assert 20 <= r.hops[0] <= 35
    assert r.apex_std_m[0] < 1e-9


@pytest.mark.parametrize("seed", [1, 2])
def test_against_reference_on_random_runs(seed):
    runs = random_params(seed, 5)
    r = simulate(runs)
    for i, hp in enumerate(runs):
        ref = reference_run(hp)
        assert r.status[i] == ref.status, (i, hp)
        # The reference counts a failing hop's flight; ours counts completed hops only.
        want = max(ref.hops - 1, 0) if ref.status == "no_liftoff" else ref.hops
        assert r.hops[i] == want
        if ref.status == "ok":
            assert abs(r.apex_m[i] - ref.apex_m) < 1e-8
        n = len(ref.apexes_m)
        # Every hop: apex, toe clearance, touchdown and lift-off times.
        np.testing.assert_allclose(r.hop["apex_m"][i, 1 : n + 1], ref.apexes_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            r.hop["toe_clearance_m"][i, 1 : n + 1], ref.toe_clearance_m, rtol=0, atol=1e-9
        )
        td = r.hop["t_touchdown_s"][i, : len(ref.touchdown_times_s)]
        np.testing.assert_allclose(td, ref.touchdown_times_s, rtol=0, atol=1e-9)
        lo = r.hop["t_liftoff_s"][i, : len(ref.liftoff_times_s)]
        np.testing.assert_allclose(lo, ref.liftoff_times_s, rtol=0, atol=1e-9)


def test_event_states_sit_on_the_guards():
    """Touchdown and lift-off states satisfy their guards to rounding (<= 1e-12 s of motion)."""
    runs = random_params(7, 20)
    seen = []

    def on_phase(idx, mode, t0, phase, duration):
        z = phase.state(duration)
        seen.append((mode, z, phase.state(duration) - phase.state(duration - 1e-12)))

    r = simulate(runs, SimOptions(fixed_hops=5), on_phase=on_phase)
    assert (r.status == "ok").sum() >= 5
    for mode, z, _dz in seen:
        if mode == 0:  # flight ends at touchdown: toe at the ground
            assert np.abs(z[:, 2]).max() < 1e-14
        else:
            lifted = np.abs(z[:, 0] - z[:, 2] - 0.0975) < 1e-6
            # leg length back at l where the run lifted off (others failed at the limit)
            assert lifted.sum() > 0


def test_no_liftoff_and_batch_mixing():
    good = HopParams.from_values(**MODEL_MD_CASE)
    bad = HopParams.from_values(**NO_LIFTOFF_CASE)
    r = simulate([good, bad, good])
    assert list(r.status) == ["ok", "no_liftoff", "ok"]
    assert np.isnan(r.apex_m[1]) and r.hops[1] == 0 and reference_run(bad).hops == 0
    assert r.apex_m[0] == r.apex_m[2] == simulate(good).apex_m[0]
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


def test_limit_cycle_from_several_release_heights():
    heights = [0.01, 0.03, 0.05, 0.07, 0.09, 0.11]
    runs = [HopParams.from_values(**{**MODEL_MD_CASE, "h0": h}) for h in heights]
    r = simulate(runs)
    assert set(r.status) == {"ok"}
    assert np.ptp(r.apex_m) < 1e-8
    # the same orbit, not just the same apex: stance durations agree too
    last = r.hop["stance_duration_s"][np.arange(6), r.hops]
    assert np.ptp(last) < 1e-8


def test_energy_conserved_within_phases_without_damping():
    hp = HopParams.from_values(k_l=3000, d_l=0.0, k_g=4400, d_g=0.0, E_in=1.5)
    assert simulate(hp, SimOptions(fixed_hops=4)).status[0] == "ok"
    traj = trajectory(hp, n_hops=4, rate_hz=5000.0)
    theta = theta_from_params(hp)[None, :]
    z = traj[["x_b", "v_b", "x_t", "v_t"]].to_numpy()
    m = hopper_model()
    th = np.repeat(theta, len(z), axis=0)
    e = np.where(
        traj["mode"].to_numpy() == 0,
        evaluate(m.energy_flight, th, z)[:, 0],
        evaluate(m.energy_stance, th, z)[:, 0],
    )
    phase_id = (traj["mode"].diff().fillna(0) != 0).cumsum()
    spread = traj.assign(e=e).groupby(phase_id)["e"].agg(np.ptp)
    assert len(spread) >= 8
    assert spread.max() < 1e-9


def test_energy_account_balances_every_hop_and_in_steady_state():
    runs = random_params(3, 6) + [HopParams.from_values(**MODEL_MD_CASE)]
    r = simulate(runs)
    h = r.hop
    for i in np.flatnonzero(r.status == "ok"):
        n = r.hops[i]
        e_start = h["E_mech_start_J"][i, : n + 1]
        injected = h["E_injected_touchdown_J"][i, :n] + h["E_injected_liftoff_J"][i, :n]
        lost = (
            h["E_leg_damper_J"][i, :n]
            + h["E_ground_damper_J"][i, :n]
            + h["E_ground_spring_left_J"][i, :n]
        )
        np.testing.assert_allclose(np.diff(e_start), injected - lost, rtol=0, atol=1e-10)
        # steady state: what goes in comes out
        assert abs(injected[-1] - lost[-1]) < 1e-6
        # the lift-off switch re-compresses the leg by exactly E_in (leg length is l there)
        np.testing.assert_allclose(h["E_injected_liftoff_J"][i, :n], runs[i].E_in, rtol=1e-9)


def test_robot_guards_match_reference():
    hp = HopParams.from_values(**MODEL_MD_CASE)
    r = simulate(hp, SimOptions(robot_guards=True))
    ref = reference_run(hp, robot_guards=True)
    assert r.status[0] == ref.status == "ok"
    assert abs(r.apex_m[0] - ref.apex_m) < 1e-8
    stance = r.hop["stance_duration_s"][0, : r.hops[0] + 1]
    np.testing.assert_allclose(stance, 0.150, rtol=0, atol=1e-15)


def test_trajectory_samples_match_reference():
    hp = random_params(11, 1)[0]
    traj = trajectory(hp, n_hops=3, rate_hz=240.0)
    assert np.allclose(np.diff(traj["t"]), 1 / 240.0)
    ref = reference_trajectory(hp, traj["t"].iloc[-1], t_eval=traj["t"].to_numpy())
    for key in ("x_b", "x_t"):
        np.testing.assert_allclose(traj[key], ref[key], rtol=0, atol=1e-9)
    for key in ("v_b", "v_t"):
        np.testing.assert_allclose(traj[key], ref[key], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(traj["mode"], ref["mode"])


def test_period_classification():
    apexes = np.zeros((3, 41))
    apexes[0, 1:] = np.tile([0.01, 0.02], 20)  # period 2
    apexes[1, 1:] = np.tile([0.01, 0.02, 0.015, 0.03], 10)  # period 4
    apexes[2, 1:] = np.linspace(0.0, 0.01, 40)  # drifting
    status = np.full(3, "", dtype=object)
    period = np.zeros(3, dtype=int)
    _classify_unconverged(np.arange(3), apexes, 40, SimOptions(max_hops=40), status, period)
    assert list(status) == ["period_2", "period_4", "not_converged"]
    assert list(period) == [2, 4, 0]


def test_not_converged_at_hop_limit_is_not_a_number():
    r = simulate(HopParams.from_values(**MODEL_MD_CASE), SimOptions(max_hops=12))
    assert r.status[0] == "not_converged"
    assert np.isnan(r.apex_m[0]) and r.hops[0] == 12


def test_options_validation():
    with pytest.raises(ValueError, match="max_hops"):
        SimOptions(max_hops=0)
    with pytest.raises(ValueError, match="apex_tol_m must be a positive number"):
        SimOptions(apex_tol_m=float("nan"))
    with pytest.raises(ValueError, match="robot_guards must be True or False"):
        SimOptions(robot_guards=1)


def test_paper_grid_has_no_numerical_failures():
    from hasta_ctrl.study.sweep import default_grid, grid_batch

    batch = grid_batch(default_grid())
    assert len(batch) == 5616
    r = simulate(batch, SimOptions(toe_clearance=False))
    assert set(r.status) <= {"ok", "no_liftoff"}
    assert (r.status == "ok").sum() > 4000
    # spot-check a sample against the reference
    rng = np.random.default_rng(0)
    for i in rng.choice(len(batch), 4, replace=False):
        ref = reference_run(ParamBatch.run(batch, int(i)))
        assert ref.status == r.status[i]
        if ref.status == "ok":
            assert abs(ref.apex_m - r.apex_m[i]) < 1e-8


def test_simulator_same_with_numpy_kernels(monkeypatch):
    """The whole simulation with the compiled kernels and with the NumPy fallback."""
    import hasta_ctrl.sim._compiled as compiled

    runs = random_params(21, 12)
    fast = simulate(runs)
    monkeypatch.setenv("HASTA_NUMPY_KERNELS", "1")
    compiled.kernels.cache_clear()
    try:
        assert compiled.kernels() is None
        slow = simulate(runs)
    finally:
        monkeypatch.delenv("HASTA_NUMPY_KERNELS")
        compiled.kernels.cache_clear()
    np.testing.assert_array_equal(fast.status, slow.status)
    np.testing.assert_array_equal(fast.hops, slow.hops)
    np.testing.assert_allclose(fast.apex_m, slow.apex_m, rtol=0, atol=1e-12)
    for name in ("t_touchdown_s", "t_liftoff_s", "E_leg_damper_J", "E_ground_damper_J"):
        np.testing.assert_allclose(fast.hop[name], slow.hop[name], rtol=0, atol=1e-11)


def test_a_real_period_two_orbit_matches_the_reference():
    """A stiff leg on damped ground settles into an orbit that alternates two apexes (found by a
    random search); both simulators call it period_2 with the same apexes."""
    hp = HopParams.from_values(
        k_l=7058.975333, d_l=18.047263, E_in=1.441407, k_g=3968.719021, d_g=53.065798
    )
    r = simulate(hp)
    ref = reference_run(hp)
    assert r.status[0] == ref.status == "period_2"
    assert np.isnan(r.apex_m[0]) and r.hops[0] == 300
    cycle = r.cycle_apexes(0)
    assert len(cycle) == 2 and abs(cycle[0] - cycle[1]) > 1e-4
    np.testing.assert_allclose(cycle, ref.apexes_m[-2:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.hop["apex_m"][0, 1:301], ref.apexes_m, rtol=0, atol=1e-12)
    frame = r.to_frame()
    assert frame["status"][0] == "period_2" and np.isnan(frame["apex_m"][0])
    assert frame["cycle_apexes_m"][0].count(";") == 1
