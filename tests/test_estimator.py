"""The ground estimator against independent references: the Riccati solution (python-control's
``dlqe`` and scipy's ``solve_discrete_are``) on a linear parameter-free case, a per-sample
filterpy ``KalmanFilter`` on the compressed batch update, and the truth on synthetic logs."""

import math

import numpy as np
import pytest

from hasta_ctrl.estimator import EstimatorConfig, GroundEstimator, estimate
from hasta_ctrl.sensorlog import Sample
from hasta_ctrl.synthlog import GroundSpell, PaperPhysics, synthetic_log

LEG = {"k_l": 4300.0, "d_l": 35.0, "E_in": 1.5}


@pytest.fixture(scope="module")
def switch_log():
    return synthetic_log(
        [GroundSpell(4400.0, 35.0, 8), GroundSpell(3200.0, 50.0, 8)], **LEG, seed=3
    )


def _flight_state(est, t0):
    """A mid-flight state at ``t0`` with the leg oscillating (a lift-off just happened)."""
    x = np.array([0.0975 + 0.01, 0.8, 0.01, 1.3, math.log(4000.0), math.log(40.0)])
    return x


def _leg_coordinates(P):
    """Covariance of ``(q, q') = (x_b - x_t, v_b - v_t)`` from the 6-state covariance."""
    T = np.array([[1.0, 0, -1, 0, 0, 0], [0, 1.0, 0, -1, 0, 0]])
    return T @ P @ T.T


def test_flight_filter_covariance_is_the_riccati_solution():
    """Known-ground (parameter-free) linear case: flight, chunks of M samples each applied as
    one compressed update, process noise once per chunk. The leg oscillator (q, q') is an
    autonomous, observable, stable subsystem and the only one the compression sees, so the
    filter's predicted covariance of (q, q') must converge to the DARE of the lifted chunk model
    x_{k+1} = Phi(M dt) x_k + w,  y_k = O x_k + v."""
    import control
    from scipy.linalg import solve_discrete_are

    sigma_v, noise, M, dt = 0.02, 3e-4, 25, 1e-3
    cfg = EstimatorConfig(**LEG, velocity_noise_mps=sigma_v, walk_k=0.0, walk_d=0.0, noise_m=noise)
    est = GroundEstimator(cfg)
    rng = np.random.default_rng(0)
    x = _flight_state(est, 0.0)
    P = np.diag([1e-4, 1e-2, 1e-4, 1e-2, 0.1, 0.1])
    t = 0.0
    est._t_walk = 0.0
    history = []
    for _ in range(60):
        ts = list(t + dt * np.arange(M))
        cs = list(0.02 + noise * rng.standard_normal(M))  # the data do not enter P
        x, P = est._flight_update(x, P, t, ts, cs)
        x, P = est._flight_predict(x, P, t, t + M * dt)
        t += M * dt
        history.append(_leg_coordinates(P))

    # the lifted leg subsystem, from the estimator's own exact flight solution
    Phi_all, _ = est._m.flight_linear(np.arange(M + 1) * dt)
    T4 = np.array([[1.0, 0, -1, 0], [0, 1.0, 0, -1]])
    # (q, q') evolve on their own: Phi_q = T4 Phi T4^+ restricted (checked: T4 Phi has no
    # centre-of-mass part)
    basis = np.array(
        [[1.0, 0], [0, 1.0], [0, 0], [0, 0]]
    )  # x_b, v_b carry q, q' with x_t = v_t = 0
    Phi_q = T4 @ Phi_all[M] @ basis
    O = np.vstack([-(T4 @ Phi_all[j] @ basis)[0] for j in range(M)])  # c = l - q
    Qw = np.diag([0.0, 2 * sigma_v**2])  # v_b and v_t noise: var(q') = 2 sigma^2
    R = noise**2 * np.eye(M)
    P_scipy = solve_discrete_are(Phi_q.T, O.T, Qw, R)
    _, P_dlqe, _ = control.dlqe(Phi_q, np.eye(2), O, Qw, R)
    np.testing.assert_allclose(P_dlqe, P_scipy, rtol=1e-8, atol=1e-16)
    np.testing.assert_allclose(history[-1], P_scipy, rtol=1e-6, atol=1e-14)
    # and it did converge (not just start) there
    assert not np.allclose(history[0], P_scipy, rtol=1e-2)


@pytest.mark.parametrize("gap", [False, True])
def test_compressed_update_equals_per_sample_kalman_filter(gap):
    """One flight applied as one SVD-compressed update = filterpy's KalmanFilter run sample by
    sample with the exact per-sample transition (no process noise inside the flight); with
    uniform samples (the cached compression) and with missing samples (the general path)."""
    from filterpy.kalman import KalmanFilter

    cfg = EstimatorConfig(**LEG, velocity_noise_mps=0.0, walk_k=0.0, walk_d=0.0)
    est = GroundEstimator(cfg)
    rng = np.random.default_rng(1)
    x0 = _flight_state(est, 0.0)
    A = rng.standard_normal((6, 6))
    P0 = A @ A.T * 1e-4 + np.diag([1e-6, 1e-3, 1e-6, 1e-3, 1e-2, 1e-2])
    dt, n = 1e-3, 80
    ts = dt * np.arange(n)
    cs = 0.02 + 3e-4 * rng.standard_normal(n)
    used = np.ones(n, dtype=bool)
    if gap:
        used[[5, 6, 7, 30, 61]] = False  # absent rows
    x_b, P_b = est._flight_update(x0, P0, 0.0, list(ts[used]), list(cs[used]))

    Phi, gamma = est._m.flight_linear(np.array([dt]))
    kf = KalmanFilter(dim_x=6, dim_z=1)
    kf.x, kf.P = x0.copy(), P0.copy()
    kf.F = np.eye(6)
    kf.F[:4, :4] = Phi[0]
    kf.B = np.eye(6)
    u = np.zeros(6)
    u[:4] = gamma[0]
    kf.H = np.array([[-1.0, 0, 1.0, 0, 0, 0]])  # c = l - x_b + x_t
    kf.R = np.array([[cfg.noise_m**2]])
    kf.Q = np.zeros((6, 6))
    l = cfg.robot.l
    for j in range(n):
        if j:
            kf.predict(u=u)
        if used[j]:
            kf.update(np.array([cs[j] - l]))
    # bring the batch posterior (at t = 0) to the last sample
    F = np.eye(6)
    Phi_n, gamma_n = est._m.flight_linear(np.array([ts[-1]]))
    F[:4, :4] = Phi_n[0]
    x_end = F @ x_b
    x_end[:4] += gamma_n[0]
    P_end = F @ P_b @ F.T
    np.testing.assert_allclose(x_end, kf.x, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(P_end, kf.P, rtol=1e-6, atol=1e-14)


@pytest.mark.parametrize("robot_guards", [False, True])
def test_estimate_converges_to_the_truth_and_follows_a_change(robot_guards):
    log = synthetic_log(
        [GroundSpell(4400.0, 35.0, 8), GroundSpell(3200.0, 50.0, 8)],
        **LEG,
        seed=3,
        physics=PaperPhysics(robot_guards=robot_guards),
    )
    assert log.status == "ok"
    res = estimate(log, EstimatorConfig(**LEG, robot_guards=robot_guards))
    st = [s for s in res.stances if s.status == "ok"]
    assert len(st) == 15
    switch = log.switch_times_s[0]
    before = [s for s in st if s.t_touchdown_s < switch]
    after = [s for s in st if s.t_touchdown_s > switch]
    assert len(before) == 8 and len(after) == 7
    for group, (k_g, d_g) in ((before, (4400.0, 35.0)), (after, (3200.0, 50.0))):
        fifth = group[4]
        assert abs(fifth.k_g / k_g - 1) < 0.01
        assert abs(fifth.d_g / d_g - 1) < 0.03
        for s in group[1:]:  # the intervals are honest: within 4 sd
            assert abs(s.k_g - k_g) < 4 * s.k_g_sd
            assert abs(s.d_g - d_g) < 4 * s.d_g_sd
        # more stances, tighter estimates
        assert group[-1].k_g_sd < group[0].k_g_sd
    assert after[0].change and not any(s.change for s in before + after[1:])
    # t_s is when the estimate became available: after the stance, at a sample time
    td = np.array([h.t_touchdown_s for h in log.hops])
    lo = np.array([h.t_liftoff_s for h in log.hops])
    for s in st:
        i = int(np.argmin(np.abs(td - s.t_touchdown_s)))
        assert abs(s.t_touchdown_s - td[i]) < 5e-4  # inside the touch edge interval
        assert lo[i] <= s.t_s <= lo[i] + 2e-3 + 1e-12
        assert abs(s.t_stance_end_s - lo[i]) < 5e-4


def test_streaming_equals_batch_and_is_deterministic(switch_log):
    cfg = EstimatorConfig(**LEG)
    batch = estimate(switch_log, cfg).to_frame()
    est = GroundEstimator(cfg)
    out = []
    for t, touch, c in zip(
        switch_log.t_s, switch_log.touch, switch_log.leg_compression_m, strict=True
    ):
        r = est.update(Sample(float(t), bool(touch), float(c)))
        if r is not None:
            out.append(r.row())
    import pandas as pd

    stream = pd.DataFrame(out)
    pd.testing.assert_frame_equal(stream, batch, check_dtype=False)
    pd.testing.assert_frame_equal(estimate(switch_log, cfg).to_frame(), batch)


def test_missing_samples_and_a_log_starting_mid_stance(switch_log):
    rng = np.random.default_rng(5)
    t = switch_log.t_s[60:].copy()  # starts inside the first stance
    touch = switch_log.touch[60:].astype(float)
    c = switch_log.leg_compression_m[60:].copy()
    c[rng.random(len(c)) < 0.05] = np.nan  # 5 % empty compression cells
    keep = rng.random(len(t)) > 0.05  # 5 % absent rows
    t, touch, c = t[keep], touch[keep], c[keep]
    touch[rng.random(len(t)) < 0.01] = np.nan  # a few unknown touch states
    from hasta_ctrl.sensorlog import validate_arrays

    log = validate_arrays(t, touch, c)
    st = [s for s in estimate(log, EstimatorConfig(**LEG)).stances if s.status == "ok"]
    assert len(st) >= 12
    last = st[-1]
    assert abs(last.k_g / 3200.0 - 1) < 0.01 and abs(last.d_g / 50.0 - 1) < 0.03


def test_robot_schedule_refuses_a_contact_that_ends_before_the_timer(switch_log):
    """The paper physics' stance ends at the leg-length guard (~110 ms here), not with a tendon
    released for 150 ms: with the robot schedule the estimator says so instead of fitting."""
    res = estimate(switch_log, EstimatorConfig(**LEG, robot_guards=True))
    assert res.stances
    assert all(s.status != "ok" for s in res.stances)
    assert all("tendon retraction" in s.status for s in res.stances)


def test_update_rejects_time_going_back():
    est = GroundEstimator(EstimatorConfig(**LEG))
    est.update((0.0, False, 0.02))
    with pytest.raises(ValueError, match="increase"):
        est.update((0.0, False, 0.02))


def test_config_validation():
    with pytest.raises(ValueError, match="E_in"):
        EstimatorConfig(k_l=4300.0, d_l=35.0, E_in=-1.0)
    with pytest.raises(ValueError, match="pre-compression"):
        EstimatorConfig(k_l=10.0, d_l=35.0, E_in=1.5)
    with pytest.raises(ValueError, match="robot_guards"):
        EstimatorConfig(**LEG, robot_guards=1)


def test_set_leg_follows_a_stiffness_change_between_hops():
    """The selector moves the bellows: the log's leg changes from 4300 to 5341 N/m after hop 7
    (same ground); telling the estimator keeps it on the ground, not telling it does not."""
    log = synthetic_log(
        [GroundSpell(4400.0, 35.0, 8), GroundSpell(4400.0, 35.0, 6, k_l=5341.0)], **LEG, seed=4
    )
    assert log.status == "ok"
    switch = log.switch_times_s[0]
    told = GroundEstimator(EstimatorConfig(**LEG))
    blind = GroundEstimator(EstimatorConfig(**LEG))
    samples = zip(log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True)
    for t, touch, c in samples:
        told.update((t, touch, c))
        blind.update((t, touch, c))
        # the sample after the lift-off closed the old leg's last stance: now the bellows move
        if t > switch and told.config.k_l != 5341.0:
            told.set_leg(k_l=5341.0)
    good = [s for s in told.estimates if s.status == "ok"]
    after = [s for s in good if s.t_touchdown_s > switch]
    assert len(after) == 5 and not any(s.change for s in after)
    assert abs(after[-1].k_g / 4400.0 - 1) < 0.005 and abs(after[-1].d_g / 35.0 - 1) < 0.02
    wrong = [s for s in blind.estimates if s.status == "ok" and s.t_touchdown_s > switch]
    assert any(s.change for s in wrong) or abs(wrong[-1].k_g / 4400.0 - 1) > 0.02


def test_a_stance_without_compression_is_skipped_and_the_estimator_recovers(switch_log):
    log = switch_log
    td = log.hops[3].t_touchdown_s
    lo = log.hops[3].t_liftoff_s
    est = GroundEstimator(EstimatorConfig(**LEG))
    for t, touch, c in zip(
        log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True
    ):
        est.update((t, touch, math.nan if td <= t <= lo else c))
    skipped = [s for s in est.estimates if s.status != "ok"]
    assert len(skipped) == 1 and "fewer than 3" in skipped[0].status
    assert math.isnan(skipped[0].nis)
    after = [s for s in est.estimates if s.status == "ok" and s.t_s > lo]
    assert after and all(
        abs(s.k_g / 4400.0 - 1) < 0.01 for s in after if s.t_touchdown_s < log.switch_times_s[0]
    )
    assert abs(after[-1].k_g / 3200.0 - 1) < 0.01


def test_lean_phase_solutions_equal_the_simulators():
    """The estimator's lean flight and stance solutions reproduce the simulator's closed-form
    phases (hasta_ctrl.sim.modal) on random states, grounds and times."""
    from hasta_ctrl.model import affine_matrices
    from hasta_ctrl.sim.modal import StanceBasis

    est = GroundEstimator(EstimatorConfig(**LEG))
    m = est._m
    rng = np.random.default_rng(0)
    n = 9
    z = np.column_stack(
        [
            0.08 + rng.normal(0, 0.01, n),
            rng.normal(0, 1, n),
            rng.normal(0.0, 0.01, n),
            rng.normal(0, 1, n),
        ]
    )
    s = rng.uniform(0, 0.3, n)
    np.testing.assert_allclose(m.flight(z).state(s), m.flight_start(z).state(s), atol=1e-14)
    k_g = rng.uniform(2400, 5400, n)
    d_g = rng.uniform(15, 75, n)
    theta = np.column_stack(
        [np.full(n, 2.5), np.full(n, 0.3), np.full(n, 0.0975), np.full(n, 9.81)]
        + [np.full(n, LEG["k_l"]), np.full(n, LEG["d_l"]), k_g, d_g, np.full(n, LEG["E_in"])]
    )
    _, _, A_s, b_s = affine_matrices(theta)
    ref = StanceBasis(A_s, b_s).start(np.arange(n), z).state(s)
    lean = m.stance(np.log(k_g), np.log(d_g), z).state(s)
    np.testing.assert_allclose(lean, ref, atol=1e-12)
