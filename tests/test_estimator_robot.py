"""The ground estimator under the robot physics: its episode map against the exact plant
(independent: the plant's certified event search and closed-form phases of
``hasta_ctrl.sim.robot``), convergence on synthetic robot-physics logs with bounces and a terrain
change, a leg moving during hops (the bellows), and the paper physics' general map against its
fast path."""

import math

import numpy as np
import pytest

from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain
from hasta_ctrl.estimator import EstimatorConfig, GroundEstimator, estimate
from hasta_ctrl.process_model import (
    EpisodeProgram,
    compiled_episode_map,
    episode_program,
    evaluate,
)
from hasta_ctrl.synthlog import GroundSpell, RobotPhysics, synthetic_log

LEG = {"k_l": 5341.0, "d_l": 35.0, "E_in": 0.97}
#: the episode map's implementations here: NumPy, and the compiled kernel where it is built
BACKENDS = ("numpy", "compiled") if compiled_episode_map() else ("numpy",)


def spec_is_fast_path(spec) -> bool:
    """Whether an episode's map is the NumPy fast path of the paper physics (not the chain)."""
    return not isinstance(spec.fn.__defaults__[0], EpisodeProgram)


@pytest.fixture(scope="module")
def bounce_log():
    """(4420, 53.3) with the 5341 leg bounces (two contacts per hop from the 4th hop), then
    (2401.7, 71.4), where the toe stays on the plate through the retraction."""
    log = synthetic_log(
        [GroundSpell(4420.0, 53.3, 8), GroundSpell(2401.7, 71.4, 8)],
        **LEG,
        physics=RobotPhysics(),
        seed=3,
    )
    assert log.status == "ok"
    return log


def _capture(est: GroundEstimator):
    """Record every episode the estimator fits: ``(ep, t_close, spec)``."""
    caught = []
    inner = est._stance_update

    def spy(x0, P0, ep, t_close, spec):
        caught.append((ep, t_close, spec))
        return inner(x0, P0, ep, t_close, spec)

    est._stance_update = spy
    return caught


def test_episode_map_at_the_truth_is_the_plant():
    """The map from the plant's exact state at t_a reproduces the plant's compression at every
    sample (~1e-15 m) and its state at the episode's end, through bounces, retractions in
    contact, the relaxing plate and a terrain change."""
    cfg = LoopConfig(seed=1, noise_m=0.0, k_l0=5341.0)
    loop = ClosedLoop(cfg, Terrain.switch((4420.0, 53.3), (2401.7, 71.4), 6))
    states = {}
    tick = loop.tick

    def record():
        tick()
        g = loop.plant.params.ground
        states[round(loop.t, 9)] = np.concatenate([loop.plant.z, [g.k_g, g.d_g]])

    loop.tick = record
    res = loop.run(10)
    s = res.samples
    est = GroundEstimator(EstimatorConfig(**LEG, physics="robot"))
    caught = _capture(est)
    for t, touch, c in zip(s["t_s"], s["touch"], s["compression_true_m"], strict=True):
        est.update((float(t), bool(touch), float(c)))
    kinds = set()
    for ep, t_close, spec in caught:
        prog = spec.fn.__defaults__[0]
        import dataclasses

        prog = dataclasses.replace(prog, t_plate=ep.t_a, warm={})  # the plate given at t_a
        za = states[round(ep.t_a, 9)]
        W = np.concatenate([za[:5], np.log(za[5:7])])[None, :]
        c, ev, z_close, ok, t_td, t_end = evaluate(prog, W)
        assert ok[0]
        idx = np.searchsorted(s["t_s"], spec.ts - 1e-12)
        np.testing.assert_allclose(c[0], s["compression_true_m"][idx], rtol=0, atol=1e-12)
        np.testing.assert_allclose(z_close[0], states[round(t_close, 9)][:5], rtol=0, atol=1e-10)
        for (lo, hi), tev in zip(spec.edges, ev[0], strict=True):
            assert lo < tev <= hi + 1e-12  # every event inside its sensor interval
        kinds.add(tuple(st.kind for st in prog.steps))
    # the episodes seen: bounces and retractions during contact
    assert ("start", "release", "end", "start", "retract", "end") in kinds
    assert ("start", "release", "retract", "end") in kinds
    assert len(caught) == 10


def test_estimate_converges_through_bounces_and_follows_a_change(bounce_log):
    log = bounce_log
    res = estimate(log, EstimatorConfig(**LEG, physics="robot"))
    st = [s for s in res.stances if s.status == "ok"]
    assert len(st) == 16 and len(res.stances) == 16
    switch = log.switch_times_s[0]
    before = [s for s in st if s.t_touchdown_s < switch]
    after = [s for s in st if s.t_touchdown_s > switch]
    assert len(before) == 8 and len(after) == 8
    for group, (k_g, d_g) in ((before, (4420.0, 53.3)), (after, (2401.7, 71.4))):
        fifth = group[4]
        assert abs(fifth.k_g / k_g - 1) < 0.01
        assert abs(fifth.d_g / d_g - 1) < 0.02
        for s in group[1:]:  # the intervals are honest: within 4 sd
            assert abs(s.k_g - k_g) < 4 * s.k_g_sd
            assert abs(s.d_g - d_g) < 4 * s.d_g_sd
        assert group[-1].k_g_sd < group[1].k_g_sd
    assert after[0].change and not any(s.change for s in before + after[1:])
    assert all(s.residual_rms_m < 3.6e-4 for s in st)  # the noise (0.3 mm): the model fits
    td = np.array([h.t_touchdown_s for h in log.hops])
    assert abs(st[0].t_touchdown_s - td[0]) < 1e-3  # the first: inside its touch interval
    for s, t in zip(st[1:], td[1:], strict=True):
        assert abs(s.t_touchdown_s - t) < 3e-4  # then well inside it


def test_episode_map_fast_forms_equal_the_direct_ones(bounce_log, monkeypatch):
    """The map's shortcuts change no number beyond rounding: the samples' exponentials split
    into per-sample and per-row factors (flights; a Jacobian's few grounds) against the direct
    form, a Jacobian batch started from the previous batch's per-row linear prediction against
    a cold start, and a rank-only evaluation (a grid of starts) against the full one where it
    finds the events (and not ok where it does not)."""
    import dataclasses
    import functools

    from hasta_ctrl import process_model as pm

    evaluate = functools.partial(pm.evaluate, backend="numpy")  # the shortcuts are NumPy's
    est = GroundEstimator(EstimatorConfig(**LEG, physics="robot", map_backend="numpy"))
    caught = []  # each fit's prior mean at t_a and its map
    inner = est._stance_update

    def spy(x0, P0, ep, t_close, spec):
        caught.append((x0.copy(), spec))
        return inner(x0, P0, ep, t_close, spec)

    est._stance_update = spy
    log = bounce_log
    for t, touch, c in zip(log.t_s, log.touch, log.leg_compression_m, strict=True):
        est.update((float(t), bool(touch), float(c)))
    rng = np.random.default_rng(5)
    steps = np.array([1e-7, 1e-6, 1e-7, 1e-6, 1e-7, 1e-6, 1e-6])
    offsets = np.vstack([np.zeros(7), np.diag(steps)])
    checked = grid_dropped = 0
    for x, spec in caught:
        prog = spec.fn.__defaults__[0]
        sub = spec.coarse.__defaults__[0]
        # the map from the prior mean, then from a Gauss-Newton-sized step away
        cold = dataclasses.replace(prog, warm={})
        first = evaluate(cold, x + offsets)
        if not first[3].all():
            continue
        step = np.concatenate([1e-5 * rng.standard_normal(5), 2e-3 * rng.standard_normal(2)])
        if not any(isinstance(k, tuple) for k in cold.warm):  # no batch linearization kept
            continue
        warm_second = evaluate(cold, x + step + offsets)  # rows started from the prediction
        fresh = evaluate(dataclasses.replace(prog, warm={}), x + step + offsets)
        for a, b in zip(warm_second, fresh, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
        with monkeypatch.context() as mp:  # the direct exponentials
            mp.setattr(pm.StancePhase, "values_window", lambda self, *a: None)
            mp.setattr(pm.FlightPhase, "values_window", lambda self, *a: None)
            direct = evaluate(dataclasses.replace(prog, warm={}), x + step + offsets)
        for a, b in zip(fresh, direct, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
        # a grid over the ground, coarse samples: rank-only equals full where it finds events
        grid = np.repeat(x[None, :], 25, axis=0)
        g = np.linspace(-2.0, 2.0, 5)
        grid[:, 5] += 0.4 * np.repeat(g, 5)
        grid[:, 6] += 0.7 * np.tile(g, 5)
        full = evaluate(dataclasses.replace(sub, warm={}), grid)
        rank = evaluate(dataclasses.replace(sub, warm={}), grid, rank_only=True)
        found = rank[3]
        assert not (found & ~full[3]).any()
        for a, b in zip(rank[:3], full[:3], strict=True):
            np.testing.assert_allclose(a[found], b[found], rtol=1e-12, atol=1e-15)
        grid_dropped += int((full[3] & ~found).sum())
        checked += 1
    assert checked >= 12
    assert grid_dropped > 0  # far grid points whose events only a closest approach gives


def test_streaming_equals_batch_and_a_log_with_gaps(bounce_log):
    log = bounce_log
    cfg = EstimatorConfig(**LEG, physics="robot")
    batch = estimate(log, cfg).to_frame()
    est = GroundEstimator(cfg)
    rows = []
    for t, touch, c in zip(log.t_s, log.touch, log.leg_compression_m, strict=True):
        r = est.update((float(t), bool(touch), float(c)))
        if r is not None:
            rows.append(r.row())
    import pandas as pd

    pd.testing.assert_frame_equal(pd.DataFrame(rows), batch, check_dtype=False)
    # 3 % empty compression cells, 2 % absent rows (in flight only: a missing tick at the
    # retraction would hide its time), a log starting in the first stance
    rng = np.random.default_rng(7)
    t, touch, c = log.t_s[40:].copy(), log.touch[40:].astype(float), log.leg_compression_m[40:]
    c = c.copy()
    c[rng.random(len(c)) < 0.03] = np.nan
    keep = (rng.random(len(t)) > 0.02) | (touch > 0)
    from hasta_ctrl.sensorlog import validate_arrays

    gappy = validate_arrays(t[keep], touch[keep], c[keep])
    st = [s for s in estimate(gappy, cfg).stances if s.status == "ok"]
    assert len(st) >= 12
    assert abs(st[-1].k_g / 2401.7 - 1) < 0.01 and abs(st[-1].d_g / 71.4 - 1) < 0.02


def test_a_leg_moving_during_hops_is_followed_exactly():
    """The bellows move from 4279 to 5341 N/m with their lag while the robot hops on one
    ground: told the leg at every tick (set_leg with t_s) the estimator stays on the ground,
    with no change detected; told it once per hop (the old constant-leg API) it does not."""
    cfg = LoopConfig(seed=2, bellows_tau_s=0.4)
    loop = ClosedLoop(cfg, Terrain.switch((4420.0, 35.2)))
    loop.bellows.set_target(5341.0)
    res = loop.run(9)
    s = res.samples
    moving = np.flatnonzero(np.diff(s["k_l_actual"]) != 0)
    assert moving.size > 500  # the leg moves during several hops
    told = GroundEstimator(EstimatorConfig(k_l=4279.0, d_l=cfg.d_l, E_in=cfg.E_in, physics="robot"))
    per_hop = GroundEstimator(
        EstimatorConfig(k_l=4279.0, d_l=cfg.d_l, E_in=cfg.E_in, physics="robot")
    )
    k_prev = 4279.0
    for t, touch, c, k in zip(
        s["t_s"], s["touch"], s["leg_compression_m"], s["k_l_actual"], strict=True
    ):
        if k != k_prev:
            told.set_leg(k_l=float(k), t_s=float(t))
            k_prev = k
        told.update((float(t), bool(touch), float(c)))
        if per_hop.update((float(t), bool(touch), float(c))) is not None:
            per_hop.set_leg(k_l=float(k))  # after the stance, the leg of now
    good = [e for e in told.estimates if e.status == "ok"]
    assert len(good) == 9 and not any(e.change for e in good)
    assert all(e.residual_rms_m < 3.6e-4 for e in good)
    assert abs(good[-1].k_g / 4420.0 - 1) < 0.005 and abs(good[-1].d_g / 35.2 - 1) < 0.02
    for e in good[1:]:
        assert abs(e.k_g - 4420.0) < 4 * e.k_g_sd and abs(e.d_g - 35.2) < 4 * e.d_g_sd
    coarse = [e for e in per_hop.estimates if e.status == "ok"]
    assert any(e.change for e in coarse[1:]) or max(e.residual_rms_m for e in coarse) > 5e-4


def test_set_leg_validation():
    est = GroundEstimator(EstimatorConfig(**LEG, physics="robot"))
    with pytest.raises(ValueError, match="t_s"):
        est.set_leg(k_l=4000.0, t_s=math.nan)
    with pytest.raises(ValueError, match="k_l"):
        est.set_leg(k_l=-1.0, t_s=0.1)
    est.set_leg(k_l=4000.0, t_s=0.5)
    assert est.config.k_l == 4000.0 and est._legs[-1][0] == 0.5


def test_config_physics_and_guards():
    with pytest.raises(ValueError, match="physics"):
        EstimatorConfig(**LEG, physics="moon")
    with pytest.raises(ValueError, match="paper physics only"):
        EstimatorConfig(**LEG, physics="robot", robot_guards=True)
    assert EstimatorConfig(**LEG).physics == "paper"  # the library default, as before


@pytest.mark.parametrize("robot_guards", [False, True])
def test_general_map_equals_the_paper_fast_path(robot_guards):
    """The paper physics' episodes through the general chain (used when the leg changes within
    an episode) give the fast path's numbers near the truth (where the filter evaluates them),
    and both reproduce the simulator's exact samples at the truth."""
    from hasta_ctrl.params import HopParams
    from hasta_ctrl.synthlog import PaperPhysics

    leg = {"k_l": 4300.0, "d_l": 35.0, "E_in": 1.5}
    physics = PaperPhysics(robot_guards=robot_guards)
    hp = HopParams.from_values(**leg, k_g=4400.0, d_g=35.0)
    run = physics.run(hp, physics.release_state(hp), 0.0, 5)
    log = synthetic_log([GroundSpell(4400.0, 35.0, 5)], **leg, physics=physics, noise_m=0.0)
    # the NumPy map: its fast path for the paper physics on one leg
    est = GroundEstimator(EstimatorConfig(**leg, robot_guards=robot_guards, map_backend="numpy"))
    caught = _capture(est)
    for t, touch, c in zip(log.t_s, log.touch, log.leg_compression_m, strict=True):
        est.update((float(t), bool(touch), float(c)))
    assert len(caught) >= 4
    assert spec_is_fast_path(caught[0][2])
    rng = np.random.default_rng(0)
    for ep, t_close, spec in caught[1:]:
        times = [ep.t_b, ep.t_last_touch] if not robot_guards else list(spec.ts)
        prog = episode_program(
            physics="paper",
            robot_guards=robot_guards,
            delay_s=0.150,
            t_a=ep.t_a,
            t_b=ep.t_b,
            times=times,
            touch=[True] * len(times),
            ts=spec.ts,
            t_close=t_close,
            t_retract=math.nan,
            legs=[(-math.inf, est._m)],
        )
        assert not isinstance(prog, str)
        seg = next(sg for sg in run.segments if sg.t0_s <= ep.t_a < sg.t1_s)
        truth = np.concatenate([seg.states(np.array([ep.t_a]))[0], np.log([4400.0, 35.0])])
        idx = np.searchsorted(log.t_s, spec.ts - 1e-12)
        general = [lambda W, b=b, prog=prog: evaluate(prog, W, backend=b) for b in BACKENDS]
        for f in (spec.fn, *general):
            c = f(truth[None, :])[0][0]
            np.testing.assert_allclose(c, log.compression_true_m[idx], rtol=0, atol=1e-13)
        W = truth + rng.normal(0, [1e-6, 1e-5, 1e-6, 1e-5, 1e-5, 1e-5], size=(5, 6))
        fast = spec.fn(W)
        for g in general:
            out = g(W)
            assert fast[3].all() and out[3].all()
            for a, b in zip(fast[:3] + fast[4:], out[:3] + out[4:], strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def _with_reports(log, cfg, lag_s):
    """The estimator over ``log`` told the tendon's switches: the robot's schedule (the touch
    onset sample, the first sample ``liftoff_delay_s`` later) plus ``lag_s``."""
    est = GroundEstimator(cfg)
    rows, open_, onset, retracted, prev = [], False, math.nan, False, None
    samples = zip(log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True)
    for t, touch, c in samples:
        if open_ and not retracted and t >= onset + cfg.liftoff_delay_s - 1e-9:
            est.tendon("retract", t + lag_s)
            retracted = True
        r = est.update((t, bool(touch), c))
        if r is not None:
            rows.append(r.row())
            open_ = False
        elif not open_ and touch and prev is False:
            open_, onset, retracted = True, t, False
            est.tendon("release", t + lag_s)
        prev = bool(touch)
    return rows


def test_tendon_reports_replace_the_schedule(bounce_log):
    """Reported tendon switches at the schedule's own times give the schedule's estimates, number
    for number; reported 1 ms later they are what the estimator uses."""
    import pandas as pd

    cfg = EstimatorConfig(**LEG, physics="robot")
    reported = EstimatorConfig(**LEG, physics="robot", tendon_reports=True)
    want = pd.DataFrame([s.row() for s in estimate(bounce_log, cfg).stances])
    same = pd.DataFrame(_with_reports(bounce_log, reported, 0.0))
    pd.testing.assert_frame_equal(same, want, check_dtype=False)
    late = pd.DataFrame(_with_reports(bounce_log, reported, 1e-3))
    assert len(late) == len(want)
    ok = (want.status == "ok") & (late.status == "ok")
    assert ok.sum() >= 10
    assert (late.k_g[ok] != want.k_g[ok]).all()
    with pytest.raises(ValueError, match="tendon_reports"):
        GroundEstimator(cfg).tendon("release", 1.0)
    with pytest.raises(ValueError, match="robot physics only"):
        EstimatorConfig(**LEG, tendon_reports=True)
    est = GroundEstimator(reported)
    for bad in (("hold", 1.0), ("release", math.nan)):
        with pytest.raises(ValueError):
            est.tendon(*bad)
