"""Certified search for guard crossings of ``g(s) = c0 + c1 s + c2 s^2 + Re sum a_i e^{lam_i s}``.

No crossing can be missed, however short: for ``s >= s_k`` every mode decays
(``Re lam_i <= 0``), so ``|g''(s)| <= M_k = |2 c2| + sum_i |a_i| |lam_i|^2 e^{Re lam_i s_k}``, and
Taylor's theorem gives the lower bound (for ``g(s_k) > 0``; mirror it for ``g < 0``)::

    g(s_k + h) >= g(s_k) + g'(s_k) h - M_k h^2 / 2.

The first positive root ``h*`` of that quadratic is a step over which ``g`` provably keeps its
sign; the march ``s_{k+1} = s_k + h*`` therefore never steps over a root. Near a simple root the
step is a Newton step from the safe side and converges quadratically; a root is accepted when the
bound's own error ``M h*^2 / (2 |g'|)`` is below ``time_tol`` (default 1e-14 s). Crossings in the
wrong direction are stepped over and the march goes on.
"""

from __future__ import annotations

import numpy as np

from hasta_ctrl.modal import Functional

__all__ = ["first_crossing", "maximum_on_interval"]

#: Step taken past a crossing in the unwanted direction [s].
_NUDGE_S = 1e-10


def first_crossing(
    fn: Functional,
    s0: np.ndarray,
    s_max: np.ndarray,
    direction: int,
    *,
    time_tol: float = 1e-14,
    max_iter: int = 2000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First time ``s`` in ``(s0, s_max]`` where ``g`` crosses zero in ``direction``
    (``-1`` downward, ``+1`` upward), per run.

    Returns ``(s_root, found, stuck)``: ``s_root`` is NaN where not found; ``stuck`` flags runs
    whose search hit ``max_iter`` (a tangency to within rounding), which the caller must report.
    """
    n = fn.c.shape[0]
    root = np.full(n, np.nan)
    found = np.zeros(n, dtype=bool)
    stuck = np.zeros(n, dtype=bool)
    work = np.arange(n)
    c, a, lam = fn.c, fn.a, fn.lam
    s = np.broadcast_to(np.asarray(s0, dtype=float), (n,)).copy()
    smax = np.broadcast_to(np.asarray(s_max, dtype=float), (n,)).copy()
    prev_sgn = np.zeros(n)  # sign of g at the previous iterate (0: none, or just nudged)
    s_prev = s.copy()
    lam_abs2 = np.abs(lam) ** 2
    lam_re = lam.real
    a_abs = np.abs(a)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(max_iter):
            if work.size == 0:
                break
            e = np.exp(lam * s[:, None])
            ae = a * e
            G = c[:, 0] + s * (c[:, 1] + s * c[:, 2]) + ae.real.sum(axis=1)
            G1 = c[:, 1] + 2.0 * c[:, 2] * s + (ae * lam).real.sum(axis=1)
            M = 2.0 * np.abs(c[:, 2]) + (a_abs * np.exp(lam_re * s[:, None]) * lam_abs2).sum(axis=1)
            sgn = np.sign(G)
            Gn, G1n = sgn * G, sgn * G1
            sq = np.sqrt(G1n * G1n + 2.0 * M * Gn)
            step = np.where(G1n > 0, (G1n + sq) / M, 2.0 * Gn / (sq - G1n))
            step = np.where(np.isnan(step), np.inf, step)
            exact_zero = G == 0.0
            # A sign change since the last iterate: rounding carried a (tight) step just past
            # the root; it lies in [s_prev, s], to within a Newton correction.
            crossed = (prev_sgn != 0) & (sgn != prev_sgn) & ~exact_zero
            converged = (G1n < 0) & (M * step * step <= 2.0 * time_tol * -G1n)
            at_root = exact_zero | converged | crossed
            r = np.where(exact_zero, s, s + step)
            r = np.where(crossed, np.clip(s - G / G1, s_prev, s), r)
            crossing_dir = np.where(exact_zero, np.sign(G1), -sgn)
            crossing_dir = np.where(crossed, -prev_sgn, crossing_dir)
            hit = at_root & (crossing_dir == direction) & (r <= smax)
            wrong = at_root & ~hit
            s_next = np.where(wrong, r + _NUDGE_S, s + step)
            prev_sgn = np.where(wrong, 0.0, sgn)
            s_prev = s
            beyond = ~hit & (s_next > smax)
            finished = hit | beyond
            if finished.any():
                idx_hit = work[hit]
                root[idx_hit] = r[hit]
                found[idx_hit] = True
                keep = ~finished
                work, s = work[keep], s_next[keep]
                prev_sgn, s_prev = prev_sgn[keep], s_prev[keep]
                c, a, lam = c[keep], a[keep], lam[keep]
                lam_abs2, lam_re, a_abs, smax = (
                    lam_abs2[keep],
                    lam_re[keep],
                    a_abs[keep],
                    smax[keep],
                )
            else:
                s = s_next
        else:
            stuck[work] = True
    return root, found, stuck


def maximum_on_interval(
    position: Functional, velocity: Functional, duration: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Maximum of ``position`` over ``[0, duration]`` per run, from the endpoints and every
    downward zero of ``velocity`` (its derivative) in between. Returns ``(max, stuck)``."""
    n = duration.shape[0]
    zeros = np.zeros(n)
    best = np.maximum(position.value(zeros), position.value(duration))
    stuck = np.zeros(n, dtype=bool)
    idx = np.arange(n)
    start = zeros
    sub_v = velocity
    while idx.size:
        r, found, st = first_crossing(sub_v, start, duration[idx], -1)
        stuck[idx[st]] = True
        if not found.any():
            break
        idx, r = idx[found], r[found]
        sub_p = _take(position, idx)
        best[idx] = np.maximum(best[idx], sub_p.value(r))
        sub_v = _take(velocity, idx)
        start = r + _NUDGE_S
    return best, stuck


def _take(fn: Functional, idx: np.ndarray) -> Functional:
    return Functional(c=fn.c[idx], a=fn.a[idx], lam=fn.lam[idx])
