"""Certified search for guard crossings of ``g(s) = c0 + c1 s + c2 s^2 + Re sum a_i e^{lam_i s}``.

No crossing can be missed, however short: for ``s >= s_k`` every mode decays
(``Re lam_i <= 0``), so ``|g''(s)| <= M_k = |2 c2| + sum_i |a_i| |lam_i|^2 e^{Re lam_i s_k}``, and
Taylor's theorem gives the lower bound (for ``g(s_k) > 0``; mirror it for ``g < 0``)::

    g(s_k + h) >= g(s_k) + g'(s_k) h - M_k h^2 / 2,

and, with ``B_k = sum_i |a_i| e^{Re lam_i s_k}`` bounding the modal part, a second one that is
better far from a root: ``g(s) >= c0 + c1 s + c2 s^2 - B_k``. The first positive root ``h*`` of
either quadratic is a step over which ``g`` provably keeps its sign; the march
``s_{k+1} = s_k + max(h*)`` therefore never steps over a root (and the second bound proves
quickly that a decaying stance never reaches the lift-off length). Near a simple root the
step is a Newton step from the safe side and converges quadratically; a root is accepted when the
bound's own error ``M h*^2 / (2 |g'|)`` is below ``time_tol`` (default 1e-14 s). Crossings in the
wrong direction are stepped over and the march goes on. A sign change between iterates (a tight
step carried just past the root by rounding) is taken as the root, Newton-corrected.
"""

from __future__ import annotations

import numpy as np

from hasta_ctrl.sim._compiled import kernels, pointer, select
from hasta_ctrl.sim.modal import Functional

__all__ = ["first_crossing", "maximum_on_interval", "compiled_available"]

#: Step taken past a crossing in the unwanted direction [s].
_NUDGE_S = 1e-10


def compiled_available() -> bool:
    """Whether the compiled event search is in use."""
    return kernels() is not None


def first_crossing(
    fn: Functional,
    s0: np.ndarray,
    s_max: np.ndarray,
    direction: int,
    *,
    time_tol: float = 1e-14,
    max_iter: int = 2000,
    backend: str = "auto",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First time ``s`` in ``(s0, s_max]`` where ``g`` crosses zero in ``direction``
    (``-1`` downward, ``+1`` upward), per run.

    Returns ``(s_root, found, stuck)``: ``s_root`` is NaN where not found; ``stuck`` flags runs
    whose search hit ``max_iter`` (a tangency to within rounding), which the caller must report.
    ``backend``: ``"auto"`` (compiled if built, else NumPy), ``"numpy"`` or ``"compiled"``.
    """
    kernel = select(backend, fn.a.shape[1])
    if kernel is not None:
        return _first_crossing_compiled(
            kernel.first_crossing, fn, s0, s_max, direction, time_tol, max_iter
        )
    return _first_crossing_numpy(fn, s0, s_max, direction, time_tol, max_iter)


def _first_crossing_compiled(kernel, fn, s0, s_max, direction, time_tol, max_iter):
    n, m = fn.a.shape
    c = np.ascontiguousarray(fn.c, dtype=np.float64)
    a = np.ascontiguousarray(fn.a, dtype=np.complex128)
    lam = np.ascontiguousarray(fn.lam, dtype=np.complex128)
    s0 = np.ascontiguousarray(np.broadcast_to(np.asarray(s0, dtype=float), (n,)))
    smax = np.ascontiguousarray(np.broadcast_to(np.asarray(s_max, dtype=float), (n,)))
    root = np.empty(n)
    found = np.empty(n, dtype=np.uint8)
    stuck = np.empty(n, dtype=np.uint8)
    kernel(
        n,
        m,
        pointer(c),
        pointer(a),
        pointer(lam),
        pointer(s0),
        pointer(smax),
        int(direction),
        float(time_tol),
        int(max_iter),
        pointer(root),
        pointer(found),
        pointer(stuck),
    )
    return root, found.astype(bool), stuck.astype(bool)


def _first_crossing_numpy(fn, s0, s_max, direction, time_tol, max_iter):
    n, m = fn.a.shape
    root = np.full(n, np.nan)
    found = np.zeros(n, dtype=bool)
    stuck = np.zeros(n, dtype=bool)
    # Per-run constants packed in two arrays so that dropping finished runs is two gathers:
    # R = [c0, c1, c2, s_max, |c2|, Re lam (m), |lam|^2 (m), |a| (m)], K = [a (m), lam (m)].
    R = np.column_stack(
        [
            fn.c,
            np.broadcast_to(np.asarray(s_max, dtype=float), (n,)),
            2.0 * np.abs(fn.c[:, 2]),
            fn.lam.real,
            np.abs(fn.lam) ** 2,
            np.abs(fn.a),
        ]
    )
    K = np.concatenate([fn.a, fn.lam], axis=1)
    # Per-run march state: [s, s_prev, sign of g at s_prev (0: none or just nudged)].
    S = np.zeros((n, 3))
    S[:, 0] = S[:, 1] = np.broadcast_to(np.asarray(s0, dtype=float), (n,))
    work = np.arange(n)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(max_iter):
            if work.size == 0:
                break
            s, s_prev, prev_sgn = S[:, 0], S[:, 1], S[:, 2]
            c0, c1, c2, smax, two_abs_c2 = R[:, 0], R[:, 1], R[:, 2], R[:, 3], R[:, 4]
            lam_re, lam_abs2, a_abs = R[:, 5 : 5 + m], R[:, 5 + m : 5 + 2 * m], R[:, 5 + 2 * m :]
            a, lam = K[:, :m], K[:, m:]
            ae = a * np.exp(lam * s[:, None])
            poly1 = c1 + 2.0 * c2 * s
            poly0 = c0 + s * (c1 + s * c2)
            G = poly0 + ae.real.sum(axis=1)
            G1 = poly1 + (ae * lam).real.sum(axis=1)
            decay = a_abs * np.exp(lam_re * s[:, None])  # |a_i e^{lam_i s}|
            M = two_abs_c2 + (decay * lam_abs2).sum(axis=1)
            sgn = np.sign(G)
            Gn, G1n = sgn * G, sgn * G1
            sq = np.sqrt(G1n * G1n + 2.0 * M * Gn)
            step = np.where(G1n > 0, (G1n + sq) / M, 2.0 * Gn / (sq - G1n))
            step[np.isnan(step)] = np.inf
            # Second certificate: polynomial part minus the bound B on the modal part.
            alpha, beta = sgn * c2, sgn * poly1
            q0 = sgn * poly0 - decay.sum(axis=1)
            disc = beta * beta - 4.0 * alpha * q0
            sqd = np.sqrt(np.maximum(disc, 0.0))
            h0 = np.where(
                beta < 0,
                np.where(disc >= 0, 2.0 * q0 / (sqd - beta), np.inf),
                np.where(alpha < 0, (beta + sqd) / (-2.0 * alpha), np.inf),
            )
            step = np.maximum(step, np.where(q0 > 0, h0, 0.0))
            exact_zero = G == 0.0
            # A sign change since the last iterate: rounding carried a (tight) step just past
            # the root; it lies in [s_prev, s], to within a Newton correction.
            crossed = (prev_sgn != 0) & (sgn != prev_sgn) & ~exact_zero
            converged = (G1n < 0) & (M * step * step <= 2.0 * time_tol * -G1n)
            at_root = exact_zero | converged | crossed
            r = np.where(exact_zero, s, s + step)
            r = np.where(crossed, np.clip(s - G / G1, s_prev, s), r)
            crossing_dir = np.where(crossed, -prev_sgn, np.where(exact_zero, np.sign(G1), -sgn))
            hit = at_root & (crossing_dir == direction) & (r <= smax)
            wrong = at_root & ~hit
            s_next = np.where(wrong, r + _NUDGE_S, s + step)
            finished = hit | (~hit & (s_next > smax))
            S = np.column_stack([s_next, s, np.where(wrong, 0.0, sgn)])
            if finished.any():
                idx_hit = work[hit]
                root[idx_hit] = r[hit]
                found[idx_hit] = True
                keep = ~finished
                work, S, R, K = work[keep], S[keep], R[keep], K[keep]
        else:
            stuck[work] = True
    return root, found, stuck


def maximum_on_interval(
    position: Functional,
    velocity: Functional,
    duration: np.ndarray,
    *,
    time_tol: float = 1e-14,
    max_iter: int = 2000,
    backend: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Maximum of ``position`` over ``[0, duration]`` per run, from the endpoints and every
    downward zero of ``velocity`` (its derivative, with the same modes) in between.
    Returns ``(max, stuck)``; ``backend`` as for :func:`first_crossing`."""
    kernel = select(backend, position.a.shape[1])
    n = duration.shape[0]
    if kernel is not None:
        if not np.array_equal(position.lam, velocity.lam):
            raise ValueError("position and velocity must share their modes")
        arrays = [
            np.ascontiguousarray(x, dtype=dt)
            for x, dt in (
                (position.c, np.float64),
                (position.a, np.complex128),
                (velocity.c, np.float64),
                (velocity.a, np.complex128),
                (position.lam, np.complex128),
                (duration, np.float64),
            )
        ]
        best = np.empty(n)
        stuck = np.empty(n, dtype=np.uint8)
        kernel.maximum(
            n,
            position.a.shape[1],
            *(pointer(x) for x in arrays),
            float(time_tol),
            int(max_iter),
            pointer(best),
            pointer(stuck),
        )
        return best, stuck.astype(bool)
    zeros = np.zeros(n)
    best = np.maximum(position.value(zeros), position.value(duration))
    stuck = np.zeros(n, dtype=bool)
    idx = np.arange(n)
    start = zeros
    sub_v = velocity
    while idx.size:
        r, found, st = first_crossing(
            sub_v,
            start,
            duration[idx],
            -1,
            time_tol=time_tol,
            max_iter=max_iter,
            backend="numpy",
        )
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
