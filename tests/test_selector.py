"""The stiffness selector: scores against a brute-force evaluation (one simulation per point),
the interpolant against the simulator, the rule (bound, ties), dwell, hysteresis and the CLI."""

import math

import numpy as np
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import HopParams
from hasta_ctrl.selector import (
    HARDWARE_SETTINGS,
    ApexTable,
    SelectorConfig,
    SettingScore,
    SimulatedApex,
    StiffnessSelector,
    choose,
    posterior_points,
    score_settings,
)
from hasta_ctrl.sim.simulate import SimOptions, simulate

D_L, E_IN = 35.0, 1.5


def test_scores_match_a_brute_force_evaluation():
    """Every posterior point simulated on its own (HopParams, one run each) and averaged by
    hand, against score_settings' one batch; and the choice is the brute-force argmax."""
    mean = [math.log(3400.0), math.log(30.0)]
    cov = [[0.04**2, 0.3 * 0.04 * 0.15], [0.3 * 0.04 * 0.15, 0.15**2]]
    n = 8
    scores = score_settings(mean, cov, HARDWARE_SETTINGS, SimulatedApex(D_L, E_IN), n_points=n)
    pts = posterior_points(mean, cov, n)
    assert np.cov(pts.T).shape == (2, 2)
    for s in scores:
        apexes, fails = [], 0
        for lk, ld in pts:
            hp = HopParams.from_values(
                k_l=s.k_l, d_l=D_L, E_in=E_IN, k_g=math.exp(lk), d_g=math.exp(ld)
            )
            r = simulate(hp, SimOptions(toe_clearance=False))
            if r.status[0] == "ok":
                apexes.append(r.apex_m[0])
            else:
                fails += 1
        assert s.failure_prob == pytest.approx(fails / n, abs=1e-12)
        assert s.expected_apex_m == pytest.approx(np.mean(apexes), abs=1e-12)
    ok = [s for s in scores if s.failure_prob <= 0.01]
    assert choose(scores).k_l == max(ok, key=lambda s: s.expected_apex_m).k_l


def test_posterior_points_have_the_posterior_moments():
    mean = np.array([8.0, 3.5])
    cov = np.array([[0.01, 0.004], [0.004, 0.04]])
    pts = posterior_points(mean, cov, 1024)
    np.testing.assert_allclose(pts.mean(axis=0), mean, atol=2e-3)
    np.testing.assert_allclose(np.cov(pts.T), cov, rtol=0.05)
    with pytest.raises(ValueError, match="semi-definite"):
        posterior_points(mean, [[0.01, 0.1], [0.1, 0.01]])


@pytest.fixture(scope="module")
def table():
    return ApexTable.build(
        HARDWARE_SETTINGS,
        d_l=D_L,
        E_in=E_IN,
        k_g_range=(2200.0, 5600.0),
        d_g_range=(12.0, 80.0),
        n=21,
    )


def test_table_agrees_with_the_simulator_away_from_failures(table, tmp_path):
    sim = SimulatedApex(D_L, E_IN)
    for k_g, d_g in ((4420.0, 17.1), (3000.0, 30.0), (5000.0, 60.0)):
        mean, cov = [math.log(k_g), math.log(d_g)], np.diag([0.01**2, 0.02**2])
        a = score_settings(mean, cov, HARDWARE_SETTINGS, table, n_points=64)
        b = score_settings(mean, cov, HARDWARE_SETTINGS, sim, n_points=64)
        for x, y in zip(a, b, strict=True):
            if x.failure_prob == 0 and y.failure_prob == 0:
                assert abs(x.expected_apex_m - y.expected_apex_m) < 3e-4  # 0.3 mm
    path = tmp_path / "table.npz"
    table.save(path)
    again = ApexTable.load(path)
    np.testing.assert_array_equal(again.apex_m, table.apex_m)
    assert (again.d_l, again.E_in, again.robot_guards) == (D_L, E_IN, False)
    outside = score_settings(
        [math.log(9000.0), math.log(30.0)], np.zeros((2, 2)), HARDWARE_SETTINGS, table
    )
    assert all(s.failure_prob == 1.0 for s in outside)
    with pytest.raises(ValueError, match="not in this apex table"):
        table.evaluate([4000.0], np.array([8.0]), np.array([3.0]))


def _s(k, apex_mm, fail=0.0):
    return SettingScore(k, apex_mm * 1e-3, fail)


def test_rule_bound_ties_and_current():
    scores = [_s(3351, 10.0), _s(4279, 10.6), _s(5341, 13.0, fail=0.2)]
    # 5341 is the highest but breaks the 1 % bound; 4279 best; 3351 tied within 1 mm
    assert choose(scores).k_l == 4279
    assert choose(scores, current=3351).k_l == 3351  # tie resolved towards the current
    assert choose(scores, current=5341).k_l == 4279  # nearest tie to the current
    assert choose(scores, max_failure_prob=0.25).k_l == 5341
    none = choose([_s(3351, 1.0, 0.5), _s(4279, 2.0, 0.3)])
    assert not none.admissible and none.k_l == 4279  # least likely to fail
    assert choose([_s(3351, 1.0), _s(4279, 1.0 + 0.999)], current=3351).k_l == 3351
    assert choose([_s(3351, 1.0), _s(4279, 1.0 + 1.001)], current=3351).k_l == 4279


def _ground_where(table, predicate):
    """A grid ground (log k_g, log d_g) of the table where predicate(apex per setting) holds."""
    for i in range(1, len(table.log_k_g) - 1):
        for j in range(1, len(table.log_d_g) - 1):
            hops = table.ok[:, i - 1 : i + 2, j - 1 : j + 2].all()  # every leg, all around
            if hops and predicate(table.apex_m[:, i, j]):
                return np.array([table.log_k_g[i], table.log_d_g[j]])
    raise AssertionError("no such ground in the table")


def test_online_selector_dwell_confirmation_and_hysteresis(table):
    cov = np.diag([1e-6, 1e-6])
    stiff = _ground_where(table, lambda a: a[2] - a[0] > 3e-3 and a[2] - a[1] > 3e-3)
    soft = _ground_where(table, lambda a: a[0] - max(a[1], a[2]) > 1.55e-3)
    cfg = SelectorConfig(min_dwell_s=3.0, confirm=2, hysteresis_m=0.5e-3)
    sel = StiffnessSelector(cfg, table)
    d = sel.step(stiff, cov, 0.0)
    assert d.changed and d.k_l == 5341 and sel.current == 5341
    # the ground changes: the soft leg is better, but the bellows moved 0.5 s ago
    reasons = []
    for t in np.arange(0.5, 6.0, 0.5):
        d = sel.step(soft, cov, float(t))
        reasons.append(d.reason)
        if d.changed:
            break
    assert d.changed and d.k_l == 3351
    assert d.t_s >= 3.0  # not before the dwell
    assert "minimum dwell not over" in reasons
    assert sel.step(soft, cov, d.t_s + 0.5).reason == "current setting is best or tied"
    # a setting inside the tie band is kept, however close to its edge
    inside = _ground_where(table, lambda a: 0.6e-3 < a.max() - a[0] < 0.95e-3)
    sel2 = StiffnessSelector(cfg, table, current=3351.0)
    for t in range(10):
        d = sel2.step(inside, cov, 10.0 + t)
        assert not d.changed and d.reason == "current setting is best or tied"
    # one just outside it is left (after the confirmation), for a setting well inside the band:
    # its apex within tie_m - hysteresis_m of the best, so it has to drift by more than the
    # hysteresis before it is left in turn
    near = _ground_where(table, lambda a: 1.05e-3 < a.max() - a[0] < 1.45e-3)
    sel2 = StiffnessSelector(cfg, table, current=3351.0)
    first = sel2.step(near, cov, 10.0)
    assert not first.changed and first.reason == "waiting for confirmation"
    d = sel2.step(near, cov, 11.0)
    assert d.changed and d.reason == "current setting not tied with the best"
    best = d.choice.score(d.choice.best_k_l).expected_apex_m
    assert best - d.choice.score(d.k_l).expected_apex_m <= 0.5e-3
    assert sel2.step(near, cov, 12.0).reason == "current setting is best or tied"
    # a current setting that breaks the failure bound is left at once, dwell or not
    fail = None
    for i, lk in enumerate(table.log_k_g):
        for j, ld in enumerate(table.log_d_g):
            if table.ok[0, i, j] and not table.ok[2, i, j] and fail is None:
                fail = np.array([lk, ld])
    sel3 = StiffnessSelector(cfg, table, current=5341.0, t_changed_s=100.0)
    d = sel3.step(fail, cov, 100.1)
    assert d.changed and d.k_l != 5341 and "failure bound" in d.reason


def test_config_validation():
    with pytest.raises(ValueError, match="settings"):
        SelectorConfig(settings=())
    with pytest.raises(ValueError, match="max_failure_prob"):
        SelectorConfig(max_failure_prob=2.0)
    with pytest.raises(ValueError, match="confirm"):
        SelectorConfig(confirm=0)


def test_cli_select(capsys):
    args = ["select", "--k-g", "4420", "--d-g", "17.1", "--k-g-sd", "20", "--d-g-sd", "0.5"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "E[apex | ok]" in out and "choice: k_l = 5341 N/m" in out
    assert out.count("N/m") >= 2 and "3351.0" in out and "4279.0" in out
    assert main(["select", "--k-g", "4420", "--d-g", "17.1", "--settings", "4000:500:5000"]) == 0
    out = capsys.readouterr().out
    assert "4500.0" in out and "choice:" in out
    for bad in (["--k-g", "-1", "--d-g", "17"], ["--k-g", "4420", "--d-g", "17", "--corr", "1.5"]):
        assert main(["select"] + bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err


def test_robot_physics_apex_models(tmp_path):
    """The apex models with the robot physics: the simulator's steady state at a point, the
    interpolant within 0.3 mm of it away from failures, saved and loaded with its physics (a
    table saved before the physics field loads as the paper physics)."""
    sim = SimulatedApex(35.0, 0.97, physics="robot")
    apex, ok = sim.evaluate([4279.0], np.log([4420.0]), np.log([17.1]))
    hp = HopParams.from_values(k_l=4279.0, d_l=35.0, E_in=0.97, k_g=4420.0, d_g=17.1)
    ref = simulate(hp, SimOptions(physics="robot", toe_clearance=False))
    assert ok[0, 0] == 1 and apex[0, 0] == pytest.approx(ref.apex_m[0], abs=1e-12)
    table = ApexTable.build(
        HARDWARE_SETTINGS,
        d_l=35.0,
        E_in=0.97,
        physics="robot",
        k_g_range=(3500.0, 5500.0),
        d_g_range=(12.0, 70.0),
        n=15,
    )
    cov = np.diag([0.01**2, 0.02**2])
    for k_g, d_g in ((4420.0, 17.1), (4800.0, 45.0)):
        mean = [math.log(k_g), math.log(d_g)]
        a = score_settings(mean, cov, HARDWARE_SETTINGS, table, n_points=32)
        b = score_settings(mean, cov, HARDWARE_SETTINGS, sim, n_points=32)
        for x, y in zip(a, b, strict=True):
            assert x.failure_prob == y.failure_prob == 0
            assert abs(x.expected_apex_m - y.expected_apex_m) < 3e-4
    path = tmp_path / "robot.npz"
    table.save(path)
    assert ApexTable.load(path).physics == "robot"
    with np.load(path) as f:
        old = {k: f[k] for k in f.files}
    old["meta"] = old["meta"][:3]
    np.savez(tmp_path / "old.npz", **old)
    assert ApexTable.load(tmp_path / "old.npz").physics == "paper"
    with pytest.raises(ValueError, match="robot_guards"):
        SimulatedApex(35.0, 0.97, robot_guards=True, physics="robot")
