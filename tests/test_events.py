"""The certified crossing search: never misses a crossing, locates it to ~1e-14 s."""

from decimal import Decimal, getcontext

import numpy as np
import pytest
from scipy.optimize import brentq

from hasta_ctrl.sim.events import compiled_available, first_crossing, maximum_on_interval
from hasta_ctrl.sim.modal import Functional


def poly(c0, c1, c2):
    c = np.array([[c0, c1, c2]], dtype=float)
    return Functional(c=c, a=np.zeros((1, 1), complex), lam=np.zeros((1, 1), complex))


def test_finds_a_dip_two_microseconds_wide():
    # g = (s - 0.1)^2 - 1e-12: below zero only on 0.1 +- 1e-6 s, invisible to any camera rate.
    fn = poly(0.01 - 1e-12, -0.2, 1.0)
    samples = np.arange(3e-5, 0.3, 1 / 10000.0)  # even a 10 kHz sampler sees no sign change
    assert ((samples - 0.1) ** 2 - 1e-12 > 0).all()
    # exact roots of the stored (rounded) coefficients, in 50-digit decimal arithmetic
    getcontext().prec = 50
    c0, c1 = Decimal(fn.c[0, 0]), Decimal(fn.c[0, 1])
    disc = (c1 * c1 - 4 * c0).sqrt()
    lo, hi = float((-c1 - disc) / 2), float((-c1 + disc) / 2)
    assert hi - lo == pytest.approx(2e-6, rel=1e-3)
    down, found, stuck = first_crossing(fn, np.zeros(1), np.ones(1), -1)
    assert found[0] and not stuck[0]
    assert abs(down[0] - lo) < 1e-12
    up, found, _ = first_crossing(fn, np.zeros(1), np.ones(1), +1)
    assert found[0] and abs(up[0] - hi) < 1e-12


def test_no_crossing_when_the_dip_stays_above_zero():
    fn = poly(0.01 + 1e-12, -0.2, 1.0)
    root, found, stuck = first_crossing(fn, np.zeros(1), np.ones(1), -1)
    assert not found[0] and not stuck[0] and np.isnan(root[0])


def _random_functionals(rng, n):
    lam = np.column_stack(
        [-rng.uniform(0, 80, n) + 1j * rng.uniform(50, 400, n), -rng.uniform(0, 20, n) + 0j]
    )
    a = rng.normal(0, 0.01, (n, 2)) + 1j * rng.normal(0, 0.01, (n, 2))
    a[:, 1] = a[:, 1].real
    c = np.column_stack([rng.uniform(-0.005, 0.02, n), rng.uniform(-1, 1, n), -4.905 * np.ones(n)])
    return Functional(c=c, a=a, lam=lam)


@pytest.mark.parametrize("direction", [-1, +1])
def test_matches_dense_brute_force(direction):
    rng = np.random.default_rng(42)
    n = 300
    fn = _random_functionals(rng, n)
    horizon = 0.3
    root, found, stuck = first_crossing(fn, np.zeros(n), np.full(n, horizon), direction)
    assert not stuck.any()
    grid = np.linspace(0, horizon, 300001)  # 1 us spacing
    for i in range(n):
        one = Functional(c=fn.c[i : i + 1], a=fn.a[i : i + 1], lam=fn.lam[i : i + 1])

        def g(s, one=one):
            return one.value(np.atleast_1d(np.asarray(s, float)))

        vals = g(grid)
        sign_change = np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0)
        wanted = [j for j in sign_change if np.sign(vals[j + 1] - vals[j]) == direction]
        if not wanted:
            assert not found[i], i
            continue
        j = wanted[0]
        exact = brentq(lambda s: g(s)[0], grid[j], grid[j + 1], xtol=1e-16, rtol=1e-15)
        assert found[i], i
        assert abs(root[i] - exact) < 1e-12, (i, root[i], exact)


def test_maximum_includes_every_local_maximum():
    # x(s) = -(s - 0.2)^2 + 0.001 sin(100 s) e^{-s}: many local maxima; check against sampling.
    lam = np.array([[-1.0 + 100j]])
    x = Functional(c=np.array([[-0.04, 0.4, -1.0]]), a=np.array([[-0.001j]]), lam=lam)
    v = Functional(c=np.array([[0.4, -2.0, 0.0]]), a=x.a * lam, lam=lam)
    best, stuck = maximum_on_interval(x, v, np.array([0.5]))
    s = np.linspace(0, 0.5, 2_000_001)
    dense = -0.04 + 0.4 * s - s**2 + (x.a[0, 0] * np.exp(lam[0, 0] * s)).real
    assert not stuck[0]
    assert best[0] >= dense.max() - 1e-15
    assert best[0] - dense.max() < 1e-12


@pytest.mark.skipif(not compiled_available(), reason="C compiler absent at install")
@pytest.mark.parametrize("direction", [-1, +1])
def test_compiled_and_numpy_searches_agree(direction):
    rng = np.random.default_rng(5)
    n = 2000
    fn = _random_functionals(rng, n)
    fast = first_crossing(fn, np.zeros(n), np.full(n, 0.3), direction, backend="compiled")
    slow = first_crossing(fn, np.zeros(n), np.full(n, 0.3), direction, backend="numpy")
    np.testing.assert_array_equal(fast[1], slow[1])
    np.testing.assert_array_equal(fast[2], slow[2])
    found = fast[1]
    assert found.sum() > n // 4
    np.testing.assert_allclose(fast[0][found], slow[0][found], rtol=0, atol=1e-12)


@pytest.mark.skipif(not compiled_available(), reason="C compiler absent at install")
def test_compiled_and_numpy_square_integrals_agree():
    rng = np.random.default_rng(6)
    fn = _random_functionals(rng, 500)
    T = rng.uniform(0.0, 0.3, 500)
    fast = fn.integral_of_square(T, backend="compiled")
    slow = fn.integral_of_square(T, backend="numpy")
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=1e-18)
    # and both equal a quadrature of the modal part
    from scipy.integrate import quad

    for i in range(5):
        a, lam = fn.a[i], fn.lam[i]
        val, _ = quad(
            lambda s, a=a, lam=lam: (a * np.exp(lam * s)).real.sum() ** 2,
            0,
            T[i],
            epsabs=1e-16,
            epsrel=1e-12,
            limit=200,
        )
        assert fast[i] == pytest.approx(val, rel=1e-9, abs=1e-16)


def test_compiled_backend_can_be_required_or_refused():
    fn = poly(1.0, -1.0, 0.0)
    with pytest.raises(ValueError, match="unknown backend"):
        first_crossing(fn, np.zeros(1), np.ones(1), -1, backend="gpu")
    root, found, _ = first_crossing(fn, np.zeros(1), np.full(1, 2.0), -1, backend="numpy")
    assert found[0] and root[0] == pytest.approx(1.0, abs=1e-14)


@pytest.mark.skipif(not compiled_available(), reason="C compiler absent at install")
def test_compiled_and_numpy_maxima_agree():
    rng = np.random.default_rng(8)
    n = 1000
    x = _random_functionals(rng, n)
    v = Functional(
        c=np.column_stack([x.c[:, 1], 2 * x.c[:, 2], np.zeros(n)]), a=x.a * x.lam, lam=x.lam
    )
    T = rng.uniform(0.01, 0.3, n)
    fast, fast_stuck = maximum_on_interval(x, v, T, backend="compiled")
    slow, slow_stuck = maximum_on_interval(x, v, T, backend="numpy")
    assert not fast_stuck.any() and not slow_stuck.any()
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-13)
    s = np.linspace(0, 1, 20001)[None, :] * T[:, None]
    dense = x.c[:, :1] + s * (x.c[:, 1:2] + s * x.c[:, 2:3])
    dense = dense + (x.a[:, None, :] * np.exp(x.lam[:, None, :] * s[:, :, None])).real.sum(2)
    assert (fast >= dense.max(axis=1) - 1e-12).all()
    assert (fast - dense.max(axis=1) < 1e-6).all()
