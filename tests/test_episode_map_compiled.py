"""The compiled episode map (``hasta_episode`` in hasta_ctrl/sim/_march.c) against the NumPy
one (:func:`hasta_ctrl.process_model._evaluate`, the reference): the same compressions, event
times, end states, validity and warm starts to rounding, on the estimator's own episodes (robot
physics with bounces, retractions in contact, a terrain change and a leg moving within hops;
the paper physics with and without the robot's guards), at Jacobian batches, points far from
the data (the guards' closest approach) and rank-only grids; and the estimator's results with
either map."""

import copy
import dataclasses
import math

import numpy as np
import pytest

from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain
from hasta_ctrl.estimator import EstimatorConfig, GroundEstimator, estimate
from hasta_ctrl.process_model import EpisodeProgram, compiled_episode_map, evaluate
from hasta_ctrl.synthlog import GroundSpell, PaperPhysics, RobotPhysics, synthetic_log

pytestmark = pytest.mark.skipif(
    not compiled_episode_map(), reason="C compiler absent at install (the NumPy map is used)"
)

LEG = {"k_l": 5341.0, "d_l": 35.0, "E_in": 0.97}


def _episodes(cfg: EstimatorConfig, samples):
    """Every episode the estimator fits: ``(prior mean, prior cov, program)``."""
    est = GroundEstimator(dataclasses.replace(cfg, map_backend="numpy"))
    caught = []
    inner = est._stance_update

    def spy(x0, P0, ep, t_close, spec):
        prog = spec.fn.__defaults__[0]
        if isinstance(prog, EpisodeProgram):
            caught.append((x0.copy(), P0.copy(), prog))
        return inner(x0, P0, ep, t_close, spec)

    est._stance_update = spy
    for t, touch, c, *leg in samples:
        if leg and leg[0] is not None:
            est.set_leg(k_l=leg[0], t_s=t)
        est.update((t, touch, c))
    return caught


def _fresh(prog, warm=None):
    return dataclasses.replace(prog, warm=copy.deepcopy(warm) if warm else {})


def _warm_starts(prog):
    """The warm starts a call left (the compiled map's cache of arrays aside)."""
    return {k: v for k, v in prog.warm.items() if not (isinstance(k, tuple) and k[0] == "compiled")}


def _same(prog, W, *, rank_only=False, warm=None):
    """Both maps on ``W`` from the same warm starts: equal outputs and equal warm starts after."""
    a_prog, b_prog = _fresh(prog, warm), _fresh(prog, warm)
    a = evaluate(a_prog, W, rank_only=rank_only, backend="numpy")
    b = evaluate(b_prog, W, rank_only=rank_only, backend="compiled")
    np.testing.assert_array_equal(a[3], b[3])  # validity, row by row
    ok = a[3]
    for x, y in zip(a[:3] + a[4:], b[:3] + b[4:], strict=True):
        assert x.shape == y.shape
        np.testing.assert_allclose(y[ok], x[ok], rtol=1e-11, atol=1e-12)
    wa, wb = _warm_starts(a_prog), _warm_starts(b_prog)
    assert wa.keys() == wb.keys()
    for k in wa:
        if isinstance(k, tuple) and k[0] == "lin":
            (w0a, t0a, ga), (w0b, t0b, gb) = wa[k], wb[k]
            np.testing.assert_array_equal(w0a, w0b)
            assert abs(t0a - t0b) < 1e-12
            # forward differences of event times (rounding ~1e-14 s) over steps of 1e-7
            np.testing.assert_allclose(gb, ga, rtol=0, atol=1e-6)
        elif k != "contact_legs":
            assert abs(wa[k] - wb[k]) < 1e-12
    return a, wa, int(ok.sum())


def _check_programs(caught, rng, *, min_programs):
    steps = np.array([1e-7, 1e-6, 1e-7, 1e-6, 1e-7, 1e-6, 1e-6])
    kinds, checked, far_bad = set(), 0, 0
    for x0, P0, prog in caught:
        nw = len(x0)
        offsets = np.vstack([np.zeros(nw), np.diag(steps[-nw:])])
        first, warm, n_ok = _same(prog, x0 + offsets)
        if n_ok == 0:
            continue
        # the next Jacobian batch, a Gauss-Newton-sized step away, started from the first's
        # per-row linear predictions
        sd = np.sqrt(np.diag(P0))
        step = 0.3 * sd * rng.standard_normal(nw)
        _same(prog, x0 + step + offsets, warm=warm)
        # points several prior sd away (some guards only approach: the closest approach)
        far = x0 + 3.0 * sd * rng.standard_normal((12, nw))
        out, _, n_far = _same(prog, far)
        far_bad += 12 - n_far
        # a rank-only grid over the ground on every third sample
        sub = dataclasses.replace(prog, ts=prog.ts[::3], warm={})
        grid = np.repeat(x0[None, :], 25, axis=0)
        g = np.linspace(-2.0, 2.0, 5)
        grid[:, -2] += sd[-2] * np.repeat(g, 5)  # +-2 sd in log k_g and log d_g
        grid[:, -1] += sd[-1] * np.tile(g, 5)
        _same(sub, grid, rank_only=True)
        kinds.add(tuple(st.kind for st in prog.steps))
        checked += 1
    assert checked >= min_programs
    return kinds, far_bad


def test_compiled_map_equals_numpy_on_robot_episodes():
    """Bounces (two contacts a hop), retractions in contact, a terrain change."""
    log = synthetic_log(
        [GroundSpell(4420.0, 53.3, 6), GroundSpell(2401.7, 71.4, 6)],
        **LEG,
        physics=RobotPhysics(),
        seed=3,
    )
    samples = zip(log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True)
    caught = _episodes(EstimatorConfig(**LEG, physics="robot"), samples)
    kinds, far_bad = _check_programs(caught, np.random.default_rng(1), min_programs=10)
    assert ("start", "release", "end", "start", "retract", "end") in kinds
    assert ("start", "release", "retract", "end") in kinds
    assert far_bad > 0  # some far points are not the data's (rejected alike by both)


def test_compiled_map_equals_numpy_with_a_leg_moving_within_hops():
    cfg = LoopConfig(seed=2, bellows_tau_s=0.4)
    loop = ClosedLoop(cfg, Terrain.switch((4420.0, 35.2)))
    loop.bellows.set_target(5341.0)
    s = loop.run(6).samples
    k_prev, samples = 4279.0, []
    for t, touch, c, k in zip(
        s["t_s"], s["touch"], s["leg_compression_m"], s["k_l_actual"], strict=True
    ):
        samples.append((float(t), bool(touch), float(c), float(k) if k != k_prev else None))
        k_prev = k
    est_cfg = EstimatorConfig(k_l=4279.0, d_l=cfg.d_l, E_in=cfg.E_in, physics="robot")
    caught = _episodes(est_cfg, samples)
    kinds, _ = _check_programs(caught, np.random.default_rng(2), min_programs=4)
    assert any("leg" in k for k in kinds)


@pytest.mark.parametrize("robot_guards", [False, True])
def test_compiled_map_equals_numpy_on_paper_episodes(robot_guards):
    leg = {"k_l": 4300.0, "d_l": 35.0, "E_in": 1.5}
    log = synthetic_log(
        [GroundSpell(4400.0, 35.0, 4), GroundSpell(2800.0, 60.0, 4)],
        **leg,
        physics=PaperPhysics(robot_guards=robot_guards),
        seed=4,
    )
    samples = zip(log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True)
    cfg = EstimatorConfig(**leg, robot_guards=robot_guards)
    # the programs the compiled estimator fits (the NumPy one takes its fast path here)
    est = GroundEstimator(cfg)
    caught = []
    inner = est._stance_update

    def spy(x0, P0, ep, t_close, spec):
        caught.append((x0.copy(), P0.copy(), spec.fn.__defaults__[0]))
        return inner(x0, P0, ep, t_close, spec)

    est._stance_update = spy
    for sample in samples:
        est.update(sample)
    assert all(isinstance(p, EpisodeProgram) for _, _, p in caught)
    kinds, _ = _check_programs(caught, np.random.default_rng(3), min_programs=5)
    assert kinds == {("start", "timer")} if robot_guards else {("start", "lift")}


def test_estimates_with_either_map():
    """The estimator's results with the compiled map equal the NumPy map's (robot physics: the
    same chain, to rounding); for the paper physics the NumPy fast path's events are a fixed
    number of Newton steps, so they agree to its (small) error."""
    log = synthetic_log(
        [GroundSpell(4420.0, 53.3, 6), GroundSpell(2401.7, 71.4, 6)],
        **LEG,
        physics=RobotPhysics(),
        seed=3,
    )
    for physics, leg, lg, tol in (
        ("robot", LEG, log, 1e-7),
        (
            "paper",
            {"k_l": 4300.0, "d_l": 35.0, "E_in": 1.5},
            synthetic_log([GroundSpell(4400.0, 35.0, 8)], k_l=4300.0, d_l=35.0, E_in=1.5, seed=5),
            1e-4,
        ),
    ):
        out = {}
        for backend in ("numpy", "compiled"):
            cfg = EstimatorConfig(**leg, physics=physics, map_backend=backend)
            out[backend] = estimate(lg, cfg).stances
        a, b = out["numpy"], out["compiled"]
        assert len(a) == len(b) >= 6
        for x, y in zip(a, b, strict=True):
            assert x.status == y.status == "ok" and x.change == y.change
            assert abs(y.k_g / x.k_g - 1) < tol and abs(y.d_g / x.d_g - 1) < tol
            assert abs(y.k_g_sd / x.k_g_sd - 1) < 100 * tol
            assert math.isclose(y.t_s, x.t_s)


def test_map_backend_setting(monkeypatch):
    with pytest.raises(ValueError, match="map_backend must be one of"):
        EstimatorConfig(**LEG, map_backend="fortran")
    import hasta_ctrl.estimator as est_mod

    monkeypatch.setattr(est_mod, "compiled_episode_map", lambda: False)
    with pytest.raises(ValueError, match="not built"):
        EstimatorConfig(**LEG, map_backend="compiled")
    assert EstimatorConfig(**LEG).map_backend == "auto"
