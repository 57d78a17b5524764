"""One hop as a return map on the lift-off section, with exact Jacobians (``docs/return_map.md``).

A hop (``docs/model.md``) is a flight from a lift-off state followed by a stance up to the next
lift-off. As a map of the flight's start state ``z0 = [x_b, v_b, x_t, v_t]``::

    z_td = Phi_f(T_f; z0)          x_t(T_f) = 0, first downward crossing  (touchdown)
    P(z0) = Phi_s(T_s; z_td)       x_b - x_t - l = 0, first upward crossing (lift-off)

with ``Phi_f``, ``Phi_s`` the closed-form phases of :mod:`hasta_ctrl.sim.modal` and the event
times found by the certified search of :mod:`hasta_ctrl.sim.events`, called exactly as the
simulator calls them (the map *is* the simulator's hop: iterating it from the release state
gives the simulator's lift-off states). Lift-off states lie on the section ``x_b = x_t + l``,
so the map is used in the reduced coordinates ``u = (x_t, v_b, v_t)`` (:data:`SECTION_NAMES`).

Jacobian with respect to the start state (``Phi_z = e^{A s}`` from the modal bases; ``f_f``,
``f_s`` the vector fields, ``w_td``, ``w_lo`` the guards' gradients)::

    S_td = I + (f_s(z_td) - f_f(z_td)) w_td^T / (w_td^T f_f(z_td))     saltation at touchdown
    Pi_lo = I - f_s(z_lo) w_lo^T / (w_lo^T f_s(z_lo))                   lift-off time projection
    dP/dz0 = Pi_lo  Phi_s(T_s)  S_td  Phi_f(T_f)

(The monodromy matrix of the whole cycle is ``S_lo Phi_s S_td Phi_f`` with the lift-off
saltation ``S_lo = Pi_lo + f_f(z_lo) w_lo^T / (w_lo^T f_s(z_lo))``; it differs from ``dP/dz0``
only along the flow direction ``f_f(z_lo)``, so both have the same Floquet multipliers.)

Parameter Jacobians ``d/d theta`` (``theta`` as :data:`hasta_ctrl.model.PARAM_NAMES`) use the
Frechet derivative of the matrix exponential in the modal basis (with ``A = V diag(lam) V^-1``,
``X = V^-1 (dA/dtheta) V``, ``d e^{As} = V (X o F) V^-1``, ``F_ij = s e^{(lam_i + lam_j) s / 2}
sinhc((lam_i - lam_j) s / 2)``), the equilibria's derivatives and the same event-time terms.
The derivatives of ``A``, ``b``, the flight split and the guards with respect to ``theta`` are
CasADi Jacobians of the model's own expressions (:func:`hasta_ctrl.model.hopper_model`).

Only the paper's guards are supported (not ``robot_guards``).
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass, replace
from functools import cache
from types import SimpleNamespace

import numpy as np

from hasta_ctrl.model import PARAM_NAMES, hopper_model
from hasta_ctrl.params import ParamBatch
from hasta_ctrl.sim.events import first_crossing
from hasta_ctrl.sim.modal import FlightBasis, Functional, Phase, StanceBasis, _modal_sum
from hasta_ctrl.sim.simulate import PHASE_START_TOL, SimOptions, release_state

__all__ = ["SECTION_NAMES", "HopMap", "Hop", "Apex"]

#: Reduced coordinates on the lift-off section ``x_b = x_t + l``.
SECTION_NAMES = ("x_t", "v_b", "v_t")
_SECTION_ROWS = [2, 1, 3]
_L = PARAM_NAMES.index("l")
_NUDGE_S = 1e-10


#: Hop outcomes by code: 0 completed, then the simulator's failure statuses.
HOP_STATUSES = np.array(["", "no_touchdown", "no_liftoff", "numerical"], dtype=object)
_NO_TOUCHDOWN, _NO_LIFTOFF, _NUMERICAL = 1, 2, 3
#: The reasons of a ``numerical`` hop, as ``_hop`` words them, by the compiled hop's codes.
_FUSED_REASONS = np.array(
    [
        "",
        "closed-form flight lost precision (extreme parameters)",
        "touchdown search did not converge (tangency)",
        "lift-off search did not converge (tangency)",
        "closed-form stance lost precision (extreme parameters)",
        "state not finite at lift-off (extreme parameters)",
    ],
    dtype=object,
)


@dataclass(frozen=True)
class Hop:
    """One evaluation of the map for runs ``idx``: lift-off state ``z_lo``, touchdown state
    ``z_td``, flight and stance durations ``T_f``, ``T_s``, an outcome ``code`` per run (index
    into :data:`HOP_STATUSES`: the hop completed, or ``no_touchdown``, ``no_liftoff``,
    ``numerical`` with a ``reason``) and, when asked, ``jac = dP/dz0`` ``(n, 4, 4)`` and the
    event times' gradients ``dT_f``, ``dT_s`` ``(n, 4)``."""

    idx: np.ndarray
    z0: np.ndarray
    z_td: np.ndarray
    z_lo: np.ndarray
    T_f: np.ndarray
    T_s: np.ndarray
    code: np.ndarray
    reason: np.ndarray
    flight: Phase
    stance: Phase
    jac: np.ndarray | None = None
    dT_f: np.ndarray | None = None
    dT_s: np.ndarray | None = None

    @property
    def ok(self) -> np.ndarray:
        return self.code == 0

    @property
    def status(self) -> np.ndarray:
        """The simulator's status of each run's hop (``""`` when it completed)."""
        return HOP_STATUSES[self.code]

    @staticmethod
    def concat(hops: list[Hop]) -> Hop:
        """The hops of one map's runs, one after the other (as one evaluation)."""
        if len(hops) == 1:
            return hops[0]

        def cat(name):
            parts = [getattr(h, name) for h in hops]
            return None if any(p is None for p in parts) else np.concatenate(parts)

        def phases(name):
            ph = [getattr(h, name) for h in hops]
            return Phase(*(np.concatenate([getattr(p, k) for p in ph]) for k in ("P", "C", "lam")))

        arrays = ("idx", "z0", "z_td", "z_lo", "T_f", "T_s", "code", "reason")
        return Hop(
            *(cat(k) for k in arrays),
            phases("flight"),
            phases("stance"),
            *(cat(k) for k in ("jac", "dT_f", "dT_s")),
        )

    def take(self, sel) -> Hop:
        """The hop of a subset of its runs (a mask or indices into this hop)."""
        return Hop(
            self.idx[sel],
            self.z0[sel],
            self.z_td[sel],
            self.z_lo[sel],
            self.T_f[sel],
            self.T_s[sel],
            self.code[sel],
            self.reason[sel],
            self.flight.subset(sel),
            self.stance.subset(sel),
            *(None if a is None else a[sel] for a in (self.jac, self.dT_f, self.dT_s)),
        )


@dataclass(frozen=True)
class Apex:
    """The apex of the flight starting at ``z0``: ``apex_m = max x_b - l``, reached at
    ``t_s`` after the start (``0``, the touchdown time or a downward zero of ``v_b``), and its
    gradients ``d_z0`` ``(n, 4)`` and ``d_theta`` ``(n, 9)`` (when asked)."""

    apex_m: np.ndarray
    t_s: np.ndarray
    stuck: np.ndarray
    d_z0: np.ndarray | None = None
    d_theta: np.ndarray | None = None


class HopMap:
    """The return map of one hop for a batch of runs (the paper physics and guards).

    Built once per batch: the model's numeric terms and the two modal bases, exactly as the
    simulator builds them. ``ok`` flags the runs whose modes can be solved; ``reason`` says why
    not (the simulator's ``numerical`` reasons).
    """

    def __init__(self, params: ParamBatch, options: SimOptions | None = None):
        options = options or SimOptions()
        if options.robot_guards:
            raise ValueError("the return map is defined for the paper's guards, not robot_guards")
        self.params = params
        self.options = options
        self.terms = t = _batch_terms(params.theta)
        # Runs sharing a mode's matrices share its basis (the paper grid has 27 distinct flight
        # modes for 5616 runs): each basis is built once per distinct (A, b) and indexed per run
        # (fu, su). Each row of a basis depends on its own matrices only, so the numbers are
        # those of a basis built for every run.
        fu, first_f = _distinct(t["A_flight"], t["b_flight"], params["m_b"], params["m_t"])
        su, first_s = _distinct(t["A_stance"], t["b_stance"])
        self.flight = FlightBasis(
            t["A_flight"][first_f], t["b_flight"][first_f],
            params["m_b"][first_f], params["m_t"][first_f],
        )  # fmt: skip
        self.stance = StanceBasis(t["A_stance"][first_s], t["b_stance"][first_s])
        self.fu, self.su = fu, su
        f_ok, s_ok = self.flight.ok[fu], self.stance.ok[su]
        self.ok = f_ok & s_ok
        self.reason = np.where(f_ok, self.stance.reason[su], self.flight.reason[fu])
        self._dterms = None
        # Each hop's starting outcome per run (gathered per hop): a run without modes fails.
        self._code0 = np.where(self.ok, 0, _NUMERICAL).astype(np.int8)
        self._reason0 = np.where(self.ok, "", self.reason).astype(object)

    def __len__(self) -> int:
        return len(self.params)

    # -- section coordinates -------------------------------------------------------------
    def release(self) -> np.ndarray:
        """The simulator's release state per run (rest, toe at ``h0``, leg at ``l - p``)."""
        fb = self.flight
        return release_state(self.params, SimpleNamespace(ok=fb.ok[self.fu], q_eq=fb.q_eq[self.fu]))

    def embed(self, idx: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Full state on the lift-off section from ``u = (x_t, v_b, v_t)``: ``x_b = x_t + l``."""
        z = np.empty((len(idx), 4))
        z[:, 0] = u[:, 0] + self.params["l"][idx]
        z[:, 1], z[:, 2], z[:, 3] = u[:, 1], u[:, 0], u[:, 2]
        return z

    @staticmethod
    def reduce(z: np.ndarray) -> np.ndarray:
        """``u = (x_t, v_b, v_t)`` of states on the lift-off section."""
        return z[..., _SECTION_ROWS]

    @staticmethod
    def reduce_jacobian(jac: np.ndarray) -> np.ndarray:
        """``dP_u/du`` ``(n, 3, 3)`` from ``dP/dz0`` ``(n, 4, 4)`` (``dz0/du`` of :meth:`embed`)."""
        cols = jac[:, :, [2, 1, 3]].copy()
        cols[:, :, 0] += jac[:, :, 0]  # x_b = x_t + l moves with x_t
        return cols[:, _SECTION_ROWS, :]

    # -- the map -------------------------------------------------------------------------
    def hop(
        self, idx: np.ndarray, z0: np.ndarray, *, jacobian: bool = False, fused: bool = False
    ) -> Hop:
        """``P(z0)`` for runs ``idx`` (global indices) from flight start states ``z0`` ``(n, 4)``:
        the simulator's hop (the same phase solutions and certified event searches).

        ``fused=True`` evaluates the same map, Jacobian included, in one compiled pass per run
        (``hasta_hop`` in ``_march.c``: the same formulas and event search): equal to the
        simulator's hop to rounding, not bit for bit (NumPy's complex products may fuse
        multiply-adds), so it is for points that are not simulated hops (Newton's iterates).
        Without the compiled extension it is the default evaluation."""
        idx, z0 = np.asarray(idx), np.asarray(z0, dtype=float)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            if fused and self._fused_arrays() is not None:
                return self._hop_fused(idx, z0, jacobian)
            return self._hop(idx, z0, jacobian)

    def _hop(self, idx, z0, jacobian):
        o = self.options
        code = self._code0[idx]
        reason = self._reason0[idx]

        def fail(mask, why):
            mask = mask & (code == 0)
            code[mask], reason[mask] = _NUMERICAL, why

        fl = self.flight.start(self.fu[idx], z0)
        T_f, found, stuck, lost = self._crossing(fl, z0, idx, "touchdown", o.flight_limit_s, -1)
        fail(lost, "closed-form flight lost precision (extreme parameters)")
        fail(stuck, "touchdown search did not converge (tangency)")
        code[~found & (code == 0)] = _NO_TOUCHDOWN
        T_f = np.where(found, T_f, 0.0)
        z_td = fl.state(T_f)

        st = self.stance.start(self.su[idx], z_td)
        T_s, lifted, stuck, lost = self._crossing(st, z_td, idx, "liftoff", o.stance_limit_s, +1)
        fail(stuck & found, "lift-off search did not converge (tangency)")
        fail(lost & found, "closed-form stance lost precision (extreme parameters)")
        code[found & ~lifted & (code == 0)] = _NO_LIFTOFF
        T_s = np.where(lifted, T_s, 0.0)
        z_lo = st.state(T_s)
        fail(~(np.isfinite(z_lo).all(axis=1)), "state not finite at lift-off (extreme parameters)")
        hop = Hop(idx, z0, z_td, z_lo, T_f, T_s, code, reason, fl, st)
        return self._with_jacobian(hop) if jacobian else hop

    def _crossing(self, phase, z0, idx, guard, s_max, direction, *, compiled=True):
        """First crossing of ``guard`` (``touchdown`` or ``liftoff``) by ``phase`` in
        ``(0, s_max]``: ``(s, found, stuck, lost)``, ``lost`` where the phase does not reproduce
        its start ``z0`` (:func:`_start_error`). The functional, the certified search and the
        check as in NumPy (``functional``, ``first_crossing``, ``_start_error``); by one compiled
        call (``hasta_phase_crossing``, the same numbers) when built and ``compiled``."""
        w, w0 = self.terms[guard + "_w"][idx], self.terms[guard + "_w0"][idx]
        n, m = phase.lam.shape
        fused = self._fused_arrays() if compiled else None
        if fused is None:
            fn = phase.functional(w, w0)
            s, found, stuck = first_crossing(fn, np.zeros(n), np.full(n, s_max), direction)
            return s, found, stuck, _start_error(phase, z0)
        arrays = [
            np.ascontiguousarray(a, dtype=dt)
            for a, dt in (
                (phase.P, np.float64),
                (phase.C, np.complex128),
                (phase.lam, np.complex128),
                (z0, np.float64),
                (w, np.float64),
                (w0, np.float64),
            )
        ]
        s = np.empty(n)
        flags = np.empty((3, n), dtype=np.uint8)
        fused[0].phase_crossing(
            n,
            m,
            *(a.ctypes.data for a in arrays),
            float(s_max),
            int(direction),
            PHASE_START_TOL,
            1e-14,  # first_crossing's defaults
            2000,
            s.ctypes.data,
            *(f.ctypes.data for f in flags),
        )
        found, stuck, lost = flags.astype(bool)
        return s, found, stuck, lost

    def _fused_arrays(self):
        """The compiled hop's inputs (``HopArrays``), built once per map; None without the
        compiled extension (or with ``HASTA_NUMPY_KERNELS``) or with more modes than it takes."""
        if getattr(self, "_fused", None) is None:
            from hasta_ctrl.sim._compiled import MAX_MODES, HopArrays, kernels

            k = kernels()
            fb, sb = self.flight, self.stance
            mf, ms = fb.lam.shape[1], sb.lam.shape[1]
            if k is None or k.phase_crossing is None or max(mf, ms) > MAX_MODES:
                self._fused = False
                return None
            t, ops = self.terms, self._operators()

            def c(a, dtype=np.float64):
                return np.ascontiguousarray(a, dtype=dtype)

            cx = np.complex128
            keep = {
                "fu": c(self.fu, np.int64),
                "su": c(self.su, np.int64),
                "fT": c(fb.T),
                "fTinv": c(fb.Tinv),
                "fq_eq": c(fb.q_eq),
                "fa_cm": c(fb.a_cm),
                "fops": c(ops["flight"]),
                "fW": c(fb.W, cx),
                "fVinv": c(fb.Vinv_rel, cx),
                "flam": c(fb.lam, cx),
                "sV": c(sb.V, cx),
                "sVinv": c(sb.Vinv, cx),
                "slam": c(sb.lam, cx),
                "sz_eq": c(sb.z_eq),
                "sops": c(ops["stance"]),
                "td_w": c(t["touchdown_w"]),
                "td_w0": c(t["touchdown_w0"]),
                "lo_w": c(t["liftoff_w"]),
                "lo_w0": c(t["liftoff_w0"]),
                "A_f": c(t["A_flight"]),
                "b_f": c(t["b_flight"]),
                "A_s": c(t["A_stance"]),
                "b_s": c(t["b_stance"]),
                "code0": c(self._code0, np.int8),
            }
            o = self.options
            arrays = HopArrays(
                mf=mf,
                ms=ms,
                flight_limit=o.flight_limit_s,
                stance_limit=o.stance_limit_s,
                start_tol=PHASE_START_TOL,
                time_tol=1e-14,  # first_crossing's default, as in _hop
                max_iter=2000,
                **{name: a.ctypes.data for name, a in keep.items()},
            )
            self._fused = (k, arrays, keep)  # keep: the arrays the pointers point into
        return self._fused or None

    def _hop_fused(self, idx, z0, jacobian):
        kernels, arrays, _ = self._fused_arrays()
        n = idx.size
        mf, ms = arrays.mf, arrays.ms
        idx_c = np.ascontiguousarray(idx, dtype=np.int64)
        z0 = np.ascontiguousarray(z0)
        z_td, z_lo = np.empty((n, 4)), np.empty((n, 4))
        T_f, T_s = np.empty(n), np.empty(n)
        code, why = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int8)
        fP, sP = np.empty((n, 4, 3)), np.empty((n, 4, 3))
        fC, sC = np.empty((n, 4, mf), dtype=complex), np.empty((n, 4, ms), dtype=complex)
        jac = np.empty((n, 4, 4)) if jacobian else None
        dT_f = np.empty((n, 4)) if jacobian else None
        dT_s = np.empty((n, 4)) if jacobian else None
        out = [z_td, z_lo, T_f, T_s, code, why, fP, fC, sP, sC]
        kernels.hop(
            ctypes.byref(arrays),
            n,
            idx_c.ctypes.data,
            z0.ctypes.data,
            int(jacobian),
            *(a.ctypes.data for a in out),
            *(0 if a is None else a.ctypes.data for a in (jac, dT_f, dT_s)),
        )
        reason = np.where(why > 0, _FUSED_REASONS[why], self._reason0[idx]).astype(object)
        flight = Phase(fP, fC, self.flight.lam[self.fu[idx]])
        stance = Phase(sP, sC, self.stance.lam[self.su[idx]])
        return Hop(idx, z0, z_td, z_lo, T_f, T_s, code, reason, flight, stance, jac, dT_f, dT_s)

    # -- state Jacobian -----------------------------------------------------------------------
    def vector_field(self, mode: str, idx: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``f(z) = A z + b`` of ``mode`` (``"flight"`` or ``"stance"``) for runs ``idx``."""
        A, b = self.terms["A_" + mode][idx], self.terms["b_" + mode][idx]
        return np.einsum("nij,nj->ni", A, z) + b

    def _operators(self):
        """Per distinct basis, the flows' pieces as real arrays, stacked for one contraction:
        ``e^{A s} = sum_k c_k(s) O_k`` with ``O = [C0, C1, R_1..R_m, I_1..I_m]`` (flight) or
        ``[R_1..R_m, I_1..I_m]`` (stance), ``c = [1, s, Re e^{lam_i s}, -Im e^{lam_i s}]`` (flight)
        or ``[Re e^{lam_i s}, -Im e^{lam_i s}]``; ``C0 + s C1`` is the centre of mass's flow and
        ``R_i + j I_i`` the outer product of eigenvector ``i`` and row ``i`` of the inverse (folded
        conjugate pairs). Each operator is ``(distinct, terms, 16)`` (row-major ``4 x 4``)."""
        if getattr(self, "_ops", None) is None:
            fb, sb = self.flight, self.stance
            T, Tinv = fb.T, fb.Tinv
            # Flight: centre of mass x_cm(s) = x_cm0 + s v_cm0 (rows 0, 1 of T); leg oscillator.
            C0 = Tinv[:, :, 0, None] * T[:, 0, None, :] + Tinv[:, :, 1, None] * T[:, 1, None, :]
            C1 = Tinv[:, :, 0, None] * T[:, 1, None, :]
            VinvT = fb.Vinv_rel @ T[:, 2:, :].astype(complex)  # (n, m, 4)
            Of = fb.W.transpose(0, 2, 1)[:, :, :, None] * VinvT[:, :, None, :]  # (n, m, 4, 4)
            Os = sb.V.transpose(0, 2, 1)[:, :, :, None] * sb.Vinv[:, :, None, :]
            flight = np.concatenate([C0[:, None], C1[:, None], Of.real, Of.imag], axis=1)
            stance = np.concatenate([Os.real, Os.imag], axis=1)
            self._ops = {
                "flight": np.ascontiguousarray(flight.reshape(len(flight), -1, 16)),
                "stance": np.ascontiguousarray(stance.reshape(len(stance), -1, 16)),
            }
        return self._ops

    def flight_flow(self, idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``dz(s)/dz0 = e^{A_f s} = T^-1 blockdiag([[1, s], [0, 1]], e^{A_rel s}) T`` (n, 4, 4)."""
        return self._flight_rows(idx, s, slice(None)).reshape(-1, 4, 4)

    def _flight_rows(self, idx, s, rows):
        """Rows ``rows`` (a slice of the 16 row-major entries) of :meth:`flight_flow`."""
        k = self.fu[idx]
        e = np.exp(self.flight.lam[k] * s[:, None])
        c = np.concatenate([np.ones((s.size, 1)), s[:, None], e.real, -e.imag], axis=1)
        return np.einsum("nk,nkj->nj", c, self._operators()["flight"][k, :, rows])

    def stance_flow(self, idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``dz(s)/dz0 = e^{A_s s} = Re(V diag(e^{lam s}) V^-1)`` ``(n, 4, 4)``."""
        k = self.su[idx]
        e = np.exp(self.stance.lam[k] * s[:, None])
        c = np.concatenate([e.real, -e.imag], axis=1)
        return np.einsum("nk,nkj->nj", c, self._operators()["stance"][k]).reshape(-1, 4, 4)

    def saltation_touchdown(self, idx, z_td):
        """``S_td = I + (f_s - f_f) w_td^T / (w_td^T f_f)`` at the touchdown states."""
        f_f = self.vector_field("flight", idx, z_td)
        f_s = self.vector_field("stance", idx, z_td)
        w = self.terms["touchdown_w"][idx]
        rate = (w * f_f).sum(axis=1)
        return np.eye(4) + (f_s - f_f)[:, :, None] * (w / rate[:, None])[:, None, :]

    def liftoff_projection(self, idx, z_lo):
        """``Pi_lo = I - f_s w_lo^T / (w_lo^T f_s)`` at the lift-off states."""
        f_s = self.vector_field("stance", idx, z_lo)
        w = self.terms["liftoff_w"][idx]
        rate = (w * f_s).sum(axis=1)
        return np.eye(4) - f_s[:, :, None] * (w / rate[:, None])[:, None, :]

    def saltation_liftoff(self, idx, z_lo):
        """``S_lo = I + (f_f - f_s) w_lo^T / (w_lo^T f_s)`` at the lift-off states."""
        f_s = self.vector_field("stance", idx, z_lo)
        f_f = self.vector_field("flight", idx, z_lo)
        w = self.terms["liftoff_w"][idx]
        rate = (w * f_s).sum(axis=1)
        return np.eye(4) + (f_f - f_s)[:, :, None] * (w / rate[:, None])[:, None, :]

    def _with_jacobian(self, hop: Hop, *, compiled: bool = True) -> Hop:
        """``hop`` with ``jac = Pi_lo Phi_s S_td Phi_f`` and the event times' gradients
        ``dT_f/dz0 = -w_td^T Phi_f / (w_td^T f_f)``, ``dT_s/dz0 = -w_lo^T Phi_s dz_td/dz0 /
        (w_lo^T f_s)`` with ``dz_td/dz0 = Phi_f + f_f dT_f/dz0``; by the compiled kernel
        (``hasta_hop_jacobian``, the same formulas, equal to rounding) when built and
        ``compiled``, else in NumPy (the reference)."""
        fused = self._fused_arrays() if compiled else None
        if fused is not None:
            kernels, arrays, _ = fused
            n = hop.idx.size
            jac, dT_f, dT_s = np.empty((n, 4, 4)), np.empty((n, 4)), np.empty((n, 4))
            inputs = [np.ascontiguousarray(hop.idx, dtype=np.int64)]
            inputs += [np.ascontiguousarray(a) for a in (hop.z_td, hop.z_lo, hop.T_f, hop.T_s)]
            kernels.hop_jacobian(
                ctypes.byref(arrays), n, *(a.ctypes.data for a in inputs + [jac, dT_f, dT_s])
            )
            return replace(hop, jac=jac, dT_f=dT_f, dT_s=dT_s)
        idx, t = hop.idx, self.terms
        phi_f = self.flight_flow(idx, hop.T_f)
        phi_s = self.stance_flow(idx, hop.T_s)
        w_td, w_lo = t["touchdown_w"][idx], t["liftoff_w"][idx]
        f_f = self.vector_field("flight", idx, hop.z_td)
        f_s_lo = self.vector_field("stance", idx, hop.z_lo)
        dT_f = -np.einsum("ni,nij->nj", w_td, phi_f) / (w_td * f_f).sum(axis=1)[:, None]
        dz_td = phi_f + f_f[:, :, None] * dT_f[:, None, :]
        dz_lo = phi_s @ dz_td
        dT_s = -np.einsum("ni,nij->nj", w_lo, dz_lo) / (w_lo * f_s_lo).sum(axis=1)[:, None]
        jac = dz_lo + f_s_lo[:, :, None] * dT_s[:, None, :]
        return replace(hop, jac=jac, dT_f=dT_f, dT_s=dT_s)

    def monodromy(self, hop: Hop) -> np.ndarray:
        """``S_lo Phi_s S_td Phi_f`` of a hop (the whole cycle's state-transition matrix)."""
        idx = hop.idx
        return (
            self.saltation_liftoff(idx, hop.z_lo)
            @ self.stance_flow(idx, hop.T_s)
            @ self.saltation_touchdown(idx, hop.z_td)
            @ self.flight_flow(idx, hop.T_f)
        )

    # -- apex ------------------------------------------------------------------------------
    def apex(self, hop: Hop, *, gradient: bool = False, theta: bool = False) -> Apex:
        """Apex of the flight of ``hop`` (the maximum of ``x_b`` over ``[0, T_f]`` minus ``l``:
        endpoints and every downward zero of ``v_b``, as the simulator), with its gradient with
        respect to the start state (``gradient``) and to the parameters (``theta``)."""
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._apex(hop, gradient or theta, theta)

    def _apex(self, hop, gradient, theta):
        fl, T = hop.flight, hop.T_f
        n = T.size
        unit = np.eye(4)
        pos, vel = fl.functional(unit[0]), fl.functional(unit[1])
        best = pos.value(np.zeros(n))
        t_best = np.zeros(n)
        end = pos.value(T)
        at_end = end > best
        best, t_best = np.where(at_end, end, best), np.where(at_end, T, t_best)
        stuck = np.zeros(n, dtype=bool)
        work = np.arange(n)
        start = np.zeros(n)
        while work.size:
            sub = Functional(c=vel.c[work], a=vel.a[work], lam=vel.lam[work])
            r, found, st = first_crossing(sub, start, T[work], -1)
            stuck[work[st]] = True
            work, r = work[found], r[found]
            if not work.size:
                break
            val = Functional(c=pos.c[work], a=pos.a[work], lam=pos.lam[work]).value(r)
            better = val > best[work]
            best[work[better]], t_best[work[better]] = val[better], r[better]
            start = r + _NUDGE_S
        apex = best - self.params["l"][hop.idx]
        if not gradient:
            return Apex(apex, t_best, stuck)
        idx = hop.idx
        d_z0 = self._flight_rows(idx, t_best, slice(0, 4))  # row 0 of the flow (x_b)
        # At the touchdown end the apex moves with the touchdown time: + v_b dT_f.
        f_f = self.vector_field("flight", idx, hop.z_td)
        w = self.terms["touchdown_w"][idx]
        if hop.dT_f is not None:  # the hop's Jacobian already has the touchdown time's gradient
            dT_dz0 = hop.dT_f
        else:
            dT_dz0 = -np.einsum("ni,nij->nj", w, self.flight_flow(idx, T))
            dT_dz0 = dT_dz0 / (w * f_f).sum(1)[:, None]
        end_flag = (t_best == T) & (T > 0)
        d_z0 = d_z0 + np.where(end_flag, f_f[:, 0], 0.0)[:, None] * dT_dz0
        d_theta = self._apex_theta(hop, t_best, end_flag) if theta else None
        return Apex(apex, t_best, stuck, d_z0, d_theta)

    # -- parameter Jacobians ---------------------------------------------------------------
    def _derivatives(self) -> dict:
        if self._dterms is None:
            self._dterms = _derivative_terms(self.params.theta)
        return self._dterms

    def flight_param_flow(self, idx, z0, s) -> np.ndarray:
        """``dz(s)/dtheta`` ``(n, 4, 9)`` of the flight from fixed ``z0``."""
        d = self._derivatives()
        T, Tinv, dT, dTinv = d["T"][idx], d["Tinv"][idx], d["dT"][idx], d["dTinv"][idx]
        A_rel, b_rel = d["A_rel"][idx], d["b_rel"][idx]
        dA_rel, db_rel = d["dA_rel"][idx], d["db_rel"][idx]
        a_cm, da_cm = d["a_cm"][idx], d["da_cm"][idx]
        n = idx.size
        y0 = np.einsum("nij,nj->ni", T, z0)
        dy0 = np.einsum("nijp,nj->nip", dT, z0)  # (n, 4, 9)
        # y(s) at fixed y0 and its derivative with respect to y0 and theta.
        q_eq = -np.linalg.solve(A_rel, b_rel[:, :, None])[:, :, 0]
        E, L = _expm_and_frechet(A_rel, dA_rel, s)
        y = np.empty((n, 4))
        y[:, 0] = y0[:, 0] + y0[:, 1] * s + 0.5 * a_cm * s * s
        y[:, 1] = y0[:, 1] + a_cm * s
        y[:, 2:] = q_eq + np.einsum("nij,nj->ni", E, y0[:, 2:] - q_eq)
        rhs = np.einsum("nijp,nj->npi", dA_rel, q_eq) + db_rel.transpose(0, 2, 1)
        dq_eq = -np.linalg.solve(A_rel[:, None], rhs[..., None])[..., 0].transpose(0, 2, 1)
        dy = np.empty((n, 4, len(PARAM_NAMES)))
        dy[:, 0] = dy0[:, 0] + dy0[:, 1] * s[:, None] + 0.5 * da_cm * (s * s)[:, None]
        dy[:, 1] = dy0[:, 1] + da_cm * s[:, None]
        eye = np.eye(2)
        dy[:, 2:] = (
            np.einsum("nij,njp->nip", eye - E, dq_eq)
            + np.einsum("nijp,nj->nip", L, y0[:, 2:] - q_eq)
            + np.einsum("nij,njp->nip", E, dy0[:, 2:])
        )
        return np.einsum("nijp,nj->nip", dTinv, y) + np.einsum("nij,njp->nip", Tinv, dy)

    def stance_param_flow(self, idx, z0, s) -> np.ndarray:
        """``dz(s)/dtheta`` ``(n, 4, 9)`` of the stance from fixed ``z0``."""
        d = self._derivatives()
        A, b = self.terms["A_stance"][idx], self.terms["b_stance"][idx]
        dA, db = d["dA_stance"][idx], d["db_stance"][idx]
        z_eq = -np.linalg.solve(A, b[:, :, None])[:, :, 0]
        rhs = np.einsum("nijp,nj->npi", dA, z_eq) + db.transpose(0, 2, 1)
        dz_eq = -np.linalg.solve(A[:, None], rhs[..., None])[..., 0].transpose(0, 2, 1)
        E, L = _expm_and_frechet(A, dA, s)
        return np.einsum("nij,njp->nip", np.eye(4) - E, dz_eq) + np.einsum(
            "nijp,nj->nip", L, z0 - z_eq
        )

    def param_jacobian(self, hop: Hop) -> np.ndarray:
        """``dP/dtheta`` ``(n, 4, 9)`` at fixed ``z0``: the flows' parameter derivatives carried
        through the touchdown and lift-off times (the guards' own ``theta`` terms included)."""
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._param_jacobian(hop)

    def _param_jacobian(self, hop):
        idx, d = hop.idx, self._derivatives()
        # Touchdown: g_td(z_td; theta) = 0 moves the touchdown time.
        f_f = self.vector_field("flight", idx, hop.z_td)
        w_td = self.terms["touchdown_w"][idx]
        dz = self.flight_param_flow(idx, hop.z0, hop.T_f)
        dT = (
            -(np.einsum("ni,nip->np", w_td, dz) + d["dtouchdown_w0"][idx])
            / ((w_td * f_f).sum(1)[:, None])
        )
        dz_td = dz + f_f[:, :, None] * dT[:, None, :]
        # Stance from z_td(theta), then the lift-off time.
        dz = np.einsum("nij,njp->nip", self.stance_flow(idx, hop.T_s), dz_td)
        dz = dz + self.stance_param_flow(idx, hop.z_td, hop.T_s)
        f_s = self.vector_field("stance", idx, hop.z_lo)
        w_lo = self.terms["liftoff_w"][idx]
        dT = (
            -(np.einsum("ni,nip->np", w_lo, dz) + d["dliftoff_w0"][idx])
            / ((w_lo * f_s).sum(1)[:, None])
        )
        return dz + f_s[:, :, None] * dT[:, None, :]

    def _apex_theta(self, hop, t_best, end_flag):
        idx = hop.idx
        d_theta = self.flight_param_flow(idx, hop.z0, t_best)[:, 0, :]
        if end_flag.any():
            f_f = self.vector_field("flight", idx, hop.z_td)
            w = self.terms["touchdown_w"][idx]
            dz = self.flight_param_flow(idx, hop.z0, hop.T_f)
            dT = -(np.einsum("ni,nip->np", w, dz) + self._derivatives()["dtouchdown_w0"][idx])
            dT = dT / (w * f_f).sum(1)[:, None]
            d_theta = d_theta + np.where(end_flag, f_f[:, 0], 0.0)[:, None] * dT
        d_theta[:, _L] -= 1.0  # apex = max x_b - l
        return d_theta

    def embed_theta(self, idx: np.ndarray) -> np.ndarray:
        """``dz0/dtheta`` ``(n, 4, 9)`` of :meth:`embed` at fixed ``u`` (``x_b = x_t + l``)."""
        out = np.zeros((idx.size, 4, len(PARAM_NAMES)))
        out[:, 0, _L] = 1.0
        return out


#: Runs per block of the cached CasADi maps (:func:`_evaluate_blocks`).
_TERMS_BLOCK = 256
_maps = threading.local()


def _block_map(fn):
    """``fn`` mapped over :data:`_TERMS_BLOCK` runs, with its buffer: built once per function
    and thread (constructing a CasADi map costs about 10 us per mapped run, and a buffer must
    not be shared between threads)."""
    cache = getattr(_maps, "cache", None)
    if cache is None:
        cache = _maps.cache = {}
    if id(fn) not in cache:
        mapped = fn.map(_TERMS_BLOCK, "serial")
        cache[id(fn)] = (fn, mapped, mapped.buffer())
    return cache[id(fn)][2]


def _evaluate_blocks(fn, theta: np.ndarray) -> np.ndarray:
    """``fn(theta_i)`` (one dense column output) for every row of ``theta``: ``(N, rows)``,
    evaluated block by block through the cached map (a partial last block repeats a row)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    B = _TERMS_BLOCK
    blocks = -(-n // B)
    padded = np.empty((blocks * B, theta.shape[1]))
    padded[:n] = theta
    padded[n:] = theta[-1] if n else 1.0
    table = np.empty((blocks * B, fn.size1_out(0)))
    buf, evaluate_now = _block_map(fn)
    for k in range(blocks):
        buf.set_arg(0, memoryview(padded[k * B : (k + 1) * B]))
        buf.set_res(0, memoryview(table[k * B : (k + 1) * B]))
        evaluate_now()
    return table[:n]


#: The model's terms the map uses (the first outputs of ``hopper_model().terms``).
MAP_TERMS = (
    "A_flight",
    "b_flight",
    "A_stance",
    "b_stance",
    "touchdown_w",
    "touchdown_w0",
    "liftoff_w",
    "liftoff_w0",
)


@cache
def _map_terms_function():
    """``theta -> `` the :data:`MAP_TERMS` outputs of the model's ``terms`` Function, stacked
    into one column: the model's own expressions (``terms`` called on its symbols), so the
    numbers are those of :func:`hasta_ctrl.model.batch_terms` bit for bit (tested), without
    evaluating the energy terms the simulator also needs."""
    import casadi as ca

    model = hopper_model()
    f = model.terms
    names = list(f.name_out())
    outs = f(model.theta)
    outs = outs if isinstance(outs, list | tuple) else [outs]
    chosen = [outs[names.index(name)] for name in MAP_TERMS]
    sizes = [f.size1_out(names.index(name)) for name in MAP_TERMS]
    return ca.Function("map_terms", [model.theta], [ca.densify(ca.vertcat(*chosen))]), sizes


def _batch_terms(theta: np.ndarray) -> dict[str, np.ndarray]:
    """The :data:`MAP_TERMS` of :func:`hasta_ctrl.model.batch_terms` (the same expressions, the
    same numbers bit for bit), evaluated block by block through one cached map:
    ``batch_terms`` builds a new CasADi map of ``N`` runs per call, whose construction (~10 us
    per run, 0.06 s for the paper grid) costs more than the evaluation."""
    fn, sizes = _map_terms_function()
    table = _evaluate_blocks(fn, theta)
    n = table.shape[0]
    out, start = {}, 0
    for name, size in zip(MAP_TERMS, sizes, strict=True):
        arr = table[:, start : start + size]
        start += size
        if size == 16:
            arr = arr.reshape(n, 4, 4).transpose(0, 2, 1)  # column-major vec -> (N, 4, 4)
        elif size == 1:
            arr = arr[:, 0]
        out[name] = np.ascontiguousarray(arr)
    return out


def _distinct(*arrays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows shared by runs, compared byte for byte over ``arrays`` (each ``(N, ...)``): returns
    ``(inverse, first)`` with ``first`` the first run of each distinct row and ``inverse`` the
    distinct row of every run. Rows are grouped by a 64-bit hash of their bytes, then checked
    byte for byte (on a collision, by sorting the rows' bytes)."""
    n = len(arrays[0])
    key = np.ascontiguousarray(np.column_stack([np.reshape(a, (n, -1)) for a in arrays]))
    words = key.view(np.uint64)
    h = np.full(n, 0xCBF29CE484222325, dtype=np.uint64)
    for j in range(words.shape[1]):  # FNV-style mix, wrapping
        h = (h ^ words[:, j]) * np.uint64(0x100000001B3)
        h ^= h >> np.uint64(29)
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    inverse = inverse.reshape(n)
    if not np.array_equal(words[first][inverse], words):
        rows = key.view(np.dtype((np.void, key.dtype.itemsize * key.shape[1])))[:, 0]
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        inverse = inverse.reshape(n)
    return inverse, first


def _start_error(phase: Phase, z0: np.ndarray) -> np.ndarray:
    """Runs whose closed-form phase does not reproduce its start state (the simulator's check).

    ``phase.state(0) = P0 + 0 (P1 + 0 P2) + Re sum_i C_i e^{lam_i 0}`` is formed without the
    exponentials: ``e^{lam 0} = 1 + 0j`` exactly where ``lam`` is finite, so each term is
    ``Re C_i - 0 Im C_i`` (summed in the same order: the same number up to the sign of a zero,
    and not finite exactly where the exponential form is not)."""
    P, C, lam = phase.P, phase.C, phase.lam
    zero = (lam.real * 0.0 + lam.imag * 0.0).sum(axis=1)  # NaN where a mode is not finite
    state = P[:, :, 0] + 0.0 * (P[:, :, 1] + 0.0 * P[:, :, 2])
    state = state + _modal_sum(C.real - C.imag * 0.0) + zero[:, None]
    err = np.abs(state - z0)
    return ~(err <= PHASE_START_TOL + 1e-12 * np.abs(z0)).all(axis=1)


def _sinhc(x: np.ndarray) -> np.ndarray:
    """``sinh(x) / x`` (complex), 1 at 0, by its series near 0."""
    small = np.abs(x) < 1e-4
    safe = np.where(small, 1.0, x)
    return np.where(small, 1.0 + x * x / 6.0, np.sinh(safe) / safe)


def _expm_and_frechet(A: np.ndarray, dA: np.ndarray, s: np.ndarray):
    """``e^{A s}`` ``(n, k, k)`` and its derivatives ``L[..., p] = d e^{A s} / d theta_p`` for
    ``dA[..., p] = dA / d theta_p``, from the eigendecomposition of ``A`` (diagonalizable: the
    modal bases have checked its conditioning): ``L = V ((V^-1 dA V) o F) V^-1`` with
    ``F_ij = s e^{(lam_i + lam_j) s / 2} sinhc((lam_i - lam_j) s / 2)``."""
    lam, V = np.linalg.eig(A)
    V = V.astype(complex)
    Vinv = np.linalg.inv(V)
    sl = lam * s[:, None]
    E = ((V * np.exp(sl)[:, None, :]) @ Vinv).real
    mid = 0.5 * (sl[:, :, None] + sl[:, None, :])
    half = 0.5 * (sl[:, :, None] - sl[:, None, :])
    F = s[:, None, None] * np.exp(mid) * _sinhc(half)
    X = np.einsum("nij,njkp,nkl->nilp", Vinv, dA, V)
    L = np.einsum("nij,njkp,nkl->nilp", V, X * F[..., None], Vinv).real
    return E, L


@cache
def _derivative_functions():
    """CasADi Functions ``theta -> terms`` for the parameter Jacobians, from the model's own
    expressions: ``dA/dtheta`` and ``db/dtheta`` of stance; the flight split ``y = T z`` (centre
    of mass and leg length) with ``A_rel``, ``b_rel``, ``a_cm`` and their Jacobians; the guards'
    offsets' Jacobians."""
    import casadi as ca

    m = hopper_model()
    z, th = m.z, m.theta
    zero = ca.SX.zeros(4)
    A_s = ca.jacobian(m.f_stance_expr, z)
    b_s = ca.substitute(m.f_stance_expr, z, zero)
    A_f = ca.jacobian(m.f_flight_expr, z)
    b_f = ca.substitute(m.f_flight_expr, z, zero)
    m_b, m_t = th[PARAM_NAMES.index("m_b")], th[PARAM_NAMES.index("m_t")]
    M = m_b + m_t
    T = ca.SX(4, 4)
    T[0, 0], T[0, 2], T[1, 1], T[1, 3] = m_b / M, m_t / M, m_b / M, m_t / M
    T[2, 0], T[2, 2], T[3, 1], T[3, 3] = 1, -1, 1, -1
    Tinv = ca.SX(4, 4)
    Tinv[0, 0], Tinv[0, 2], Tinv[1, 1], Tinv[1, 3] = 1, m_t / M, 1, m_t / M
    Tinv[2, 0], Tinv[2, 2], Tinv[3, 1], Tinv[3, 3] = 1, -m_b / M, 1, -m_b / M
    Ay = ca.mtimes([T, A_f, Tinv])
    by = ca.mtimes(T, b_f)
    A_rel, b_rel, a_cm = Ay[2:, 2:], by[2:], by[1]
    g_td = ca.substitute(m.guard_touchdown(z, th), z, zero)
    g_lo = ca.substitute(m.guard_liftoff(z, th), z, zero)

    def shape(expr):
        return () if expr.numel() == 1 else (expr.size1(),) if expr.size2() == 1 else expr.shape

    parts = []  # (name, expression, shape of the term, whether it is a Jacobian)
    for name, expr in (
        ("A_stance", A_s),
        ("b_stance", b_s),
        ("T", T),
        ("Tinv", Tinv),
        ("A_rel", A_rel),
        ("b_rel", b_rel),
        ("a_cm", a_cm),
        ("touchdown_w0", g_td),
        ("liftoff_w0", g_lo),
    ):
        if name in ("T", "Tinv", "A_rel", "b_rel", "a_cm"):
            parts.append((name, ca.vec(expr), shape(expr), False))
        parts.append(("d" + name, ca.vec(ca.jacobian(ca.vec(expr), th)), shape(expr), True))
    stacked = ca.Function(
        "derivative_terms", [th], [ca.densify(ca.vertcat(*(e for _, e, _, _ in parts)))]
    )
    layout = [(name, e.numel(), shp, jac) for name, e, shp, jac in parts]
    return stacked, layout


def _derivative_terms(theta: np.ndarray) -> dict[str, np.ndarray]:
    """Numeric parameter-derivative terms for a batch ``theta`` ``(N, 9)`` (see
    :func:`_derivative_functions`): square matrices ``(N, k, k)``, their Jacobians
    ``(N, k, k, 9)``, vectors ``(N, k)`` and theirs ``(N, k, 9)``, scalars ``(N,)`` and theirs
    ``(N, 9)``."""
    fn, layout = _derivative_functions()
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n, p = theta.shape
    table = _evaluate_blocks(fn, theta)
    out, start = {}, 0
    for name, size, shape, jac in layout:
        arr = table[:, start : start + size]
        start += size
        if jac:  # vec of an (entries, p) Jacobian, column-major: (n, p, entries) -> (n, entries, p)
            arr = arr.reshape(n, p, size // p).transpose(0, 2, 1)
            if len(shape) == 2:  # entries are vec(matrix), column-major
                arr = arr.reshape(n, shape[1], shape[0], p).transpose(0, 2, 1, 3)
            elif shape == ():
                arr = arr[:, 0, :]
        elif len(shape) == 2:
            arr = arr.reshape(n, shape[1], shape[0]).transpose(0, 2, 1)
        elif shape == ():
            arr = arr[:, 0]
        out[name] = np.ascontiguousarray(arr)
    return out
