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

from dataclasses import dataclass

import numpy as np

from hasta_ctrl.sim._compiled import pointer, select

__all__ = ["Functional", "Phase", "StanceBasis", "FlightBasis"]


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``A[n] @ x[n]``."""
    return (A @ x[:, :, None])[:, :, 0]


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
        modal = (self.a * np.exp(self.lam * s[:, None])).real.sum(axis=1)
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
        t = duration[:, None, None]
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

        ei, ej = e[:, :, None], e[:, None, :]
        same = a[:, :, None] * a[:, None, :] * phi(lam[:, :, None] + lam[:, None, :], ei * ej)
        cross = (
            a[:, :, None]
            * a.conj()[:, None, :]
            * phi(lam[:, :, None] + lam.conj()[:, None, :], ei * ej.conj())
        )
        return 0.5 * (same.real + cross.real).sum(axis=(1, 2))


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
        return poly + (e @ self.C.transpose(0, 2, 1)).real

    def functional(self, w: np.ndarray, offset: np.ndarray | float = 0.0) -> Functional:
        """The functional ``w . z(s) + offset``; ``w`` is ``(4,)`` or ``(n, 4)``."""
        w = np.asarray(w, dtype=float)
        if w.ndim == 1:  # one functional for every run
            c = np.tensordot(self.P, w, axes=([1], [0]))
            a = np.tensordot(self.C, w, axes=([1], [0]))
        else:
            c = (w[:, None, :] @ self.P)[:, 0, :]
            a = (w[:, None, :] @ self.C)[:, 0, :]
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
    """
    n, k = A.shape[0], A.shape[-1]
    lam, V = np.linalg.eig(A)
    V = V.astype(complex)
    try:  # condition number in the 1-norm (an upper bound on the 2-norm one, up to k)
        Vinv = np.linalg.inv(V)
        cond = np.abs(V).sum(axis=1).max(axis=1) * np.abs(Vinv).sum(axis=1).max(axis=1)
    except np.linalg.LinAlgError:  # an exactly singular V somewhere in the batch
        cond = np.linalg.cond(V)
        Vinv = None
    ok = np.isfinite(cond) & (cond < MAX_CONDITION)
    if Vinv is None or not ok.all():
        V = np.where(ok[:, None, None], V, np.eye(k))
        Vinv = np.linalg.inv(V)
    lam = np.where(ok[:, None], lam, -1.0).astype(complex)
    # LAPACK lists a conjugate pair consecutively, positive imaginary part first.
    weight = np.where(lam.imag > 0, 2.0, np.where(lam.imag < 0, 0.0, 1.0))
    order = np.argsort(weight == 0, axis=1, kind="stable")
    m = int((weight > 0).sum(axis=1).max())
    order = order[:, :m]
    rows = np.arange(n)[:, None]
    w = weight[rows, order]
    lam = lam[rows, order]
    V = V[rows[:, :, None], np.arange(k)[None, :, None], order[:, None, :]] * w[:, None, :]
    Vinv = Vinv[rows, order]
    return lam, V, Vinv, ok


class StanceBasis:
    """Per-run decomposition of the stance mode: equilibrium and eigenvectors."""

    def __init__(self, A: np.ndarray, b: np.ndarray):
        self.z_eq = np.linalg.solve(A, -b[:, :, None])[:, :, 0]
        self.lam, self.V, self.Vinv, self.ok = _eig(A)
        if np.any(self.lam.real[self.ok] > 1e-9):
            raise ValueError("stance mode is unstable (an eigenvalue has a positive real part)")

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
        Tinv = np.linalg.inv(T)
        Ay = T @ A @ Tinv
        by = np.einsum("nij,nj->ni", T, b)
        scale = np.abs(Ay).max(axis=(1, 2))
        off = np.abs(np.concatenate([Ay[:, :2, 2:], Ay[:, 2:, :2]], axis=1)).max(axis=(1, 2))
        cm_ok = np.allclose(Ay[:, :2, :2], [[0.0, 1.0], [0.0, 0.0]], atol=1e-12 * scale.max())
        if np.any(off > 1e-12 * scale) or not cm_ok or np.any(np.abs(by[:, 0]) > 0):
            raise ValueError("flight mode does not split into centre of mass and leg oscillator")
        self.T, self.Tinv = T, Tinv
        self.a_cm = by[:, 1]
        A_rel = Ay[:, 2:, 2:]
        self.q_eq = np.linalg.solve(A_rel, -by[:, 2:, None])[:, :, 0]
        self.lam, V_rel, Vinv_rel, self.ok = _eig(A_rel)
        if np.any(self.lam.real[self.ok] > 1e-9):
            raise ValueError("flight leg oscillator is unstable")
        self.W = np.einsum("nij,njm->nim", Tinv[:, :, 2:].astype(complex), V_rel)
        self.Vinv_rel = Vinv_rel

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
        return Phase(P=P, C=C, lam=self.lam[idx])
