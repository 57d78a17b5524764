"""Independent ``solve_ivp`` reference for the robot physics (the check for the exact simulator).

Like :mod:`hasta_ctrl.sim.reference`, deliberately separate from the main simulator: the
equations below are typed by hand from ``docs/model.md`` ("The robot physics"), nothing here
imports CasADi or any ``hasta_ctrl`` module but :mod:`hasta_ctrl.params` (and the paper
reference's period test, itself independent of the simulator). Each phase is
integrated with :func:`scipy.integrate.solve_ivp` (DOP853, ``rtol = atol = 1e-12``, a step cap:
grazing contacts are short) and the mode switches are ``solve_ivp`` events. Slow, simple, for
tests and benchmarks.

Model (SI). State ``[x_b, v_b, x_t, v_t, r, v_r]`` plus two integrals of the dampers' power,
``p = sqrt(2 E_in / k_l)``, the tendon's rest length ``L = l - p`` (retracted) or ``l``
(released)::

    F_l = k_l (L - (x_b - x_t)) - d_l (v_b - v_t)
    free:     m_b x_b'' = F_l - m_b g,   m_t x_t'' = -F_l - m_t g
              massless plate (m_p = 0): r' = -(k_g / d_g) r   (r stays put if d_g = 0)
              plate mass m_p > 0:       m_p r'' = -k_g r - d_g r'
    contact:  r = x_t;  m_b x_b'' = F_l - m_b g,
              (m_t + m_p) x_t'' = -F_l - k_g x_t - d_g v_t - m_t g

Guards: contact starts when ``x_t - r`` falls through 0 (then, with a plate mass, the velocities
merge: ``v = (m_t v_t + m_p v_r) / (m_t + m_p)``); it ends when the plate's force on the toe
``F_c = m_t (x_t'' + g) + F_l`` (``= -k_g x_t - d_g v_t`` for a massless plate) falls through 0.
A contact that starts with ``F_c <= 0`` ends at once. Tendon: retracted -> released at a contact
start while retracted (a touchdown), released -> retracted ``liftoff_delay_s`` later.

Hops: hop ``k >= 1`` from touchdown ``k`` to touchdown ``k + 1``; apex ``max x_b - l`` over it.
The release interval (from rest, toe at ``h0``, leg at ``l - p``, plate at 0) is not a hop.
Statuses as the simulator's (``ok``, ``period_k``, ``not_converged``, ``no_liftoff``: contact
``stance_limit_s`` after a retraction, ``no_touchdown``: no contact ``flight_limit_s`` after a
lift-off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.reference import periodic_status

__all__ = ["RobotReferenceResult", "reference_robot_run"]


@dataclass(frozen=True)
class RobotReferenceResult:
    """Outcome of :func:`reference_robot_run`.

    Per counted hop (release interval excluded): ``apexes_m``, ``toe_clearance_m``,
    ``n_contacts``, ``E_leg_damper_J``, ``E_ground_damper_J`` (the dampers' dissipation,
    integrated as extra states), ``E_impact_J``. Event times: ``touchdown_times_s`` (every
    touchdown, the first included), ``contact_starts_s`` and ``contact_ends_s`` (every contact
    change), ``retract_times_s``.
    """

    status: str
    apex_m: float
    apex_std_m: float
    hops: int
    apexes_m: np.ndarray
    toe_clearance_m: np.ndarray
    n_contacts: np.ndarray
    touchdown_times_s: np.ndarray
    contact_starts_s: np.ndarray
    contact_ends_s: np.ndarray
    retract_times_s: np.ndarray
    release_apex_m: float
    E_leg_damper_J: np.ndarray = field(default_factory=lambda: np.zeros(0))
    E_ground_damper_J: np.ndarray = field(default_factory=lambda: np.zeros(0))
    E_impact_J: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: With ``sample_times``: ``t`` (the times sampled before the run ended), ``z`` ``(k, 6)``
    #: and ``contact`` ``(k,)`` (a sample at an event's time shows the state after it).
    samples: dict = field(default_factory=dict)


class _Robot:
    def __init__(self, params: HopParams, m_p: float):
        r, lg, gr = params.robot, params.leg, params.ground
        self.m_b, self.m_t, self.l, self.g = r.m_b, r.m_t, r.l, r.g
        self.k_l, self.d_l, self.k_g, self.d_g = lg.k_l, lg.d_l, gr.k_g, gr.d_g
        self.p = math.sqrt(2.0 * params.E_in / lg.k_l)
        self.m_p = float(m_p)

    def rest(self, released: bool) -> float:
        return self.l if released else self.l - self.p

    def leg_force(self, y, released):
        x_b, v_b, x_t, v_t = y[0], y[1], y[2], y[3]
        return self.k_l * (self.rest(released) - (x_b - x_t)) - self.d_l * (v_b - v_t)

    def rhs(self, contact: bool, released: bool):
        m_b, m_t, m_p, g = self.m_b, self.m_t, self.m_p, self.g
        k_g, d_g, d_l = self.k_g, self.d_g, self.d_l

        def f(t, y):
            x_b, v_b, x_t, v_t, r, v_r = y[:6]
            F_l = self.leg_force(y, released)
            a_b = F_l / m_b - g
            if contact:
                a_t = (-F_l - k_g * x_t - d_g * v_t - m_t * g) / (m_t + m_p)
                return [v_b, a_b, v_t, a_t, v_t, a_t, d_l * (v_b - v_t) ** 2, d_g * v_t**2]
            a_t = -F_l / m_t - g
            if m_p > 0:
                dr, dv = v_r, (-k_g * r - d_g * v_r) / m_p
                plate_rate = v_r
            else:
                dr = -k_g / d_g * r if d_g > 0 else 0.0
                dv, plate_rate = 0.0, dr
            return [v_b, a_b, v_t, a_t, dr, dv, d_l * (v_b - v_t) ** 2, d_g * plate_rate**2]

        return f

    def contact_force(self, y, released):
        """The plate's force on the toe in contact, from the toe's own equation."""
        x_t, v_t = y[2], y[3]
        if self.m_p == 0:
            return -self.k_g * x_t - self.d_g * v_t
        F_l = self.leg_force(y, released)
        a_t = (-F_l - self.k_g * x_t - self.d_g * v_t - self.m_t * self.g) / (self.m_t + self.m_p)
        return self.m_t * (a_t + self.g) + F_l

    def energy(self, y, released) -> float:
        x_b, v_b, x_t, v_t, r, v_r = y[:6]
        return (
            0.5 * self.m_b * v_b**2
            + 0.5 * self.m_t * v_t**2
            + 0.5 * self.m_p * v_r**2
            + self.m_b * self.g * x_b
            + self.m_t * self.g * x_t
            + 0.5 * self.k_l * (self.rest(released) - (x_b - x_t)) ** 2
            + 0.5 * self.k_g * r**2
        )


def _event(fun, direction):
    fun.terminal = True
    fun.direction = direction
    return fun


def _maximum(direction_index):
    def fun(t, y):
        return y[direction_index]

    fun.terminal = False
    fun.direction = -1.0
    return fun


def reference_robot_run(
    params: HopParams,
    *,
    plate_mass_kg: float = 0.0,
    method: str = "DOP853",
    rtol: float = 1e-12,
    atol: float = 1e-12,
    max_step: float = 5e-4,
    apex_tol_m: float = 1e-9,
    n_converge: int = 10,
    max_hops: int = 300,
    stance_limit_s: float = 1.0,
    flight_limit_s: float = 10.0,
    liftoff_delay_s: float = 0.150,
    fixed_hops: int | None = None,
    sample_times=None,
) -> RobotReferenceResult:
    """Hop from release until steady state, failure, the hop limit or ``fixed_hops`` hops
    (see the module docstring for the model and its definitions). ``sample_times``
    (increasing): also sample the state there (DOP853's dense output)."""
    rb = _Robot(params, plate_mass_kg)
    kw = dict(method=method, rtol=rtol, atol=atol, max_step=max_step)
    times = np.zeros(0) if sample_times is None else np.asarray(sample_times, dtype=float)
    kw["dense_output"] = times.size > 0
    s_t, s_z, s_c = [], [], []
    j_sample = 0
    y = np.zeros(8)
    y[0], y[2] = params.h0 + rb.l - rb.p, params.h0
    t, contact, released = 0.0, False, False
    t_due = math.inf
    t_limit = flight_limit_s
    t_free = 0.0
    nan = math.nan

    apexes, toes, n_contacts, e_legs, e_grounds, e_impacts = [], [], [], [], [], []
    tds, starts, ends, retracts = [], [], [], []
    hop_xb, hop_xt, hop_nc, hop_imp = y[0], -math.inf, 0, 0.0
    hop_y = y.copy()
    release_apex = nan

    def result(status, apex=nan, std=nan):
        return RobotReferenceResult(
            status,
            apex,
            std,
            len(apexes),
            np.array(apexes),
            np.array(toes),
            np.array(n_contacts),
            np.array(tds),
            np.array(starts),
            np.array(ends),
            np.array(retracts),
            release_apex,
            np.array(e_legs),
            np.array(e_grounds),
            np.array(e_impacts),
            {
                "t": times[: len(s_t)],
                "z": np.array(s_z).reshape(-1, 6),
                "contact": np.array(s_c, dtype=bool),
            }
            if times.size
            else {},
        )

    while True:
        t_stop = min(t_due, t_limit)
        if contact:
            F0 = rb.contact_force(y, released)
            guard = _event(lambda t_, y_, r=released: rb.contact_force(y_, r), -1.0)
        else:
            F0 = 1.0
            guard = _event(lambda t_, y_: y_[2] - y_[4], -1.0)
        if contact and not F0 > 0:  # the plate cannot push: the contact ends at once
            t_event, y_event, hit = t, y.copy(), True
        else:
            sol = solve_ivp(
                rb.rhs(contact, released),
                (t, t_stop),
                y,
                events=[guard, _maximum(1), _maximum(3)],
                **kw,
            )
            if sol.status == -1:
                raise RuntimeError(f"solve_ivp failed: {sol.message}")
            hit = sol.status == 1
            if hit:
                t_event, y_event = float(sol.t_events[0][0]), np.array(sol.y_events[0][0])
            else:
                t_event, y_event = float(sol.t[-1]), np.array(sol.y[:, -1])
            k = int(np.searchsorted(times, t_event, side="left"))
            if k > j_sample:
                ys = sol.sol(times[j_sample:k])
                for col in range(k - j_sample):
                    s_t.append(times[j_sample + col])
                    s_z.append(ys[:6, col])
                    s_c.append(contact)
                j_sample = k
            hop_xb = max(
                hop_xb, y_event[0], *(sol.y_events[1][:, 0] if len(sol.y_events[1]) else [])
            )
            if not contact:
                cands = [y[2], y_event[2]]
                if len(sol.y_events[2]):
                    cands += list(sol.y_events[2][:, 2])
                hop_xt = max(hop_xt, *cands)
        t, y = t_event, y_event
        if not hit:
            if t_due <= t_limit:  # the timer: retract
                t = t_due
                released = False
                retracts.append(t)
                t_due = math.inf
                t_limit = t + stance_limit_s if contact else t_free + flight_limit_s
                continue
            return result("no_liftoff" if contact else "no_touchdown")
        if contact:  # contact end
            ends.append(t)
            contact = False
            t_free = t
            t_limit = t + flight_limit_s if not released else math.inf
            continue
        # contact start
        starts.append(t)
        touchdown = not released
        if touchdown:
            tds.append(t)
            if len(tds) == 1:
                release_apex = hop_xb - rb.l
            else:
                apexes.append(hop_xb - rb.l)
                toes.append(hop_xt)
                n_contacts.append(hop_nc)
                e_legs.append(y[6] - hop_y[6])
                e_grounds.append(y[7] - hop_y[7])
                e_impacts.append(hop_imp)
            hop_xb, hop_xt, hop_nc, hop_imp, hop_y = y[0], -math.inf, 0, 0.0, y.copy()
        before = rb.energy(y, released)
        v = (rb.m_t * y[3] + rb.m_p * y[5]) / (rb.m_t + rb.m_p)
        y = y.copy()
        y[3] = y[5] = v if rb.m_p > 0 else y[3]
        y[4] = y[2]
        hop_imp += before - rb.energy(y, released)
        hop_nc += 1
        contact = True
        t_limit = math.inf
        if touchdown:
            released = True
            t_due = t + liftoff_delay_s
            n = len(apexes)
            if fixed_hops is not None:
                if n >= fixed_hops:
                    return result("ok")
                continue
            if n >= n_converge and np.ptp(apexes[-n_converge:]) <= apex_tol_m:
                tail = np.asarray(apexes[-n_converge:])
                return result("ok", float(tail.mean()), float(tail.std()))
            if n >= max_hops:
                return result(periodic_status(apexes, n_converge, apex_tol_m))
