"""Periodic hopping as fixed points of the return map: Newton, Floquet multipliers, statuses.

The steady hop of ``docs/model.md`` is a fixed point ``u* = P(u*)`` of the lift-off return map
(:class:`hasta_ctrl.sim.return_map.HopMap`, reduced coordinates ``u = (x_t, v_b, v_t)``). Instead of
hopping until ten apexes agree, :func:`find_orbits`:

1. hops from the release (the release hop and ``warmup_hops`` more, 1 by default: the
   simulator's hop, evaluated by the compiled hop, equal to rounding, so a run that fails there
   fails as in the simulation; from the state after hop 1 Newton needs fewer iterations than
   from the release hop's lift-off, and the linearity test below, on hops 1 and 2, passes for
   more runs at once);
2. solves ``P(u) = u`` by Newton, ``u <- u - (DP - I)^-1 (P(u) - u)``, with the exact Jacobian
   ``DP`` (saltation terms included), from the last lift-off state: its first evaluation is the
   simulation's next hop; a run converges when its scaled step is below ``newton_tol``, or below
   ``100 newton_tol`` with the error left after it predicted (quadratic rate) below
   ``newton_error_tol``, and the step is then applied (error of the order of its square); the
   eigenvalues of ``DP`` at the last iterate are the Floquet multipliers ``mu``;
3. classifies the orbit (``orbit``): ``stable`` (every ``|mu| < 1``), ``unstable`` (a
   ``|mu| > 1``: the simulation can never settle there), ``period_k`` (no stable fixed point of
   ``P``, but one of ``P^k``, ``k = 2..max_period``, of least period ``k``), ``none``;
4. decides the run's ``status`` in the simulation's vocabulary (``ok``, ``no_liftoff``, ...):
   ``ok`` when the orbit is stable, the last hops obey its linearisation (``|e_w - DP e_{w-1}|
   <= linear_tol |e_w|``, ``e = u - u*``, and the map's Jacobian at the start of the last hop is
   within ``linear_tol`` of ``DP``: the run is inside the orbit's linear neighbourhood, so the
   simulated hops converge to it) and the linearised apex sequence settles (ten apexes
   within ``apex_tol_m``) within the hop limit; ``hops`` is that predicted hop count.
   A run whose first predicted window already agrees has its hops made judged too (their
   apexes evaluated in one batch, :func:`_hops_with_history`). A run the analysis cannot
   decide this way hops on (``extra_hops`` more, in rounds of ``round_hops``, failures decided
   on the way) and is finally simulated (``decided_by = "simulation"``: hopped again from its
   release by the simulator's own hop and judged by the simulation's rules, bit for bit;
   :func:`_simulation_of`), so that ``status`` always means what ``hasta sweep`` means by it.

``apex_m`` of an ``ok`` run is the apex of the exact orbit (the simulation reports the mean of
its last ten apexes, within ``apex_tol_m`` of it); ``apex_std_m`` is 0 (an orbit has no spread).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from itertools import chain

import numpy as np

from hasta_ctrl.params import ParamBatch
from hasta_ctrl.sim.events import maximum_on_interval
from hasta_ctrl.sim.return_map import Hop, HopMap
from hasta_ctrl.sim.simulate import SimOptions, _classify_unconverged, mark_steady

__all__ = ["FixedPointOptions", "Orbits", "NewtonResult", "find_orbits", "newton", "ORBIT_COLUMNS"]

#: Scaled distance above which two points of a cycle are distinct (least period).
_DISTINCT = 1e-6
#: Scale of the section coordinates (x_t [m], v_b, v_t [m/s]) in Newton's convergence test.
_SCALE = np.array([1e-2, 1.0, 1.0])


@dataclass(frozen=True)
class FixedPointOptions:
    """Settings of the fixed-point analysis (see the module docstring)."""

    warmup_hops: int = 1
    newton_iterations: int = 12
    newton_tol: float = 1e-7
    newton_error_tol: float = 1e-12
    linear_tol: float = 0.1
    round_hops: int = 3
    extra_hops: int = 12
    fallback: bool = True

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "fallback":
                if not isinstance(v, bool):
                    raise ValueError(f"FixedPointOptions.fallback must be True or False, got {v!r}")
                continue
            integer = f.type in ("int", int)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not np.isfinite(v)
                or v < (0 if f.name in ("extra_hops", "warmup_hops") else 1e-300)
                or (integer and int(v) != v)
            ):
                kind = "a non-negative integer" if integer else "a positive number"
                raise ValueError(f"FixedPointOptions.{f.name} must be {kind}, got {v!r}")


#: Columns the fixed-point method adds to a sweep table (after the simulation's columns).
ORBIT_COLUMNS = (
    "orbit",
    "orbit_period",
    "orbit_cycle_apexes_m",
    "orbit_mu_abs_max",
    "fixed_point_apex_m",
    "fixed_point_x_t_m",
    "fixed_point_v_b_m_s",
    "fixed_point_v_t_m_s",
    "fixed_point_flight_duration_s",
    "fixed_point_stance_duration_s",
    "mu1_re",
    "mu1_im",
    "mu2_re",
    "mu2_im",
    "mu3_re",
    "mu3_im",
    "newton_iterations",
    "decided_by",
)


@dataclass(frozen=True)
class Orbits:
    """Per-run results of :func:`find_orbits` (arrays of length ``N``).

    ``status``, ``apex_m``, ``apex_std_m``, ``hops``, ``reason``, ``cycle_apexes`` mean what the
    simulation's do (``apex_m`` is the exact orbit's apex, ``apex_std_m`` 0, ``hops`` the
    predicted hop of the simulation's steady state). ``orbit``: ``stable``, ``unstable``,
    ``period_<k>`` or ``none``; ``orbit_period``, ``orbit_cycle_apexes`` and ``orbit_mu_abs_max``
    (the spectral radius of ``DP^k`` there) describe that orbit. The period-1 fixed point,
    whenever one was found (stable or unstable): ``u`` ``(N, 3)`` (NaN if none), its apex
    ``fixed_point_apex_m``, flight and stance durations, and ``multipliers`` ``(N, 3)`` (the
    eigenvalues of ``DP`` by decreasing modulus). ``sensitivity`` ``(N, 9)``: ``d
    fixed_point_apex / d theta`` when asked for. ``decided_by``: ``fixed_point`` or
    ``simulation`` (the run was simulated to learn its status).
    """

    params: ParamBatch
    options: SimOptions
    status: np.ndarray
    apex_m: np.ndarray
    apex_std_m: np.ndarray
    hops: np.ndarray
    reason: np.ndarray
    cycle_apexes: list
    orbit: np.ndarray
    orbit_period: np.ndarray
    orbit_cycle_apexes: list
    orbit_mu_abs_max: np.ndarray
    u: np.ndarray
    fixed_point_apex_m: np.ndarray
    flight_duration_s: np.ndarray
    stance_duration_s: np.ndarray
    multipliers: np.ndarray
    iterations: np.ndarray
    decided_by: np.ndarray
    sensitivity: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.status)

    def to_frame(self):
        """The sweep table: :data:`hasta_ctrl.study.sweep.SWEEP_COLUMNS` first (meaning what the
        simulation's do), the robot parameters, ``h0``, ``cycle_apexes_m``, ``reason``, then
        :data:`ORBIT_COLUMNS` and, when computed, the sensitivities ``dapex_d<name>``."""
        import pandas as pd

        p = self.params
        data = {k: p[k] for k in ("k_l", "d_l", "E_in", "k_g", "d_g")}
        data.update(apex_m=self.apex_m, apex_std_m=self.apex_std_m, hops=self.hops)
        data["status"] = self.status
        for k in ("m_b", "m_t", "l", "g", "h0"):
            data[k] = p[k]
        memo: dict = {}  # an ok run's cycle and orbit share their apex: formatted once
        data["cycle_apexes_m"] = _joined(self.cycle_apexes, memo)
        data["reason"] = self.reason
        data.update(
            orbit=self.orbit,
            orbit_period=self.orbit_period,
            orbit_cycle_apexes_m=_joined(self.orbit_cycle_apexes, memo),
            orbit_mu_abs_max=self.orbit_mu_abs_max,
            fixed_point_apex_m=self.fixed_point_apex_m,
            fixed_point_x_t_m=self.u[:, 0],
            fixed_point_v_b_m_s=self.u[:, 1],
            fixed_point_v_t_m_s=self.u[:, 2],
            fixed_point_flight_duration_s=self.flight_duration_s,
            fixed_point_stance_duration_s=self.stance_duration_s,
        )
        mu = self.multipliers
        for j in range(3):
            data[f"mu{j + 1}_re"], data[f"mu{j + 1}_im"] = mu[:, j].real, mu[:, j].imag
        data.update(newton_iterations=self.iterations, decided_by=self.decided_by)
        if self.sensitivity is not None:
            from hasta_ctrl.study.sensitivity import SENSITIVITY_COLUMNS

            for j, name in enumerate(SENSITIVITY_COLUMNS):
                data[name] = self.sensitivity[:, j]
        return pd.DataFrame(data)


def _joined(cycles, memo: dict | None = None) -> list[str]:
    """``;``-joined apexes per run (the simulation's ``cycle_apexes_m`` format, ``.12g``).
    ``memo`` (filled here) maps apexes already formatted to their text: an ok run's cycle and
    its orbit's are the same apex (zeros, whose sign a key would lose, are not kept)."""
    lens = [len(c) for c in cycles]
    flat = np.fromiter(chain.from_iterable(cycles), float, sum(lens)).tolist()
    fmt = "{:.12g}".format
    if memo is None:
        texts = list(map(fmt, flat))
    else:
        get = memo.get
        texts = [get(a) or fmt(a) for a in flat]
        memo.update(zip(flat, texts, strict=True))
        memo.pop(0.0, None)  # 0.0 and -0.0 are one key
    if len(texts) == len(lens) and all(n == 1 for n in lens):
        return texts
    out, i = [], 0
    for n in lens:
        out.append(texts[i] if n == 1 else ";".join(texts[i : i + n]))
        i += n
    return out


def _power(m: HopMap, idx: np.ndarray, u: np.ndarray, k: int, jacobian: bool = True):
    """``P^k(u)`` in section coordinates, its Jacobian ``(n, 3, 3)``, which runs completed all
    ``k`` hops, and the hops (certified)."""
    z = m.embed(idx, u)
    ok = np.ones(idx.size, dtype=bool)
    jac = np.broadcast_to(np.eye(3), (idx.size, 3, 3)).copy() if jacobian else None
    hops = []
    for _ in range(k):
        h = m.hop(idx, z, jacobian=jacobian, fused=True)
        ok &= h.ok
        if jacobian:
            jac = m.reduce_jacobian(h.jac) @ jac
        z = np.where(h.ok[:, None], h.z_lo, z)
        hops.append(h)
    return m.reduce(z), jac, ok, hops


@dataclass(frozen=True)
class NewtonResult:
    """``u`` ``(n, 3)`` (the point after the last step), ``converged``, Newton steps taken; for
    period 1 the hop from the start point (``first``, ``P(u0)``) and, per converged run, the
    hop of its last iterate and the last step (``last``: a list of ``(runs, hop, step)`` with
    ``runs`` indices into ``idx``)."""

    u: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    first: Hop | None
    last: list


def newton(
    m: HopMap,
    idx: np.ndarray,
    u0: np.ndarray,
    *,
    period: int = 1,
    iterations: int = 12,
    tol: float = 1e-7,
    error_tol: float = 0.0,
    z0: np.ndarray | None = None,
) -> NewtonResult:
    """Newton on ``P^period(u) = u`` from ``u0`` ``(n, 3)`` for runs ``idx``.

    A run converges when its scaled Newton step ``s_k`` (``x_t`` in 1 cm, velocities in 1 m/s)
    falls below ``tol``, or below ``100 tol`` when the error left after it, predicted from the
    observed quadratic rate (``e_{k+1} = C s_k^2`` with ``C = s_k / s_{k-1}^2``), is below
    ``error_tol``; ``u`` is then the point after that step (quadratic convergence: its error is
    of the order of the step squared). A run whose iterate leaves the map's domain (a hop fails)
    or whose step is not finite stops unconverged. For period 1 the first evaluation, the hop
    from ``u0`` (from the full states ``z0`` when given: a simulated lift-off state, whose
    ``x_b`` is ``x_t + l`` only to rounding), is returned as ``first``.
    """
    n = idx.size
    u = np.array(u0, dtype=float)
    converged = np.zeros(n, dtype=bool)
    used = np.zeros(n, dtype=int)
    work = np.arange(n)
    prev = np.full(n, np.nan)  # each run's last scaled step (NaN: no rate yet)
    eye = np.eye(3)
    first = None
    last = []
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(iterations):
            if work.size == 0:
                break
            if period == 1:
                # The first evaluation is the hop from u0 (from z0 when given: the simulated
                # state itself, x_b = x_t + l only to rounding), so it is the next simulated hop.
                if first is None and z0 is not None:
                    z = z0[work]
                else:
                    z = m.embed(idx[work], u[work])
                h = m.hop(idx[work], z, jacobian=True, fused=True)
                if first is None:
                    first = h
                Pu, J, ok = m.reduce(h.z_lo), m.reduce_jacobian(h.jac), h.ok
            else:
                Pu, J, ok, _ = _power(m, idx[work], u[work], period)
            F = Pu - u[work]
            good = ok & np.isfinite(J).all(axis=(1, 2)) & np.isfinite(F).all(axis=1)
            step = np.full_like(F, np.nan)
            if good.any():
                step[good] = _solve(J[good] - eye, -F[good])
            good &= np.isfinite(step).all(axis=1)
            used[work] += 1
            u[work[good]] += step[good]
            size = np.abs(step / _SCALE).max(axis=1)
            quadratic = (size <= 100 * tol) & (size**3 <= error_tol * prev[work] ** 2)
            done = good & ((size <= tol) | quadratic)
            prev[work] = size
            converged[work[done]] = True
            if period == 1 and done.any():
                last.append((work[done], h.take(done), step[done]))
            keep = good & ~done
            work = work[keep]
    return NewtonResult(u, converged, used, first, last)


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``A x = b`` for ``3 x 3`` systems by the adjugate, ``x = adj(A) b / det(A)``
    (Cramer's rule; Newton's ``(J - I) x = -F`` is well conditioned away from a multiplier at
    1, where any method loses the step). Singular or non-finite systems give NaN rather than an
    exception. Several times faster than LAPACK's per-matrix ``gesv`` at these sizes, and the
    same to rounding (tested)."""
    A = np.moveaxis(A, 0, -1)  # A[i, j] is the (n,) column of entries (i, j)
    # Columns of adj(A): the cross products of the rows (r1 x r2, r2 x r0, r0 x r1).
    k00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    k10 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    k20 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    k01 = A[2, 1] * A[0, 2] - A[2, 2] * A[0, 1]
    k11 = A[2, 2] * A[0, 0] - A[2, 0] * A[0, 2]
    k21 = A[2, 0] * A[0, 1] - A[2, 1] * A[0, 0]
    k02 = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    k12 = A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]
    k22 = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    det = A[0, 0] * k00 + A[0, 1] * k10 + A[0, 2] * k20
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    x = np.empty_like(b)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x[:, 0] = (k00 * b0 + k01 * b1 + k02 * b2) / det
        x[:, 1] = (k10 * b0 + k11 * b1 + k12 * b2) / det
        x[:, 2] = (k20 * b0 + k21 * b1 + k22 * b2) / det
    x[~((det != 0) & np.isfinite(det))] = np.nan
    return x


def _multipliers(jac: np.ndarray) -> np.ndarray:
    """Eigenvalues ``(n, 3)`` sorted by decreasing modulus (NaN rows where not finite)."""
    out = np.full(jac.shape[:2], np.nan, dtype=complex)
    good = np.isfinite(jac).all(axis=(1, 2))
    if good.any():
        mu = np.linalg.eigvals(jac[good])
        order = np.argsort(-np.abs(mu), axis=1, kind="stable")
        out[good] = np.take_along_axis(mu, order, axis=1)
    return out


def _predicted_hops(
    jac, grad, e_w, hop_w, options: SimOptions, apex_star, block: int = 24, made=None
):
    """Hop at which the simulation's rule (``n_converge`` apexes within ``apex_tol_m``) first
    holds on the linearised sequence ``e_{j+1} = DP e_j``, ``apex = apex* + grad . e``, where
    ``e_w`` is the start state of hop ``hop_w + 1``; 0 where it does not hold within the hop
    limit. Without ``made``, also flags runs whose first predicted window already agrees: the
    simulation may have settled earlier, among hops not predicted. ``made`` ``(n, L)``, the
    apexes of the last ``L < n_converge`` hops made (hops ``hop_w - L + 1 .. hop_w``, the rule
    already checked on every window ending among them), starts the windows with them."""
    n = e_w.shape[0]
    nc, H = int(options.n_converge), int(options.max_hops)
    L = 0 if made is None else made.shape[1]
    K = np.zeros(n, dtype=int)
    early = np.zeros(n, dtype=bool)
    if n == 0:
        return K, early
    horizon = H - hop_w  # predicted hops available per run
    early[horizon < nc - L] = True
    pending = np.flatnonzero(horizon >= nc - L)
    # Runs along the last axis (contiguous rows): e[i] is component i of every pending run.
    e = np.ascontiguousarray(e_w[pending].T)
    # The last nc - 1 apexes of the sequence so far (made, then predicted).
    tail = np.empty((0, pending.size)) if made is None else np.ascontiguousarray(made[pending].T)
    done_hops = 0
    while pending.size and done_hops < horizon[pending].max():
        J = np.ascontiguousarray(jac[pending].transpose(2, 1, 0))  # J[c, i] = DP_ic per run
        g, a0 = np.ascontiguousarray(grad[pending].T), apex_star[pending]
        E = np.empty((block, 3, pending.size))  # the predicted e of each hop of the block
        tmp = np.empty_like(e)
        for j in range(block):
            E[j] = e
            nxt = J[0] * e[0]  # DP e, summed in the order J_0 e_0 + J_1 e_1 + J_2 e_2
            nxt += np.multiply(J[1], e[1], out=tmp)
            nxt += np.multiply(J[2], e[2], out=tmp)
            e = nxt
        block_apex = a0 + g[0] * E[:, 0]
        block_apex += g[1] * E[:, 1]
        block_apex += g[2] * E[:, 2]
        seq = np.concatenate([tail, block_apex], axis=0)
        if seq.shape[0] >= nc:
            width = seq.shape[0] - nc + 1  # windows seq[w : w + nc]
            hi, lo = seq[:width].copy(), seq[:width].copy()
            for shift in range(1, nc):
                np.maximum(hi, seq[shift : shift + width], out=hi)
                np.minimum(lo, seq[shift : shift + width], out=lo)
            settled = (hi - lo) <= options.apex_tol_m
            # Window w ends at predicted hop done_hops - tail + w + nc (1-based).
            end = done_hops - tail.shape[0] + np.arange(settled.shape[0]) + nc
            settled &= end[:, None] <= horizon[pending][None, :]
            hit = settled.any(axis=0)
            first = settled.argmax(axis=0)
            runs = pending[hit]
            K[runs] = hop_w[runs] + end[first[hit]]
            early[runs] = (end[first[hit]] == nc) & (made is None)
            keep = ~hit
        else:
            keep = np.ones(pending.size, dtype=bool)
        done_hops += block
        keep &= done_hops < horizon[pending]
        pending, e = pending[keep], e[:, keep]
        tail = seq[-(nc - 1) :, keep]
    return K, early


def _hops_with_history(m, options, runs, history, jac, grad, e_w, hop_w, apex_star):
    """The simulation's hop count for stable runs already inside their orbit's linear
    neighbourhood whose first predicted window agrees (the rule may have held among the hops
    made): the apexes of the hops made (from ``history``, evaluated in one batch: the
    simulator's apex of each hop, to rounding) judged window by window, then the predicted
    apexes after them (:func:`_predicted_hops` with the last hops' apexes). 0 where an apex
    search got stuck or the rule does not hold within the hop limit (the simulation decides)."""
    n, nc, tol = runs.size, int(options.n_converge), options.apex_tol_m
    pos = np.full(len(m), -1)
    pos[runs] = np.arange(n)
    W = int(hop_w.max()) + 1
    apexes = np.full((n, W), np.nan)
    stuck = np.zeros(n, dtype=bool)
    parts = [(pos[r], z0, k) for r, z0, k in history if r.size]
    j, z0, k = (np.concatenate(a) for a in zip(*parts, strict=True))
    sel = j >= 0
    j, z0, k = j[sel], z0[sel], k[sel]
    a, st = _simulated_apex(m, m.hop(runs[j], z0, fused=True), options)
    apexes[j, k] = a
    np.logical_or.at(stuck, j, st)
    K = np.zeros(n, dtype=int)
    open_ = ~stuck
    for end in range(nc, W):  # windows ending at hop `end` (hops end - nc + 1 .. end)
        hit = open_ & (end <= hop_w) & (np.ptp(apexes[:, end - nc + 1 : end + 1], axis=1) <= tol)
        K[hit] = end
        open_ &= ~hit
    for w in np.unique(hop_w[open_]):
        at = np.flatnonzero(open_ & (hop_w == w))
        L = min(nc - 1, int(w))  # windows never hold hop 0's apex
        made = apexes[at, w - L + 1 : w + 1]
        K[at], _ = _predicted_hops(
            jac[at], grad[at], e_w[at], hop_w[at], options, apex_star[at], made=made
        )
    return K


def find_orbits(
    params,
    options: SimOptions | None = None,
    fp: FixedPointOptions | None = None,
    *,
    sensitivities: bool = False,
    periodic: bool = True,
) -> Orbits:
    """The fixed-point analysis of every run (see the module docstring).

    ``options`` are the simulation's (steady-state tolerance, hop limit, time limits,
    ``max_period``; ``robot_guards`` is not supported). With ``sensitivities=True`` the result's
    ``sensitivity`` holds ``d apex / d theta`` ``(N, 9)`` at every period-1 fixed point
    (:mod:`hasta_ctrl.study.sensitivity`). ``periodic=False`` skips the search for period-k
    orbits (``orbit`` is then never ``period_k``; statuses are unchanged).
    """
    options = options or SimOptions()
    fp = fp or FixedPointOptions()
    if options.fixed_hops is not None:
        raise ValueError("the fixed-point method finds steady states; fixed_hops does not apply")
    if not isinstance(params, ParamBatch):
        params = ParamBatch.from_params(params)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _find_orbits(params, options, fp, sensitivities, periodic)


def _find_orbits(params, options, fp, sensitivities, periodic):
    m = HopMap(params, options)
    n = len(params)
    nan = np.full(n, np.nan)
    status = np.full(n, "", dtype=object)
    reason = m.reason.astype(object).copy()
    status[~m.ok] = "numerical"
    hops = np.zeros(n, dtype=int)
    apex = nan.copy()
    apex_std = nan.copy()
    decided = np.full(n, "fixed_point", dtype=object)
    orbit = np.full(n, "none", dtype=object)
    orbit_period = np.zeros(n, dtype=int)
    u_star = np.full((n, 3), np.nan)
    mu = np.full((n, 3), np.nan, dtype=complex)
    orbit_apex = nan.copy()
    T_f_star, T_s_star = nan.copy(), nan.copy()
    iterations = np.zeros(n, dtype=int)
    grad_star = np.full((n, 3), np.nan)
    jac_star = np.full((n, 3, 3), np.nan)
    cycle = [[] for _ in range(n)]
    orbit_cycle = [[] for _ in range(n)]
    orbit_rho = nan.copy()

    # Hop from the release (hop 0) and warm up: the simulator's hops (compiled, to rounding).
    active = np.flatnonzero(m.ok)
    z = m.release()
    u_prev = np.full((n, 3), np.nan)
    # DP at the start of each run's last hop, where that hop was made with its Jacobian
    jac_prev = np.full((n, 3, 3), np.nan)
    u_now = np.full((n, 3), np.nan)
    hop_count = np.zeros(n, dtype=int)  # hops completed (0 = the release hop done)
    history = []  # (runs, start states, hop number) of every simulated hop that completed

    def apply(idx, h):
        """Take the certified hop ``h`` of runs ``idx`` as their next simulated hop (failures
        get the simulation's status); returns the runs still hopping."""
        history.append((idx[h.ok], h.z0[h.ok], hop_count[idx[h.ok]]))
        failed = ~h.ok
        status[idx[failed]] = h.status[failed]
        reason[idx[failed]] = h.reason[failed]
        idx = idx[h.ok]
        z[idx] = h.z_lo[h.ok]
        u_prev[idx] = u_now[idx]
        jac_prev[idx] = np.nan if h.jac is None else m.reduce_jacobian(h.jac[h.ok])
        u_now[idx] = m.reduce(h.z_lo[h.ok])
        hop_count[idx] += 1
        return idx

    def advance(idx, k_hops, jacobian=False):
        """``k_hops`` simulated hops of runs ``idx`` (the last with its Jacobian if asked)."""
        for k in range(k_hops):
            if idx.size == 0:
                break
            idx = apply(idx, m.hop(idx, z[idx], fused=True, jacobian=jacobian and k == k_hops - 1))
        return idx

    def solve(todo, start=u_now):
        """Newton on P(u) = u from each run's current state (or its row of ``start``); a stable
        fixed point replaces anything found before, an unstable one only fills a blank."""
        res = newton(
            m,
            todo,
            start[todo],
            iterations=fp.newton_iterations,
            tol=fp.newton_tol,
            error_tol=fp.newton_error_tol,
            z0=z[todo] if start is u_now else None,  # the simulated states: hop exactly there
        )
        iterations[todo] += res.iterations
        found = _orbit_at(m, todo, res.last)
        stable = np.abs(found["mu"][:, 0]) < 1.0
        take = stable | (orbit[found["idx"]] == "none")
        for key, arr in (
            ("u", u_star),
            ("mu", mu),
            ("apex", orbit_apex),
            ("T_f", T_f_star),
            ("T_s", T_s_star),
            ("grad", grad_star),
            ("jac", jac_star),
        ):
            arr[found["idx"][take]] = found[key][take]
        orbit[found["idx"][take]] = np.where(stable[take], "stable", "unstable")
        return res

    # The release hop and the warm-up hops (hop_count counts them all; counted = hop_count - 1).
    pending = advance(active, 1 + fp.warmup_hops)
    to_sim = np.zeros(n, dtype=bool)
    budget = fp.extra_hops
    first_round = True
    while True:
        # Newton from the current state where no stable fixed point is known yet; its first
        # evaluation is the certified hop from that state, i.e. the next simulated hop.
        todo = pending[orbit[pending] != "stable"]
        others = np.setdiff1d(pending, todo)
        if todo.size:
            first = solve(todo).first
            if first_round and fp.warmup_hops:
                # A run that fails in this hop may still have an orbit (an unstable one, which
                # it never reaches): Newton from the start of its last completed hop.
                again = todo[~first.ok & np.isfinite(u_prev[todo]).all(axis=1)]
                if again.size:
                    solve(again, u_prev)
            todo = apply(todo, first)
        first_round = False
        pending = np.union1d(todo, advance(others, 1, jacobian=True)) if others.size else todo
        # Runs inside a stable orbit's linear neighbourhood are decided here.
        cand = pending[orbit[pending] == "stable"]
        if cand.size:
            e_w = u_now[cand] - u_star[cand]
            e_p = u_prev[cand] - u_star[cand]
            J = jac_star[cand]
            size = np.abs(e_w / _SCALE).max(axis=1)
            miss = np.abs((e_w - np.einsum("nij,nj->ni", J, e_p)) / _SCALE).max(axis=1)
            # ... and DP at the start of the last hop is within linear_tol of DP at the orbit:
            # the map is nearly linear from there on (one step can agree by chance)
            bend = np.abs(jac_prev[cand] - J).max(axis=(1, 2)) / np.abs(J).max(axis=(1, 2))
            linear = (miss <= fp.linear_tol * size) & (bend <= fp.linear_tol)
            lin = cand[linear | (size <= 1e-12)]
            K, early = _predicted_hops(
                jac_star[lin],
                grad_star[lin],
                u_now[lin] - u_star[lin],
                hop_count[lin] - 1,
                options,
                orbit_apex[lin],
            )
            if early.any():
                # The apexes may have settled among the hops made: the rule over those too.
                K[early] = _hops_with_history(
                    m,
                    options,
                    lin[early],
                    history,
                    jac_star[lin[early]],
                    grad_star[lin[early]],
                    u_now[lin[early]] - u_star[lin[early]],
                    hop_count[lin[early]] - 1,
                    orbit_apex[lin[early]],
                )
            good = K > 0
            done = lin[good]
            status[done] = "ok"
            hops[done] = K[good]
            apex[done] = orbit_apex[done]
            apex_std[done] = 0.0
            for i, a in zip(done.tolist(), orbit_apex[done].tolist(), strict=True):
                cycle[i] = [a]
            # Settling too slow for the hop limit (or an apex search stuck among the hops
            # made): the simulation's own answer is needed.
            to_sim[lin[~good]] = True
            pending = pending[(status[pending] == "") & ~to_sim[pending]]
        if pending.size == 0 or budget <= 0:
            break
        step = min(fp.round_hops, budget)
        budget -= step
        pending = advance(pending, step - 1)  # the round's last hop is the next Newton's first

    # Whatever is still open is simulated (the simulation's own status, apex and hops, bit for
    # bit: hopped again from the release by the simulator's hop and rules).
    rest = np.flatnonzero(status == "")
    if rest.size and fp.fallback:
        decided[rest] = "simulation"
        r = _simulation_of(m, options, rest)
        z[rest], u_now[rest] = r["last"], m.reduce(r["last"])
        status[rest], reason[rest], hops[rest] = r["status"], r["reason"], r["hops"]
        apex[rest], apex_std[rest] = r["apex"], r["apex_std"]
        for i, c in zip(rest, r["cycle"], strict=True):
            cycle[i] = c
        # A run the simulation settled without a known stable orbit: Newton from its last state.
        settled = rest[(status[rest] == "ok") & (orbit[rest] != "stable")]
        if settled.size:
            solve(settled)
    elif rest.size:
        status[rest] = "undecided"
        decided[rest] = "none"

    # Periodic orbits of P^k where no stable fixed point of P was found.
    periods = [f"period_{k}" for k in range(2, int(options.max_period) + 1)]
    periodic_status = np.isin(status, periods + ["not_converged"])
    want = np.flatnonzero(m.ok & (orbit != "stable") & periodic_status & periodic)
    _periodic_orbits(
        m, options, fp, want, u_now, orbit, orbit_period, orbit_cycle, orbit_rho, iterations
    )
    p1 = np.flatnonzero(orbit == "stable")
    orbit_period[p1] = 1
    orbit_rho[p1] = np.abs(mu[p1, 0])
    for i, a in zip(p1.tolist(), orbit_apex[p1].tolist(), strict=True):
        orbit_cycle[i] = [a]
    unstable = np.flatnonzero(orbit == "unstable")
    orbit_rho[unstable] = np.abs(mu[unstable, 0])
    orbit_period[unstable] = 1
    for i, a in zip(unstable.tolist(), orbit_apex[unstable].tolist(), strict=True):
        orbit_cycle[i] = [a]

    sens = None
    if sensitivities:
        from hasta_ctrl.study.sensitivity import apex_sensitivities

        sens = np.full((n, params.theta.shape[1]), np.nan)
        have = np.flatnonzero(np.isfinite(orbit_apex))
        if have.size:
            sens[have] = apex_sensitivities(m, have, u_star[have])
    return Orbits(
        params=params,
        options=options,
        status=status.astype(str),
        apex_m=apex,
        apex_std_m=apex_std,
        hops=hops,
        reason=reason.astype(str),
        cycle_apexes=cycle,
        orbit=orbit.astype(str),
        orbit_period=orbit_period,
        orbit_cycle_apexes=orbit_cycle,
        orbit_mu_abs_max=orbit_rho,
        u=u_star,
        fixed_point_apex_m=orbit_apex,
        flight_duration_s=T_f_star,
        stance_duration_s=T_s_star,
        multipliers=mu,
        iterations=iterations,
        decided_by=decided.astype(str),
        sensitivity=sens,
    )


def _orbit_at(m: HopMap, todo: np.ndarray, last: list) -> dict:
    """The fixed points Newton converged to, from each run's last (certified) iterate ``u_i``
    and last step ``delta`` (``u* = u_i + delta``, error of order ``delta^2``: below
    ``newton_tol^2`` or the predicted ``newton_error_tol``): multipliers and reduced Jacobian at
    ``u_i`` (relative error of order ``delta``, at most ``100 newton_tol``), apex and phase
    durations first-order corrected by ``delta`` (exact to rounding).
    Only runs whose apex is sound are returned."""
    parts = []
    if len(last) > 1:  # one evaluation of the apexes for all Newton iterations
        last = [
            (
                np.concatenate([r for r, _, _ in last]),
                Hop.concat([h for _, h, _ in last]),
                np.concatenate([d for _, _, d in last]),
            )
        ]
    for runs, h, delta in last:
        ap = m.apex(h, gradient=True)
        good = ~ap.stuck & np.isfinite(ap.apex_m)
        dz = ap.d_z0[good]
        grad = np.column_stack([dz[:, 0] + dz[:, 2], dz[:, 1], dz[:, 3]])
        d = delta[good]
        dz0 = np.column_stack([d[:, 0], d[:, 1], d[:, 0], d[:, 2]])  # x_b = x_t + l
        J = m.reduce_jacobian(h.jac[good])
        parts.append(
            {
                "idx": todo[runs[good]],
                "u": m.reduce(h.z0[good]) + d,
                "jac": J,
                "apex": ap.apex_m[good] + (grad * d).sum(axis=1),
                "T_f": h.T_f[good] + (h.dT_f[good] * dz0).sum(axis=1),
                "T_s": h.T_s[good] + (h.dT_s[good] * dz0).sum(axis=1),
                "grad": grad,
            }
        )
    if not parts:
        empty = np.empty((0, 3))
        out = {"idx": np.empty(0, dtype=int), "u": empty, "jac": np.empty((0, 3, 3))}
        out.update(apex=np.empty(0), T_f=np.empty(0), T_s=np.empty(0), grad=empty)
    else:
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["mu"] = _multipliers(out["jac"])
    return out


#: The map's reasons for a hop that failed in flight (before any apex search).
_FLIGHT_FAILURES = (
    "closed-form flight lost precision (extreme parameters)",
    "touchdown search did not converge (tangency)",
)


def _simulated_apex(m: HopMap, h: Hop, options: SimOptions):
    """The simulator's apex of each hop of ``h`` (``maximum_on_interval`` of ``x_b`` over the
    flight, and of ``x_t`` with ``toe_clearance``, as :func:`hasta_ctrl.sim.simulate.simulate`
    calls it: the same numbers) and whether a search got stuck; NaN without a touchdown."""
    found = (h.code != 1) & ~np.isin(h.reason, _FLIGHT_FAILURES)  # 1: no_touchdown
    unit = np.eye(4)
    stuck = np.zeros(h.T_f.size, dtype=bool)
    best = None
    for row in [0, 2] if options.toe_clearance else [0]:
        top, st = maximum_on_interval(
            h.flight.functional(unit[row]), h.flight.functional(unit[row + 1]), h.T_f
        )
        stuck |= st
        best = top if best is None else best
    apex = np.where(found, best - m.params["l"][h.idx], np.nan)
    return apex, stuck & found


def _simulation_of(m: HopMap, options: SimOptions, runs):
    """What ``hasta sweep`` reports for ``runs`` (status, reason, hops, steady apex, its spread,
    cycle) and each run's last lift-off state: the runs hopped again from their release by the
    simulator's own hop (:meth:`HopMap.hop`, the simulator's formulas: the same numbers bit for
    bit, where the analysis's hops are the compiled evaluation, equal to rounding), judged hop
    by hop by the simulation's rules (:func:`~hasta_ctrl.sim.simulate.mark_steady`; the period-k
    check at the hop limit)."""
    n, H, nc = runs.size, options.hop_limit, int(options.n_converge)
    apexes = np.full((n, H + 1), np.nan)
    status = np.full(n, "", dtype=object)
    reason = np.full(n, "", dtype=object)
    hops, period = np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    apex, apex_std = np.full(n, np.nan), np.full(n, np.nan)
    state = m.release()[runs]
    last = state.copy()  # the last lift-off state
    active = np.arange(n)
    for k in range(H + 1):
        if active.size == 0:
            break
        h = m.hop(runs[active], state[active])
        a, st = _simulated_apex(m, h, options)
        apexes[active, k] = a
        code, why = h.status.astype(object), h.reason.astype(object)
        code[st], why[st] = "numerical", "apex search did not converge (tangency)"
        ok = code == ""
        status[active[~ok]], reason[active[~ok]] = code[~ok], why[~ok]
        up = active[ok]
        state[up] = last[up] = h.z_lo[ok]
        if k >= 1:
            hops[up] = k
        if k >= nc:
            mark_steady(up, apexes[up, k - nc + 1 : k + 1], options, status, period, apex, apex_std)
        active = active[status[active] == ""]
    # Hop limit reached: period-k or not converged, as the simulation classifies them.
    at_limit = np.flatnonzero(status == "")
    _classify_unconverged(at_limit, apexes, H, options, status, period)
    cycle = []
    for j in range(n):
        p, last_hop = int(period[j]), int(hops[j])
        cycle.append([float(x) for x in apexes[j, last_hop - p + 1 : last_hop + 1]] if p else [])
    return {
        "status": status.astype(str),
        "reason": reason.astype(str),
        "hops": hops,
        "apex": apex,
        "apex_std": apex_std,
        "cycle": cycle,
        "last": last,
    }


def _periodic_orbits(m, options, fp, idx, u_now, orbit, period, cycle, rho, iterations):
    """Newton on ``P^k(u) = u`` (``k = 2..max_period``) from each run's last hop state, for runs
    without a stable fixed point of ``P``; a stable solution of least period ``k`` gives
    ``orbit = period_k`` (unless the run already has an unstable period-1 orbit and none is
    found, which keeps ``unstable``)."""
    idx = idx[np.isfinite(u_now[idx]).all(axis=1)]
    for k in range(2, int(options.max_period) + 1):
        if idx.size == 0:
            return
        res = newton(m, idx, u_now[idx], period=k, iterations=fp.newton_iterations + 4, tol=1e-10)
        iterations[idx] += res.iterations
        got, ug = idx[res.converged], res.u[res.converged]
        if got.size:
            _, J, ok, hops = _power(m, got, ug, k)
            mu = _multipliers(J)
            pts = np.stack([m.reduce(h.z0) for h in hops], axis=1)  # (n, k, 3)
            dist = np.abs((pts - pts[:, :1]) / _SCALE).max(axis=2)  # each point vs the first
            # Least period k: no earlier point of the cycle returns to the first.
            least = (dist[:, 1:] > _DISTINCT).all(axis=1)
            stable = ok & least & (np.abs(mu[:, 0]) < 1.0)
            found = got[stable]
            orbit[found] = f"period_{k}"
            period[found] = k
            rho[found] = np.abs(mu[stable, 0])
            apexes = np.column_stack([m.apex(h).apex_m for h in hops])
            for j in np.flatnonzero(stable):
                cycle[got[j]] = [float(a) for a in apexes[j]]
            idx = np.setdiff1d(idx, found)
