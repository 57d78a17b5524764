"""One-trial damped-oscillation fit (identification.oscillation)."""

import math

import numpy as np
import pandas as pd
import pytest

from identification.oscillation import (
    OscillationFitError,
    fit_oscillation,
    fit_tracker_trial,
    simulate_release,
)


def test_noise_free_recovers_exactly():
    t, y, t_rel = simulate_release(4400.0, 35.0, 2.5, y_unloaded=0.31)
    fit = fit_oscillation(t, y, 2.5, trial="clean")
    assert fit.k_g == pytest.approx(4400.0, rel=1e-6)
    assert fit.d_g == pytest.approx(35.0, rel=1e-6)
    assert fit.alpha == pytest.approx(4400.0 / 2.5, rel=1e-6)
    assert fit.beta == pytest.approx(35.0 / 5.0, rel=1e-6)
    assert fit.offset == pytest.approx(0.31 - 9.81 * 2.5 / 4400.0, abs=1e-9)
    assert fit.r2 == pytest.approx(1.0, abs=1e-9)
    assert abs(fit.t_release - t_rel) < 1e-6
    assert t_rel < fit.t_start < t_rel + 0.05
    assert fit.A > 0 and -math.pi < fit.phi <= math.pi
    np.testing.assert_allclose(fit.predict(t[t >= fit.t_start]), y[t >= fit.t_start], atol=1e-8)


def test_noise_free_with_known_unloaded_position_and_drops():
    rng = np.random.default_rng(0)
    t, y, _ = simulate_release(2600.0, 60.0, 1.5, y_unloaded=-0.2, drop_rate=0.05, rng=rng)
    assert np.isnan(y).sum() > 10
    fit = fit_oscillation(t, y, 1.5, y0=-0.2, trial="y0")
    assert not fit.offset_fitted
    assert fit.k_g == pytest.approx(2600.0, rel=1e-6)
    assert fit.d_g == pytest.approx(60.0, rel=1e-6)
    assert fit.stderr["offset"] >= 0


def test_dropped_frames_are_omitted_not_interpolated():
    rng = np.random.default_rng(3)
    t, y, _ = simulate_release(3500.0, 30.0, 2.5, noise=3e-4, drop_rate=0.03, rng=rng)
    ok = np.isfinite(y)
    a = fit_oscillation(t, y, 2.5)
    b = fit_oscillation(t[ok], y[ok], 2.5)
    assert a.k_g == b.k_g and a.d_g == b.d_g and a.n_samples == b.n_samples
    assert a.n_samples < np.sum((t >= a.t_start) & (t <= a.t_end))


def test_noisy_fits_are_accurate_and_intervals_honest():
    rng = np.random.default_rng(42)
    z_k, z_d, rel_k, rel_d = [], [], [], []
    for _ in range(40):
        k, d, m = rng.uniform(2400, 5400), rng.uniform(15, 75), rng.choice([1.5, 2.5, 4.0])
        t, y, _ = simulate_release(
            k,
            d,
            m,
            depth=0.02,
            noise=3e-4,
            drop_rate=0.02,
            tremor=2e-4,
            y_unloaded=rng.uniform(-0.5, 0.5),
            rng=rng,
        )
        fit = fit_oscillation(t, y, m)
        assert fit.r2 > 0.99
        lo, hi = fit.ci95["k_g"]
        assert lo < fit.k_g < hi
        z_k.append((fit.k_g - k) / fit.stderr["k_g"])
        z_d.append((fit.d_g - d) / fit.stderr["d_g"])
        rel_k.append(abs(fit.k_g / k - 1))
        rel_d.append(abs(fit.d_g / d - 1))
    assert np.median(rel_k) < 0.01 and np.median(rel_d) < 0.03
    # standard errors from the Jacobian are the right size (z scores with unit spread)
    assert 0.6 < np.std(z_k) < 1.6 and 0.6 < np.std(z_d) < 1.6


def test_known_y0_narrows_k_g():
    rng = np.random.default_rng(7)
    t, y, _ = simulate_release(3000.0, 40.0, 4.0, noise=3e-4, y_unloaded=0.1, rng=rng)
    free = fit_oscillation(t, y, 4.0)
    tied = fit_oscillation(t, y, 4.0, y0=0.1)
    assert tied.stderr["k_g"] < free.stderr["k_g"]
    assert tied.k_g == pytest.approx(3000.0, rel=0.01)


def test_length_scale_for_tracks_in_millimetres():
    rng = np.random.default_rng(5)
    t, y, _ = simulate_release(5000.0, 20.0, 2.5, noise=3e-4, y_unloaded=0.2, rng=rng)
    in_m = fit_oscillation(t, y, 2.5)
    in_mm = fit_oscillation(t, y * 1000.0, 2.5, length_scale=1e-3)
    assert in_mm.k_g == pytest.approx(in_m.k_g, rel=1e-6)
    assert in_mm.A == pytest.approx(in_m.A, rel=1e-6)


def _overdamped(k=3000.0, d=250.0, m=1.5):
    alpha, beta = k / m, d / (2 * m)
    s1, s2 = -beta + math.sqrt(beta**2 - alpha), -beta - math.sqrt(beta**2 - alpha)
    t = np.arange(0, 2.0, 1 / 240)
    tau = np.clip(t - 0.5, 0, None)
    x0 = -0.02
    c1 = x0 * s2 / (s2 - s1)
    x = c1 * np.exp(s1 * tau) + (x0 - c1) * np.exp(s2 * tau)
    return t, x + np.random.default_rng(1).normal(0, 3e-4, t.size)


def test_overdamped_is_an_error_naming_the_trial():
    t, y = _overdamped()
    with pytest.raises(OscillationFitError, match=r"trial T7: overdamped or no oscillation"):
        fit_oscillation(t, y, 1.5, trial="T7")


def test_no_oscillation():
    t = np.arange(0, 2, 1 / 240)
    y = 0.3 + np.random.default_rng(2).normal(0, 3e-4, t.size)
    with pytest.raises(OscillationFitError, match=r"trial still\.txt: no oscillation"):
        fit_oscillation(t, y, 2.5, trial="still.txt")


def test_too_few_samples():
    t, y, _ = simulate_release(4400.0, 35.0, 2.5)
    with pytest.raises(OscillationFitError, match="trial short: too few samples"):
        fit_oscillation(t[:10], y[:10], 2.5, trial="short")
    keep = t < 0.4 + 0.2 + 0.4 + 0.05  # tracking lost 50 ms after the release
    with pytest.raises(OscillationFitError, match="trial lost: too few samples"):
        fit_oscillation(t[keep], y[keep], 2.5, trial="lost")


def _frame(t, y):
    cols = pd.MultiIndex.from_tuples(
        [("plate", "x"), ("plate", "y"), ("mass A", "x"), ("mass A", "y")],
        names=["track", "variable"],
    )
    data = np.column_stack([np.zeros_like(y), y - 0.05, np.zeros_like(y), y])
    return pd.DataFrame(data, index=pd.Index(t, name="t"), columns=cols)


def test_fit_tracker_trial_picks_track_and_column():
    t, y, _ = simulate_release(4000.0, 45.0, 2.5, y_unloaded=0.2)
    frame = _frame(t, y)
    first = fit_tracker_trial(frame, 2.5, trial="f")
    assert first.offset == pytest.approx(0.2 - 0.05 - 9.81 * 2.5 / 4000, abs=1e-8)
    named = fit_tracker_trial(frame, 2.5, track="mass A", column="y", trial="f")
    assert named.k_g == pytest.approx(4000.0, rel=1e-6)


def test_fit_tracker_trial_missing_track_or_column():
    t, y, _ = simulate_release(4000.0, 45.0, 2.5)
    frame = _frame(t, y)
    with pytest.raises(OscillationFitError, match=r"trial a\.txt: track 'weight' not found"):
        fit_tracker_trial(frame, 2.5, track="weight", trial="a.txt")
    with pytest.raises(OscillationFitError, match=r"trial a\.txt: column 'z' not found"):
        fit_tracker_trial(frame, 2.5, column="z", trial="a.txt")


def test_bad_weight():
    t, y, _ = simulate_release(4000.0, 45.0, 2.5)
    with pytest.raises(OscillationFitError, match="m_w must be positive"):
        fit_oscillation(t, y, 0.0, trial="w")
