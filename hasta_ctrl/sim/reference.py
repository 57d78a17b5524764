"""Independent reference simulator of the HASTA hopper (the check for the main simulator).

This module is deliberately separate from the project's main simulator: the equations of
motion below are typed by hand from ``docs/model.md`` (they are *not* derived
from the CasADi model and nothing here imports CasADi or any other ``hasta_ctrl`` module
except :mod:`hasta_ctrl.params`). Each mode is integrated numerically with
:func:`scipy.integrate.solve_ivp` (DOP853, ``rtol = atol = 1e-12`` by default) and the mode
switches are found with ``solve_ivp`` events. It is slow but simple and obviously correct;
use it in tests and benchmarks to check the fast simulator.

Model (SI, state ``z = [x_b, v_b, x_t, v_t]``, ``p = sqrt(2 E_in / k_l)``)::

    flight:  F_l = k_l (l - p - (x_b - x_t)) - d_l (v_b - v_t)
             m_b v_b' = F_l - m_b g
             m_t v_t' = -F_l - m_t g
    stance:  F_l = k_l (l - (x_b - x_t)) - d_l (v_b - v_t)
             F_g = -k_g x_t - d_g v_t
             m_b v_b' = F_l - m_b g
             m_t v_t' = -F_l + F_g - m_t g

Guards: touchdown (flight -> stance) when ``x_t`` crosses 0 downward; lift-off
(stance -> flight) when the leg length ``x_b - x_t`` crosses ``l`` upward. With
``robot_guards=True`` lift-off is instead a timer ``liftoff_delay_s`` after touchdown.
A stance longer than ``stance_limit_s`` without lift-off is the failure ``"no_liftoff"``.

Start: released from rest in flight with the toe at ``h0`` and the leg at ``l - p``.
Hop ``n`` (``n = 1, 2, ...``) is the flight that starts at lift-off ``n`` plus the stance
after it; its apex is ``max(x_b) - l`` over that flight. The release flight is not a hop
(its apex is reported separately as ``release_apex_m``).

Steady state: after each new hop apex, if the last ``n_converge`` apexes agree within
``apex_tol_m`` (max - min) the run stops with status ``"ok"``. After ``max_hops`` hops without
that, an orbit repeating every ``k`` hops (``k = 2..8``: in every residue class mod ``k`` the
last ``n_converge`` apexes agree within tolerance) gives status ``f"period_{k}"`` (smallest
``k``), otherwise ``"not_converged"``; in both cases ``apex_m`` is NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from hasta_ctrl.params import HopParams

__all__ = ["ReferenceResult", "reference_run", "reference_trajectory", "energy", "FLIGHT", "STANCE"]

FLIGHT = 0
STANCE = 1

# Upper bound on one flight's duration; gravity always brings the toe down long before.
_MAX_FLIGHT_S = 100.0


@dataclass(frozen=True)
class ReferenceResult:
    """Outcome of :func:`reference_run`.

    ``apexes_m`` and ``toe_clearance_m`` hold one entry per counted hop (release flight
    excluded). ``touchdown_times_s`` holds every touchdown, including the first one after
    release; ``liftoff_times_s`` every lift-off.
    """

    status: str
    apex_m: float
    apex_std_m: float
    hops: int
    apexes_m: np.ndarray
    toe_clearance_m: np.ndarray
    touchdown_times_s: np.ndarray
    liftoff_times_s: np.ndarray
    release_apex_m: float


def _constants(params: HopParams):
    r, lg, gr = params.robot, params.leg, params.ground
    return (r.m_b, r.m_t, r.l, r.g, lg.k_l, lg.d_l, gr.k_g, gr.d_g, params.precompression_m)


def _make_rhs(params: HopParams, mode: int):
    """Right-hand side ``dz/dt`` of the given mode, hand-typed from docs/model.md."""
    m_b, m_t, l, g, k_l, d_l, k_g, d_g, p = _constants(params)  # noqa: E741
    if mode == FLIGHT:

        def rhs(t, z):
            x_b, v_b, x_t, v_t = z
            F_l = k_l * (l - p - (x_b - x_t)) - d_l * (v_b - v_t)
            return [v_b, (F_l - m_b * g) / m_b, v_t, (-F_l - m_t * g) / m_t]

    else:

        def rhs(t, z):
            x_b, v_b, x_t, v_t = z
            F_l = k_l * (l - (x_b - x_t)) - d_l * (v_b - v_t)
            F_g = -k_g * x_t - d_g * v_t
            return [v_b, (F_l - m_b * g) / m_b, v_t, (-F_l + F_g - m_t * g) / m_t]

    return rhs


def _event(fun, terminal: bool, direction: float):
    fun.terminal = terminal
    fun.direction = direction
    return fun


def _flight_events(toe_clearance: bool = True):
    touchdown = _event(lambda t, z: z[2], True, -1.0)
    body_max = _event(lambda t, z: z[1], False, -1.0)
    if not toe_clearance:
        return [touchdown, body_max]
    toe_max = _event(lambda t, z: z[3], False, -1.0)
    return [touchdown, body_max, toe_max]


def _liftoff_event(l: float):  # noqa: E741
    return _event(lambda t, z: z[0] - z[2] - l, True, 1.0)


def energy(z, params: HopParams, mode: int):
    """Total mechanical energy [J] of state(s) ``z`` (shape ``(4,)`` or ``(4, n)``) in ``mode``.

    Kinetic + gravity (reference height 0) + leg spring at the mode's rest length
    (``l - p`` in flight, ``l`` in stance) + ground spring (stance only).
    """
    m_b, m_t, l, g, k_l, _d_l, k_g, _d_g, p = _constants(params)  # noqa: E741
    x_b, v_b, x_t, v_t = (np.asarray(z, dtype=float)[i] for i in range(4))
    rest = l - p if mode == FLIGHT else l
    e = (
        0.5 * m_b * v_b**2
        + 0.5 * m_t * v_t**2
        + m_b * g * x_b
        + m_t * g * x_t
        + 0.5 * k_l * (x_b - x_t - rest) ** 2
    )
    if mode == STANCE:
        e = e + 0.5 * k_g * x_t**2
    return float(e) if np.ndim(e) == 0 else e


def _initial_state(params: HopParams) -> np.ndarray:
    l, p, h0 = params.robot.l, params.precompression_m, params.h0  # noqa: E741
    return np.array([h0 + l - p, 0.0, h0, 0.0])


class _Phases:
    """Chains the phases; each step integrates one phase with solve_ivp."""

    def __init__(
        self,
        params,
        method,
        rtol,
        atol,
        max_step,
        stance_limit_s,
        robot_guards,
        liftoff_delay_s,
        dense=False,
        t_eval=None,
        toe_clearance=True,
    ):
        self.params = params
        self.kw = dict(method=method, rtol=rtol, atol=atol, max_step=max_step, dense_output=dense)
        self.t_eval = None if t_eval is None else np.asarray(t_eval, dtype=float)
        self.stance_limit_s = stance_limit_s
        self.robot_guards = robot_guards
        self.liftoff_delay_s = liftoff_delay_s
        self.rhs = {FLIGHT: _make_rhs(params, FLIGHT), STANCE: _make_rhs(params, STANCE)}
        self.flight_events = _flight_events(toe_clearance)
        self.liftoff = _liftoff_event(params.robot.l)

    def _teval(self, t0, t1):
        if self.t_eval is None:
            return None
        te = self.t_eval[(self.t_eval >= t0) & (self.t_eval <= t1)]
        return te

    def flight(self, t0, z0, t_stop=None):
        """Integrate a flight. Returns (sol, t_end, z_end, apex_x_b, toe_max, landed)."""
        t1 = t0 + _MAX_FLIGHT_S if t_stop is None else t_stop
        sol = solve_ivp(
            self.rhs[FLIGHT],
            (t0, t1),
            z0,
            events=self.flight_events,
            t_eval=self._teval(t0, t1),
            **self.kw,
        )
        if sol.status == -1:
            raise RuntimeError(f"solve_ivp failed in flight: {sol.message}")
        landed = sol.status == 1
        if landed:
            t_end, z_end = float(sol.t_events[0][0]), np.array(sol.y_events[0][0])
        else:
            if t_stop is None:
                raise RuntimeError("no touchdown within the flight time bound")
            t_end, z_end = float(sol.t[-1]), np.array(sol.y[:, -1])
        xb = (
            [z0[0], z_end[0], *sol.y_events[1][:, 0]] if len(sol.y_events[1]) else [z0[0], z_end[0]]
        )
        if len(sol.y_events) < 3:  # toe clearance not asked for
            return sol, t_end, z_end, max(xb), math.nan, landed
        xt = (
            [z0[2], z_end[2], *sol.y_events[2][:, 2]] if len(sol.y_events[2]) else [z0[2], z_end[2]]
        )
        return sol, t_end, z_end, max(xb), max(xt), landed

    def stance(self, t0, z0, t_stop=None):
        """Integrate a stance. Returns (sol, t_end, z_end, lifted_off)."""
        if self.robot_guards:
            t1 = t0 + self.liftoff_delay_s
            events = None
        else:
            t1 = t0 + self.stance_limit_s
            events = [self.liftoff]
        timer_end = t1
        if t_stop is not None:
            t1 = min(t1, t_stop)
        sol = solve_ivp(
            self.rhs[STANCE], (t0, t1), z0, events=events, t_eval=self._teval(t0, t1), **self.kw
        )
        if sol.status == -1:
            raise RuntimeError(f"solve_ivp failed in stance: {sol.message}")
        if sol.status == 1:
            return sol, float(sol.t_events[0][0]), np.array(sol.y_events[0][0]), True
        t_end, z_end = float(sol.t[-1]), np.array(sol.y[:, -1])
        lifted = self.robot_guards and t1 == timer_end
        return sol, t_end, z_end, lifted


def periodic_status(apexes: list[float], n_converge: int, tol: float) -> str:
    a = np.asarray(apexes)
    for k in range(2, 9):
        if a.size < n_converge * k:
            break
        tail = a[-n_converge * k :]
        if all(np.ptp(tail[r::k]) <= tol for r in range(k)):
            return f"period_{k}"
    return "not_converged"


def reference_run(
    params: HopParams,
    *,
    method: str = "DOP853",
    rtol: float = 1e-12,
    atol: float = 1e-12,
    max_step: float = 1e-3,
    apex_tol_m: float = 1e-9,
    n_converge: int = 10,
    max_hops: int = 300,
    stance_limit_s: float = 1.0,
    robot_guards: bool = False,
    liftoff_delay_s: float = 0.150,
    fixed_hops: int | None = None,
    toe_clearance: bool = True,
) -> ReferenceResult:
    """Hop from release until steady state, failure or the hop limit (see module docstring).

    ``toe_clearance=False`` leaves out the toe-maximum event (``toe_clearance_m`` is NaN).

    With ``fixed_hops=N`` exactly ``N`` hops (each flight and its stance) are simulated with no
    convergence stopping; status is ``"ok"`` (or ``"no_liftoff"``) and ``apex_m`` NaN: use the
    per-hop arrays.
    """
    ph = _Phases(
        params,
        method,
        rtol,
        atol,
        max_step,
        stance_limit_s,
        robot_guards,
        liftoff_delay_s,
        toe_clearance=toe_clearance,
    )
    l = params.robot.l  # noqa: E741
    apexes: list[float] = []
    toes: list[float] = []
    tds: list[float] = []
    los: list[float] = []
    nan = math.nan

    def result(status, apex=nan, std=nan):
        return ReferenceResult(
            status,
            apex,
            std,
            len(apexes),
            np.array(apexes),
            np.array(toes),
            np.array(tds),
            np.array(los),
            release_apex,
        )

    # Release flight (not a hop).
    _, t, z, xb_max, _, _ = ph.flight(0.0, _initial_state(params))
    release_apex = xb_max - l
    tds.append(t)
    while True:
        _, t, z, lifted = ph.stance(t, z)
        if not lifted:
            return result("no_liftoff")
        los.append(t)
        if fixed_hops is not None and len(apexes) >= fixed_hops:
            return result("ok")
        _, t, z, xb_max, xt_max, _ = ph.flight(t, z)
        tds.append(t)
        apexes.append(xb_max - l)
        toes.append(xt_max)
        if fixed_hops is not None:
            continue
        if len(apexes) >= n_converge:
            tail = np.asarray(apexes[-n_converge:])
            if np.ptp(tail) <= apex_tol_m:
                return result("ok", float(tail.mean()), float(tail.std()))
        if len(apexes) >= max_hops:
            return result(periodic_status(apexes, n_converge, apex_tol_m))


def reference_trajectory(
    params: HopParams,
    t_end: float,
    *,
    robot_guards: bool = False,
    method: str = "DOP853",
    rtol: float = 1e-12,
    atol: float = 1e-12,
    max_step: float = 1e-3,
    stance_limit_s: float = 1.0,
    liftoff_delay_s: float = 0.150,
    t_eval=None,
) -> dict[str, np.ndarray]:
    """Simulate from release up to ``t_end`` and return the samples.

    Keys ``"t", "x_b", "v_b", "x_t", "v_t", "mode"`` (0 flight, 1 stance). Samples are
    solve_ivp's own steps (each phase's start and end included, so switch times appear twice,
    once per mode), or the given ``t_eval`` times. Stops early at a ``no_liftoff`` failure.
    """
    ph = _Phases(
        params,
        method,
        rtol,
        atol,
        max_step,
        stance_limit_s,
        robot_guards,
        liftoff_delay_s,
        t_eval=t_eval,
    )
    ts, zs, modes = [], [], []
    t, z, mode = 0.0, _initial_state(params), FLIGHT
    while t < t_end:
        if mode == FLIGHT:
            sol, t_new, z_new, _, _, switched = ph.flight(t, z, t_stop=t_end)
        else:
            sol, t_new, z_new, switched = ph.stance(t, z, t_stop=t_end)
        keep = sol.t <= t_new
        ts.append(sol.t[keep])
        zs.append(sol.y[:, keep])
        modes.append(np.full(int(keep.sum()), mode, dtype=int))
        if t_eval is None and (sol.t.size == 0 or sol.t[keep][-1] < t_new):
            ts.append(np.array([t_new]))
            zs.append(z_new[:, None])
            modes.append(np.array([mode]))
        t, z = t_new, z_new
        if not switched:
            break
        mode = STANCE if mode == FLIGHT else FLIGHT
    t_all = np.concatenate(ts) if ts else np.empty(0)
    z_all = np.concatenate(zs, axis=1) if zs else np.empty((4, 0))
    return {
        "t": t_all,
        "x_b": z_all[0],
        "v_b": z_all[1],
        "x_t": z_all[2],
        "v_t": z_all[3],
        "mode": np.concatenate(modes) if modes else np.empty(0, dtype=int),
    }
