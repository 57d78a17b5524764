"""Uncertainty of the identified parameters: Gauss-Newton covariance and profile likelihood.

**Gauss-Newton covariance of a constrained least-squares problem.** At the solution ``w*`` of
``min 1/2 |r(w)|^2`` subject to ``c(w) = 0`` (the residuals already divided by each track's noise
level, the constraints the continuity and guard conditions), with ``J = dr/dw`` and
``G = dc/dw``, the linearized estimator has covariance ``s^2 Z (Z^T J^T J Z)^-1 Z^T`` (``Z`` a
basis of the null space of ``G``): the top-left block of ``K^-1``,
``K = [[J^T J, G^T], [G, 0]]``. Only the parameters' block is needed: the unknowns every
residual touches (parameters, offsets) are eliminated last, ``(K^-1)_GG = S^-1`` with the Schur
complement ``S = K_GG - K_GL K_LL^-1 K_LG``, so the sparse factorization of ``K_LL`` keeps the
node-by-node band structure. ``s^2 = sum r_data^2 / (n - p)``, with ``n``
the marked samples and ``p = dim(w) - rank(G)`` the free directions: the noise level estimated
from the residuals (priors count as information, not as data). The 95 % interval is
``value +- t_{0.975, n - p} se``.

**Profile likelihood** for one parameter ``theta_i``: the objective minimized over everything else
with ``theta_i`` held, ``f_i(v)``; the interval is where ``2 (f_i(v) - f*) / s^2`` stays below
``chi2_1(0.95) = 3.841``. Each end is found by the secant method from the Wald interval's end
(a few re-solves, each started from the one before).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Covariance", "gn_covariance", "profile_interval", "t975", "CHI2_95"]

#: The 0.95 quantile of chi-square with one degree of freedom.
CHI2_95 = 3.841458820694124


def t975(dof: int) -> float:
    """The 0.975 quantile of Student's t with ``dof`` degrees of freedom."""
    from scipy.special import stdtrit

    return float(stdtrit(max(int(dof), 1), 0.975))


@dataclass(frozen=True)
class Covariance:
    """Covariance ``cov`` of the identified parameters (original units, the problem's entry
    order), the standard errors ``se``, ``s2`` (the residual variance factor), ``dof`` and the
    ``t`` factor of the 95 % intervals."""

    cov: np.ndarray
    se: np.ndarray
    s2: float
    dof: int
    t: float
    n_data: int
    n_free: int


def gn_covariance(solver, w: np.ndarray, par: np.ndarray | None = None) -> Covariance:
    """The Gauss-Newton covariance of the parameters at ``w`` (see the module docstring);
    ``solver`` is the :class:`~identification.shooting.NLPSolver` that found ``w``."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    pb = solver.problem
    par = solver.par if par is None else par
    r, J, G = solver.jacobians(w, par)
    eq = pb.lbg == pb.ubg
    G = G[eq].tocsc()
    n_w = pb.n_w
    # The few unknowns that every residual or constraint touches (parameters, offsets, ...) are
    # eliminated last (a Schur complement), so the sparse factorization sees only the banded
    # node-by-node structure.
    glob = np.zeros(n_w, dtype=bool)
    glob[pb.p_slice] = True
    for lay in pb.layouts:
        for sl in (lay.offsets, lay.deltas, lay.plate0):
            if sl is not None:
                glob[sl] = True
    gi, li = np.flatnonzero(glob), np.flatnonzero(~glob)
    H = (J.T @ J).tocsc()
    K_LL = sp.bmat([[H[li][:, li], G[:, li].T], [G[:, li], None]], format="csc")
    K_LG = sp.vstack([H[li][:, gi], G[:, gi]]).toarray()
    K_GG = H[gi][:, gi].toarray()
    try:
        lu = spl.splu(K_LL)
    except RuntimeError:  # a singular local block: regularize it slightly
        reg = sp.block_diag([1e-12 * sp.identity(li.size), -1e-12 * sp.identity(G.shape[0])])
        lu = spl.splu((K_LL + reg).tocsc())
    S = K_GG - K_LG.T @ lu.solve(K_LG)
    S_inv = np.linalg.inv(0.5 * (S + S.T))
    pos = np.searchsorted(gi, np.arange(n_w)[pb.p_slice])
    C_u = S_inv[np.ix_(pos, pos)]
    C_u = 0.5 * (C_u + C_u.T)
    n_data = pb.n_res
    rank = int(G.shape[0])
    n_free = n_w - rank
    dof = max(n_data - n_free, 1)
    s2 = float(np.sum(r[:n_data] ** 2) / dof)
    scale = pb.p_scale
    cov = s2 * C_u * np.outer(scale, scale)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return Covariance(cov=cov, se=se, s2=s2, dof=dof, t=t975(dof), n_data=n_data, n_free=n_free)


def profile_interval(
    solver,
    w_opt: np.ndarray,
    k: int,
    se: float,
    f_opt: float,
    s2: float,
    *,
    par: np.ndarray | None = None,
    rel_tol: float = 0.01,
    max_steps: int = 8,
) -> tuple[float, float]:
    """The 95 % profile-likelihood interval of entry ``k`` (original units).

    ``w_opt``, ``f_opt``: the optimum and its objective (under ``par``); ``se``: the
    Gauss-Newton standard error; ``s2``: the residual variance factor. The end on each side is
    the root of ``h(v) = sqrt(f_k(v) - f*) - sqrt(chi2_1(0.95) s2 / 2)`` (linear in ``v`` for an
    exactly quadratic profile), found by the secant method from the Wald end, each step a
    re-solve started from the previous one, to ``rel_tol`` of ``se``. An end that cannot be
    found (a re-solve fails, or the search range's bound comes first) is NaN."""
    pb = solver.problem
    i = np.arange(pb.n_w)[pb.p_slice][k]
    scale = pb.p_scale[k]
    u_opt = w_opt[i]
    root_target = math.sqrt(0.5 * CHI2_95 * s2)
    lbx0, ubx0 = pb.lbw.copy(), pb.ubw.copy()

    def h(u: float, start: np.ndarray):
        lbx, ubx = lbx0.copy(), ubx0.copy()
        lbx[i] = ubx[i] = u
        w0 = start.copy()
        w0[i] = u
        w, f, _, stats = solver(w0, lbx=lbx, ubx=ubx, par=par)
        ok = stats.get("success") or stats.get("return_status") == "Solved_To_Acceptable_Level"
        if not ok:
            return math.nan, w
        return math.sqrt(max(f - f_opt, 0.0)) - root_target, w

    ends = []
    tol = rel_tol * se / scale
    for side in (-1.0, 1.0):
        # (u, h) pairs: the optimum (h = -root_target) and the Wald end
        u0, h0, w_prev = u_opt, -root_target, w_opt
        u1 = u_opt + side * 1.96 * math.sqrt(max(s2, 1e-300)) * se / scale / math.sqrt(s2)
        end = math.nan
        for _ in range(max_steps):
            if not (lbx0[i] <= u1 <= ubx0[i]):
                break
            h1, w1 = h(u1, w_prev)
            if not math.isfinite(h1):
                break
            if abs(h1) <= 1e-3 * root_target or abs(u1 - u0) <= tol:
                end = u1 * scale
                break
            slope = (h1 - h0) / (u1 - u0)
            if slope * side <= 0:  # not rising away from the optimum: step on
                u0, h0, w_prev, u1 = u1, h1, w1, u1 + side * abs(u1 - u_opt)
                continue
            u0, h0, w_prev = u1, h1, w1
            u1 = u1 - h1 / slope
        ends.append(end)
    return ends[0], ends[1]
