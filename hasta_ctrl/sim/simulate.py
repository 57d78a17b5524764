"""Exact, batched hybrid simulation of the hopper (definitions: ``docs/model.md``).

Every run of a batch advances phase by phase together with the others: each phase is solved in
closed form (:mod:`hasta_ctrl.sim.modal`, matrices from the CasADi model), guard crossings are
found by the certified search of :mod:`hasta_ctrl.sim.events` (none can be missed, times to
~1e-14 s), and the apex of each flight is the maximum of ``x_b`` over the flight (endpoints and
every downward zero of ``v_b``) minus ``l``.

A hop is one flight followed by one stance; the release flight (from rest, toe at ``h0``, leg at
``l - p``) and its stance form hop 0, which is recorded but not counted. Statuses per run:

* ``ok``: the last ``n_converge`` (10) apex heights agree within ``apex_tol_m`` (1e-9 m);
  ``apex_m`` is their mean and ``apex_std_m`` their standard deviation.
* ``period_k``: at the hop limit, the apexes repeat every ``k`` hops (each residue class mod ``k``
  agrees within the tolerance over its last 10 members); ``apex_m`` is NaN.
* ``not_converged``: neither, at the hop limit; ``apex_m`` is NaN.
* ``no_liftoff``: a stance lasted ``stance_limit_s`` (1 s) without the leg returning to ``l``.
* ``no_touchdown``: a flight lasted ``flight_limit_s`` (10 s) without the toe crossing the ground
  downward. This happens (with little damping, a stiff leg on soft ground, or none at all) when
  the leg reaches ``l`` while the robot is still sinking into the ground: the lift-off guard
  fires with the toe below the surface and falling, and the paper's guards never fire again.
* ``numerical``: the run cannot be solved reliably: a mode is near-defective, singular or
  unstable for these parameters, a closed-form phase does not reproduce its own start state to
  :data:`PHASE_START_TOL` (a parameter so extreme that the closed form loses its precision), a
  result is not finite, or an event search could not decide (tangency to rounding). The reason
  is in :attr:`BatchResult.reason`. Never seen on the paper's grid; reported, never guessed.

Energy account per hop (J): ``E_injected_touchdown_J`` and ``E_injected_liftoff_J`` (the spring
energy jumps at the rest-length switches), ``E_leg_damper_J = int d_l (v_b - v_t)^2 dt``,
``E_ground_damper_J = int d_g v_t^2 dt`` (closed-form integrals of the modal solution) and
``E_ground_spring_left_J = k_g x_t^2 / 2`` at lift-off (stored in the massless ground, lost to the
robot). The change of mechanical energy over a hop equals injected minus the other three.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from hasta_ctrl.model import batch_terms
from hasta_ctrl.params import ParamBatch, require_number
from hasta_ctrl.sim.events import first_crossing, maximum_on_interval
from hasta_ctrl.sim.modal import (
    FlightBasis,
    Functional,
    Phase,
    StanceBasis,
    rebased_flight,
    rebased_stance,
    run_rows,
)

__all__ = ["SimOptions", "BatchResult", "simulate", "HOP_FIELDS", "STATUSES"]

STATUSES = ("ok", "no_liftoff", "no_touchdown", "not_converged", "numerical")  # plus "period_<k>"

#: A closed-form phase must reproduce its start state to this (m and m/s, absolute, plus 1e-12
#: relative); a phase that does not is numerically unreliable and its run is ``numerical``.
PHASE_START_TOL = 1e-9

#: Per-hop records (arrays ``(N, max_hops + 1)``; column 0 is the uncounted release hop).
HOP_FIELDS = (
    "t_flight_start_s",
    "t_touchdown_s",
    "t_liftoff_s",
    "apex_m",
    "toe_clearance_m",
    "flight_duration_s",
    "stance_duration_s",
    "E_mech_start_J",
    "E_injected_touchdown_J",
    "E_injected_liftoff_J",
    "E_leg_damper_J",
    "E_ground_damper_J",
    "E_ground_spring_left_J",
)


#: The two physics (docs/model.md): the paper's model and the robot's (contact and actuation
#: as separate modes, :mod:`hasta_ctrl.sim.robot`).
PHYSICS = ("paper", "robot")


@dataclass(frozen=True)
class SimOptions:
    """Simulation settings (SI units).

    ``physics``: ``"paper"`` (default; the paper's sticky stance, lift-off when the leg reaches
    ``l``) or ``"robot"`` (contact and actuation as separate modes, a relaxing plate, the robot's
    touch sensor and 150 ms timer; :mod:`hasta_ctrl.sim.robot`). ``plate_mass_kg`` (robot physics
    only, default 0: a massless plate) gives the plate a mass driven by the ground's PD force.
    ``robot_guards=True`` (paper physics only) uses the hardware's guards: touchdown from the toe
    touch sensor (toe at the ground, the same as the simulation guard) and lift-off
    ``liftoff_delay_s`` after touchdown, with the paper's sticky stance.
    ``fixed_hops=N`` runs exactly ``N`` counted hops (no convergence stop; status ``ok`` unless the
    run fails). ``toe_clearance=False`` skips the toe-clearance search (NaN) for speed.
    """

    apex_tol_m: float = 1e-9
    n_converge: int = 10
    max_hops: int = 300
    max_period: int = 8
    stance_limit_s: float = 1.0
    flight_limit_s: float = 10.0
    robot_guards: bool = False
    liftoff_delay_s: float = 0.150
    fixed_hops: int | None = None
    toe_clearance: bool = True
    physics: str = "paper"
    plate_mass_kg: float = 0.0

    def __post_init__(self):
        if self.physics not in PHYSICS:
            raise ValueError(
                f"SimOptions.physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}"
            )
        m_p = self.plate_mass_kg
        if isinstance(m_p, bool) or not isinstance(m_p, int | float) or not m_p >= 0:
            raise ValueError(f"SimOptions.plate_mass_kg must be a non-negative number, got {m_p!r}")
        if m_p == float("inf"):
            raise ValueError(f"SimOptions.plate_mass_kg must be finite, got {m_p!r}")
        if self.physics == "paper" and m_p != 0:
            raise ValueError("SimOptions.plate_mass_kg applies to the robot physics only")
        if self.physics == "robot" and self.robot_guards is True:
            raise ValueError(
                "SimOptions.robot_guards applies to the paper physics only (the robot physics "
                "always uses the robot's touch sensor and timer)"
            )
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("robot_guards", "toe_clearance"):
                if not isinstance(v, bool):
                    raise ValueError(f"SimOptions.{f.name} must be True or False, got {v!r}")
                continue
            if v is None or f.name in ("physics", "plate_mass_kg"):
                continue
            require_number("SimOptions", f.name, v)
        for name in ("n_converge", "max_hops", "max_period"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(
                    f"SimOptions.{name} must be an integer, got {getattr(self, name)!r}"
                )
        if self.fixed_hops is None and self.max_hops < self.n_converge:
            raise ValueError(
                f"SimOptions.max_hops ({self.max_hops}) must be at least n_converge "
                f"({self.n_converge})"
            )

    @property
    def hop_limit(self) -> int:
        return int(self.fixed_hops if self.fixed_hops is not None else self.max_hops)


@dataclass(frozen=True)
class BatchResult:
    """Results of a batch: per-run arrays (length ``N``) and per-hop arrays ``(N, H + 1)``."""

    params: ParamBatch
    options: SimOptions
    status: np.ndarray  # (N,) str
    apex_m: np.ndarray
    apex_std_m: np.ndarray
    hops: np.ndarray  # counted hops completed
    period: np.ndarray  # k of a period-k orbit (1 for ok), 0 otherwise
    hop: dict  # name -> (N, H + 1) array, see HOP_FIELDS
    reason: np.ndarray  # (N,) str: why a run is ``numerical`` ("" otherwise)

    def __len__(self) -> int:
        return len(self.status)

    def cycle_apexes(self, i: int) -> np.ndarray:
        """The ``k`` apex heights [m] of run ``i``'s orbit (``ok``: one value; ``period_k``: k)."""
        k = int(self.period[i])
        if k == 0:
            return np.array([])
        n = int(self.hops[i])
        return self.hop["apex_m"][i, n - k + 1 : n + 1].copy()

    def to_frame(self):
        """One row per run: ``k_l, d_l, E_in, k_g, d_g, apex_m, apex_std_m, hops, status`` first,
        then the robot parameters, ``h0``, the last hop's stance, clearance and energies, the
        cycle's apexes and ``reason`` (why a run is ``numerical``; empty otherwise)."""
        import pandas as pd

        p = self.params
        data = {k: p[k] for k in ("k_l", "d_l", "E_in", "k_g", "d_g")}
        data.update(apex_m=self.apex_m, apex_std_m=self.apex_std_m, hops=self.hops)
        data["status"] = self.status
        for k in ("m_b", "m_t", "l", "g", "h0"):
            data[k] = p[k]
        last = np.clip(self.hops, 0, None)
        rows = np.arange(len(self))
        has = self.hops > 0
        names = ["toe_clearance_m"] if self.options.toe_clearance else []
        if self.options.physics == "robot":
            from hasta_ctrl.sim.robot import ROBOT_LAST_FIELDS as per_hop
        else:
            per_hop = [
                "stance_duration_s",
                "flight_duration_s",
                "E_injected_touchdown_J",
                "E_injected_liftoff_J",
                "E_leg_damper_J",
                "E_ground_damper_J",
                "E_ground_spring_left_J",
            ]
        for name in names + list(per_hop):
            data["last_" + name] = np.where(has, self.hop[name][rows, last], np.nan)
        data["cycle_apexes_m"] = [
            ";".join(f"{a:.12g}" for a in self.cycle_apexes(i)) for i in range(len(self))
        ]
        data["reason"] = self.reason
        return pd.DataFrame(data)

    def hop_frame(self):
        """One row per recorded hop (``hop`` 0 is the release hop) of every run (without
        ``toe_clearance_m`` when it was not computed)."""
        import pandas as pd

        n, h = self.hop["apex_m"].shape
        run = np.repeat(np.arange(n), h)
        hop = np.tile(np.arange(h), n)
        start = "t_start_s" if self.options.physics == "robot" else "t_flight_start_s"
        keep = np.isfinite(self.hop[start].ravel())
        data = {"run": run[keep], "hop": hop[keep]}
        for name in self.hop:
            if name != "toe_clearance_m" or self.options.toe_clearance:
                data[name] = self.hop[name].ravel()[keep]
        return pd.DataFrame(data)


def _quad(terms, key, idx, z):
    """Evaluate the model's quadratic ``z.H.z/2 + h.z + e0`` for runs ``idx``."""
    H, h, e0 = terms[key + "_H"][idx], terms[key + "_h"][idx], terms[key + "_e0"][idx]
    return ((0.5 * (z[:, None, :] @ H)[:, 0, :] + h) * z).sum(axis=1) + e0


class _Batch:
    """Per-batch constants: the model's numeric terms and the two mode bases."""

    def __init__(self, params: ParamBatch, like: _Batch | None = None):
        """``like``: a batch of the same size whose runs differ at most in ``E_in`` (the flight
        rest length): where a mode's matrix is the same, its eigendecomposition is reused, the
        numbers being those of a build without it (``modal.rebased_flight``)."""
        self.terms = batch_terms(params.theta)
        t = self.terms
        # Spring energy gained when the rest length switches from l - p to l (touchdown);
        # lift-off gains its negative.
        for part in ("_H", "_h", "_e0"):
            t["rest_length_switch" + part] = t["spring_stance" + part] - t["spring_flight" + part]
        m_b, m_t = params["m_b"], params["m_t"]
        if like is not None and len(like.ok) == len(params):
            lt = like.terms
            self.flight = rebased_flight(
                like.flight, lt["A_flight"], t["A_flight"], t["b_flight"], m_b, m_t
            )
            self.stance = rebased_stance(like.stance, lt["A_stance"], t["A_stance"], t["b_stance"])
        else:
            self.flight = FlightBasis(t["A_flight"], t["b_flight"], m_b, m_t)
            self.stance = StanceBasis(t["A_stance"], t["b_stance"])
        self.ok = self.flight.ok & self.stance.ok
        self.reason = np.where(self.flight.ok, self.stance.reason, self.flight.reason)

        self.uniform = self._uniform(t)

    @staticmethod
    def _uniform(terms) -> dict:
        """A guard or rate that is the same linear form for every run, kept as one vector."""
        out = {}
        for key in ("touchdown", "liftoff", "leg_rate", "ground_rate"):
            w = terms[key + "_w"]
            if len(w) and np.all(w == w[0]):
                out[key] = w[0].copy()
        return out

    def row(self, i: int) -> _Batch:
        """Run ``i`` alone, equal to ``_Batch`` of that run (``modal.run_rows``)."""
        out = object.__new__(_Batch)
        out.__dict__.update(run_rows(vars(self), i))  # ok, reason
        out.terms = run_rows(self.terms, i)
        out.flight, out.stance = self.flight.row(i), self.stance.row(i)
        out.uniform = self._uniform(out.terms)
        return out

    def functional(self, phase: Phase, key: str, idx: np.ndarray):
        w = self.uniform.get(key)
        w = self.terms[key + "_w"][idx] if w is None else w
        return phase.functional(w, self.terms[key + "_w0"][idx])

    def rate_integrals(self, phase: Phase, keys, idx: np.ndarray, duration: np.ndarray):
        """``damping * int_0^T rate^2 ds`` for each damper in ``keys`` (``leg``, ``ground``)."""
        return [
            self.terms[key + "_damping"][idx]
            * self.functional(phase, key + "_rate", idx).integral_of_square(duration)
            for key in keys
        ]


def release_state(params: ParamBatch, flight: FlightBasis | None = None) -> np.ndarray:
    """Start state per run: at rest, toe at ``h0``, leg at its flight rest length ``l - p``.

    Given the flight basis, the leg length is its equilibrium ``q_eq`` as computed there (``l - p``
    to rounding), so that the leg oscillator starts exactly at rest and the release flight is an
    exact parabola: a toe released from any height above the ground, however small, touches down.
    """
    z = np.zeros((len(params), 4))
    z[:, 2] = params["h0"]
    leg = params["l"] - params.precompression_m
    if flight is not None:
        leg = np.where(flight.ok, flight.q_eq[:, 0], leg)
    z[:, 0] = params["h0"] + leg
    return z


class _HopStore:
    """Per-hop records ``(N, columns)``, grown by doubling as hops are added."""

    def __init__(self, n: int, limit: int):
        self.limit = limit
        self.cols = min(limit, 63) + 1
        self.data = {name: np.full((n, self.cols), np.nan) for name in HOP_FIELDS}

    def put(self, name: str, idx: np.ndarray, k: int, values) -> None:
        if k >= self.cols:
            grow = min(self.limit + 1, 2 * self.cols) - self.cols
            for key, arr in self.data.items():
                self.data[key] = np.pad(arr, ((0, 0), (0, grow)), constant_values=np.nan)
            self.cols += grow
        self.data[name][idx, k] = values

    def trimmed(self, last: int) -> dict:
        return {name: arr[:, : last + 1].copy() for name, arr in self.data.items()}


def simulate(
    params, options: SimOptions | None = None, *, progress=None, on_phase=None
) -> BatchResult:
    """Simulate every run of ``params`` (a :class:`ParamBatch`, a ``HopParams`` or a sequence of
    them) to steady state or failure, with the physics of ``options`` (paper by default; the
    robot's: :func:`hasta_ctrl.sim.robot.simulate_robot`). A batch never fails because one run
    did.

    ``progress(finished_runs)`` is called after every hop round. ``on_phase(idx, mode, t0, phase,
    duration)`` is called for every phase solved (``mode`` 0 flight, 1 stance; ``phase`` the
    exact :class:`~hasta_ctrl.sim.modal.Phase` of runs ``idx`` starting at absolute times ``t0``),
    which is how :mod:`hasta_ctrl.sim.trajectory` samples trajectories without re-deriving anything.
    """
    options = options or SimOptions()
    if not isinstance(params, ParamBatch):
        params = ParamBatch.from_params(params)
    if options.physics == "robot":
        from hasta_ctrl.sim.robot import simulate_robot

        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return simulate_robot(params, options, progress=progress, on_phase=on_phase)
    # An extreme run may overflow; its status checks catch that (numerical, with the reason), so
    # the floating-point warnings would only be noise beside the other runs' results.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _simulate(params, options, progress, on_phase)


def _simulate(params: ParamBatch, options: SimOptions, progress, on_phase) -> BatchResult:
    n = len(params)
    H = options.hop_limit
    batch = _Batch(params)
    store = _HopStore(n, H)
    status = np.full(n, "", dtype=object)
    status[~batch.ok] = "numerical"
    reason = batch.reason.astype(object)
    hops = np.zeros(n, dtype=int)
    period = np.zeros(n, dtype=int)
    apex = np.full(n, np.nan)
    apex_std = np.full(n, np.nan)
    z = release_state(params, batch.flight)
    t = np.zeros(n)
    active = np.flatnonzero(batch.ok)
    last_k = 0
    for k in range(H + 1):
        if active.size == 0:
            break
        last_k = k
        idx = active
        z[idx], t[idx], lifted = _hop(
            batch, params, options, idx, k, z[idx], t[idx], store, status, reason, on_phase
        )
        done_idx = idx[lifted & (status[idx] == "")]
        if k >= 1:
            hops[done_idx] = k
        # Steady state: the last n_converge apexes agree within the tolerance.
        nc = options.n_converge
        if options.fixed_hops is None and k >= nc:
            window = store.data["apex_m"][done_idx, k - nc + 1 : k + 1]
            mark_steady(done_idx, window, options, status, period, apex, apex_std)
        active = idx[status[idx] == ""]
        if progress is not None:
            progress(n - active.size)

    hop = store.trimmed(last_k)
    # Hop limit reached: fixed-hop runs are ok; the rest are checked for period-k orbits.
    if options.fixed_hops is not None:
        status[active] = "ok"
    else:
        _classify_unconverged(active, hop["apex_m"], H, options, status, period)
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


_UNIT = np.eye(4)


def _fail(status, reason, runs, why: str) -> None:
    """Mark ``runs`` (global indices) ``numerical`` with ``why``, unless already failed."""
    runs = runs[status[runs] == ""]
    status[runs] = "numerical"
    reason[runs] = why


def _start_error(phase: Phase, z0: np.ndarray) -> np.ndarray:
    """Runs whose closed-form phase does not reproduce its start state ``z0`` to
    :data:`PHASE_START_TOL` (or is not finite): the closed form lost its precision."""
    with np.errstate(over="ignore", invalid="ignore"):
        err = np.abs(phase.state(np.zeros(len(z0))) - z0)
        tol = PHASE_START_TOL + 1e-12 * np.abs(z0)
        return ~(err <= tol).all(axis=1)


def _hop(batch, params, options, idx, k, z0, t0, store, status, reason, on_phase=None):
    """Hop ``k`` (flight then stance) of runs ``idx`` from lift-off state ``z0`` at time ``t0``.

    Records everything in ``store``, marks failures in ``status`` (and ``reason``) and returns
    the lift-off state, its time and whether each run lifted off. A run that fails in flight
    (no touchdown, or numerically) gets no stance record.
    """
    terms = batch.terms
    put = store.put
    put("t_flight_start_s", idx, k, t0)
    put("E_mech_start_J", idx, k, _quad(terms, "energy_flight", idx, z0))
    n = idx.size
    zeros = np.zeros(n)

    # Flight: touchdown, then the maxima of x_b (apex) and x_t (toe clearance) before it.
    fl = batch.flight.start(idx, z0)
    bad_fl = _start_error(fl, z0)
    T_f, found, stuck = first_crossing(
        batch.functional(fl, "touchdown", idx), zeros, np.full(n, options.flight_limit_s), -1
    )
    found &= ~bad_fl
    T = np.where(found, T_f, 0.0)
    rows = [0, 2] if options.toe_clearance else [0]
    pos = _stack([fl.functional(_UNIT[r]) for r in rows])
    vel = _stack([fl.functional(_UNIT[r + 1]) for r in rows])
    best, stuck_max = maximum_on_interval(pos, vel, np.tile(T, len(rows)))
    put("apex_m", idx, k, np.where(found, best[:n] - params["l"][idx], np.nan))
    if options.toe_clearance:
        put("toe_clearance_m", idx, k, np.where(found, best[n:], np.nan))
    put("flight_duration_s", idx, k, np.where(found, T_f, np.nan))
    (e_leg,) = batch.rate_integrals(fl, ["leg"], idx, T)
    z_td = fl.state(T)
    t = t0 + T
    put("t_touchdown_s", idx, k, np.where(found, t, np.nan))
    put(
        "E_injected_touchdown_J",
        idx,
        k,
        np.where(found, _quad(terms, "rest_length_switch", idx, z_td), np.nan),
    )
    _fail(status, reason, idx[bad_fl], "closed-form flight lost precision (extreme parameters)")
    _fail(status, reason, idx[stuck], "touchdown search did not converge (tangency)")
    stuck_max = stuck_max.reshape(len(rows), n).any(axis=0)
    _fail(status, reason, idx[stuck_max & found], "apex search did not converge (tangency)")
    status[idx[~found & (status[idx] == "")]] = "no_touchdown"
    if on_phase is not None:
        on_phase(idx[found], 0, t0[found], fl.subset(found), T[found])

    # Stance: lift-off by the leg-length guard (or the robot's timer).
    st = batch.stance.start(idx, z_td)
    bad_st = _start_error(st, z_td) & found
    if options.robot_guards:
        T_s = np.full(n, options.liftoff_delay_s)
        lifted = np.ones(n, dtype=bool)
    else:
        T_s, lifted, stuck = first_crossing(
            batch.functional(st, "liftoff", idx), zeros, np.full(n, options.stance_limit_s), +1
        )
        _fail(status, reason, idx[stuck & found], "lift-off search did not converge (tangency)")
    _fail(status, reason, idx[bad_st], "closed-form stance lost precision (extreme parameters)")
    in_stance = found & ~bad_st
    lifted &= in_stance
    T_end = np.where(lifted, T_s, np.where(in_stance, options.stance_limit_s, 0.0))
    z_lo = st.state(T_end)
    if on_phase is not None:
        on_phase(idx[in_stance], 1, t[in_stance], st.subset(in_stance), T_end[in_stance])
    t = t + T_end
    put("stance_duration_s", idx, k, np.where(lifted, T_s, np.nan))
    e_leg_stance, e_ground = batch.rate_integrals(st, ["leg", "ground"], idx, T_end)
    put("E_leg_damper_J", idx, k, np.where(found, e_leg + e_leg_stance, np.nan))
    put("E_ground_damper_J", idx, k, np.where(in_stance, e_ground, np.nan))
    put("t_liftoff_s", idx, k, np.where(lifted, t, np.nan))
    put(
        "E_ground_spring_left_J",
        idx,
        k,
        np.where(lifted, _quad(terms, "ground_spring", idx, z_lo), np.nan),
    )
    jump = -_quad(terms, "rest_length_switch", idx, z_lo)
    put("E_injected_liftoff_J", idx, k, np.where(lifted, jump, np.nan))
    status[idx[in_stance & ~lifted & (status[idx] == "")]] = "no_liftoff"
    with np.errstate(invalid="ignore"):
        broken = lifted & ~(np.isfinite(z_lo).all(axis=1) & np.isfinite(t))
    _fail(status, reason, idx[broken], "state not finite at lift-off (extreme parameters)")
    return z_lo, t, lifted & ~broken


def _stack(fns):
    """Concatenate functionals of the same runs along the batch axis."""
    if len(fns) == 1:
        return fns[0]
    return Functional(
        c=np.concatenate([f.c for f in fns]),
        a=np.concatenate([f.a for f in fns]),
        lam=np.concatenate([f.lam for f in fns]),
    )


def mark_steady(runs, window, options, status, period, apex, apex_std) -> None:
    """The steady-state rule (``docs/model.md``): runs whose last ``n_converge`` apexes
    (``window``, one row per run) agree within ``apex_tol_m`` are ``ok`` with period 1, their
    steady apex the window's mean and ``apex_std_m`` its standard deviation."""
    good = np.ptp(window, axis=1) <= options.apex_tol_m
    g = runs[good]
    status[g] = "ok"
    period[g] = 1
    apex[g] = window[good].mean(axis=1)
    apex_std[g] = window[good].std(axis=1)


def _classify_unconverged(active, apexes, H, options, status, period):
    """Mark runs at the hop limit as ``period_k`` (smallest ``k``) or ``not_converged``."""
    nc = options.n_converge
    remaining = active
    for k in range(2, int(options.max_period) + 1):
        if remaining.size == 0 or nc * k > H:
            break
        window = apexes[remaining, H - nc * k + 1 : H + 1].reshape(remaining.size, nc, k)
        periodic = (np.ptp(window, axis=1) <= options.apex_tol_m).all(axis=1)
        status[remaining[periodic]] = f"period_{k}"
        period[remaining[periodic]] = k
        remaining = remaining[~periodic]
    status[remaining] = "not_converged"
