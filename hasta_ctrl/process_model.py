"""The ground estimator's process model: the exact solution of every mode for one leg (from the
CasADi models) and the exact hybrid map of one episode, the sensors' view of a hop
(``docs/estimator.md``).

Per leg (:class:`LegModel`, built in batches by :func:`leg_models`), the affine modes
``z' = A z + b`` of ``z = [x_b, v_b, x_t, v_t]``, with all matrices from
:mod:`hasta_ctrl.model` (``hopper_model`` for the paper physics, ``robot_model`` for the robot
physics, massless plate):

* free (the toe off the ground; the paper's flight): a centre-of-mass parabola and a damped leg
  oscillator about the tendon's rest length (``l - p`` retracted, ``l`` released),
  ``z(s) = z0 + Tinv_0 (v_cm s + a s^2 / 2) + Tinv_1 a s + Re W (gamma (exp(lam s) - 1))``;
* contact (the paper's stance): ``A = A0 + k_g A_k + d_g A_d`` (checked affine in the ground),
  ``z(s) = z_eq + Re V diag(exp(lam s)) V^-1 (z0 - z_eq)``, ``z_eq = -A^-1 b``;
* the massless plate (robot physics) while the toe is free: ``k_g r + d_g r' = 0``, so
  ``r(s) = r0 exp(-kappa s)`` with ``kappa = k_g / d_g`` (checked against the model's free-mode
  row); in contact ``r = x_t``, and the plate's force on the toe is ``F_g = -k_g x_t - d_g v_t``
  (checked against the model's contact force).

The episode map (:class:`EpisodeProgram`, :func:`episode_program`, :func:`evaluate`): from the
state at the last airborne sample ``t_a`` before a touch onset to the sample ``t_close`` that
ends the episode, a chain of phases in an order fixed by the data (the touch sensor's edges, the
tendon's release and retraction at sample times, the leg's changes at given times). Each guard
event (a contact start ``x_t - r = 0``, a contact end ``F_g = 0``, the paper's lift-off
``x_b - x_t = l``) is solved by Newton's method on the closed form, started inside the sensor's
edge interval; each known-time event ends its phase there. The map is exact where its events
keep the data's order (a contact too short for the sensor to see is not in the data and not in
the map). :func:`evaluate` runs the map in C (``hasta_episode`` in ``hasta_ctrl/sim/_march.c``:
the same formulas, checks and order, row by row; the contact modes' eigendecompositions stay
NumPy's) where the extension is built, else in NumPy (:func:`_evaluate`, the reference); the two
agree to rounding (tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "RETRACTED",
    "RELEASED",
    "LegModel",
    "leg_models",
    "EpisodeProgram",
    "episode_program",
    "evaluate",
    "compiled_episode_map",
]

RETRACTED, RELEASED = 0, 1
#: Newton iterations for a guard event (from inside the edge interval it needs 3-4).
NEWTON_ITERATIONS = 8
#: Newton iterations for a guard event when only ranking candidate points (`evaluate`'s
#: ``rank_only``; from inside the edge interval a crossing needs 3-4).
RANK_NEWTON_ITERATIONS = 5
#: A guard event is accepted when Newton's last step is below this [s].
NEWTON_TOL_S = 1e-11
#: A guard event further than this from the middle of its sensor interval is not the data's [s].
MAX_EVENT_OFFSET_S = 0.05
#: Known times (a leg change, a tendon switch) this close to a sensor interval's end are at it [s].
_SAME_INSTANT_S = 1e-9
_W_C = np.array([-1.0, 0.0, 1.0, 0.0])  # c = l - (x_b - x_t) = l + w_c . z
_W_XT = np.array([0.0, 0.0, 1.0, 0.0])  # the toe's height x_t
#: :meth:`StancePhase.values_window` and :meth:`FlightPhase.values_window` split
#: ``exp(lam (t_j - t_i))`` into a factor per sample and one per row when the rows' start
#: times spread by at most this many decay times (the row factor at most e^30: no overflow)
_SPLIT_DECAYS = 30.0
#: ... and (contact) when the rows have at most this many distinct grounds (a Jacobian's batch
#: has 3; the product evaluates every row on every ground)
_SPLIT_GROUNDS = 4
_W_LIFT = np.array([1.0, 0.0, -1.0, 0.0])  # the leg's length x_b - x_t


@dataclass(frozen=True)
class LegKey:
    """A leg: stiffness ``k_l`` [N/m], damping ``d_l`` [N s/m], energy input ``E_in`` [J]."""

    k_l: float
    d_l: float
    E_in: float


class LegModel:
    """The exact mode solutions for one leg (see the module docstring); build with
    :func:`leg_models`. ``physics`` is ``"paper"`` or ``"robot"``."""

    def __init__(self, *, physics, l, p, key, flight, i, A0, Ak, Ad, b_contact, q_eq_released):
        self.physics = physics
        self.key = key
        self.l = l
        self.p = p
        self.fl_T, self.fl_Tinv = flight.T[i], flight.Tinv[i]
        self.fl_a, self.fl_q_eq = float(flight.a_cm[i]), flight.q_eq[i]
        self.fl_lam, self.fl_W, self.fl_Vinv = flight.lam[i], flight.W[i], flight.Vinv_rel[i]
        self.fl_q_eq_released = q_eq_released
        self.A0, self.Ak, self.Ad = A0, Ak, Ad
        self.b_contact = b_contact  # (RETRACTED, RELEASED) offsets of the contact mode
        self.b_s = b_contact[RELEASED]  # the paper's stance offset
        # the offsets present (retracted, released), one column each (the map's one solve)
        self.b_contact_columns = np.stack([b for b in b_contact if b is not None], axis=-1)
        self._basis_view = FlightBasisView(flight, i)
        # flight_linear's constant terms: the modes of z0 = 0 (y0 = 0), d gamma / d z0 (modes,
        # 4) and the centre of mass's drift Tinv_0 (d v_cm / d z0)
        self._fl_linear_terms = (
            -self.fl_q_eq @ self.fl_Vinv.T,
            self.fl_Vinv @ self.fl_T[2:],
            self.fl_Tinv[:, 0][:, None] * self.fl_T[1][None, :],
        )
        self._flight_cache: dict = {}
        self._flight_rows: dict = {}
        self._episode_arrays = None  # _episode_flight's, built on first use

    # -- free (flight) --------------------------------------------------------------------
    def flight(self, z: np.ndarray, tendon: int = RETRACTED) -> FlightPhase:
        """The exact free phase from states ``z`` (n, 4), in a lean closed form."""
        q_eq = self.fl_q_eq if tendon == RETRACTED else self.fl_q_eq_released
        return FlightPhase(self, z, q_eq)

    def flight_start(self, z: np.ndarray):
        """The same phase with the simulator's own :class:`~hasta_ctrl.sim.modal.FlightBasis`
        (a reference for tests)."""
        return self._basis_view.start(z)

    def flight_linear(self, s: np.ndarray):
        """``(Phi, gamma)`` of the retracted free phase over offsets ``s`` (N,):
        ``z(s) = Phi z0 + gamma``, shapes ``(N, 4, 4)`` and ``(N, 4)``."""
        s = np.asarray(s, dtype=float)
        # gamma(s) = z(s) from z0 = 0; column j of Phi(s) = z(s) from e_j minus gamma(s); the
        # lean form is linear in z0, so both come from its terms evaluated once
        Tinv, a = self.fl_Tinv, self.fl_a
        gamma_modes, G, drift = self._fl_linear_terms
        e = np.expm1(self.fl_lam[None, :] * s[:, None])  # (N, modes)
        poly = (0.5 * a * s * s)[:, None] * Tinv[:, 0] + (a * s)[:, None] * Tinv[:, 1]
        gamma = poly + ((gamma_modes[None, :] * e) @ self.fl_W.T).real
        # d z(s) / d z0 = I + Tinv_0 (d v_cm / d z0) s + Re W diag(e) Vinv T[2:]
        Phi = np.eye(4)[None] + s[:, None, None] * drift[None]
        Phi = Phi + ((self.fl_W[None, :, :] * e[:, None, :]) @ G).real
        return Phi, gamma

    def uniform_flight(self, s: np.ndarray, noise_m: float):
        """For offsets ``s = 0, dt, 2 dt, ...`` (no gap): the leg length's affine part and the
        SVD compression ``(U, S V^T)`` of the whitened flight rows, cached per ``(dt, N)``;
        ``None`` for any other offsets."""
        n = len(s)
        if n < 2 or s[0] != 0.0:
            return None
        dt = float(s[1])
        if not dt > 0 or np.max(np.abs(s - dt * np.arange(n))) > 1e-9:
            return None
        key = (round(dt, 12), n, noise_m)
        hit = self._flight_cache.get(key)
        if hit is None:
            if len(self._flight_cache) > 256:
                self._flight_cache.clear()
            # the rows of the first n samples of a longer uniform grid (kept per (dt, noise);
            # row j depends on j dt only, so a prefix is the n-sample grid's rows exactly)
            grid = self._flight_rows.get(key[:1] + key[2:])
            if grid is None or len(grid[0]) < n:
                Phi, gamma = self.flight_linear(dt * np.arange(max(2 * n, 256)))
                grid = (gamma[:, 0] - gamma[:, 2], -(Phi[:, 0, :] - Phi[:, 2, :]) / noise_m)
                self._flight_rows[key[:1] + key[2:]] = grid
            U, S, Vt = np.linalg.svd(grid[1][:n], full_matrices=False)
            keep = S > S[0] * 1e-10
            hit = (grid[0][:n], U[:, keep], S[keep, None] * Vt[keep])
            self._flight_cache[key] = hit
        return hit

    def _episode_flight(self):
        """This leg's flight arrays for the compiled episode map (``hasta_episode``): ``T``,
        ``Tinv`` (1, 4, 4), ``q_eq`` (1, 2 tendon states, 2; NaN for a state the physics has
        not), ``a_cm`` (1,), ``W`` (1, 4, modes), ``Vinv`` (1, modes, 2), ``lam`` (1, modes);
        built once), and their data pointers."""
        if self._episode_arrays is None:
            q_rel = _or(self.fl_q_eq_released, np.full(2, np.nan))
            arrays = (
                np.ascontiguousarray(self.fl_T[None], dtype=float),
                np.ascontiguousarray(self.fl_Tinv[None], dtype=float),
                np.ascontiguousarray([[self.fl_q_eq, q_rel]], dtype=float),
                np.array([self.fl_a], dtype=float),
                np.ascontiguousarray(self.fl_W[None], dtype=complex),
                np.ascontiguousarray(self.fl_Vinv[None], dtype=complex),
                np.ascontiguousarray(self.fl_lam[None], dtype=complex),
            )
            self._episode_arrays = (arrays, [a.ctypes.data for a in arrays])
        return self._episode_arrays

    # -- contact (stance) ---------------------------------------------------------------
    def contact_matrices(self, log_k, log_d):
        """The contact mode's ``A`` (g, 4, 4) for the grounds ``exp(log_k), exp(log_d)``."""
        kg = np.exp(np.asarray(log_k, dtype=float))[:, None, None]
        dg = np.exp(np.asarray(log_d, dtype=float))[:, None, None]
        return self.A0[None] + kg * self.Ak[None] + dg * self.Ad[None]

    def stance(self, log_k, log_d, z0, tendon: int = RELEASED) -> StancePhase:
        """The exact contact phase from ``z0`` (n, 4) on the grounds ``exp(log_k),
        exp(log_d)`` (the paper's stance: ``tendon`` released)."""
        rows, pick = _ground_rows(log_k, log_d)
        A = self.contact_matrices(log_k[pick], log_d[pick])
        return StancePhase(A, self.b_contact[tendon], z0, rows)


class FlightBasisView:
    """One leg's row of a batched :class:`~hasta_ctrl.sim.modal.FlightBasis` (tests' reference)."""

    def __init__(self, basis, i: int):
        self.basis, self.i = basis, i

    def start(self, z):
        return self.basis.start(np.full(len(z), self.i, dtype=int), z)


def _ground_rows(log_k, log_d):
    """Rows on the first row's ground (the state perturbations of a Jacobian) share its
    eigendecomposition: ``(rows, pick)``, the distinct grounds ``pick`` and each row's one."""
    same = (log_k == log_k[0]) & (log_d == log_d[0])
    rows = np.where(same, 0, np.cumsum(~same))
    pick = np.concatenate([[0], np.flatnonzero(~same)])
    return rows, pick


def leg_models(robot, legs, physics: str) -> list:
    """:class:`LegModel` for each :class:`LegKey` in ``legs``, from one batched evaluation of
    the CasADi model (``physics`` ``"paper"``: :func:`hasta_ctrl.model.affine_matrices`;
    ``"robot"``: :func:`hasta_ctrl.model.robot_terms`, massless plate)."""
    from hasta_ctrl.sim.modal import FlightBasis

    legs = list(legs)
    n = len(legs)
    r = robot
    grounds = ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (3e3, 40.0))
    rows = []
    for leg in legs:
        for k_g, d_g in grounds:
            row = [r.m_b, r.m_t, r.l, r.g, leg.k_l, leg.d_l, k_g, d_g, leg.E_in]
            rows.append(row + ([0.0] if physics == "robot" else []))
    theta = np.array(rows, dtype=float)
    if physics == "robot":
        from hasta_ctrl.model import robot_terms

        t = robot_terms(theta)
        A_f = t["free_retracted_A"][:, :4, :4]
        b_f = t["free_retracted_b"][:, :4]
        b_fr = t["free_released_b"][:, :4]
        A_c = t["contact_released_A"][:, :4, :4]
        b_c = (t["contact_retracted_b"][:, :4], t["contact_released_b"][:, :4])
        _check_robot_structure(t, theta)
    else:
        from hasta_ctrl.model import affine_matrices

        A_f, b_f, A_s, b_s = affine_matrices(theta)
        b_fr = None
        A_c = A_s
        b_c = (None, b_s)
    if not (np.isfinite(A_f).all() and np.isfinite(A_c).all()):  # e.g. k_l = 1e308
        raise ValueError(
            "the model's matrices are not finite for the leg(s) "
            + ", ".join(f"k_l {leg.k_l:g} N/m, d_l {leg.d_l:g} N s/m" for leg in legs)
        )
    A_c = A_c.reshape(n, 4, 4, 4)
    A0, Ak, Ad = A_c[:, 0], A_c[:, 1] - A_c[:, 0], A_c[:, 2] - A_c[:, 0]
    first = np.arange(n) * 4
    for i in range(n):
        # the contact mode is affine in (k_g, d_g) with a fixed b (a guard on model edits)
        aff = np.allclose(A_c[i, 3], A0[i] + 3e3 * Ak[i] + 40.0 * Ad[i], rtol=1e-12, atol=1e-9)
        for b in b_c:
            if b is not None:
                aff &= bool(np.array_equal(b[4 * i : 4 * i + 4], np.repeat(b[None, 4 * i], 4, 0)))
        if not aff:  # pragma: no cover - a guard on future model edits
            raise AssertionError("the contact mode is not affine in (k_g, d_g) with a fixed b")
    m_b = np.full(n, r.m_b)
    m_t = np.full(n, r.m_t)
    flight = FlightBasis(A_f[first], b_f[first], m_b, m_t)
    released = FlightBasis(A_f[first], b_fr[first], m_b, m_t) if b_fr is not None else None
    out = []
    for i, leg in enumerate(legs):
        if not flight.ok[i] or (released is not None and not released.ok[i]):
            raise ValueError(f"the flight mode of {leg} cannot be solved: {flight.reason[i]}")
        j = first[i]
        b_ret = b_c[RETRACTED][j] if b_c[RETRACTED] is not None else None
        out.append(
            LegModel(
                physics=physics,
                l=r.l,
                p=math.sqrt(2.0 * leg.E_in / leg.k_l),
                key=leg,
                flight=flight,
                i=i,
                A0=A0[i],
                Ak=Ak[i],
                Ad=Ad[i],
                b_contact=(b_ret, b_c[RELEASED][j]),
                q_eq_released=released.q_eq[i] if released is not None else None,
            )
        )
    return out


def _check_robot_structure(t, theta) -> None:
    """The robot model's plate and contact force are what the map assumes (massless plate):
    free ``r' = -(k_g / d_g) r``, contact force ``-k_g x_t - d_g v_t``, the tendon changing only
    ``b`` (a guard on model edits, at the test ground ``(3e3, 40)``)."""
    j = np.arange(3, len(theta), 4)
    k_g, d_g = theta[j, 6], theta[j, 7]
    plate = t["free_retracted_A"][j, 4, 4]
    force = t["contact_force_released_w"][j]
    want = np.zeros_like(force)
    want[:, 2], want[:, 3] = -k_g, -d_g
    ok = (
        np.allclose(plate, -k_g / d_g, rtol=1e-12)
        and np.allclose(force, want, rtol=1e-12, atol=0)
        and np.allclose(t["contact_force_retracted_w"][j], want, rtol=1e-12, atol=0)
        and np.array_equal(t["contact_retracted_A"], t["contact_released_A"])
        and np.array_equal(t["free_retracted_A"], t["free_released_A"])
    )
    if not ok:  # pragma: no cover - a guard on future model edits
        raise AssertionError("the robot model's plate or contact force is not the map's")


class FlightPhase:
    """The free phase of :class:`~hasta_ctrl.sim.modal.FlightBasis` written from its start
    state: with ``y = T z`` (centre of mass and leg) and the leg modes ``gamma = V^-1 (q - q_eq)``,
    ``z(s) = z0 + Tinv_0 (v_cm s + a s^2 / 2) + Tinv_1 a s + Re W (gamma (exp(lam s) - 1))``,
    exact at ``s = 0`` and a handful of array operations per evaluation."""

    def __init__(self, m: LegModel, z0: np.ndarray, q_eq: np.ndarray):
        self.m = m
        self.z0 = z0
        y0 = z0 @ m.fl_T.T
        self.v_cm = y0[:, 1]
        self.gamma = (y0[:, 2:] - q_eq) @ m.fl_Vinv.T  # (n, modes)

    @property
    def ok(self) -> np.ndarray:
        """Rows with a finite start state."""
        return np.isfinite(self.z0).all(axis=1)

    def state(self, s: np.ndarray) -> np.ndarray:
        m = self.m
        poly = (self.v_cm * s + 0.5 * m.fl_a * s * s)[:, None] * m.fl_Tinv[:, 0]
        poly = poly + (m.fl_a * s)[:, None] * m.fl_Tinv[:, 1]
        modal = ((self.gamma * np.expm1(m.fl_lam * s[:, None])) @ m.fl_W.T).real
        return self.z0 + poly + modal

    def rate(self, s: np.ndarray) -> np.ndarray:
        """``dz/ds`` at one time per row."""
        return self.state_rate(s)[1]

    def state_rate(self, s: np.ndarray):
        """``(z(s), dz/ds)`` at one time per row (one exponential for both)."""
        m = self.m
        e = np.exp(m.fl_lam * s[:, None])
        ge = self.gamma * e
        poly = (self.v_cm * s + 0.5 * m.fl_a * s * s)[:, None] * m.fl_Tinv[:, 0]
        poly = poly + (m.fl_a * s)[:, None] * m.fl_Tinv[:, 1]
        z = self.z0 + poly + ((ge - self.gamma) @ m.fl_W.T).real
        dpoly = (self.v_cm + m.fl_a * s)[:, None] * m.fl_Tinv[:, 0] + m.fl_a * m.fl_Tinv[:, 1]
        return z, dpoly + ((ge * m.fl_lam) @ m.fl_W.T).real

    def functional(self, w: np.ndarray):
        """``w . z(s)`` for ``w`` (4,) or one per row (n, 4), in the form
        :meth:`functional_rate` evaluates:
        ``c0 + c1 s + c2 s^2 + Re sum_j a_j (exp(lam_j s) - 1)`` (the same closed form)."""
        m = self.m
        w0, w1 = w @ m.fl_Tinv[:, 0], w @ m.fl_Tinv[:, 1]
        a = self.gamma * (w @ m.fl_W)
        c0 = self.z0 @ w if w.ndim == 1 else np.einsum("ni,ni->n", w, self.z0)
        return (c0, self.v_cm * w0 + m.fl_a * w1, 0.5 * m.fl_a * w0, a, a * m.fl_lam)

    def functional_rate(self, f, s: np.ndarray):
        """``(w . z(s), w . dz/ds)`` at one time per row, ``f`` from :meth:`functional`."""
        c0, c1, c2, a, al = f
        em = np.expm1(self.m.fl_lam * s[:, None])
        value = c0 + (c1 + c2 * s) * s + (a * em).real.sum(axis=1)
        return value, c1 + 2.0 * c2 * s + (al * (em + 1.0)).real.sum(axis=1)

    def values(self, w: np.ndarray, offset: float, s: np.ndarray) -> np.ndarray:
        """``w . z(s) + offset`` at times ``s`` (n, k)."""
        m = self.m
        w0, w1 = w @ m.fl_Tinv[:, 0], w @ m.fl_Tinv[:, 1]
        a = self.gamma * (w @ m.fl_W)[None, :]  # (n, modes)
        e = np.expm1(m.fl_lam[None, None, :] * s[:, :, None])
        poly = (self.v_cm[:, None] * s + 0.5 * m.fl_a * s * s) * w0 + m.fl_a * s * w1
        return (self.z0 @ w + offset)[:, None] + poly + (e * a[:, None, :]).real.sum(axis=2)

    def values_window(self, w: np.ndarray, offset: float, tw: np.ndarray, cur: np.ndarray):
        """``w . z(tw_j - cur_i) + offset`` (n, k) for sample times ``tw`` (k,) from each row's
        phase start ``cur`` (n,), the modes' ``exp(lam (tw_j - cur_i))`` split as
        ``exp(lam (tw_j - t0)) exp(lam (t0 - cur_i))``, ``t0 = min cur`` (one matrix product);
        meaningful where ``tw_j >= cur_i``; None when the rows' starts spread too far."""
        m = self.m
        lam = m.fl_lam
        t0 = np.fmin.reduce(cur)
        if not (np.fmax.reduce(cur) - t0) * np.max(-lam.real, initial=0.0) <= _SPLIT_DECAYS:
            return None
        w0, w1 = w @ m.fl_Tinv[:, 0], w @ m.fl_Tinv[:, 1]
        a = self.gamma * (w @ m.fl_W)[None, :]  # (n, modes)
        S = tw[None, :] - cur[:, None]
        poly = (self.v_cm[:, None] * S + 0.5 * m.fl_a * S * S) * w0 + m.fl_a * S * w1
        E = np.exp(np.multiply.outer(tw - t0, lam))  # (k, modes)
        # Re sum_j a_j (exp(lam_j s) - 1), the row factors folded into a
        modal = ((a * np.exp(lam * (t0 - cur)[:, None])) @ E.T).real - a.real.sum(axis=1)[:, None]
        return (self.z0 @ w + offset)[:, None] + poly + modal


def _fold(lam: np.ndarray):
    """A conjugate pair contributes ``2 Re(a e^{lam s})`` of its upper member: the order of the
    terms kept, their weights (2 for a pair, 1 for a real mode) and eigenvalues (half the
    exponentials in :meth:`StancePhase.values`)."""
    weight = np.sign(lam.imag) + 1.0  # 2 (upper member of a pair), 1 (real), 0 (lower)
    order = np.argsort(weight == 0, axis=1, kind="stable")
    m = max(int((weight > 0).sum(axis=1).max()), 1) if len(lam) else 1
    rows = np.arange(len(weight))[:, None]
    order = order[:, :m]
    return order, weight[rows, order], lam[rows, order]


def contact_bases(A: np.ndarray, bs) -> list:
    """Eigendecompositions of contact matrices ``A`` (g, 4, 4) in one batch, and the
    equilibria ``z_eq = -A^-1 b`` for each offset of ``bs`` (each ``(4,)`` or ``(g, 4)``):
    ``[(lam, V, Vinv, [z_eq, ...])]`` (a list of one, for symmetry with the batched use)."""
    lam, V = np.linalg.eig(A)
    Vinv = np.linalg.inv(V)
    z_eq = [-np.linalg.solve(A, np.broadcast_to(b, (len(A), 4))[..., None])[..., 0] for b in bs]
    return [(lam, V, Vinv, z_eq)]


class StancePhase:
    """``z(s) = z_eq + Re V diag(exp(lam s)) V^-1 (z0 - z_eq)`` for a batch of contact matrices
    (the closed form of :class:`hasta_ctrl.sim.modal.StanceBasis`, without its batch
    bookkeeping: the filter evaluates a handful of nearby grounds many times per stance).
    ``ok`` flags rows that are finite and decaying."""

    def __init__(self, A, b, z0: np.ndarray, rows: np.ndarray, basis=None):
        """``A`` (g, 4, 4) distinct contact matrices, ``rows`` (n,) the matrix of each start
        state ``z0`` (n, 4); ``basis``: their ``(lam, V, Vinv, z_eq)`` if already known
        (:func:`contact_bases`), else computed here; with ``rows`` None, ``basis`` is already
        one row per start state, with the folded modes and the grounds' validity."""
        n = len(z0)
        if basis is not None and rows is None:
            # from the episode map, per row already (its caller ignores floating errors):
            # (lam, V, Vinv, z_eq, (order, weight, lam folded), ok of the ground,
            # (the distinct grounds' folded lam, each row's ground))
            self.lam, V, Vinv, self.z_eq, folded, ground_ok, self._by_ground = basis
            gamma = np.einsum("nij,nj->ni", Vinv, z0 - self.z_eq)
            self.C = V * gamma[:, None, :]
            self.ok = np.isfinite(self.C).all(axis=(1, 2)) & ground_ok
            self._order, self._w, self._lam = folded
            return
        self._by_ground = None
        if basis is not None:
            lam, V, Vinv, z_eq = basis[:4]
            self.lam, self.z_eq = lam[rows], z_eq[0][rows]
            gamma = np.einsum("nij,nj->ni", Vinv[rows], (z0 - self.z_eq).astype(complex))
            self.C = V[rows] * gamma[:, None, :]
        else:
            self._init_unbased(A, b, z0, n, rows)
        self.ok = (
            np.isfinite(self.C).all(axis=(1, 2))
            & np.isfinite(self.z_eq).all(axis=1)
            & (self.lam.real < 0).all(axis=1)
        )
        folded = basis[4] if basis is not None and len(basis) > 4 else _fold(self.lam)
        if basis is not None and len(basis) > 4:
            self._order, self._w, self._lam = (x[rows] for x in folded)
        else:
            self._order, self._w, self._lam = folded

    def _init_unbased(self, A, b, z0, n, rows):
        with np.errstate(all="ignore"):
            try:
                lam, V, Vinv, z_eq = contact_bases(A, [b])[0]
                self.lam, self.z_eq = lam[rows], z_eq[0][rows]
                gamma = np.einsum("nij,nj->ni", Vinv[rows], (z0 - self.z_eq).astype(complex))
                V = V[rows]
            except np.linalg.LinAlgError:
                self.lam = np.full((n, 4), np.nan + 0j)
                self.z_eq = np.full((n, 4), np.nan)
                V = np.full((n, 4, 4), np.nan + 0j)
                gamma = np.full((n, 4), np.nan + 0j)
            self.C = V * gamma[:, None, :]  # column i: V_i gamma_i

    def state(self, s: np.ndarray) -> np.ndarray:
        e = np.exp(self.lam * s[:, None])
        return self.z_eq + np.einsum("nij,nj->ni", self.C, e).real

    def rate(self, s: np.ndarray) -> np.ndarray:
        """``dz/ds`` at one time per row."""
        e = self.lam * np.exp(self.lam * s[:, None])
        return np.einsum("nij,nj->ni", self.C, e).real

    def state_rate(self, s: np.ndarray):
        """``(z(s), dz/ds)`` at one time per row (one exponential for both)."""
        e = np.exp(self.lam * s[:, None])
        return (
            self.z_eq + np.einsum("nij,nj->ni", self.C, e).real,
            np.einsum("nij,nj->ni", self.C, self.lam * e).real,
        )

    def functional(self, w: np.ndarray):
        """``w . z(s)`` for ``w`` (4,) or one per row (n, 4), in the form
        :meth:`functional_rate` evaluates: ``w . z_eq + Re sum_j a_j exp(lam_j s)`` over the
        folded modes (a conjugate pair once, doubled)."""
        if w.ndim == 1:
            a, c0 = w @ self.C, self.z_eq @ w
        else:
            a, c0 = np.einsum("ni,nij->nj", w, self.C), np.einsum("ni,ni->n", w, self.z_eq)
        a = a[np.arange(len(a))[:, None], self._order] * self._w
        return c0, a, a * self._lam

    def functional_rate(self, f, s: np.ndarray):
        """``(w . z(s), w . dz/ds)`` at one time per row, ``f`` from :meth:`functional`."""
        c0, a, al = f
        e = np.exp(self._lam * s[:, None])
        return c0 + (a * e).real.sum(axis=1), (al * e).real.sum(axis=1)

    def values(self, w: np.ndarray, offset: float, s: np.ndarray) -> np.ndarray:
        """``w . z(s) + offset`` at times ``s`` (n, k)."""
        a = w @ self.C  # (n, 4): the functional's modal coefficients
        a = a[np.arange(len(a))[:, None], self._order] * self._w
        e = np.exp(self._lam[:, None, :] * s[:, :, None])
        return (self.z_eq @ w + offset)[:, None] + (e * a[:, None, :]).real.sum(axis=2)

    def values_window(self, w: np.ndarray, offset: float, tw: np.ndarray, cur: np.ndarray):
        """``w . z(tw_j - cur_i) + offset`` (n, k) for sample times ``tw`` (k,) from each row's
        phase start ``cur`` (n,), with ``exp(lam (tw_j - cur_i)) = exp(lam (tw_j - t0))
        exp(lam (t0 - cur_i))``, ``t0 = min cur``: exponentials per distinct ground and sample
        and per row instead of per row and sample, summed over the modes by one matrix
        product. Meaningful where ``tw_j >= cur_i``; None when the rows' starts spread too far
        for the split (the row factor could overflow) or the rows have many grounds (then use
        :meth:`values`)."""
        if self._by_ground is None or len(self._by_ground[0]) > _SPLIT_GROUNDS:
            return None
        lam_g, rows = self._by_ground
        t0 = np.fmin.reduce(cur)
        if not (np.fmax.reduce(cur) - t0) * np.max(-lam_g.real, initial=0.0) <= _SPLIT_DECAYS:
            return None
        a = w @ self.C
        a = a[np.arange(len(a))[:, None], self._order] * self._w
        a = a * np.exp(self._lam * (t0 - cur)[:, None])  # the row factors
        g, k = len(lam_g), len(tw)
        E = np.exp(np.multiply.outer(tw - t0, lam_g))  # (k, grounds, modes)
        full = (a @ E.reshape(k * g, -1).T).reshape(len(a), k, g)  # every row on every ground
        modal = full[np.arange(len(a)), :, rows].real if g > 1 else full[:, :, 0].real
        return (self.z_eq @ w + offset)[:, None] + modal


# ------------------------------------------------------------------------------ episodes
#: Step kinds: guard events (``start``: contact start; ``end``: robot contact end ``F_g = 0``;
#: ``lift``: the paper's lift-off ``x_b - x_t = l``; ``timer``: the paper's robot-guards lift-off
#: at the touchdown plus the delay) and known-time events (``release``, ``retract``, ``leg``).
GUARDS = ("start", "end", "lift", "timer")


@dataclass(frozen=True)
class Step:
    """One event of an episode: ``kind`` (see :data:`GUARDS`), the known time ``t`` (NaN for
    guards), the sensor's interval ``(lo, hi]`` of a guard event, its pseudo-measurement index
    ``edge`` (-1: none) and, for ``leg``, the new leg's index."""

    kind: str
    t: float = math.nan
    lo: float = math.nan
    hi: float = math.nan
    edge: int = -1
    leg: int = -1


@dataclass(frozen=True)
class EpisodeProgram:
    """The data-ordered chain of one episode (see the module docstring): the physics, the
    start ``t_a`` and end ``t_close``, the steps, the legs (``legs[i]`` a :class:`LegModel`;
    ``leg0`` the one at ``t_a``), the compression sample times ``ts``, the edges' intervals
    (``edges``: ``(lo, hi)`` per pseudo-measurement, the touchdown first), the index of the
    edge that ends the last contact (``end_edge``, -1 if none), the tendon's delay and, for the
    robot physics, the time ``t_plate`` at which the state's plate height is given."""

    physics: str
    t_a: float
    t_close: float
    steps: tuple
    legs: tuple
    leg0: int
    ts: np.ndarray
    edges: tuple
    end_edge: int
    delay_s: float
    t_plate: float
    #: the last solved time of each guard event (first row, by step index), the next
    #: evaluation's start; after a Jacobian's batch (row 0 and one coordinate moved in each
    #: other row), ``("lin", step index)``: its row 0, time and gradient, each next Jacobian
    #: row's start; and ``"contact_legs"``, the legs in contact (from the steps)
    warm: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_z(self) -> int:
        return 5 if self.physics == "robot" else 4


def episode_program(
    *,
    physics: str,
    robot_guards: bool,
    delay_s: float,
    t_a: float,
    t_b: float,
    times,
    touch,
    ts,
    t_close: float,
    t_retract: float,
    legs: list,
    t_plate: float = math.nan,
    t_release: float = math.nan,
):
    """The chain of one episode, or a string saying why the data cannot be ordered.

    ``times``, ``touch``: every sample of the episode (from the touch onset ``t_b`` on, before
    ``t_close``); ``ts`` the ones with a compression; ``legs``: ``(t_from, LegModel)`` pieces in
    time order, the first covering ``t_a``; ``t_retract``: the retraction's time (robot physics:
    the first sample at or after ``t_b + delay_s``, or as reported); ``t_release``: the
    release's (robot physics; NaN: at the touch onset ``t_b``)."""
    times = list(times)
    on = np.asarray(touch, dtype=bool)
    touch = on.tolist()
    edges = [(t_a, t_b, "start")]
    for j in (np.flatnonzero(on[1:] != on[:-1]) + 1).tolist():  # the touch sensor's edges
        edges.append((times[j - 1], times[j], "start" if touch[j] else "end"))
    if touch[-1]:
        edges.append((times[-1], t_close, "end"))
    if physics == "paper":
        if len(edges) != 2 and not robot_guards:
            return "the touch sensor went off and on within a stance (not the paper physics)"
        if robot_guards:
            # the contact ends with the retraction, inside (t_a + d, t_b + d]: no measurement
            edges = edges[:1]
            events = [
                Step("start", lo=t_a, hi=t_b, edge=0),
                Step("timer", lo=t_a + delay_s, hi=t_b + delay_s),
            ]
        else:
            events = [
                Step("start", lo=t_a, hi=t_b, edge=0),
                Step("lift", lo=edges[1][0], hi=edges[1][1], edge=1),
            ]
        known = []
    else:
        events = [Step(kind, lo=lo, hi=hi, edge=i) for i, (lo, hi, kind) in enumerate(edges)]
        t_rel = t_b if math.isnan(t_release) else t_release
        known = [Step("release", t=t_rel), Step("retract", t=t_retract)]
    leg_list = [m for _, m in legs]
    for i, (t_from, _m) in enumerate(legs[1:], start=1):
        if t_a < t_from < t_close:
            known.append(Step("leg", t=t_from, leg=i))
    known.sort(key=lambda s: (s.t, s.kind != "release"))
    steps = []
    i = j = 0
    while i < len(events) or j < len(known):
        # times within _SAME_INSTANT_S are one instant (t_a + delay_s can round one ulp past
        # the tick it stands for); the order of a leg change and an edge at one instant is moot
        if j == len(known) or (i < len(events) and events[i].hi <= known[j].t + _SAME_INSTANT_S):
            steps.append(events[i])
            i += 1
        elif i == len(events) or known[j].t <= events[i].lo + _SAME_INSTANT_S:
            steps.append(known[j])
            j += 1
        else:
            what = "tendon switch" if known[j].kind != "leg" else "leg change"
            return (
                f"a {what} at t = {known[j].t:.4f} s falls inside a touch edge's sample "
                "interval: the order of the two is unknown"
            )
    # the mode sequence the steps imply must be the physics'
    contact, tendon = False, RETRACTED
    for s in steps:
        if s.kind == "start":
            if contact:
                return "a contact start while in contact"  # pragma: no cover - by construction
            contact = True
            if physics == "paper":
                tendon = RELEASED
        elif s.kind in ("end", "lift", "timer"):
            contact = False
            if physics == "paper":
                tendon = RETRACTED
        elif s.kind == "release":
            if tendon == RELEASED:
                return "a release while released"  # pragma: no cover - by construction
            tendon = RELEASED
        elif s.kind == "retract":
            tendon = RETRACTED
    if contact or tendon != RETRACTED:
        return "the episode does not end in flight with the tendon retracted"
    end_edge = -1
    for s in steps:
        if s.kind in ("end", "lift") and s.edge >= 0:
            end_edge = s.edge
    return EpisodeProgram(
        physics=physics,
        t_a=float(t_a),
        t_close=float(t_close),
        steps=tuple(steps),
        legs=tuple(leg_list),
        leg0=0,
        ts=np.asarray(ts, dtype=float),
        edges=tuple((lo, hi) for lo, hi, _ in edges),
        end_edge=end_edge,
        delay_s=float(delay_s),
        t_plate=float(t_plate),
    )


def _contact_legs(prog: EpisodeProgram) -> tuple:
    """The legs (indices into ``prog.legs``) the episode is in contact with (from its steps)."""
    contact, legs = False, set()
    leg_i = prog.leg0
    for st in prog.steps:
        if contact:
            legs.add(leg_i)
        if st.kind == "start":
            contact = True
        elif st.kind in ("end", "lift", "timer"):
            contact = False
        elif st.kind == "leg":
            leg_i = st.leg
    if contact:
        legs.add(leg_i)
    return tuple(sorted(legs))


def _contact_segments(prog: EpisodeProgram, log_k, log_d) -> dict:
    """The contact bases of every leg the episode is in contact with, for the grounds given,
    from one batched eigendecomposition: ``{leg index: (lam, V, Vinv, (z_eq retracted,
    z_eq released), folded modes)}`` (``z_eq`` NaN for a tendon state the physics has not)."""
    legs = prog.warm.get("contact_legs")
    if legs is None:
        legs = prog.warm["contact_legs"] = _contact_legs(prog)
    if not legs:
        return {}
    g = len(log_k)
    ms = [prog.legs[i] for i in legs]
    A = ms[0].contact_matrices(log_k, log_d)
    if len(ms) > 1:
        A = np.concatenate([A] + [m.contact_matrices(log_k, log_d) for m in ms[1:]])
    lam, V = np.linalg.eig(A)
    Vinv = np.linalg.inv(V)
    # z_eq = -A^-1 b for each tendon state the physics has (one solve for both)
    have = [t for t in (RETRACTED, RELEASED) if ms[0].b_contact[t] is not None]
    if len(ms) == 1:
        B = np.broadcast_to(ms[0].b_contact_columns, (g, 4, len(have)))
    else:
        B = np.concatenate([np.broadcast_to(m.b_contact_columns, (g, 4, len(have))) for m in ms])
    sol = -np.linalg.solve(A, B)
    z_eq = [np.full((len(A), 4), np.nan)] * 2
    for j, t in enumerate(have):
        z_eq[t] = sol[..., j]
    folded = _fold(lam)
    if len(ms) == 1:
        return {legs[0]: (lam, V, Vinv, tuple(z_eq), folded)}
    out = {}
    for j, i in enumerate(legs):
        sl = slice(j * g, (j + 1) * g)
        fold = tuple(x[sl] for x in folded)
        out[i] = (lam[sl], V[sl], Vinv[sl], (z_eq[0][sl], z_eq[1][sl]), fold)
    return out


def _or(x, default):
    return default if x is None else x


def _jacobian_steps(W: np.ndarray):
    """For a Jacobian's batch (forward differences: row 0 and one coordinate moved in each
    other row) the steps, else None."""
    n = W.shape[0]
    if n != W.shape[1] + 1:
        return None
    d = W[1:] - W[0]
    steps = np.diagonal(d)
    return steps if np.count_nonzero(d) == n - 1 and steps.all() else None


def _guard_start(warm: dict, i_step: int, mid: float, W: np.ndarray, jacobian: bool):
    """Where Newton starts the guard event of step ``i_step``: the last solution, if inside the
    sensor's interval (nearby points: it is close), else the interval's middle; for a
    Jacobian's batch after another, each row's own linear prediction from it."""
    lin = warm.get(("lin", i_step)) if jacobian else None
    if lin is not None:
        return lin[1] + (W - lin[0]) @ lin[2]
    return warm.get(i_step, mid)


def _keep_guard(warm: dict, i_step: int, st: Step, T, ok0, solved, W, steps) -> None:
    """Keep step ``i_step``'s event times ``T`` (one per row) as the next evaluation's start
    when row 0's is valid (``ok0``) and inside its interval; for a Jacobian's batch
    (``steps``) whose every row was ``solved``, also row 0's time and gradient."""
    T0 = float(T[0])
    if ok0 and st.lo < T0 <= st.hi:
        warm[i_step] = T0
        if steps is not None and solved:
            warm[("lin", i_step)] = (W[0].copy(), T[0], (T[1:] - T0) / steps)
    else:
        warm.pop(i_step, None)
        warm.pop(("lin", i_step), None)


def evaluate(
    prog: EpisodeProgram, W: np.ndarray, *, rank_only: bool = False, backend: str = "auto"
):
    """The episode map for each row of ``W`` (m, n_w): ``w = [x_b, v_b, x_t, v_t, (r),
    log k_g, log d_g]`` with the hopper's state at ``t_a`` and (robot physics) the plate height
    at ``t_plate``. Returns ``(c, ev, z_close, ok, t_touchdown, t_end)``: the compressions at
    ``prog.ts`` (m, k), the guard events' times at the edges (m, n_edges), the state
    ``[x_b, v_b, x_t, v_t, (r)]`` at ``t_close``, a validity mask (finite, events solved and in
    order), the touchdown and the last contact end.

    ``rank_only``: for ranking candidate points only (a grid of starting points): a row whose
    guard event Newton does not find within :data:`RANK_NEWTON_ITERATIONS` is not ok (no
    closest approach: such a point's events are not the data's).

    ``backend``: ``"auto"`` (the compiled kernel ``hasta_episode`` of ``_march.c`` where it is
    built, else NumPy), ``"numpy"`` (:func:`_evaluate`, the reference) or ``"compiled"``; the
    two give the same map to rounding (tests)."""
    from hasta_ctrl.sim._compiled import select

    kern = select(backend, 1)
    with np.errstate(all="ignore"):
        if kern is not None and kern.episode is not None:
            return _evaluate_compiled(kern.episode, prog, W, rank_only)
        if backend == "compiled":
            raise RuntimeError("the compiled episode map is not built (hasta_ctrl/sim/_march.c)")
        return _evaluate(prog, W, rank_only)


def compiled_episode_map() -> bool:
    """Whether :func:`evaluate` runs the compiled kernel (``backend="auto"``)."""
    from hasta_ctrl.sim._compiled import kernels

    k = kernels()
    return k is not None and k.episode is not None


#: Batches of more rows than this (grids of starting points) find their distinct grounds by
#: sorting; smaller ones (Jacobians) take each row off the first row's ground as its own.
_FEW_ROWS = 16

_KINDS = {"start": 0, "end": 1, "lift": 2, "timer": 3, "release": 4, "retract": 5, "leg": 6}


class _CompiledProgram:
    """A program's arrays for ``hasta_episode`` (built once per program, kept in its ``warm``;
    the legs' flight arrays once per leg, kept on the leg)."""

    def __init__(self, prog: EpisodeProgram):
        from hasta_ctrl.sim._compiled import EpisodeArrays

        steps = prog.steps
        legs = prog.legs
        mf = len(legs[0].fl_lam)
        if any(len(m.fl_lam) != mf for m in legs):
            raise ValueError("the legs of one episode must have as many flight modes")
        contact = prog.warm.get("contact_legs")
        if contact is None:
            contact = prog.warm["contact_legs"] = _contact_legs(prog)
        self.contact = contact
        self.legs = [legs[i] for i in contact]
        slot = [-1] * len(legs)
        for j, i in enumerate(contact):
            slot[i] = j
        nan4 = (math.nan,) * 4
        b = [[_or(legs[i].b_contact[t], nan4) for t in (RETRACTED, RELEASED)] for i in contact]
        # the steps' integers (kind, edge, new leg; the legs' contact slots) and times (known
        # time, the sensor interval's middle), one array each
        n = len(steps)
        ints = np.empty(3 * n + len(legs), dtype=np.int64)
        ints[:n] = [_KINDS[st.kind] for st in steps]
        ints[n : 2 * n] = [st.edge for st in steps]
        ints[2 * n : 3 * n] = [st.leg for st in steps]
        ints[3 * n :] = slot
        times = np.empty(2 * n)
        times[:n] = [st.t for st in steps]
        times[n:] = [0.5 * (st.lo + st.hi) for st in steps]
        ts = np.ascontiguousarray(prog.ts, dtype=float)
        cb = np.array(b, dtype=float).reshape(-1) if b else np.zeros(8)
        if len(legs) == 1:
            flight, fptrs = legs[0]._episode_flight()
        else:
            fl = [m._episode_flight()[0] for m in legs]
            flight = tuple(np.concatenate([f[j] for f in fl]) for j in range(7))
            fptrs = [a.ctypes.data for a in flight]
        self.keep = (ints, times, ts, cb, flight)  # the arrays the pointers point into
        pi, pt = ints.ctypes.data, times.ctypes.data
        ptrs = dict(
            kind=pi,
            edge=pi + 8 * n,
            leg=pi + 16 * n,
            slot=pi + 24 * n,
            t_known=pt,
            mid=pt + 8 * n,
            ts=ts.ctypes.data,
            cb=cb.ctypes.data,
        )
        ptrs.update(zip(("fT", "fTinv", "fq_eq", "fa", "fW", "fVinv", "flam"), fptrs, strict=True))
        self.guards = [i for i, st in enumerate(steps) if st.kind in GUARDS[:3]]
        self.mids = times[n:]
        self.arrays = EpisodeArrays(
            n_steps=n,
            n_ts=len(ts),
            n_edges=len(prog.edges),
            mf=mf,
            n_grounds=0,
            robot=int(prog.physics == "robot"),
            leg0=prog.leg0,
            rank_only=0,
            iterations=NEWTON_ITERATIONS,
            t_a=prog.t_a,
            t_close=prog.t_close,
            l=legs[0].l,
            delay=prog.delay_s,
            max_offset=MAX_EVENT_OFFSET_S,
            newton_tol=NEWTON_TOL_S,
            **ptrs,
        )


def _evaluate_compiled(kernel, prog: EpisodeProgram, W: np.ndarray, rank_only: bool = False):
    """:func:`_evaluate` by the compiled kernel: the contact modes' eigendecompositions (one
    batched NumPy ``eig`` over the distinct grounds), the guard events' starts and their
    warm-start bookkeeping here; the bases' inverses and equilibria and the chain per row in
    C."""
    # kept in the warm starts, which a program on fewer samples shares (estimator's coarse
    # map): one per sample array, which the entry holds (so its id stays its own)
    key = ("compiled", id(prog.ts))
    hit = prog.warm.get(key)
    if hit is None or hit[0] is not prog.ts:
        hit = prog.warm[key] = (prog.ts, _CompiledProgram(prog))
    cp = hit[1]
    n = W.shape[0]
    nz = prog.n_z
    n_steps, n_ts, n_edges = len(prog.steps), len(prog.ts), len(prog.edges)
    # the inputs in one array (rows z0 (4), r0, k_g, d_g, kappa, then the events' starts)
    inp = np.empty((8 + n_steps, n))
    lk, ld = W[:, nz], W[:, nz + 1]
    inp[:4] = W[:, :4].T
    np.exp(lk, out=inp[5])
    np.exp(ld, out=inp[6])
    np.exp(lk - ld, out=inp[7])
    if prog.physics == "robot":
        inp[4] = W[:, 4] * np.exp(-inp[7] * (prog.t_a - prog.t_plate))
    else:
        inp[4] = 0.0
    if n > _FEW_ROWS:  # a grid of starting points: every distinct ground once
        _, pick, rows = np.unique(lk + 1j * ld, return_index=True, return_inverse=True)
    else:  # a Jacobian's batch: the first row's ground and one per moved row
        rows, pick = _ground_rows(lk, ld)
    g = len(pick)
    nslot = len(cp.contact)
    # per slot and ground: lam (4), V (16), then V^-1 (16, filled in C); z_eq (filled in C)
    basis = np.empty((max(nslot, 1), g, 36), dtype=complex)
    czeq = np.empty((max(nslot, 1), g, 8))
    if nslot:
        A = np.concatenate([m.contact_matrices(lk[pick], ld[pick]) for m in cp.legs])
        lam, V = np.linalg.eig(A)
        basis[:, :, :4] = lam.reshape(nslot, g, 4)
        basis[:, :, 4:20] = V.reshape(nslot, g, 16)
    # the guard events' starts (as in _evaluate)
    steps = _jacobian_steps(W)
    start = inp[8:]
    start.fill(np.nan)
    warm = prog.warm
    for i in cp.guards:
        start[i] = _guard_start(warm, i, cp.mids[i], W, steps is not None)
    ground = rows.astype(np.int64)
    # the outputs in one array (c, ev, z_close, t_td, t_end, T per step; the C kernel's
    # layout) and the flags in another (ok, then Newton solved and ok per row and step)
    sizes = [0]
    for size in (n * n_ts, n * n_edges, 5 * n, n, n, n * n_steps):
        sizes.append(sizes[-1] + size)
    out = np.full(sizes[-1], np.nan)
    c, ev, z_close, t_td, t_end, T_steps = (
        out[a:b] for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    )
    c, ev, z_close = c.reshape(n, n_ts), ev.reshape(n, n_edges), z_close.reshape(n, 5)
    T_steps = T_steps.reshape(n, n_steps)
    flags = np.zeros(n * (1 + 2 * n_steps), dtype=np.uint8)
    flags[:n] = np.isfinite(W).all(axis=1)
    a = cp.arrays
    a.n_grounds, a.rank_only = g, int(rank_only)
    a.cbasis, a.czeq = basis.ctypes.data, czeq.ctypes.data
    kernel(a, n, inp.ctypes.data, ground.ctypes.data, flags.ctypes.data, out.ctypes.data, nslot)
    ok = flags[:n].astype(bool)
    good, ok_steps = flags[n:].reshape(2, n, n_steps)
    for i in cp.guards:
        _keep_guard(
            warm, i, prog.steps[i], T_steps[:, i], ok_steps[0, i], good[:, i].all(), W, steps
        )
    z_close = z_close if prog.physics == "robot" else z_close[:, :4]
    return c, ev, z_close, ok, t_td, t_end


def _evaluate(prog: EpisodeProgram, W: np.ndarray, rank_only: bool = False):
    n = W.shape[0]
    nz = prog.n_z
    robot = prog.physics == "robot"
    lk, ld = W[:, nz], W[:, nz + 1]
    k_g, d_g = np.exp(lk), np.exp(ld)
    kappa = np.exp(lk - ld)
    z = W[:, :4]  # read only (each phase's state is a new array)
    r = W[:, 4] * np.exp(-kappa * (prog.t_a - prog.t_plate)) if robot else np.zeros(n)
    cur = np.full(n, prog.t_a)
    ts = prog.ts
    c = np.full((n, len(ts)), np.nan)
    ev = np.full((n, len(prog.edges)), np.nan)
    ok = np.isfinite(W).all(axis=1)
    t_td = np.full(n, np.nan)
    t_end = np.full(n, np.nan)
    contact, tendon, leg_i = False, RETRACTED, prog.leg0
    td_set = False
    rows, pick = _ground_rows(lk, ld)
    bases = _contact_segments(prog, lk[pick], ld[pick])
    steps = _jacobian_steps(W)  # a Jacobian's batch: its forward-difference steps

    per_row: dict = {}  # the contact bases gathered to the rows, per (leg, tendon)

    def phase():
        leg = prog.legs[leg_i]
        if not contact:
            return leg.flight(z, tendon)
        key = (leg_i, tendon)
        if key not in per_row:
            if leg_i not in per_row:  # the tendon changes only the equilibrium (b)
                lam, V, Vinv, _, fold = bases[leg_i]
                lam_r = lam[rows]
                per_row[leg_i] = (
                    lam_r,
                    V[rows],
                    Vinv[rows],
                    tuple(x[rows] for x in fold),
                    (lam_r.real < 0).all(axis=1),
                )
            lam_r, V_r, Vinv_r, fold_r, decays = per_row[leg_i]
            z_eq = bases[leg_i][3][tendon][rows]
            ok_r = decays & np.isfinite(z_eq).all(axis=1)
            by_ground = (bases[leg_i][4][2], rows)
            per_row[key] = (lam_r, V_r, Vinv_r, z_eq, fold_r, ok_r, by_ground)
        return StancePhase(None, None, z, None, basis=per_row[key])

    def guard_form(ph, kind):
        """The guard of ``kind`` as a linear functional of the state in phase ``ph``."""
        if kind == "start":
            return ph.functional(_W_XT)
        if kind == "end":  # F_g = -k_g x_t - d_g v_t, one ground per row
            w = np.zeros((n, 4))
            w[:, 2], w[:, 3] = -k_g, -d_g
            return ph.functional(w)
        return ph.functional(_W_LIFT)  # lift: x_b - x_t - l

    def guard(ph, kind, form, s, r0):
        """The guard of ``kind`` and its rate at offsets ``s`` of phase ``ph``."""
        g, gp = ph.functional_rate(form, s)
        if kind == "start":
            if robot:
                rr = r0 * np.exp(-kappa * s)
                return g - rr, gp + kappa * rr
            return g, gp
        if kind == "end":
            return g, gp
        return g - prog.legs[0].l, gp  # lift

    def _safe(x):
        """``x`` where ``|x| > 1e-9``, else ``-1e-9`` for a negative ``x`` and ``1e-9``
        otherwise (also for NaN)."""
        return np.where(x < 0, np.minimum(x, -1e-9), np.fmax(x, 1e-9))

    def _clip(x):
        return np.minimum(np.maximum(x, -5e-3), 5e-3)

    def newton(ph, kind, s0, r0):
        """Newton on the guard of ``kind`` in phase ``ph`` from offsets ``s0``. Rows whose guard
        does not cross near there (a point far from the data: the toe never reaches the plate,
        the force never vanishes) take the guard's closest approach instead (Newton on its
        rate): the map goes on continuously, and the data's misfit says how far off it is."""
        form = guard_form(ph, kind)
        s = s0
        for _ in range(RANK_NEWTON_ITERATIONS if rank_only else NEWTON_ITERATIONS):
            g, gp = guard(ph, kind, form, s, r0)
            step = _clip(g / _safe(gp))
            s = s - step
            if np.abs(step).max() <= NEWTON_TOL_S:  # every row (a NaN is not converged)
                return s, np.ones(n, dtype=bool)
        good = np.abs(step) <= NEWTON_TOL_S
        if rank_only:
            return s, good
        bad = ~good
        s2 = s0.copy()
        for _ in range(NEWTON_ITERATIONS):
            _, gp = guard(ph, kind, form, s2, r0)
            _, gp2 = guard(ph, kind, form, s2 + 1e-6, r0)
            step = _clip(gp / _safe((gp2 - gp) / 1e-6))
            s2 = s2 - step
            near = np.abs(step) <= 1e-9
            if near[bad].all():
                break
        use = bad & near
        return np.where(use, s2, s), good | use

    def advance(ph, T):
        """Fill the samples in [cur, T) from ``ph`` and move the state to ``T``."""
        nonlocal z, r
        j0 = int(ts.searchsorted(np.fmin.reduce(cur)))
        j1 = int(ts.searchsorted(np.fmax.reduce(T)))
        if j1 > j0:
            tw = ts[j0:j1]
            S = tw[None, :] - cur[:, None]
            mask = (S >= 0) & (tw[None, :] < T[:, None])
            vals = ph.values_window(_W_C, prog.legs[0].l, tw, cur)
            if vals is None:
                vals = ph.values(_W_C, prog.legs[0].l, np.where(mask, S, 0.0))
            c[:, j0:j1] = np.where(mask, vals, c[:, j0:j1])
        s = T - cur
        zz = ph.state(s)
        if contact:
            r = zz[:, 2].copy()
        elif robot:
            r = r * np.exp(-kappa * s)
        z = zz

    for i_step, st in enumerate(prog.steps):
        ph = phase()
        if isinstance(ph, StancePhase):
            ok &= ph.ok
        if st.kind == "timer":
            T = t_td + prog.delay_s
        elif st.kind in GUARDS:
            mid = 0.5 * (st.lo + st.hi)
            start = _guard_start(prog.warm, i_step, mid, W, steps is not None)
            s, good = newton(ph, st.kind, np.maximum(start - cur, 0.0), r)
            T = cur + s
            ok &= good & (np.abs(T - mid) < MAX_EVENT_OFFSET_S)
            _keep_guard(prog.warm, i_step, st, T, ok[0], good.all(), W, steps)
        else:
            T = np.full(n, st.t)
        # A point whose event falls on the other side of a known-time event (e.g. a touchdown
        # after the release sample) is not in the data's order: its phase between the two
        # runs backwards (the closed form at a negative duration), which continues the map
        # analytically across the boundary instead of breaking it.
        advance(ph, T)
        cur = T
        if st.edge >= 0:
            ev[:, st.edge] = T
        if st.kind == "start":
            contact = True
            if not td_set:  # the first contact start is the touchdown
                t_td, td_set = T.copy(), True
            if not robot:
                tendon = RELEASED
        elif st.kind in ("end", "lift", "timer"):
            contact = False
            t_end = T.copy()
            if not robot:
                tendon = RETRACTED
        elif st.kind == "release":
            tendon = RELEASED
        elif st.kind == "retract":
            tendon = RETRACTED
        elif st.kind == "leg":
            leg_i = st.leg
    ph = phase()
    advance(ph, np.full(n, prog.t_close))
    z_close = np.column_stack([z, r]) if robot else z
    ok &= np.isfinite(c).all(axis=1) & np.isfinite(z_close).all(axis=1)
    ok &= np.isfinite(ev).all(axis=1)
    return c, ev, z_close, ok, t_td, t_end
