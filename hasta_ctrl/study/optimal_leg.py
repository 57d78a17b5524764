"""The continuous optimal leg: the stiffness ``k_l*`` that maximises the steady apex on a ground.

For a ground profile ``(k_g, d_g)``, leg damping ``d_l`` and energy ``E_in``, ``A(k_l)`` is the
steady apex of ``docs/model.md`` (defined where the run's status is ``ok``), found as the fixed
point of the return map (:mod:`hasta_ctrl.study.fixed_point`), and ``A'(k_l)`` its exact
derivative by the implicit function theorem (:mod:`hasta_ctrl.study.sensitivity`).
:func:`optimal_leg_map` maximises ``A`` over ``k_l_range`` (the hardware's 3351-5341 N/m by
default) for many profiles at once:

1. a coarse scan (``n_coarse`` stiffnesses plus the hardware settings in the range) gives the
   best scanned ``k_l`` and the slope there;
2. the slope points into the range (or is zero): the maximum lies between that point and its
   neighbour, found by a safeguarded secant on ``A' = 0`` (regula falsi with bisection; a trial
   whose run does not hop shrinks the interval towards the hopping side), to ``k_tol`` N/m;
   otherwise the best scanned point is a bound of the range. Where a scanned interval holds the
   edge of the region where the robot keeps hopping, the edge is found by bisection (to
   ``edge_tol`` N/m): the apex may still be rising there.

``kind`` says where the optimum is: ``interior`` (``A' = 0``), ``bound`` (an end of the
range, the slope pointing out), ``edge`` (the edge of the region where the robot keeps hopping:
the apex still rises as the run stops settling), ``none`` (no ``k_l`` of the range hops). The
gain is measured against the best of the hardware's three settings (:data:`HARDWARE_K_L`).

:func:`optimal_leg` is the small API a stiffness selector calls:
``k_l_star, apex_star = optimal_leg(k_g, d_g, d_l, E_in, k_l_range)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hasta_ctrl.model import PARAM_NAMES
from hasta_ctrl.params import ParamBatch
from hasta_ctrl.sim.simulate import SimOptions
from hasta_ctrl.study.fixed_point import find_orbits

__all__ = ["HARDWARE_K_L", "HARDWARE_RANGE", "OptimalLeg", "optimal_leg", "optimal_leg_map"]

_K = PARAM_NAMES.index("k_l")


#: The hardware's three leg stiffness settings [N/m] (Table I, ``data/table1.toml``).
HARDWARE_K_L = (3351.0, 4279.0, 5341.0)
#: Their range [N/m], the default search range.
HARDWARE_RANGE = (3351.0, 5341.0)


@dataclass(frozen=True)
class OptimalLeg:
    """Per profile (arrays of one length): the inputs, ``k_l_star`` [N/m], ``apex_star_m``,
    ``slope_m_per_N_m`` (``A'`` at ``k_l_star``), ``kind``, the best hardware setting and its
    apex (``best_setting_k_l``, ``best_setting_apex_m``; NaN when none hops), ``gain_m``
    (``apex_star_m - best_setting_apex_m``) and the evaluations used per profile."""

    k_g: np.ndarray
    d_g: np.ndarray
    d_l: np.ndarray
    E_in: np.ndarray
    k_l_star: np.ndarray
    apex_star_m: np.ndarray
    slope_m_per_N_m: np.ndarray
    kind: np.ndarray
    best_setting_k_l: np.ndarray
    best_setting_apex_m: np.ndarray
    gain_m: np.ndarray
    evaluations: np.ndarray

    def to_frame(self):
        import pandas as pd

        return pd.DataFrame({k: getattr(self, k) for k in self.__dataclass_fields__})


def _evaluate(base: dict, k_l: np.ndarray, options: SimOptions):
    """Steady apex (NaN unless ``ok``) and its slope ``dA/dk_l`` at ``k_l`` per profile."""
    batch = ParamBatch.from_arrays(k_l=k_l, **base)
    orbits = find_orbits(batch, options, sensitivities=True, periodic=False)
    ok = orbits.status == "ok"
    apex = np.where(ok, orbits.apex_m, np.nan)
    slope = np.where(ok, orbits.sensitivity[:, _K], np.nan)
    return apex, slope


def _edge(base, owner, hop, fail, g, f, best, evals, options, k_tol):
    """Bisect each ``[hop, fail]`` (``hop`` hops, ``fail`` does not) to the hopping region's
    edge, to ``k_tol``; returns the last hopping point, its slope and apex. ``best`` ``(k,
    apex, slope)`` per interval is updated in place."""
    b_k, b_a, b_s = best
    active = np.arange(hop.size)
    while True:
        active = active[np.abs(fail[active] - hop[active]) > k_tol]
        if active.size == 0:
            return hop, g, f
        m = 0.5 * (hop[active] + fail[active])
        am, gm = _evaluate({k: v[owner[active]] for k, v in base.items()}, m, options)
        np.add.at(evals, owner[active], 1)
        ok = np.isfinite(am)
        i = active[ok]
        hop[i], g[i], f[i] = m[ok], gm[ok], am[ok]
        fail[active[~ok]] = m[~ok]
        better = ok & (am > b_a[active])
        j = active[better]
        b_k[j], b_a[j], b_s[j] = m[better], am[better], gm[better]


def _refine(base, owner, a, b, ga, gb, fa, best, evals, options, k_tol, max_iterations):
    """Shrink each bracket ``[a, b]`` (both ends hop; the slopes ``ga``, ``gb`` point into it)
    around its maximum: regula falsi on ``A' = 0`` with the Illinois rule (bisection where a
    trial does not hop: it becomes ``b``), to ``k_tol``. ``best`` ``(k, apex, slope)`` per
    bracket is updated in place."""
    c_k, c_a, c_s = best
    wa, wb = ga.copy(), gb.copy()  # regula falsi weights (Illinois: halved when stale)
    moved = np.zeros(a.size, dtype=int)  # which end moved last: 1 a, 2 b
    active = np.arange(a.size)
    for _ in range(max_iterations):
        active = active[np.abs(b[active] - a[active]) > k_tol]
        if active.size == 0:
            break
        A_, B_, WA, WB = a[active], b[active], wa[active], wb[active]
        secant = np.isfinite(WB) & (WA * WB < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.where(secant, A_ - WA * (B_ - A_) / (WB - WA), 0.5 * (A_ + B_))
        lo_k, hi_k = np.minimum(A_, B_), np.maximum(A_, B_)
        m = np.where(np.isfinite(m), m, 0.5 * (A_ + B_))
        m = np.clip(m, lo_k + 0.01 * (hi_k - lo_k), hi_k - 0.01 * (hi_k - lo_k))
        am, gm = _evaluate({k: v[owner[active]] for k, v in base.items()}, m, options)
        np.add.at(evals, owner[active], 1)
        hop = np.isfinite(am)
        better = hop & (am > c_a[active])
        i = active[better]
        c_k[i], c_a[i], c_s[i] = m[better], am[better], gm[better]
        # Still uphill beyond m (and not below a): a moves there; otherwise b does (the root
        # of A' lies between a and m, or m does not hop).
        move_a = hop & (np.sign(gm) == np.sign(ga[active])) & (am >= fa[active])
        ia, ib = active[move_a], active[~move_a]
        a[ia], ga[ia], wa[ia], fa[ia] = m[move_a], gm[move_a], gm[move_a], am[move_a]
        wb[ia[moved[ia] == 1]] *= 0.5
        b[ib], gb[ib], wb[ib] = m[~move_a], gm[~move_a], gm[~move_a]
        wa[ib[moved[ib] == 2]] *= 0.5
        moved[ia], moved[ib] = 1, 2


def optimal_leg_map(
    k_g,
    d_g,
    d_l,
    E_in,
    k_l_range: tuple[float, float] = HARDWARE_RANGE,
    *,
    settings: tuple[float, ...] = HARDWARE_K_L,
    n_coarse: int = 13,
    k_tol: float = 1e-3,
    edge_tol: float = 0.1,
    max_iterations: int = 60,
    options: SimOptions | None = None,
    **robot,
) -> OptimalLeg:
    """The optimal leg of every profile (``k_g, d_g, d_l, E_in`` broadcast together; ``robot``:
    ``m_b, m_t, l, g, h0`` if not Table I's). See the module docstring."""
    lo, hi = (float(v) for v in k_l_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"k_l_range must be (low, high) with 0 < low < high, got {k_l_range!r}")
    if isinstance(n_coarse, bool) or not isinstance(n_coarse, int) or n_coarse < 2:
        raise ValueError(f"n_coarse must be an integer of at least 2, got {n_coarse!r}")
    options = options or SimOptions(toe_clearance=False)
    arrays = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, dtype=float)) for v in (k_g, d_g, d_l, E_in))
    )
    kg, dg, dl, ein = (np.ascontiguousarray(a.ravel()) for a in arrays)
    P = kg.size
    extra = {k: np.broadcast_to(np.asarray(v, dtype=float), (P,)) for k, v in robot.items()}
    base = dict(k_g=kg, d_g=dg, d_l=dl, E_in=ein, **extra)

    inside = [s for s in settings if lo <= s <= hi]
    ks = np.unique(np.concatenate([np.linspace(lo, hi, n_coarse), inside]))
    M = ks.size
    # Coarse scan: every profile at every scanned stiffness, in one batch.
    rep = {k: np.repeat(v, M) for k, v in base.items()}
    apex, slope = _evaluate(rep, np.tile(ks, P), options)
    apex, slope = apex.reshape(P, M), slope.reshape(P, M)
    evals = np.full(P, M)

    setting_cols = [int(np.flatnonzero(ks == s)[0]) for s in inside]
    best_setting_apex = np.full(P, np.nan)
    best_setting_k = np.full(P, np.nan)
    if setting_cols:
        sub = apex[:, setting_cols]
        has = np.isfinite(sub).any(axis=1)
        j = np.where(has, np.argmax(np.where(np.isfinite(sub), sub, -np.inf), axis=1), 0)
        best_setting_apex[has] = sub[has, j[has]]
        best_setting_k[has] = np.asarray(inside)[j[has]]

    hops = np.isfinite(apex).any(axis=1)
    i_best = np.argmax(np.where(np.isfinite(apex), apex, -np.inf), axis=1)
    rows = np.arange(P)
    k_star = np.where(hops, ks[i_best], np.nan)
    a_star = np.where(hops, apex[rows, i_best], np.nan)
    s_star = np.where(hops, slope[rows, i_best], np.nan)
    kind = np.where(hops, "bound", "none").astype(object)

    # Candidates for the maximum between scanned points. (1) Both ends hop and their slopes
    # point into the interval: a root of A' inside. (2) One end hops, the other does not: the
    # edge of the hopping region is inside, where the apex may still be rising.
    left, right = apex[:, :-1], apex[:, 1:]
    gl, gr = slope[:, :-1], slope[:, 1:]
    p1, j1 = np.nonzero(np.isfinite(left) & np.isfinite(right) & (gl > 0) & (gr < 0))
    pe_r, je_r = np.nonzero(np.isfinite(left) & ~np.isfinite(right))
    pe_l, je_l = np.nonzero(~np.isfinite(left) & np.isfinite(right))
    # (2) first: bisect to the edge, keeping the last hopping point and its slope.
    e_owner = np.concatenate([pe_r, pe_l])
    e_hop = np.concatenate([ks[je_r], ks[je_l + 1]])
    e_fail = np.concatenate([ks[je_r + 1], ks[je_l]])
    e_f = np.concatenate([left[pe_r, je_r], right[pe_l, je_l]])
    e_g = np.concatenate([gl[pe_r, je_r], gr[pe_l, je_l]])
    start_k, start_g, start_f = e_hop.copy(), e_g.copy(), e_f.copy()
    e_best = (e_hop.copy(), e_f.copy(), e_g.copy())
    e_hop, e_g, e_f = _edge(
        base, e_owner, e_hop, e_fail, e_g, e_f, e_best, evals, options, edge_tol
    )
    towards = np.sign(e_fail - e_hop)
    at_edge = (e_best[0] == e_hop) & (np.sign(e_g) == towards)
    # An edge interval whose slope turns between its hopping end and the edge: (1) as well.
    turn = (np.sign(start_g) == towards) & (np.sign(e_g) == -towards) & (e_hop != start_k)
    owner = np.concatenate([p1, e_owner[turn]])
    a = np.concatenate([ks[j1], start_k[turn]])
    b = np.concatenate([ks[j1 + 1], e_hop[turn]])
    ga = np.concatenate([gl[p1, j1], start_g[turn]])
    gb = np.concatenate([gr[p1, j1], e_g[turn]])
    fa = np.concatenate([left[p1, j1], start_f[turn]])
    c_best = (a.copy(), fa.copy(), ga.copy())
    _refine(base, owner, a, b, ga, gb, fa, c_best, evals, options, k_tol, max_iterations)
    # The best candidate of each profile, if better than its best scanned point.
    cand_owner = np.concatenate([e_owner, owner])
    cand_k, cand_a, cand_s = (np.concatenate([e, c]) for e, c in zip(e_best, c_best, strict=True))
    cand_kind = np.concatenate(
        [np.where(at_edge, "edge", "interior"), np.full(owner.size, "interior")]
    )
    for c in np.argsort(cand_a, kind="stable"):  # ascending: a profile's best is written last
        q = cand_owner[c]
        if cand_a[c] > a_star[q]:
            k_star[q], a_star[q], s_star[q] = cand_k[c], cand_a[c], cand_s[c]
            kind[q] = cand_kind[c]
    # A best scanned point inside the range with a slope not pointing out is interior.
    inner = (
        hops
        & (kind == "bound")
        & ~(((k_star == lo) & (s_star <= 0)) | ((k_star == hi) & (s_star >= 0)))
    )
    kind[inner] = "interior"
    gain = a_star - best_setting_apex
    return OptimalLeg(
        k_g=kg,
        d_g=dg,
        d_l=dl,
        E_in=ein,
        k_l_star=k_star,
        apex_star_m=a_star,
        slope_m_per_N_m=s_star,
        kind=kind.astype(str),
        best_setting_k_l=best_setting_k,
        best_setting_apex_m=best_setting_apex,
        gain_m=gain,
        evaluations=evals,
    )


def optimal_leg(k_g, d_g, d_l, E_in, k_l_range: tuple[float, float] = HARDWARE_RANGE, **kwargs):
    """``(k_l_star, apex_star)``: the leg stiffness [N/m] in ``k_l_range`` that maximises the
    steady apex [m] on ground ``(k_g, d_g)`` with leg damping ``d_l`` and energy ``E_in``, and
    that apex; NaN, NaN when no stiffness of the range keeps the robot hopping.

    Floats for scalar inputs, arrays (broadcast) otherwise. ``kwargs`` go to
    :func:`optimal_leg_map` (``settings``, ``k_tol``, robot parameters ``m_b, m_t, l, g, h0``).
    """
    res = optimal_leg_map(k_g, d_g, d_l, E_in, k_l_range, **kwargs)
    if all(np.ndim(v) == 0 for v in (k_g, d_g, d_l, E_in)):
        return float(res.k_l_star[0]), float(res.apex_star_m[0])
    return res.k_l_star, res.apex_star_m
