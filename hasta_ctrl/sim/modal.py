"""Closed-form solution of the hopper's affine modes, batched over runs.

Each mode is ``z' = A z + b`` with ``A, b`` from :mod:`hasta_ctrl.model`. Within one phase that
starts at ``z0`` the exact solution is written as a polynomial part plus a sum of modes::

    z(s) = P0 + P1 s + P2 s^2 + sum_i C_i exp(lam_i s)        (s = time since phase start)

* Stance: ``A`` is invertible; ``P0 = z_eq = -A^{-1} b``, ``P1 = P2 = 0``, and
  ``C_i = V_i (V^{-1} (z0 - z_eq))_i`` from the eigendecomposition ``A = V diag(lam) V^{-1}``.
* Flight: ``A`` has a double zero eigenvalue (the free centre of mass), so it is split with the
  change of variables ``y = T z = [x_cm, v_cm, q, q']`` (centre of mass; leg length
  ``q = x_b - x_t``).
  The model's ``T A T^{-1}`` is checked to be block diagonal: the centre of mass is a parabola
  with acceleration ``a_cm`` and the leg a damped oscillator about ``q_eq`` (two modes).

The modal sum is real (conjugate pairs); every quantity below takes its real part. A linear
functional ``g = w . z + w0`` of the state inherits the same form (:class:`Functional`), which is
what the event search (:mod:`hasta_ctrl.sim.events`) and the dissipation integrals work on.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from hasta_ctrl.sim._compiled import pointer, select

__all__ = [
    "Functional",
    "Phase",
    "StanceBasis",
    "FlightBasis",
    "rebased_flight",
    "rebased_stance",
    "run_rows",
]


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``A[n] @ x[n]``, summed term by term in index order.

    Explicit sums (not BLAS) so that a run's result never depends on the batch it is in: the
    number of modal terms ``m`` is the batch's largest, and unused terms are exact zeros, which
    an in-order sum adds exactly (a BLAS kernel may group the products differently per size).
    """
    out = A[..., 0] * x[:, 0, None]
    for j in range(1, A.shape[-1]):
        out = out + A[..., j] * x[:, j, None]
    return out


def _modal_sum(terms: np.ndarray) -> np.ndarray:
    """``sum_i terms[..., i]`` in index order (see :func:`_mv`)."""
    out = terms[..., 0]
    for i in range(1, terms.shape[-1]):
        out = out + terms[..., i]
    return out


def run_rows(arrays: dict, i: int) -> dict:
    """The per-run arrays of ``arrays`` (an object's ``vars`` or a terms dict) cut to run ``i``
    (``(1, ...)`` views, contiguous; nothing writes to a basis after its build); entries that
    are not arrays (cached patterns) are dropped. Every number is per run and no run's
    numbers depend on the batch (see :func:`_mv`), so the cut equals a batch built for run
    ``i`` alone."""
    return {k: v[i : i + 1] for k, v in arrays.items() if isinstance(v, np.ndarray)}


def _basis_row(basis, i: int):
    out = object.__new__(type(basis))
    out.__dict__.update(run_rows(vars(basis), i))
    return out


#: Largest eigenvector condition number accepted (a near-defective mode is reported, not used).
MAX_CONDITION = 1e10


@dataclass
class Functional:
    """``g(s) = c0 + c1 s + c2 s^2 + Re sum_i a_i exp(lam_i s)`` for a batch of ``n`` runs.

    ``c`` is ``(n, 3)`` real, ``a`` and ``lam`` are ``(n, m)`` complex.
    """

    c: np.ndarray
    a: np.ndarray
    lam: np.ndarray

    def value(self, s: np.ndarray) -> np.ndarray:
        """``g(s)`` for one time per run (``s`` shape ``(n,)``)."""
        c = self.c
        modal = _modal_sum((self.a * np.exp(self.lam * s[:, None])).real)
        return c[:, 0] + s * (c[:, 1] + s * c[:, 2]) + modal

    def integral_of_square(self, duration: np.ndarray, backend: str = "auto") -> np.ndarray:
        """``int_0^T (Re sum_i a_i e^{lam_i s})^2 ds`` in closed form, using
        ``(Re x)^2 = (Re x^2 + |x|^2) / 2`` and ``int_0^T e^{mu s} ds = (e^{mu T} - 1) / mu``.

        Used for damper rates, whose polynomial part is zero. ``backend``: ``"auto"`` (the
        compiled kernel when built), ``"numpy"`` or ``"compiled"``.
        """
        compiled = select(backend, self.a.shape[1])
        if compiled is not None:
            n, m = self.a.shape
            a = np.ascontiguousarray(self.a, dtype=np.complex128)
            lam = np.ascontiguousarray(self.lam, dtype=np.complex128)
            T = np.ascontiguousarray(duration, dtype=np.float64)
            out = np.empty(n)
            compiled.square_integral(n, m, pointer(a), pointer(lam), pointer(T), pointer(out))
            return out
        a, lam = self.a, self.lam
        t = duration
        e = np.exp(lam * duration[:, None])  # one exponential per mode

        def phi(mu, growth):  # (e^{mu T} - 1) / mu, with its series where mu T is tiny
            x = mu * t
            small = np.abs(x) < 1e-5
            out = (growth - 1.0) / np.where(small, 1.0, mu)
            if small.any():
                xs = x[small]
                ts = np.broadcast_to(t, x.shape)[small]
                out[small] = ts * (1.0 + xs / 2.0 + xs * xs / 6.0 + xs * xs * xs / 24.0)
            return out

        total = np.zeros(a.shape[0])
        m = a.shape[1]
        for i in range(m):  # both terms are symmetric in (i, j): sum i <= j, doubling i < j
            for j in range(i, m):
                same = a[:, i] * a[:, j] * phi(lam[:, i] + lam[:, j], e[:, i] * e[:, j])
                cross = (
                    a[:, i]
                    * a[:, j].conj()
                    * phi(lam[:, i] + lam[:, j].conj(), e[:, i] * e[:, j].conj())
                )
                total = total + (1.0 if i == j else 2.0) * (same.real + cross.real)
        return 0.5 * total


@dataclass
class Phase:
    """The exact solution of one phase for a batch of runs (see the module docstring)."""

    P: np.ndarray  # (n, 4, 3) real: polynomial coefficients per state
    C: np.ndarray  # (n, 4, m) complex: modal coefficients per state
    lam: np.ndarray  # (n, m) complex: eigenvalues

    def state(self, s: np.ndarray) -> np.ndarray:
        """State ``(n, 4)`` at one time ``s`` ``(n,)`` per run."""
        e = np.exp(self.lam * s[:, None])
        P = self.P
        poly = P[:, :, 0] + s[:, None] * (P[:, :, 1] + s[:, None] * P[:, :, 2])
        return poly + _mv(self.C, e).real

    def states(self, s: np.ndarray) -> np.ndarray:
        """States ``(n, k, 4)`` at ``k`` times ``s`` ``(n, k)`` per run."""
        e = np.exp(self.lam[:, None, :] * s[:, :, None])
        P = self.P
        sk = s[:, :, None]
        poly = P[:, None, :, 0] + sk * (P[:, None, :, 1] + sk * P[:, None, :, 2])
        modal = _modal_sum(e[:, :, None, :] * self.C[:, None, :, :])
        return poly + modal.real

    def functional(self, w: np.ndarray, offset: np.ndarray | float = 0.0) -> Functional:
        """The functional ``w . z(s) + offset``; ``w`` is ``(4,)`` or ``(n, 4)``."""
        w = np.broadcast_to(np.asarray(w, dtype=float), (self.P.shape[0], self.P.shape[1]))
        c = _mv(self.P.transpose(0, 2, 1), w)
        a = _mv(self.C.transpose(0, 2, 1), w)
        c[:, 0] += offset
        return Functional(c=c, a=a, lam=self.lam)

    def subset(self, mask: np.ndarray) -> Phase:
        return Phase(P=self.P[mask], C=self.C[mask], lam=self.lam[mask])


def _eig(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched eigendecomposition folded to one term per conjugate pair.

    Returns ``(lam, V, Vinv, ok)`` with ``lam`` ``(n, m)``, ``V`` ``(n, k, m)`` and ``Vinv``
    ``(n, m, k)``: for a conjugate pair only the member with positive imaginary part is kept and
    its eigenvector doubled, so ``z = Re(V diag(e^{lam s}) Vinv z0)`` (the dropped member is the
    complex conjugate of the kept one). Real eigenvalues are kept as they are; ``m`` is the
    largest number of kept terms over the batch (unused slots have zero coefficients).

    Each run is decomposed on its own: a run whose matrix is not finite or whose eigenvectors
    are near-defective (condition above :data:`MAX_CONDITION`) gets ``ok = False`` and a
    placeholder basis, and never affects the other runs.
    """
    n, k = A.shape[0], A.shape[-1]
    finite = np.isfinite(A).all(axis=(1, 2))
    A = np.where(finite[:, None, None], A, -np.eye(k))
    lam, V = np.linalg.eig(A)
    V = V.astype(complex)
    good = np.isfinite(V).all(axis=(1, 2)) & np.isfinite(lam).all(axis=1)
    Vinv, solved = _per_run(np.linalg.inv, np.where(good[:, None, None], V, np.eye(k)))
    # Condition number in the 1-norm (an upper bound on the 2-norm one, up to k).
    cond = np.abs(V).sum(axis=1).max(axis=1) * np.abs(Vinv).sum(axis=1).max(axis=1)
    cond[~(good & solved)] = np.inf
    ok = finite & np.isfinite(cond) & (cond < MAX_CONDITION)
    if not ok.all():
        V = np.where(ok[:, None, None], V, np.eye(k))
        Vinv = np.where(ok[:, None, None], Vinv, np.eye(k))
    lam = np.where(ok[:, None], lam, -1.0).astype(complex)
    # LAPACK lists a conjugate pair consecutively, positive imaginary part first.
    weight = np.where(lam.imag > 0, 2.0, np.where(lam.imag < 0, 0.0, 1.0))
    weight[~ok, 1:] = 0.0  # a failed run's placeholder takes one slot (never used)
    order = np.argsort(weight == 0, axis=1, kind="stable")
    m = int((weight > 0).sum(axis=1).max()) if n else 1
    order = order[:, :m]
    rows = np.arange(n)[:, None]
    w = weight[rows, order]
    lam = lam[rows, order]
    V = V[rows[:, :, None], np.arange(k)[None, :, None], order[:, None, :]] * w[:, None, :]
    Vinv = Vinv[rows, order]
    return lam, V, Vinv, ok


def _per_run(solver, A: np.ndarray, *rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``solver(A, *rest)`` over a batch (``np.linalg.inv`` or ``np.linalg.solve``), run by run
    only if the batched call fails, so that one singular run cannot fail the others (LAPACK
    treats each matrix on its own, so the results are the same either way). Returns the result
    (the identity's for failed runs) and a mask of the runs solved."""
    try:
        return solver(A, *rest), np.ones(A.shape[0], dtype=bool)
    except np.linalg.LinAlgError:
        pass
    one = solver(np.eye(A.shape[-1], dtype=np.result_type(A, *rest))[None], *(r[:1] for r in rest))
    out = np.repeat(one, A.shape[0], axis=0)
    solved = np.zeros(A.shape[0], dtype=bool)
    for i in range(A.shape[0]):
        try:
            out[i] = solver(A[i : i + 1], *(r[i : i + 1] for r in rest))[0]
            solved[i] = True
        except np.linalg.LinAlgError:
            pass
    return out, solved


def _unstable(lam: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Runs with a growing mode (an eigenvalue with real part above 1e-9 s^-1)."""
    return ok & (lam.real > 1e-9).any(axis=1)


class StanceBasis:
    """Per-run decomposition of the stance mode: equilibrium ``z_eq = -A^{-1} b`` and
    eigenvectors. ``ok`` flags the runs that can be solved; ``reason`` says why not."""

    def __init__(self, A: np.ndarray, b: np.ndarray):
        self.lam, self.V, self.Vinv, self.ok = _eig(A)
        self.reason = np.where(self.ok, "", "stance mode near-defective or not finite").astype(
            object
        )
        # A is invertible where its eigenvalues are all non-zero; solve only those runs.
        regular = self.ok & (np.abs(self.lam) > 0).all(axis=1) & np.isfinite(b).all(axis=1)
        rhs = -np.where(regular[:, None], b, 0.0)[:, :, None]
        safe = np.where(regular[:, None, None], A, np.eye(A.shape[-1]))
        z_eq, solved = _per_run(np.linalg.solve, safe, rhs)
        self.z_eq = z_eq[:, :, 0]
        regular &= solved & np.isfinite(self.z_eq).all(axis=1)
        self.reason[self.ok & ~regular] = "stance mode singular (no finite equilibrium)"
        growing = _unstable(self.lam, regular)
        self.reason[growing] = "stance mode unstable (a growing eigenmode)"
        self.ok = regular & ~growing

    def row(self, i: int) -> StanceBasis:
        """Run ``i`` alone (:func:`run_rows`)."""
        return _basis_row(self, i)

    def start(self, idx: np.ndarray, z0: np.ndarray) -> Phase:
        z_eq = self.z_eq[idx]
        gamma = _mv(self.Vinv[idx], z0 - z_eq)
        C = self.V[idx] * gamma[:, None, :]
        P = np.zeros((len(idx), 4, 3))
        P[:, :, 0] = z_eq
        return Phase(P=P, C=C, lam=self.lam[idx])


class FlightBasis:
    """Per-run decomposition of the flight mode into a centre-of-mass parabola and a damped leg
    oscillator, derived from the model's ``A, b`` and checked for block structure."""

    def __init__(self, A: np.ndarray, b: np.ndarray, m_b: np.ndarray, m_t: np.ndarray):
        n = A.shape[0]
        M = m_b + m_t
        T = np.zeros((n, 4, 4))
        T[:, 0, 0], T[:, 0, 2] = m_b / M, m_t / M
        T[:, 1, 1], T[:, 1, 3] = m_b / M, m_t / M
        T[:, 2, 0], T[:, 2, 2] = 1.0, -1.0
        T[:, 3, 1], T[:, 3, 3] = 1.0, -1.0
        Tinv = np.zeros((n, 4, 4))  # T^{-1} in closed form: x_b = x_cm + m_t/M q, ...
        Tinv[:, 0, 0], Tinv[:, 0, 2] = 1.0, m_t / M
        Tinv[:, 1, 1], Tinv[:, 1, 3] = 1.0, m_t / M
        Tinv[:, 2, 0], Tinv[:, 2, 2] = 1.0, -m_b / M
        Tinv[:, 3, 1], Tinv[:, 3, 3] = 1.0, -m_b / M
        with np.errstate(over="ignore", invalid="ignore"):
            Ay = T @ A @ Tinv
            by = np.einsum("nij,nj->ni", T, b)
        scale = np.abs(Ay).max(axis=(1, 2))
        off = np.abs(np.concatenate([Ay[:, :2, 2:], Ay[:, 2:, :2]], axis=1)).max(axis=(1, 2))
        cm_err = np.abs(Ay[:, :2, :2] - np.array([[0.0, 1.0], [0.0, 0.0]])).max(axis=(1, 2))
        split = (
            np.isfinite(Ay).all(axis=(1, 2))
            & np.isfinite(by).all(axis=1)
            & np.isfinite(T).all(axis=(1, 2))
            & (off <= 1e-12 * scale)
            & (cm_err <= 1e-12 * scale)
            & (by[:, 0] == 0)
        )
        self.T, self.Tinv = T, Tinv
        self.a_cm = by[:, 1]
        A_rel = np.where(split[:, None, None], Ay[:, 2:, 2:], -np.eye(2))
        b_rel = np.where(split[:, None], by[:, 2:], 0.0)
        self.lam, V_rel, Vinv_rel, ok = _eig(A_rel)
        regular = ok & (np.abs(self.lam) > 0).all(axis=1)
        safe = np.where(regular[:, None, None], A_rel, -np.eye(2))
        q_eq, solved = _per_run(np.linalg.solve, safe, -b_rel[:, :, None])
        self.q_eq = q_eq[:, :, 0]
        regular &= solved
        growing = _unstable(self.lam, regular)
        self.ok = split & regular & ~growing & np.isfinite(self.q_eq).all(axis=1)
        self.reason = np.full(n, "", dtype=object)
        self.reason[~self.ok] = "flight leg oscillator near-defective or not finite"
        self.reason[split & ok & ~regular] = "flight leg oscillator singular"
        self.reason[growing] = "flight leg oscillator unstable (a growing eigenmode)"
        self.reason[~split] = "flight mode does not split into centre of mass and leg oscillator"
        with np.errstate(over="ignore", invalid="ignore"):
            # W = T^{-1}[:, 2:] V_rel, summed in order (see _mv).
            self.W = Tinv[:, :, 2, None] * V_rel[:, None, 0, :]
            self.W = self.W + Tinv[:, :, 3, None] * V_rel[:, None, 1, :]
        self.Vinv_rel = Vinv_rel

    def row(self, i: int) -> FlightBasis:
        """Run ``i`` alone (:func:`run_rows`)."""
        return _basis_row(self, i)

    def start(self, idx: np.ndarray, z0: np.ndarray) -> Phase:
        y0 = _mv(self.T[idx], z0)
        q_eq = self.q_eq[idx]
        gamma = _mv(self.Vinv_rel[idx], y0[:, 2:] - q_eq)
        C = self.W[idx] * gamma[:, None, :]
        a_cm = self.a_cm[idx]
        n = len(idx)
        Y = np.zeros((n, 4, 3))
        Y[:, 0, 0], Y[:, 1, 0] = y0[:, 0], y0[:, 1]
        Y[:, 2:, 0] = q_eq
        Y[:, 0, 1], Y[:, 1, 1] = y0[:, 1], a_cm
        Y[:, 0, 2] = 0.5 * a_cm
        P = self.Tinv[idx] @ Y
        # The constant term that reproduces z0 exactly at s = 0 (the same number as T^-1 Y0 up to
        # the rounding of the centre-of-mass transform, which would otherwise blur a toe height
        # below ~1e-17 m, e.g. a release from just above the ground).
        P[:, :, 0] = z0 - _modal_sum(C).real
        return Phase(P=P, C=C, lam=self.lam[idx])


def rebased_flight(fb: FlightBasis, fb_A, A, b, m_b, m_t, what: str = "flight") -> FlightBasis:
    """The flight mode ``z' = A z + b`` from ``fb``, the decomposition of a mode with the matrix
    ``fb_A``: where ``A`` is ``fb_A`` (only ``b``, a rest length, differs), ``fb``'s
    eigendecomposition with the mode's own ``a_cm`` and ``q_eq``, the numbers
    ``FlightBasis(A, b, m_b, m_t)`` gives (the same operations), without decomposing again;
    otherwise that. ``what`` names the mode in a failed run's reason."""
    if not np.array_equal(A, fb_A):
        return FlightBasis(A, b, m_b, m_t)
    out = copy.copy(fb)
    with np.errstate(over="ignore", invalid="ignore"):
        by = np.einsum("nij,nj->ni", fb.T, b)
    good = fb.ok & np.isfinite(by).all(axis=1) & (by[:, 0] == 0)
    out.a_cm = by[:, 1]
    A_rel = (fb.T @ A @ fb.Tinv)[:, 2:, 2:]
    safe = np.where(good[:, None, None], A_rel, -np.eye(2))
    rhs = -np.where(good[:, None], by[:, 2:], 0.0)[:, :, None]
    q_eq, solved = _per_run(np.linalg.solve, safe, rhs)
    out.q_eq = q_eq[:, :, 0]
    out.ok = good & solved & np.isfinite(out.q_eq).all(axis=1)
    out.reason = np.where(out.ok, "", np.where(fb.ok, f"{what} singular", fb.reason))
    return out


def rebased_stance(sb: StanceBasis, sb_A, A, b, what: str = "stance") -> StanceBasis:
    """The contact mode ``z' = A z + b`` from ``sb``, the decomposition of a mode with the
    matrix ``sb_A`` (as :func:`rebased_flight`: ``sb``'s eigendecomposition and the mode's own
    equilibrium ``z_eq = -A^{-1} b`` where ``A`` is ``sb_A``, else ``StanceBasis(A, b)``)."""
    if not np.array_equal(A, sb_A):
        return StanceBasis(A, b)
    out = copy.copy(sb)
    good = sb.ok & np.isfinite(b).all(axis=1)
    safe = np.where(good[:, None, None], A, np.eye(4))
    z_eq, solved = _per_run(np.linalg.solve, safe, -np.where(good[:, None], b, 0.0)[:, :, None])
    out.z_eq = z_eq[:, :, 0]
    out.ok = good & solved & np.isfinite(out.z_eq).all(axis=1)
    out.reason = np.where(out.ok, "", np.where(sb.ok, f"{what} singular", sb.reason))
    return out
