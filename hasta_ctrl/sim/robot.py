"""The robot's physics, solved exactly: contact and actuation as separate modes.

Definitions: ``docs/model.md`` ("The robot physics"); equations:
:class:`hasta_ctrl.model.RobotModel` (the CasADi model is the single source of the matrices,
guards, energies and state maps used here).

State ``z = [x_b, v_b, x_t, v_t, r, v_r]`` (``r`` the plate height). Four affine modes,
``(contact, tendon)`` in {free, contact} x {retracted, released}. Each phase is solved in closed
form from the model's ``A, b`` with the bases of :mod:`hasta_ctrl.sim.modal`:

* free: the hopper's 4x4 block is a flight (centre-of-mass parabola plus a damped leg oscillator
  about the tendon's rest length, :class:`~hasta_ctrl.sim.modal.FlightBasis`) and the plate relaxes
  on its own (``r = r0 e^{-kappa s}``, ``kappa = k_g / d_g``, for a massless plate; a damped
  oscillator about 0 for a plate mass);
* contact: the hopper's 4x4 block is a stance with toe mass ``m_t + m_p``
  (:class:`~hasta_ctrl.sim.modal.StanceBasis`) and the plate rows copy the toe's.

The model's matrices are checked to have exactly this block structure (a run whose matrices do
not is ``numerical``). Every phase is written with 6 states; each run's modes are packed in a
fixed order (free: the leg's, then the plate's) and modal columns that are zero in every run of
a call are dropped: a zero term changes no sum, so a run's numbers never depend on the batch.

Events, each found by the certified search of :mod:`hasta_ctrl.sim.events`:

* contact start: ``x_t - r`` falls through 0 (free phases);
* contact end: the plate's force on the toe ``F_c`` falls through 0 (contact phases); a contact
  phase that starts with ``F_c <= 0`` (a grazing touch, or a plate mass that cannot follow a
  retraction) ends at once;
* the tendon's timer (released -> retracted ``liftoff_delay_s`` after the release) and the limits.

A free phase that starts at a contact end starts at a root of ``g = x_t - r`` of order ``k``
(``g = g' = 0`` there, and ``g'' = 0`` too with a plate mass after a contact of positive
duration, since toe and plate then have equal accelerations): :func:`separation_start` bounds
``g >= g^(k)(0) s^k / k! - M_{k+1} s^{k+1} / (k+1)!`` (``M_{k+1}`` bounds ``|g^(k+1)|`` for all
``s >= 0``, as in the event search) and starts the search where that bound is provably positive.
The first ``~1e-12 s`` (where the event's own rounding lives) are not searched: a dip there of
less than ``1e-20 m`` is not a contact.

Hops, apexes, statuses and the energy account: see :func:`simulate_robot`.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from hasta_ctrl.model import CONTACT, FREE, RELEASED, RETRACTED, robot_terms, robot_theta
from hasta_ctrl.sim._compiled import FlightArrays, StanceArrays, pointer, select
from hasta_ctrl.sim.events import first_crossing, maximum_on_interval
from hasta_ctrl.sim.modal import (
    FlightBasis,
    Functional,
    Phase,
    StanceBasis,
    _eig,
    _mv,
    rebased_flight,
    rebased_stance,
    run_rows,
)

__all__ = [
    "ROBOT_HOP_FIELDS",
    "RobotBases",
    "Engine",
    "PhasePlan",
    "separation_start",
    "robot_release_state",
    "simulate_robot",
    "GUARD",
    "TIMER",
    "LIMIT",
]

N_STATES = 6
#: Most modes a robot-physics phase has (free: leg 2 + plate 2; contact: 4).
N_MAX_MODES = 4
_PAD_LAM = -1.0 + 0.0j
#: Event kinds of a planned phase.
GUARD, TIMER, LIMIT = 0, 1, 2
#: A closed-form phase must reproduce its start state to this (as the paper physics).
PHASE_START_TOL = 1e-9
#: Most phases in one hop before a run is called numerical (chattering contacts).
MAX_PHASES_PER_HOP = 400
#: A free phase cut (by a command or a parameter change) inside its certified separation start
#: whose toe is this far above the plate [m] starts the next phase with a plain search: far
#: above the rounding of a separation (~1e-18 m), where ``g = x_t - r`` starts at a root.
SEPARATED_M = 1e-12

#: Per-hop records of the robot physics (arrays ``(N, max_hops + 1)``; column 0 is the release
#: interval, from release to the first touchdown, which is not a hop).
ROBOT_HOP_FIELDS = (
    "t_start_s",
    "t_touchdown_s",
    "t_liftoff_s",
    "t_retract_s",
    "apex_m",
    "toe_clearance_m",
    "hop_duration_s",
    "contact_duration_s",
    "n_contacts",
    "retracted_in_contact",
    "E_mech_start_J",
    "E_tendon_release_J",
    "E_tendon_retract_J",
    "E_impact_J",
    "E_leg_damper_J",
    "E_ground_damper_J",
    "E_plate_end_J",
)


def _pattern(terms, key: str, kind: str):
    """The entries of a model matrix that are non-zero in some run of the batch (cached)."""
    name = f"{key}_{kind}_pattern"
    if name not in terms:
        if kind == "H":
            nz = (terms[key + "_H"] != 0).any(axis=0)
            pairs = [(i, j) for i in range(N_STATES) for j in range(i, N_STATES) if nz[i, j]]
            lin = [i for i in range(N_STATES) if (terms[key + "_h"][:, i] != 0).any()]
            terms[name] = (pairs, lin)
        else:
            nz = (terms[key + "_A"] != 0).any(axis=0)
            terms[name] = [[j for j in range(N_STATES) if nz[i, j]] for i in range(N_STATES)]
    return terms[name]


def _quad(terms, key, idx, z):
    """The model's quadratic ``z.H.z/2 + h.z + e0`` for runs ``idx`` at states ``z``, summed
    term by term in a fixed order over the entries that are non-zero somewhere in the batch
    (a zero entry adds an exact zero, so a run's value does not depend on the batch)."""
    H, h = terms[key + "_H"], terms[key + "_h"]
    pairs, lin = _pattern(terms, key, "H")
    out = terms[key + "_e0"][idx].copy()
    for i, j in pairs:
        coef = H[idx, i, j] * (0.5 if i == j else 1.0)
        out += coef * z[:, i] * z[:, j]
    for i in lin:
        out += h[idx, i] * z[:, i]
    return out


def _affine_map(terms, key, idx, z):
    """The model's state map ``A z + b`` (``impact``, ``separate``) for runs ``idx`` (a fixed
    order over the batch's non-zero entries, as :func:`_quad`)."""
    A, b = terms[key + "_A"], terms[key + "_b"]
    out = b[idx].copy()
    for i, cols in enumerate(_pattern(terms, key, "A")):
        for j in cols:
            out[:, i] += A[idx, i, j] * z[:, j]
    return out


class RobotBases:
    """Per-batch constants of the robot physics: the model's terms, the four hopper bases and
    the plate's. ``ok`` flags the runs that can be solved; ``reason`` says why not."""

    def __init__(self, theta: np.ndarray, like: RobotBases | None = None):
        """``like``: bases of the same batch size whose runs differ at most in the rest length
        (``E_in``): where a mode's matrix is the same, its eigendecomposition is reused, the
        numbers being those of a build without ``like`` (``modal.rebased_flight``)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        self.theta = theta
        self.terms = t = robot_terms(theta)
        n = theta.shape[0]
        self.n = n
        m_b, m_t, m_p = theta[:, 0], theta[:, 1], theta[:, 9]
        self.l = theta[:, 2].copy()
        self.m_p = m_p.copy()
        finite = np.ones(n, dtype=bool)
        split = np.ones(n, dtype=bool)
        for name in ("free_retracted", "free_released", "contact_retracted", "contact_released"):
            A, b = t[name + "_A"], t[name + "_b"]
            finite &= np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
            split &= ~(A[:, :4, 4:] != 0).any(axis=(1, 2))
            if name.startswith("free"):
                split &= ~(A[:, 4:, :4] != 0).any(axis=(1, 2)) & ~(b[:, 4:] != 0).any(axis=1)
            else:
                split &= (A[:, 4:, :] == A[:, 2:4, :]).all(axis=(1, 2))
                split &= (b[:, 4:] == b[:, 2:4]).all(axis=1)
        plate_A = t["free_retracted_A"][:, 4:, 4:]
        split &= (plate_A == t["free_released_A"][:, 4:, 4:]).all(axis=(1, 2))
        # The tendon changes only the rest length, i.e. b: the released modes reuse the
        # retracted modes' eigendecompositions (when the model's A are identical) and solve
        # only for their own equilibria; so do the retracted modes those of ``like``.
        fl_A, fl_b = t["free_retracted_A"][:, :4, :4], t["free_retracted_b"][:, :4]
        st_A, st_b = t["contact_retracted_A"][:, :4, :4], t["contact_retracted_b"][:, :4]
        like = like if like is not None and like.n == n else None
        if like is not None:
            like_fl_A = like.terms["free_retracted_A"][:, :4, :4]
            like_st_A = like.terms["contact_retracted_A"][:, :4, :4]
            fr = rebased_flight(like.flight[0], like_fl_A, fl_A, fl_b, m_b, m_t)
            sr = rebased_stance(like.stance[0], like_st_A, st_A, st_b)
        else:
            fr, sr = FlightBasis(fl_A, fl_b, m_b, m_t), StanceBasis(st_A, st_b)
        rel = "free_released", "contact_released"
        self.flight = (
            fr,
            rebased_flight(
                fr,
                fl_A,
                t[rel[0] + "_A"][:, :4, :4],
                t[rel[0] + "_b"][:, :4],
                m_b,
                m_t,
                "released flight",
            ),
        )
        self.stance = (
            sr,
            rebased_stance(
                sr, st_A, t[rel[1] + "_A"][:, :4, :4], t[rel[1] + "_b"][:, :4], "released contact"
            ),
        )
        # The plate while free: massless -> one real mode -kappa (or frozen with d_g = 0);
        # with a mass -> a 2x2 oscillator about 0 (decomposed like the other modes).
        self.massive = m_p > 0
        self.kappa = np.where(self.massive, 0.0, -plate_A[:, 0, 0])
        if (
            like is not None
            and np.array_equal(like.terms["free_retracted_A"][:, 4:, 4:], plate_A)
            and np.array_equal(like.massive, self.massive)
        ):
            lam, V, Vinv = like.plate_lam, like.plate_V, like.plate_Vinv
            plate_ok = like.plate_eig_ok
        else:
            safe = np.where(self.massive[:, None, None], plate_A, -np.eye(2))
            lam, V, Vinv, plate_ok = _eig(safe)
        self.plate_eig_ok = plate_ok
        growing = plate_ok & (lam.real > 1e-9).any(axis=1)
        self.plate_lam, self.plate_V, self.plate_Vinv = lam, V, Vinv
        plate_ok = (plate_ok & ~growing) | ~self.massive
        plate_ok &= np.isfinite(self.kappa) & (self.kappa >= 0)

        reason = np.full(n, "", dtype=object)
        for basis in (self.stance[1], self.stance[0], self.flight[1], self.flight[0]):
            reason = np.where(basis.ok, reason, basis.reason)
        reason[~plate_ok] = "plate mode near-defective, unstable or not finite"
        reason[finite & ~split] = "robot modes do not split into hopper and plate"
        reason[~finite] = "robot modes not finite (extreme parameters)"
        self.reason = reason
        self.ok = (
            finite
            & split
            & plate_ok
            & self.flight[0].ok
            & self.flight[1].ok
            & self.stance[0].ok
            & self.stance[1].ok
        )

    def row(self, i: int) -> RobotBases:
        """Run ``i`` alone, equal to ``RobotBases(theta[i])`` (``modal.run_rows``): building
        many runs at once and cutting them costs a fraction of building each alone."""
        out = object.__new__(RobotBases)
        out.__dict__.update(run_rows(vars(self), i))
        out.terms = run_rows(self.terms, i)
        out.flight = tuple(b.row(i) for b in self.flight)
        out.stance = tuple(b.row(i) for b in self.stance)
        out.n = 1
        return out

    # -- closed-form phases -------------------------------------------------------------------
    def phase(self, idx: np.ndarray, contact: np.ndarray, tendon: np.ndarray, z0) -> Phase:
        """The exact phase of runs ``idx`` in modes ``(contact, tendon)`` from states ``z0``
        ``(n, 6)``: a :class:`~hasta_ctrl.sim.modal.Phase` with 6 states. Each run's modes are
        packed in a fixed order (free: the leg's, then the plate's; contact: the stance's),
        and modal columns that are zero in every run are dropped; a zero term changes no sum,
        so a run's numbers do not depend on the batch it is in."""
        n = len(idx)
        kernel = select("auto", N_MAX_MODES)
        if kernel is not None and kernel.robot_phase is not None:
            return self._phase_compiled(kernel, idx, contact, tendon, z0)
        parts = []
        for c in (FREE, CONTACT):
            for s in (RETRACTED, RELEASED):
                sel = (contact == c) & (tendon == s)
                if sel.any():
                    ii, zz = idx[sel], z0[sel]
                    parts.append(
                        (sel, *(self._free(ii, s, zz) if c == FREE else self._contact(ii, s, zz)))
                    )
        if len(parts) == 1:
            _, P, C, lam = parts[0]
        else:
            m = max(part[2].shape[2] for part in parts)
            P = np.empty((n, N_STATES, 3))
            C = np.zeros((n, N_STATES, m), dtype=complex)
            lam = np.full((n, m), _PAD_LAM)
            for sel, Ps, Cs, ls in parts:
                k = Cs.shape[2]
                P[sel], C[sel, :, :k], lam[sel, :k] = Ps, Cs, ls
        used = (C != 0).any(axis=(0, 1))
        if not used.all():
            used[0] |= not used.any()  # keep one column
            C, lam = C[:, :, used], lam[:, used]
        return Phase(P=P, C=C, lam=lam)

    def _kernel_arrays(self):
        """The bases' arrays for the compiled phase kernel (contiguous, built once)."""
        if getattr(self, "_karrays", None) is None:

            def c(x, dtype=float):
                return np.ascontiguousarray(x, dtype=dtype)

            keep, fl, st = [], [], []
            for fb in self.flight:
                arrs = [c(fb.T), c(fb.Tinv), c(fb.q_eq), c(fb.a_cm)]
                arrs += [c(fb.W, complex), c(fb.Vinv_rel, complex), c(fb.lam, complex)]
                keep += arrs
                fl.append(FlightArrays(*(pointer(a) for a in arrs)))
            for sb in self.stance:
                arrs = [c(sb.V, complex), c(sb.Vinv, complex), c(sb.lam, complex), c(sb.z_eq)]
                keep += arrs
                st.append(StanceArrays(*(pointer(a) for a in arrs)))
            plate = [
                self.massive.astype(np.uint8),
                c(self.kappa),
                c(self.plate_V, complex),
                c(self.plate_Vinv, complex),
                c(self.plate_lam, complex),
            ]
            keep += plate
            self._karrays = (
                keep,
                (FlightArrays * 2)(*fl),
                (StanceArrays * 2)(*st),
                [pointer(a) for a in plate],
                self.flight[0].lam.shape[1],
                self.stance[0].lam.shape[1],
                self.plate_lam.shape[1],
            )
        return self._karrays

    def _phase_compiled(self, kernel, idx, contact, tendon, z0) -> Phase:
        _keep, fl, st, plate_ptrs, mf, ms, mp = self._kernel_arrays()
        n = len(idx)
        m_free = mf + (mp if self.massive.any() else 1)
        M = max(m_free, ms)
        P = np.empty((n, N_STATES, 3))
        C = np.empty((n, N_STATES, M), dtype=complex)
        lam = np.empty((n, M), dtype=complex)
        # Every array handed to the kernel is held by a name until the call returns.
        idx_c = np.ascontiguousarray(idx, dtype=np.int64)
        z0_c = np.ascontiguousarray(z0, dtype=float)
        contact_c = np.ascontiguousarray(contact, dtype=np.uint8)
        tendon_c = np.ascontiguousarray(tendon, dtype=np.int8)
        kernel.robot_phase(
            n,
            pointer(idx_c),
            pointer(z0_c),
            pointer(contact_c),
            pointer(tendon_c),
            ctypes.addressof(fl),
            mf,
            ctypes.addressof(st),
            ms,
            *plate_ptrs,
            mp,
            M,
            pointer(P),
            pointer(C),
            pointer(lam),
        )
        return Phase(P=P, C=C, lam=lam)

    def _free(self, ii, s, zz):
        k = len(ii)
        fl = self.flight[s].start(ii, zz[:, :4])
        m = fl.lam.shape[1]
        massive = self.massive[ii]
        m_plate = self.plate_lam.shape[1] if massive.any() else 1
        P = np.zeros((k, N_STATES, 3))
        C = np.zeros((k, N_STATES, m + m_plate), dtype=complex)
        lam = np.full((k, m + m_plate), _PAD_LAM)
        P[:, :4], C[:, :4, :m], lam[:, :m] = fl.P, fl.C, fl.lam
        kappa = self.kappa[ii]
        relaxing = ~massive & (kappa > 0)
        frozen = ~massive & (kappa == 0)
        if relaxing.any():  # r = r0 e^{-kappa s}, v_r = v_r0 e^{-kappa s}
            C[relaxing, 4, m] = zz[relaxing, 4]
            C[relaxing, 5, m] = zz[relaxing, 5]
            lam[relaxing, m] = -kappa[relaxing]
        if frozen.any():
            P[frozen, 4, 0] = zz[frozen, 4]
            P[frozen, 5, 0] = zz[frozen, 5]
        if massive.any():
            jj = ii[massive]
            gamma = _mv(self.plate_Vinv[jj], zz[massive, 4:6])
            C[massive, 4:6, m:] = self.plate_V[jj] * gamma[:, None, :]
            lam[massive, m:] = self.plate_lam[jj]
        return P, C, lam

    def _contact(self, ii, s, zz):
        st = self.stance[s].start(ii, zz[:, :4])
        P = np.concatenate([st.P, st.P[:, 2:4]], axis=1)
        C = np.concatenate([st.C, st.C[:, 2:4]], axis=1)
        return P, C, st.lam

    # -- model pieces ---------------------------------------------------------------------------
    def guard_weights(self, idx, contact, tendon):
        """Per-run guard ``w, w0``: ``x_t - r`` (free) or the contact force ``F_c`` (contact)."""
        t = self.terms
        w = t["contact_start_w"][idx].copy()
        w0 = t["contact_start_w0"][idx].copy()
        for s, name in ((RETRACTED, "retracted"), (RELEASED, "released")):
            sel = contact & (tendon == s)
            if sel.any():
                w[sel] = t[f"contact_force_{name}_w"][idx[sel]]
                w0[sel] = t[f"contact_force_{name}_w0"][idx[sel]]
        return w, w0

    def energy(self, idx, tendon, z):
        """Total mechanical energy (hopper and plate) at the tendon's rest length."""
        out = np.empty(len(idx))
        for s, name in ((RETRACTED, "retracted"), (RELEASED, "released")):
            sel = tendon == s
            if sel.any():
                out[sel] = _quad(self.terms, f"energy_{name}", idx[sel], z[sel])
        return out


def separation_start(fn: Functional, order: np.ndarray, s_max: np.ndarray):
    """Where the search for the next contact may start in a free phase that begins at a
    contact end, ``g = x_t - r`` having a root of order ``order`` (2 or 3) at ``s = 0``.

    With ``d_j = g^(j)(0)`` and ``M = sum_i |a_i| |lam_i|^{k+1}`` (``>= |g^(k+1)(s)|`` for all
    ``s >= 0``; the polynomial part has degree 2 < k + 1), Taylor's theorem gives
    ``g(s) >= d_k s^k / k! - M s^{k+1} / (k+1)! + sum_{j<k} d_j s^j / j!``. At
    ``h = (k+1) d_k / (2 M)`` the first two terms are ``d_k h^k / (2 k!)`` (and positive on
    ``(0, h]``); the search starts at ``min(h, s_max)``. Returns ``(s0, ok)``; ``ok`` is False
    where ``d_k <= 0`` (a tangent contact end) or where the negative parts of the lower terms
    ``d_j, j < k`` (rounding at a contact end) are not small against the bound. (The phase may
    also start a little after the separation, e.g. at a timer inside the certified zone; its
    positive ``d_0, d_1`` only help.)
    """
    c, a, lam = fn.c, fn.a, fn.lam
    k = np.asarray(order)
    lam2 = lam * lam
    d0 = c[:, 0] + a.real.sum(axis=1)
    d1 = c[:, 1] + (a * lam).real.sum(axis=1)
    d2 = 2.0 * c[:, 2] + (a * lam2).real.sum(axis=1)
    d3 = (a * lam2 * lam).real.sum(axis=1)
    abs_a, abs_l = np.abs(a), np.abs(lam)
    M3 = (abs_a * abs_l**3).sum(axis=1)
    M4 = (abs_a * abs_l**4).sum(axis=1)
    dk = np.where(k == 3, d3, d2)
    M = np.where(k == 3, M4, M3)
    fact = np.where(k == 3, 6.0, 2.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        h = np.where(M > 0, (k + 1) * dk / (2.0 * M), np.inf)
        h = np.minimum(h, s_max)
        main = dk * h**k / (2.0 * fact)
        neg0, neg1, neg2 = np.maximum(-d0, 0.0), np.maximum(-d1, 0.0), np.maximum(-d2, 0.0)
        noise = neg0 + neg1 * h + np.where(k == 3, 0.5 * neg2 * h * h, 0.0)
    ok = (dk > 0) & np.isfinite(h) & (main > noise)
    return np.where(ok, h, 0.0), ok


@dataclass
class PhasePlan:
    """The planned phases of runs ``idx``: the closed form, the guard, its first crossing."""

    idx: np.ndarray
    phase: Phase
    guard: Functional
    s0: np.ndarray  # where the guard search started (> 0 after a contact end)
    s_event: np.ndarray  # guard crossing time since phase start (NaN if none before s_max)
    found: np.ndarray
    s_max: np.ndarray
    bad: np.ndarray  # (n,) object: "" or why the phase cannot be trusted


def _start_error(phase: Phase, z0: np.ndarray) -> np.ndarray:
    """Runs whose closed-form phase does not reproduce its start state (a precision check)."""
    with np.errstate(over="ignore", invalid="ignore"):
        err = np.abs(phase.P[:, :, 0] + phase.C.real.sum(axis=2) - z0)
        tol = PHASE_START_TOL + 1e-12 * np.abs(z0)
        return ~(err <= tol).all(axis=1)


@dataclass
class Ended:
    """What :meth:`Engine.end` did to runs ``idx`` (masks over ``idx``)."""

    idx: np.ndarray
    contact_start: np.ndarray
    contact_end: np.ndarray
    touchdown: np.ndarray  # contact starts while retracted: a hop was recorded
    closed_hop: np.ndarray  # index of the hop recorded at a touchdown (-1 elsewhere)
    stuck: np.ndarray  # the maximum search could not decide
    broken: np.ndarray  # end state not finite


class Engine:
    """Per-run state of the robot physics and its phase-by-phase stepping (batched); shared by
    :func:`simulate_robot` and :class:`hasta_ctrl.sim.plant.Plant`, so that both give the same
    numbers.

    State over the batch's runs: phase start time ``t0`` and state ``z0`` ``(n, 6)``,
    ``contact`` (bool), ``tendon`` (0 retracted, 1 released), ``sep`` (the order of the root of
    ``x_t - r`` at a free phase's start: 0, 2 or 3), the built-in controller's retraction time
    ``t_due`` (inf when none), the limit ``t_limit`` (contact: a retraction plus
    ``stance_limit_s``; free and retracted: the last lift-off plus ``flight_limit_s``), and the
    per-hop :class:`HopLedger`. :meth:`plan` solves the current phases and finds their guard
    crossings; :meth:`end` ends them (maxima, damper integrals, end states, the contact
    transitions, the hop records); :meth:`switch_tendon` releases or retracts at ``t0``.
    ``builtin``: the built-in controller (release at a touchdown, retraction ``delay_s`` later);
    without it the tendon moves only when told to.
    """

    def __init__(
        self,
        bases: RobotBases,
        z0: np.ndarray,
        *,
        delay_s: float = 0.150,
        stance_limit_s: float = 1.0,
        flight_limit_s: float = 10.0,
        hop_limit: int = 300,
        toe_clearance: bool = True,
        builtin: bool = True,
    ):
        n = bases.n
        self.bases = bases
        self.z0 = np.array(z0, dtype=float).reshape(n, N_STATES)
        self.t0 = np.zeros(n)
        self.contact = np.zeros(n, dtype=bool)
        self.tendon = np.zeros(n, dtype=np.int8)
        self.sep = np.zeros(n, dtype=np.int8)
        self.t_due = np.full(n, np.inf)
        self.t_limit = np.full(n, float(flight_limit_s))
        self.t_free_start = np.zeros(n)
        self.delay_s = float(delay_s)
        self.stance_limit_s = float(stance_limit_s)
        self.flight_limit_s = float(flight_limit_s)
        self.toe_clearance = toe_clearance
        self.builtin = builtin
        self.ledger = HopLedger(n, hop_limit, toe_clearance)
        every = np.arange(n)
        self.ledger.start(every, self.t0, bases.energy(every, self.tendon, self.z0), self.z0[:, 0])

    def stop_time(self, idx: np.ndarray) -> np.ndarray:
        """The earlier of the retraction time and the limit, per run."""
        return np.minimum(self.t_due[idx], self.t_limit[idx])

    def plan(self, idx: np.ndarray, s_max: np.ndarray) -> PhasePlan:
        """Solve the current phases of runs ``idx`` and search their guards on ``(s0, s_max]``
        (``s0`` is 0, or the certified separation start after a contact end). Uses the fused
        compiled kernel when built (the same algorithm as the NumPy path below)."""
        b = self.bases
        z0 = self.z0[idx]
        contact, tendon = self.contact[idx], self.tendon[idx]
        phase = b.phase(idx, contact, tendon, z0)
        n = len(idx)
        kernel = select("auto", phase.lam.shape[1])
        if kernel is not None and kernel.robot_plan is not None:
            return self._plan_compiled(kernel, idx, phase, z0, contact, tendon, s_max)
        bad = np.full(n, "", dtype=object)
        bad[_start_error(phase, z0)] = "closed-form phase lost precision (extreme parameters)"
        w, w0 = b.guard_weights(idx, contact, tendon)
        guard = _functional(phase, w, w0)
        g0 = guard.value(np.zeros(n))
        s0 = np.zeros(n)
        sep = self.sep[idx]
        starting = ~contact & (sep > 0)
        if starting.any():
            j = np.flatnonzero(starting)
            h, ok = separation_start(_take(guard, j), sep[j], s_max[j])
            s0[j] = h
            bad[j[~ok]] = "contact end tangent to the plate (separation undecidable)"
        bad[~contact & (sep == 0) & ~(g0 > 0)] = "toe at or below the plate at a free-phase start"
        s_event, found, stuck = first_crossing(guard, s0, s_max, -1)
        bad[stuck] = "contact search did not converge (tangency)"
        at_once = contact & ~(g0 > 0)  # no force left at the start: the contact ends at once
        s_event = np.where(at_once, 0.0, s_event)
        found = (found | at_once) & (bad == "")
        s_event = np.where(found, s_event, np.nan)
        s_max = np.asarray(s_max, dtype=float)
        return PhasePlan(idx, phase, guard, s0, s_event, found, s_max, bad)

    def _plan_compiled(self, kernel, idx, phase, z0, contact, tendon, s_max) -> PhasePlan:
        n, m = len(idx), phase.lam.shape[1]
        w, w0 = self.bases.guard_weights(idx, contact, tendon)
        P = np.ascontiguousarray(phase.P)
        C = np.ascontiguousarray(phase.C)
        lam = np.ascontiguousarray(phase.lam)
        args = [
            P,
            C,
            lam,
            np.ascontiguousarray(z0),
            np.ascontiguousarray(w),
            np.ascontiguousarray(w0),
            np.ascontiguousarray(self.sep[idx]),
            np.ascontiguousarray(contact.astype(np.uint8)),
            np.array(np.broadcast_to(np.asarray(s_max, dtype=float), (n,))),
        ]
        gc, ga = np.empty((n, 3)), np.empty((n, m), dtype=complex)
        s0, s_event = np.empty(n), np.empty(n)
        found, code = np.empty(n, dtype=np.uint8), np.empty(n, dtype=np.uint8)
        kernel.robot_plan(
            n,
            m,
            *(pointer(x) for x in args),
            1e-14,
            2000,
            *(pointer(x) for x in (gc, ga, s0, s_event, found, code)),
        )
        bad = _PLAN_CODES[code]
        guard = Functional(c=gc, a=ga, lam=lam)
        return PhasePlan(idx, phase, guard, s0, s_event, found.astype(bool), args[-1], bad)

    def finish(self, plan: PhasePlan, duration: np.ndarray):
        """The planned phases' summaries over ``[0, duration]``: ``(z_end, xb_max, xt_max,
        e_leg, e_plate, stuck)`` (``xt_max`` NaN in contact or without toe clearance). Uses
        the fused compiled kernel when built (the same algorithms as the NumPy path below)."""
        b, idx, phase = self.bases, plan.idx, plan.phase
        n = len(idx)
        T = np.where(np.isfinite(duration), duration, 0.0)
        kernel = select("auto", phase.lam.shape[1])
        if kernel is not None and kernel.robot_finish is not None:
            return self._finish_compiled(kernel, plan, T)
        free = ~self.contact[idx]
        pos, vel, durations = [_row(phase, 0)], [_row(phase, 1)], [T]
        fj = np.flatnonzero(free) if self.toe_clearance else np.zeros(0, dtype=int)
        if fj.size:
            sub = phase.subset(fj)
            pos.append(_row(sub, 2))
            vel.append(_row(sub, 3))
            durations.append(T[fj])
        best, stuck = maximum_on_interval(_stack(pos), _stack(vel), np.concatenate(durations))
        xb_max = best[:n]
        xt_max = np.full(n, np.nan)
        xt_max[fj] = best[n:]
        t = b.terms
        leg = _functional(phase, t["leg_rate_w"][idx], t["leg_rate_w0"][idx])
        plate = _functional(phase, t["plate_rate_w"][idx], t["plate_rate_w0"][idx])
        sq = _stack([leg, plate]).integral_of_square(np.concatenate([T, T]))
        e_leg = t["leg_damping"][idx] * sq[:n]
        e_plate = t["plate_damping"][idx] * sq[n:]
        z_end = phase.state(T)
        stuck_any = stuck[:n].copy()
        stuck_any[fj] |= stuck[n:]
        return z_end, xb_max, xt_max, e_leg, e_plate, stuck_any

    def _finish_compiled(self, kernel, plan: PhasePlan, T):
        t, idx, phase = self.bases.terms, plan.idx, plan.phase
        n, m = len(idx), phase.lam.shape[1]
        toe = ~self.contact[idx] & self.toe_clearance
        args = [
            np.ascontiguousarray(phase.P),
            np.ascontiguousarray(phase.C),
            np.ascontiguousarray(phase.lam),
            np.ascontiguousarray(T, dtype=float),
            toe.astype(np.uint8),
            np.ascontiguousarray(t["leg_rate_w"][idx]),
            np.ascontiguousarray(t["plate_rate_w"][idx]),
            np.ascontiguousarray(t["leg_damping"][idx]),
            np.ascontiguousarray(t["plate_damping"][idx]),
        ]
        z_end = np.empty((n, N_STATES))
        out = [np.empty(n) for _ in range(4)]
        stuck = np.empty(n, dtype=np.uint8)
        kernel.robot_finish(
            n,
            m,
            *(pointer(x) for x in args),
            1e-14,
            2000,
            pointer(z_end),
            *(pointer(x) for x in out),
            pointer(stuck),
        )
        xb_max, xt_max, e_leg, e_plate = out
        return z_end, xb_max, xt_max, e_leg, e_plate, stuck.astype(bool)

    def end(self, plan: PhasePlan, T: np.ndarray, t_end: np.ndarray, guard: np.ndarray) -> Ended:
        """End the phases of ``plan`` after durations ``T`` (at absolute times ``t_end``);
        ``guard`` marks the runs whose phase ended at its guard crossing (a contact start or
        end), the others (a timer, a command, a limit) keep their mode."""
        b, led, terms = self.bases, self.ledger, self.bases.terms
        idx = plan.idx
        z_end, xb_max, xt_max, e_leg, e_plate, stuck = self.finish(plan, T)
        contact, tendon = self.contact[idx].copy(), self.tendon[idx].copy()
        led.add_phase(idx, contact, T, xb_max, xt_max, e_leg, e_plate)
        broken = ~(np.isfinite(z_end).all(axis=1) & np.isfinite(t_end))
        self.z0[idx] = z_end
        self.t0[idx] = t_end
        # A phase cut short inside its certified separation start: the next one starts there,
        # as at a root of order 2, unless the toe is clearly above the plate by then (a cut by
        # a command or a new parameter well after the separation: the next phase's own
        # Taylor bound need not hold there, and a plain search from its start is sound).
        cut = ~guard & ~contact & (self.sep[idx] > 0) & (T < plan.s0)
        if cut.any():
            with np.errstate(over="ignore", invalid="ignore"):
                clear = plan.guard.value(np.where(cut, T, 0.0)) > SEPARATED_M
            cut &= ~clear
        self.sep[idx] = np.where(cut, 2, 0)
        closed = np.full(len(idx), -1)

        ends = guard & contact
        if ends.any():  # the toe leaves the plate; a massless plate starts relaxing
            j, te = idx[ends], t_end[ends]
            self.z0[j] = _affine_map(terms, "separate", j, z_end[ends])
            self.contact[j] = False
            self.sep[j] = np.where(b.massive[j] & (T[ends] > 0), 3, 2)
            first = np.isnan(led.t_liftoff[j])
            led.t_liftoff[j[first]] = te[first]
            self.t_free_start[j] = te
            self.t_limit[j] = np.where(
                self.tendon[j] == RETRACTED, te + self.flight_limit_s, np.inf
            )

        starts = guard & ~contact
        touchdown = starts & (tendon == RETRACTED)
        if starts.any():  # plastic impact; while retracted a touchdown (a hop boundary)
            j, zb, ts = idx[starts], z_end[starts], t_end[starts]
            tdn = touchdown[starts]
            e_before = b.energy(j, tendon[starts], zb)
            if tdn.any():
                jt = j[tdn]
                closed[np.flatnonzero(touchdown)] = led.k[jt]
                led.close(jt, ts[tdn], _quad(terms, "plate_energy", jt, zb[tdn]), b.l[jt])
                led.start(jt, ts[tdn], e_before[tdn], zb[tdn, 0])
            za = _affine_map(terms, "impact", j, zb)
            led.sums["e_impact"][j] += e_before - b.energy(j, tendon[starts], za)
            led.sums["n_contacts"][j] += 1.0
            self.z0[j] = za
            self.contact[j] = True
            self.t_limit[j] = np.inf
            if self.builtin and tdn.any():
                self.switch_tendon(j[tdn], True)
        return Ended(idx, starts, ends, touchdown, closed, stuck, broken)

    def switch_tendon(self, idx: np.ndarray, released: bool) -> None:
        """Release (``True``) or retract the tendon of runs ``idx`` at their current time
        ``t0`` (the spring's rest length jumps; its energy change is the tendon's work)."""
        led, terms = self.ledger, self.bases.terms
        if idx.size == 0:
            return
        switch = _quad(terms, "tendon_switch", idx, self.z0[idx])
        t = self.t0[idx]
        if released:
            led.sums["e_release"][idx] += switch
            self.tendon[idx] = RELEASED
            self.t_due[idx] = t + self.delay_s if self.builtin else np.inf
            self.t_limit[idx] = np.inf
        else:
            led.sums["e_retract"][idx] -= switch
            led.t_retract[idx] = t
            led.in_contact_at_retract[idx] = self.contact[idx].astype(float)
            self.tendon[idx] = RETRACTED
            self.t_due[idx] = np.inf
            self.t_limit[idx] = np.where(
                self.contact[idx],
                t + self.stance_limit_s,
                self.t_free_start[idx] + self.flight_limit_s,
            )


#: Reasons for the codes of the compiled planning kernel (0: none).
_PLAN_CODES = np.array(
    [
        "",
        "closed-form phase lost precision (extreme parameters)",
        "contact end tangent to the plate (separation undecidable)",
        "toe at or below the plate at a free-phase start",
        "contact search did not converge (tangency)",
    ],
    dtype=object,
)


def _functional(phase: Phase, w: np.ndarray, w0) -> Functional:
    """``w . z(s) + w0`` of a phase (``w`` ``(6,)`` or per run ``(n, 6)``), summed over the
    states in order like :meth:`Phase.functional` but skipping the states whose weight is zero
    in every run (an exact zero term changes no sum, so a run's numbers never depend on the
    batch)."""
    w = np.asarray(w, dtype=float)
    uniform = w.ndim == 1
    cols = np.flatnonzero(w != 0) if uniform else np.flatnonzero((w != 0).any(axis=0))
    n = phase.P.shape[0]
    if cols.size == 0:
        c = np.zeros((n, 3))
        a = np.zeros((n, phase.C.shape[2]), dtype=complex)
    else:
        for k, j in enumerate(cols):
            wj = w[j] if uniform else w[:, j, None]
            if k == 0:
                c, a = phase.P[:, j, :] * wj, phase.C[:, j, :] * wj
            else:
                c, a = c + phase.P[:, j, :] * wj, a + phase.C[:, j, :] * wj
    c = c.copy() if cols.size == 1 else c
    c[:, 0] += w0
    return Functional(c=c, a=a, lam=phase.lam)


def _row(phase: Phase, j: int) -> Functional:
    """State ``j`` of a phase as a functional."""
    return Functional(c=phase.P[:, j, :], a=phase.C[:, j, :], lam=phase.lam)


def _take(fn: Functional, j) -> Functional:
    return Functional(c=fn.c[j], a=fn.a[j], lam=fn.lam[j])


def _stack(fns):
    if len(fns) == 1:
        return fns[0]
    return Functional(
        c=np.concatenate([f.c for f in fns]),
        a=np.concatenate([f.a for f in fns]),
        lam=np.concatenate([f.lam for f in fns]),
    )


def robot_release_state(params, bases: RobotBases) -> np.ndarray:
    """Start states ``(n, 6)``: at rest, toe at ``h0``, leg at its retracted rest length
    ``l - p`` (the retracted flight basis's equilibrium, so the release is an exact parabola),
    plate at rest at 0."""
    z = np.zeros((len(params), N_STATES))
    h0 = np.asarray(params["h0"], dtype=float)
    leg = np.asarray(params["l"], dtype=float) - np.asarray(params.precompression_m)
    fb = bases.flight[RETRACTED]
    leg = np.where(fb.ok, fb.q_eq[:, 0], leg)
    z[:, 2] = h0
    z[:, 0] = h0 + leg
    return z


class HopLedger:
    """Running per-hop sums of a batch (the current hop of each run) and the record store.

    A hop runs from one touchdown (contact start while retracted: the touch sensor fires and the
    tendon is released) to the next; hop 0 is the release interval, recorded, not counted.
    """

    _SUMS = (
        "apex_x",
        "toe_x",
        "contact_s",
        "n_contacts",
        "e_release",
        "e_retract",
        "e_impact",
        "e_leg",
        "e_plate",
    )

    def __init__(self, n: int, limit: int, toe_clearance: bool = True):
        self.limit = limit
        self.toe_clearance = toe_clearance
        self.cols = min(limit, 63) + 1
        self.data = {name: np.full((n, self.cols), np.nan) for name in ROBOT_HOP_FIELDS}
        self.k = np.zeros(n, dtype=int)
        self.phases = np.zeros(n, dtype=int)
        self.sums = {name: np.zeros(n) for name in self._SUMS}
        self.t_start = np.zeros(n)
        self.e_start = np.zeros(n)
        self.t_liftoff = np.full(n, np.nan)
        self.t_retract = np.full(n, np.nan)
        self.in_contact_at_retract = np.full(n, np.nan)

    def start(self, idx, t, e_start, x_b):
        s = self.sums
        for name in self._SUMS:
            s[name][idx] = 0.0
        s["apex_x"][idx] = x_b
        s["toe_x"][idx] = -np.inf
        self.t_start[idx] = t
        self.e_start[idx] = e_start
        self.t_liftoff[idx] = np.nan
        self.t_retract[idx] = np.nan
        self.in_contact_at_retract[idx] = np.nan
        self.phases[idx] = 0

    def add_phase(self, idx, contact, duration, xb_max, xt_max, e_leg, e_plate):
        s = self.sums
        s["apex_x"][idx] = np.fmax(s["apex_x"][idx], xb_max)
        s["toe_x"][idx] = np.fmax(s["toe_x"][idx], xt_max)
        s["contact_s"][idx] += np.where(contact, duration, 0.0)
        s["e_leg"][idx] += e_leg
        s["e_plate"][idx] += e_plate
        self.phases[idx] += 1

    def close(self, idx, t_end, e_plate_end, l):
        """Record the current hop of runs ``idx`` (ended by a touchdown at ``t_end``)."""
        k = self.k[idx]
        top = int(k.max()) if k.size else 0
        if top >= self.cols:
            grow = min(self.limit + 1, max(2 * self.cols, top + 1)) - self.cols
            for key, arr in self.data.items():
                self.data[key] = np.pad(arr, ((0, 0), (0, grow)), constant_values=np.nan)
            self.cols += grow
        s, d = self.sums, self.data
        toe = s["toe_x"][idx]
        values = {
            "t_start_s": self.t_start[idx],
            "t_touchdown_s": t_end,
            "t_liftoff_s": self.t_liftoff[idx],
            "t_retract_s": self.t_retract[idx],
            "apex_m": s["apex_x"][idx] - l,
            "toe_clearance_m": np.where(np.isfinite(toe), toe, np.nan)
            if self.toe_clearance
            else np.full(len(idx), np.nan),
            "hop_duration_s": t_end - self.t_start[idx],
            "contact_duration_s": s["contact_s"][idx],
            "n_contacts": s["n_contacts"][idx],
            "retracted_in_contact": self.in_contact_at_retract[idx],
            "E_mech_start_J": self.e_start[idx],
            "E_tendon_release_J": s["e_release"][idx],
            "E_tendon_retract_J": s["e_retract"][idx],
            "E_impact_J": s["e_impact"][idx],
            "E_leg_damper_J": s["e_leg"][idx],
            "E_ground_damper_J": s["e_plate"][idx],
            "E_plate_end_J": e_plate_end,
        }
        for name, v in values.items():
            d[name][idx, k] = v
        self.k[idx] += 1

    def trimmed(self, last: int) -> dict:
        return {name: arr[:, : last + 1].copy() for name, arr in self.data.items()}


#: The last hop's fields that :meth:`BatchResult.to_frame` reports for the robot physics.
ROBOT_LAST_FIELDS = (
    "contact_duration_s",
    "hop_duration_s",
    "n_contacts",
    "retracted_in_contact",
    "E_tendon_release_J",
    "E_tendon_retract_J",
    "E_impact_J",
    "E_leg_damper_J",
    "E_ground_damper_J",
    "E_plate_end_J",
)


def simulate_robot(params, options, *, progress=None, on_phase=None, plate_mass_kg=None):
    """Simulate every run of ``params`` (a :class:`~hasta_ctrl.params.ParamBatch`) with the
    robot physics (``options.physics == "robot"``); called by
    :func:`hasta_ctrl.sim.simulate.simulate`, which documents the result.

    Start: released from rest, toe at ``h0``, tendon retracted (leg at ``l - p``), plate at rest
    at 0. Hop ``k >= 1`` runs from touchdown ``k`` to touchdown ``k + 1`` (a touchdown is a
    contact start while the tendon is retracted); its apex is the maximum of ``x_b`` over it,
    minus ``l``. Statuses as the paper physics; ``no_liftoff``: the toe is still on the plate
    ``stance_limit_s`` after a retraction; ``no_touchdown``: no contact for ``flight_limit_s``
    after a lift-off (or the release). Energy account per hop (J): ``E_mech_start_J`` (hopper and
    plate, retracted spring, at the hop's start, before the impact and the release), the tendon's
    work ``E_tendon_release_J`` and ``E_tendon_retract_J`` (the spring-energy jumps at the two
    rest-length switches), the losses ``E_impact_J`` (plastic toe-plate impacts; 0 for a massless
    plate), ``E_leg_damper_J``, ``E_ground_damper_J`` (the plate's damper, in contact and while
    it relaxes), and ``E_plate_end_J``, the energy left in the plate at the hop's end (part of the
    next hop's ``E_mech_start_J``). ``E_mech_start[k+1] - E_mech_start[k]`` equals the tendon's
    work minus the three losses.

    ``progress(finished_runs)`` is called after every phase round; ``on_phase(idx, mode, t0,
    phase, duration)`` for every phase solved (``mode`` ``2 * contact + tendon``, see
    :data:`hasta_ctrl.model.ROBOT_MODES`; ``phase`` a 6-state
    :class:`~hasta_ctrl.sim.modal.Phase`). ``plate_mass_kg`` (an array, one per run) replaces
    ``options.plate_mass_kg`` (for studies over the plate mass in one batch).
    """
    from hasta_ctrl.sim.simulate import BatchResult, _classify_unconverged, mark_steady

    n = len(params)
    H = options.hop_limit
    m_p = options.plate_mass_kg if plate_mass_kg is None else plate_mass_kg
    m_p = np.broadcast_to(np.asarray(m_p, dtype=float), (n,))
    if not (np.isfinite(m_p).all() and (m_p >= 0).all()):
        raise ValueError("plate_mass_kg must be finite and non-negative")
    bases = RobotBases(robot_theta(params, m_p))
    eng = Engine(
        bases,
        robot_release_state(params, bases),
        delay_s=options.liftoff_delay_s,
        stance_limit_s=options.stance_limit_s,
        flight_limit_s=options.flight_limit_s,
        hop_limit=H,
        toe_clearance=options.toe_clearance,
    )
    led = eng.ledger
    status = np.full(n, "", dtype=object)
    reason = bases.reason.astype(object)
    status[~bases.ok] = "numerical"
    hops = np.zeros(n, dtype=int)
    period = np.zeros(n, dtype=int)
    apex = np.full(n, np.nan)
    apex_std = np.full(n, np.nan)
    at_limit = np.zeros(n, dtype=bool)
    active = np.flatnonzero(bases.ok)
    nc = options.n_converge

    def fail(runs, why):
        runs = runs[status[runs] == ""]
        status[runs] = "numerical"
        reason[runs] = why

    while active.size:
        idx = active
        t0 = eng.t0[idx]
        t_stop = eng.stop_time(idx)
        plan = eng.plan(idx, t_stop - t0)
        bad = plan.bad != ""
        for why in set(plan.bad[bad]):
            fail(idx[plan.bad == why], why)
        found = plan.found
        T = np.where(found, plan.s_event, plan.s_max)
        t_end = np.where(found, t0 + T, t_stop)  # a timer ends exactly at its time
        timer = ~found & (eng.t_due[idx] <= eng.t_limit[idx]) & ~bad
        limit = ~found & ~timer & ~bad
        if on_phase is not None:
            mode = 2 * eng.contact[idx].astype(int) + eng.tendon[idx]
            for m in np.unique(mode):
                sel = np.flatnonzero((mode == m) & ~bad)
                on_phase(idx[sel], int(m), t0[sel], plan.phase.subset(sel), T[sel])
        in_contact = eng.contact[idx].copy()
        ended = eng.end(plan, T, t_end, found)
        fail(idx[ended.stuck & ~bad], "apex search did not converge (tangency)")
        fail(idx[ended.broken & ~bad], "state not finite (extreme parameters)")
        ok_now = status[idx] == ""
        eng.switch_tendon(idx[timer & ok_now], False)
        # Limits: the paper physics' failures, in the robot's terms.
        status[idx[limit & ok_now & in_contact]] = "no_liftoff"
        status[idx[limit & ok_now & ~in_contact]] = "no_touchdown"

        # Hop bookkeeping for the runs that just touched down (hop k recorded).
        td = ended.touchdown & (status[idx] == "")
        jt, k = idx[td], ended.closed_hop[td]
        hops[jt] = k
        if options.fixed_hops is None and jt.size:
            conv = k >= nc
            jc, kc = jt[conv], k[conv]
            if jc.size:
                cols = kc[:, None] + np.arange(-nc + 1, 1)[None, :]
                window = led.data["apex_m"][jc[:, None], cols]
                mark_steady(jc, window, options, status, period, apex, apex_std)
        full = (k >= H) & (status[jt] == "")
        at_limit[jt[full]] = True
        status[jt[full]] = "limit"
        runaway = led.phases[idx] > MAX_PHASES_PER_HOP
        fail(idx[runaway], f"more than {MAX_PHASES_PER_HOP} phases in one hop (chattering)")
        active = idx[status[idx] == ""]
        if progress is not None:
            progress(n - active.size)

    last = int(led.k.max()) - 1 if n else 0
    hop = led.trimmed(max(last, 0))
    lim = np.flatnonzero(at_limit)
    if options.fixed_hops is not None:
        status[lim] = "ok"
    else:
        status[lim] = ""
        _classify_unconverged(lim, hop["apex_m"], H, options, status, period)
    return BatchResult(
        params=params,
        options=options,
        status=status.astype(str),
        apex_m=apex,
        apex_std_m=apex_std,
        hops=hops,
        period=period,
        hop=hop,
        reason=reason.astype(str),
    )
