"""The hop as a return map: it is the simulator's hop, and its Jacobians (state and parameters,
saltation terms included) match central differences and the independent solve_ivp reference."""

import numpy as np
import pytest
from conftest import MODEL_MD_CASE, random_params

from hasta_ctrl.model import PARAM_NAMES
from hasta_ctrl.params import RUN_FIELDS, HopParams, ParamBatch
from hasta_ctrl.sim.modal import Phase
from hasta_ctrl.sim.reference import _Phases
from hasta_ctrl.sim.return_map import Hop, HopMap, _distinct, _start_error
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.sim.simulate import _start_error as simulator_start_error

PERIOD_TWO = dict(k_l=7058.975333, d_l=18.047263, E_in=1.441407, k_g=3968.719021, d_g=53.065798)
#: Central differences: step per section coordinate (x_t [m], v_b, v_t [m/s]).
_H_U = np.array([1e-6, 1e-5, 1e-5])


def _runs():
    runs = [HopParams.from_values(**MODEL_MD_CASE), HopParams.from_values(**PERIOD_TWO)]
    runs += random_params(3, 10)
    return ParamBatch.from_params(runs)


@pytest.fixture(scope="module")
def section():
    """A batch and the lift-off states after three hops of its runs that hop."""
    batch = _runs()
    m = HopMap(batch)
    idx = np.arange(len(batch))
    z = m.release()
    for _ in range(4):
        h = m.hop(idx, z)
        idx, z = idx[h.ok], h.z_lo[h.ok]
    assert idx.size >= 8
    return batch, m, idx, m.reduce(z)


def _central(f, x, h):
    """Central differences of ``f`` (returns ``(n, k)``) along each column of ``x`` ``(n, d)``,
    Richardson-extrapolated (steps h and h/2): truncation error O(h^4)."""
    cols = []
    for j in range(x.shape[1]):
        est = []
        for step in (h[..., j], h[..., j] / 2):
            e = np.zeros_like(x)
            e[:, j] = step
            est.append((f(x + e) - f(x - e)) / (2 * np.atleast_1d(step))[:, None])
        cols.append((4 * est[1] - est[0]) / 3)
    return np.stack(cols, axis=2)


def _relative(a, b):
    """Largest entry of ``|a - b|`` per run relative to the largest of ``|a|`` (run by run)."""
    axes = tuple(range(1, a.ndim))
    return (np.abs(a - b).max(axis=axes) / np.abs(a).max(axis=axes)).max()


def test_the_map_is_the_simulators_hop():
    batch = _runs()
    r = simulate(batch, SimOptions(fixed_hops=12))
    m = HopMap(batch)
    idx = np.arange(len(batch))
    z, t = m.release(), np.zeros(len(batch))
    for k in range(13):
        h = m.hop(idx, z)
        alive = r.hop["t_liftoff_s"][:, k] > 0
        np.testing.assert_array_equal((t + h.T_f)[alive], r.hop["t_touchdown_s"][alive, k])
        t = t + h.T_f + h.T_s
        np.testing.assert_array_equal(t[alive], r.hop["t_liftoff_s"][alive, k])
        np.testing.assert_array_equal(m.apex(h).apex_m[alive], r.hop["apex_m"][alive, k])
        assert set(h.status[~alive]) <= {"no_liftoff", "no_touchdown"}
        z = h.z_lo
    # Lift-off states lie on the section x_b = x_t + l.
    alive = np.isfinite(r.hop["t_liftoff_s"][:, 12])
    assert alive.sum() >= 8
    np.testing.assert_allclose(z[alive, 0] - z[alive, 2], batch["l"][alive], rtol=0, atol=1e-15)


def test_state_jacobian_matches_central_differences(section):
    _, m, idx, u = section
    h = m.hop(idx, m.embed(idx, u), jacobian=True)
    J = m.reduce_jacobian(h.jac)

    def P(v):
        return m.reduce(m.hop(idx, m.embed(idx, v)).z_lo)

    fd = _central(P, u, np.broadcast_to(_H_U, u.shape))
    assert _relative(J, fd) <= 1e-6
    # The event times' gradients as well.
    for key in ("T_f", "T_s"):
        grad = getattr(h, "d" + key)
        grad_u = np.column_stack([grad[:, 0] + grad[:, 2], grad[:, 1], grad[:, 3]])

        def T(v, key=key):
            return getattr(m.hop(idx, m.embed(idx, v)), key)[:, None]

        fd_t = _central(T, u, np.broadcast_to(_H_U, u.shape))[:, 0, :]
        assert _relative(grad_u, fd_t) <= 1e-6


def test_saltation_maps_the_flight_field_onto_the_stance_field(section):
    _, m, idx, u = section
    h = m.hop(idx, m.embed(idx, u))
    S = m.saltation_touchdown(idx, h.z_td)
    f_f = m.vector_field("flight", idx, h.z_td)
    f_s = m.vector_field("stance", idx, h.z_td)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", S, f_f), f_s, rtol=1e-12, atol=1e-12)
    # The jumps written out in docs/return_map.md (typed by hand here).
    b = {k: section[0][k][idx] for k in ("k_l", "E_in", "m_b", "m_t", "k_g", "d_g")}
    p = np.sqrt(2 * b["E_in"] / b["k_l"])
    jump = np.zeros_like(f_f)
    jump[:, 1] = b["k_l"] * p / b["m_b"]
    jump[:, 3] = (-b["k_l"] * p - b["d_g"] * h.z_td[:, 3]) / b["m_t"]
    np.testing.assert_allclose(f_s - f_f, jump, rtol=1e-12, atol=1e-12)
    f_f_lo = m.vector_field("flight", idx, h.z_lo)
    f_s_lo = m.vector_field("stance", idx, h.z_lo)
    jump[:, 1] = -b["k_l"] * p / b["m_b"]
    jump[:, 3] = (b["k_l"] * p + b["k_g"] * h.z_lo[:, 2] + b["d_g"] * h.z_lo[:, 3]) / b["m_t"]
    np.testing.assert_allclose(f_f_lo - f_s_lo, jump, rtol=1e-12, atol=1e-12)
    # dP/dz0 has the flow direction in its kernel after the lift-off projection.
    Pi = m.liftoff_projection(idx, h.z_lo)
    np.testing.assert_allclose(
        np.einsum("nij,nj->ni", Pi, m.vector_field("stance", idx, h.z_lo)), 0.0, atol=1e-12
    )


def _with(batch, idx, name, values):
    v = {k: batch[k][idx].copy() for k in RUN_FIELDS}
    v[name] = values
    return ParamBatch.from_arrays(**v)


def test_parameter_jacobian_matches_central_differences(section):
    batch, m, idx, u = section
    h = m.hop(idx, m.embed(idx, u), jacobian=True)
    ap = m.apex(h, theta=True)
    # dP_u/dtheta at fixed u: the map's own parameter Jacobian plus the section's x_b = x_t + l.
    p_theta = (m.param_jacobian(h) + h.jac @ m.embed_theta(idx))[:, [2, 1, 3], :]
    a_theta = ap.d_theta + np.einsum("ni,nip->np", ap.d_z0, m.embed_theta(idx))
    local = np.arange(idx.size)
    for j, name in enumerate(PARAM_NAMES):
        base = batch[name][idx]
        est = []
        for step in (1e-5 * base, 0.5e-5 * base):
            vals = []
            for sign in (1, -1):
                mm = HopMap(_with(batch, idx, name, base + sign * step))
                hh = mm.hop(local, mm.embed(local, u))
                vals.append((mm.reduce(hh.z_lo), mm.apex(hh).apex_m))
            est.append(
                [
                    (vals[0][0] - vals[1][0]) / (2 * step[:, None]),
                    (vals[0][1] - vals[1][1]) / (2 * step),
                ]
            )
        fd_p = (4 * est[1][0] - est[0][0]) / 3
        fd_a = (4 * est[1][1] - est[0][1]) / 3
        if name == "l":
            # The motion is translation invariant: with u = (x_t, v_b, v_t) fixed, a longer leg
            # only lifts the body; neither the next u nor apex = max x_b - l changes.
            for exact, approx in ((p_theta[:, :, j], fd_p), (a_theta[:, j], fd_a)):
                np.testing.assert_allclose(exact, 0.0, atol=1e-12)
                np.testing.assert_allclose(approx, 0.0, atol=1e-7)
            continue
        scale = np.abs(p_theta[:, :, j]).max(axis=1)
        err = (np.abs(p_theta[:, :, j] - fd_p).max(axis=1) / scale).max()
        assert err <= 1e-6, (name, err)
        if name in ("k_g", "d_g"):  # the apex of a flight does not see the ground
            assert (a_theta[:, j] == 0).all() and np.abs(fd_a).max() <= 1e-12
            continue
        err = (np.abs(a_theta[:, j] - fd_a) / np.abs(a_theta[:, j])).max()
        assert err <= 1e-6, (name, err)


def test_apex_gradient_matches_central_differences(section):
    _, m, idx, u = section
    ap = m.apex(m.hop(idx, m.embed(idx, u)), gradient=True)
    grad = np.column_stack([ap.d_z0[:, 0] + ap.d_z0[:, 2], ap.d_z0[:, 1], ap.d_z0[:, 3]])

    def A(v):
        return m.apex(m.hop(idx, m.embed(idx, v))).apex_m[:, None]

    fd = _central(A, u, np.broadcast_to(_H_U, u.shape))[:, 0, :]
    assert _relative(grad, fd) <= 1e-6


def _reference_hop(hp: HopParams, z0: np.ndarray) -> np.ndarray:
    """One hop of the independent solve_ivp reference (hand-typed equations) from ``z0``."""
    ph = _Phases(hp, "DOP853", 1e-13, 1e-13, 1e-3, 1.0, False, 0.15, toe_clearance=False)
    _, t, z_td, _, _, _ = ph.flight(0.0, np.asarray(z0, dtype=float))
    _, _, z_lo, lifted = ph.stance(t, z_td)
    assert lifted
    return z_lo


def test_map_and_jacobian_agree_with_the_reference(section):
    batch, m, idx, u = section
    for i in (0, 3):  # the model.md case and a random run
        run = batch.run(int(idx[i]))
        one = np.array([idx[i]])
        z0 = m.embed(one, u[i : i + 1])
        h = m.hop(one, z0, jacobian=True)
        z_ref = _reference_hop(run, z0[0])
        np.testing.assert_allclose(h.z_lo[0], z_ref, rtol=0, atol=1e-10)
        J = m.reduce_jacobian(h.jac)[0]

        def P_ref(v, run=run, one=one):
            return np.array([m.reduce(_reference_hop(run, m.embed(one, w[None])[0])) for w in v])

        fd = _central(P_ref, u[i : i + 1], 10 * _H_U[None])[0]
        # The reference's own error (rtol 1e-13) limits its differences to about 1e-7.
        assert np.abs(J - fd).max() / np.abs(J).max() <= 1e-5


def test_robot_guards_are_refused():
    with pytest.raises(ValueError, match="paper's guards"):
        HopMap(_runs(), SimOptions(robot_guards=True))


def test_start_check_is_the_simulators_on_corrupted_phases(section):
    """The start check without exponentials flags exactly the runs the simulator's check (the
    exponential form at s = 0) flags, also where a coefficient or mode is not finite."""
    _, m, idx, u = section
    h = m.hop(idx, m.embed(idx, u))
    rng = np.random.default_rng(3)
    for phase, z0 in ((h.flight, h.z0), (h.stance, h.z_td)):
        assert not simulator_start_error(phase, z0).any()
        for bad in (np.nan, np.inf, -np.inf, 1e300, -0.0):
            for where in ("P", "C_re", "C_im", "lam", "z0"):
                P, C, lam, z = phase.P.copy(), phase.C.copy(), phase.lam.copy(), z0.copy()
                runs = rng.choice(len(z), 3, replace=False)
                i, j = rng.integers(4), rng.integers(C.shape[2])
                if where == "P":
                    P[runs, i, rng.integers(3)] = bad
                elif where == "C_re":
                    C[runs, i, j] = bad + 1j * C[runs, i, j].imag
                elif where == "C_im":
                    C[runs, i, j] = C[runs, i, j].real + 1j * bad
                elif where == "lam":
                    lam[runs, j] = bad
                else:
                    z[runs, i] = bad
                with np.errstate(all="ignore"):
                    got = _start_error(Phase(P=P, C=C, lam=lam), z)
                    want = simulator_start_error(Phase(P=P, C=C, lam=lam), z)
                np.testing.assert_array_equal(got, want, err_msg=f"{where} = {bad}")


def test_distinct_rows_are_grouped_byte_for_byte():
    rng = np.random.default_rng(4)
    base = rng.standard_normal((7, 3, 2))
    base[1, 0, 0], base[2, 0, 0] = 0.0, -0.0  # different bytes: different rows
    base[3, 1, 1] = np.nan
    pick = rng.integers(0, 7, 200)
    rows, extra = base[pick], np.arange(7.0)[pick]
    inverse, first = _distinct(rows, extra)
    assert len(first) == len(np.unique(pick))
    np.testing.assert_array_equal(pick[first][inverse], pick)  # same class, same row
    assert all(first[c] == np.flatnonzero(inverse == c)[0] for c in range(len(first)))


def test_concatenated_hops_are_the_hops_evaluated_together(section):
    _, m, idx, u = section
    z0 = m.embed(idx, u)
    whole = m.hop(idx, z0, jacobian=True)
    parts = Hop.concat(
        [m.hop(idx[:3], z0[:3], jacobian=True), m.hop(idx[3:], z0[3:], jacobian=True)]
    )
    for name in ("idx", "z_lo", "T_f", "T_s", "jac", "dT_f", "dT_s"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    np.testing.assert_array_equal(
        m.apex(parts, gradient=True).d_z0, m.apex(whole, gradient=True).d_z0
    )


def test_fused_hop_and_compiled_jacobian_are_the_numpy_map_to_rounding():
    """The compiled hop (``fused=True``) and Jacobian (``_march.c``) against the NumPy map, the
    reference: the same outcomes and reasons, states and times to rounding, on a sample of the
    paper grid (runs that hop, fail to lift off or never touch down again) over four hops."""
    from hasta_ctrl.sim._compiled import kernels
    from hasta_ctrl.study.sweep import default_grid, grid_batch

    if kernels() is None or kernels().hop is None:
        pytest.skip("the compiled kernels are not built")
    batch = grid_batch(default_grid())
    batch = ParamBatch(values={k: v[::5] for k, v in batch.values.items()})
    m = HopMap(batch)
    idx = np.arange(len(batch))
    z = m.release()
    codes = set()
    for _ in range(4):
        with np.errstate(divide="ignore", invalid="ignore"):  # failed runs' rates are 0
            ref = m._with_jacobian(m.hop(idx, z), compiled=False)
        fused = m.hop(idx, z, jacobian=True, fused=True)
        jac_only = m._with_jacobian(m.hop(idx, z))
        np.testing.assert_array_equal(fused.code, ref.code)
        np.testing.assert_array_equal(fused.reason, ref.reason)
        codes |= set(ref.status)
        ok = ref.ok
        for name in ("z_td", "z_lo", "T_f", "T_s"):
            np.testing.assert_allclose(getattr(fused, name), getattr(ref, name), rtol=0, atol=1e-14)
        for phase in ("flight", "stance"):
            for part in ("P", "C", "lam"):
                a, b = getattr(getattr(fused, phase), part), getattr(getattr(ref, phase), part)
                np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=1e-13)
        for got in (fused, jac_only):
            assert _relative(ref.jac[ok], got.jac[ok]) < 1e-12
            for name in ("dT_f", "dT_s"):
                assert _relative(getattr(ref, name)[ok], getattr(got, name)[ok]) < 1e-12
        z = np.where(ok[:, None], ref.z_lo, z)
    assert {"", "no_liftoff"} <= codes


def test_map_terms_are_the_models_bit_for_bit():
    from hasta_ctrl.model import batch_terms
    from hasta_ctrl.sim.return_map import MAP_TERMS, _batch_terms

    theta = _runs().theta
    ours, model = _batch_terms(theta), batch_terms(theta)
    for name in MAP_TERMS:
        assert ours[name].shape == model[name].shape
        np.testing.assert_array_equal(ours[name], model[name])


def test_compiled_guard_crossing_is_the_numpy_one_bit_for_bit():
    """``HopMap._crossing`` by one compiled call and by NumPy's functional, first_crossing and
    start check: the same numbers (touchdown and lift-off, over four hops of a grid sample)."""
    from hasta_ctrl.sim._compiled import kernels
    from hasta_ctrl.study.sweep import default_grid, grid_batch

    if kernels() is None or kernels().phase_crossing is None:
        pytest.skip("the compiled kernels are not built")
    batch = grid_batch(default_grid())
    batch = ParamBatch(values={k: v[::7] for k, v in batch.values.items()})
    m = HopMap(batch)
    idx = np.arange(len(batch))
    z = m.release()
    for _ in range(4):
        h = m.hop(idx, z)
        for phase, start, guard, limit, sign in (
            (h.flight, h.z0, "touchdown", 10.0, -1),
            (h.stance, h.z_td, "liftoff", 1.0, +1),
        ):
            fast = m._crossing(phase, start, idx, guard, limit, sign)
            slow = m._crossing(phase, start, idx, guard, limit, sign, compiled=False)
            for a, b in zip(fast, slow, strict=True):
                np.testing.assert_array_equal(a, b)
        idx, z = idx[h.ok], h.z_lo[h.ok]
