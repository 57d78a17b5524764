"""The hybrid hopper model as CasADi SX expressions: the single source of the equations.

State ``z = [x_b, v_b, x_t, v_t]`` (body and toe height [m] and velocity [m/s], up positive),
parameters ``theta = [m_b, m_t, l, g, k_l, d_l, k_g, d_g, E_in]`` (SI units).

Flight (toe off the ground), with pre-compression ``p = sqrt(2 E_in / k_l)``::

    F_l = k_l (l - p - (x_b - x_t)) - d_l (v_b - v_t)
    m_b v_b' = F_l - m_b g,    m_t v_t' = -F_l - m_t g

Stance (toe on the ground)::

    F_l = k_l (l - (x_b - x_t)) - d_l (v_b - v_t),    F_g = -k_g x_t - d_g v_t
    m_b v_b' = F_l - m_b g,    m_t v_t' = -F_l + F_g - m_t g

Guards: touchdown when ``x_t`` crosses 0 downward; lift-off when the leg length ``x_b - x_t``
crosses ``l`` upward. Energy enters through the rest-length switch: at touchdown the spring's
rest length jumps from ``l - p`` to ``l`` (it then holds ``E_in = k_l p^2 / 2`` more when the leg
is at ``l - p``), and at lift-off it jumps back (the tendon re-compresses the leg in flight).

Both modes are affine, ``z' = A z + b``; :func:`affine_matrices` returns ``A`` and ``b`` obtained by
differentiating these expressions, and everything else in the toolkit (simulator, identification,
estimator) takes its matrices from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache, lru_cache

import casadi as ca
import numpy as np

__all__ = [
    "STATE_NAMES",
    "PARAM_NAMES",
    "FLIGHT",
    "STANCE",
    "HopperModel",
    "hopper_model",
    "theta_from_params",
    "affine_matrices",
    "evaluate",
    "batch_terms",
    "ROBOT_STATE_NAMES",
    "ROBOT_PARAM_NAMES",
    "ROBOT_MODES",
    "RETRACTED",
    "RELEASED",
    "FREE",
    "CONTACT",
    "RobotModel",
    "robot_model",
    "robot_theta",
    "robot_terms",
]

STATE_NAMES = ("x_b", "v_b", "x_t", "v_t")
PARAM_NAMES = ("m_b", "m_t", "l", "g", "k_l", "d_l", "k_g", "d_g", "E_in")
FLIGHT, STANCE = 0, 1


@dataclass(frozen=True)
class HopperModel:
    """Symbols, expressions and ``casadi.Function``s of the hybrid model.

    Functions (each ``(z, theta) -> ...`` unless noted):
    ``f_flight``, ``f_stance`` (vector fields), ``jac_flight``, ``jac_stance`` (``df/dz``),
    ``affine`` (``theta -> (A_flight, b_flight, A_stance, b_stance)``),
    ``guard_touchdown`` (``x_t``, fires downward), ``guard_liftoff`` (``x_b - x_t - l``, fires
    upward), ``energy_flight``, ``energy_stance`` (total mechanical energy with each mode's
    spring rest length; gravity potential referenced to height 0), ``spring_flight``,
    ``spring_stance`` (leg spring energy alone), ``leg_damper_rate`` (``v_b - v_t``),
    ``ground_damper_rate`` (``v_t``), ``precompression`` (``theta -> p``).
    """

    z: ca.SX
    theta: ca.SX
    f_flight_expr: ca.SX
    f_stance_expr: ca.SX
    f_flight: ca.Function
    f_stance: ca.Function
    jac_flight: ca.Function
    jac_stance: ca.Function
    affine: ca.Function
    guard_touchdown: ca.Function
    guard_liftoff: ca.Function
    energy_flight: ca.Function
    energy_stance: ca.Function
    spring_flight: ca.Function
    spring_stance: ca.Function
    leg_damper_rate: ca.Function
    ground_damper_rate: ca.Function
    precompression: ca.Function
    terms: ca.Function
    terms_stacked: ca.Function
    touchdown_direction: int = -1
    liftoff_direction: int = +1


@cache
def hopper_model() -> HopperModel:
    """Build the model once (cached)."""
    z = ca.SX.sym("z", 4)
    theta = ca.SX.sym("theta", len(PARAM_NAMES))
    x_b, v_b, x_t, v_t = (z[i] for i in range(4))
    m_b, m_t, l, g, k_l, d_l, k_g, d_g, e_in = (theta[i] for i in range(len(PARAM_NAMES)))
    p = ca.sqrt(2 * e_in / k_l)

    leg_length = x_b - x_t
    leg_rate = v_b - v_t
    f_leg_flight = k_l * (l - p - leg_length) - d_l * leg_rate
    f_leg_stance = k_l * (l - leg_length) - d_l * leg_rate
    f_ground = -k_g * x_t - d_g * v_t

    f_flight = ca.vertcat(v_b, f_leg_flight / m_b - g, v_t, -f_leg_flight / m_t - g)
    f_stance = ca.vertcat(v_b, f_leg_stance / m_b - g, v_t, (-f_leg_stance + f_ground) / m_t - g)
    for name, f in (("flight", f_flight), ("stance", f_stance)):
        if not ca.is_linear(f, z):  # pragma: no cover - a guard on future edits
            raise AssertionError(f"{name} vector field is not affine in the state")

    kinetic = 0.5 * m_b * v_b**2 + 0.5 * m_t * v_t**2
    gravity = m_b * g * x_b + m_t * g * x_t
    spring_flight = 0.5 * k_l * (l - p - leg_length) ** 2
    spring_stance = 0.5 * k_l * (l - leg_length) ** 2
    ground_spring = 0.5 * k_g * x_t**2

    A_f = ca.jacobian(f_flight, z)
    A_s = ca.jacobian(f_stance, z)
    zero = ca.SX.zeros(4)
    b_f = ca.substitute(f_flight, z, zero)
    b_s = ca.substitute(f_stance, z, zero)

    def fn(name, expr, inputs=(z, theta), names=("z", "theta")):
        return ca.Function(name, list(inputs), [expr], list(names), [name])

    def linear(expr):
        """Gradient and value at z = 0 of an expression affine in z."""
        return [ca.jacobian(expr, z).T, ca.substitute(expr, z, zero)]

    def quadratic(expr):
        """Hessian (column-major), gradient and value at z = 0 of a quadratic in z."""
        hess, grad = ca.hessian(expr, z)
        return [ca.vec(hess), ca.substitute(grad, z, zero), ca.substitute(expr, z, zero)]

    energy_f = kinetic + gravity + spring_flight
    energy_s = kinetic + gravity + spring_stance + ground_spring
    term_exprs = {
        "A_flight": ca.vec(A_f),
        "b_flight": b_f,
        "A_stance": ca.vec(A_s),
        "b_stance": b_s,
    }
    for key, expr in (
        ("touchdown", x_t),
        ("liftoff", leg_length - l),
        ("leg_rate", leg_rate),
        ("ground_rate", v_t),
    ):
        term_exprs[key + "_w"], term_exprs[key + "_w0"] = linear(expr)
    term_exprs["leg_damping"], term_exprs["ground_damping"] = d_l, d_g
    for key, expr in (
        ("energy_flight", energy_f),
        ("energy_stance", energy_s),
        ("spring_flight", spring_flight),
        ("spring_stance", spring_stance),
        ("ground_spring", ground_spring),
    ):
        term_exprs[key + "_H"], term_exprs[key + "_h"], term_exprs[key + "_e0"] = quadratic(expr)
    terms = ca.Function("terms", [theta], list(term_exprs.values()), ["theta"], list(term_exprs))
    # The same, stacked into one column (one conversion to NumPy per batch instead of 29).
    terms_stacked = ca.Function(
        "terms_stacked", [theta], [ca.densify(ca.vertcat(*term_exprs.values()))]
    )

    return HopperModel(
        z=z,
        theta=theta,
        f_flight_expr=f_flight,
        f_stance_expr=f_stance,
        f_flight=fn("f_flight", f_flight),
        f_stance=fn("f_stance", f_stance),
        jac_flight=fn("jac_flight", A_f),
        jac_stance=fn("jac_stance", A_s),
        affine=ca.Function(
            "affine",
            [theta],
            [ca.vec(A_f), b_f, ca.vec(A_s), b_s],
            ["theta"],
            ["A_flight", "b_flight", "A_stance", "b_stance"],
        ),
        guard_touchdown=fn("guard_touchdown", x_t),
        guard_liftoff=fn("guard_liftoff", leg_length - l),
        energy_flight=fn("energy_flight", energy_f),
        energy_stance=fn("energy_stance", energy_s),
        spring_flight=fn("spring_flight", spring_flight),
        spring_stance=fn("spring_stance", spring_stance),
        leg_damper_rate=fn("leg_damper_rate", leg_rate),
        ground_damper_rate=fn("ground_damper_rate", v_t),
        precompression=ca.Function("precompression", [theta], [p], ["theta"], ["p"]),
        terms=terms,
        terms_stacked=terms_stacked,
    )


def theta_from_params(params) -> np.ndarray:
    """Parameter vector(s) in :data:`PARAM_NAMES` order from a ``HopParams`` or a sequence of
    them; shape ``(9,)`` or ``(N, 9)``."""
    from hasta_ctrl.params import HopParams

    def one(hp: HopParams) -> list[float]:
        r, leg, gr = hp.robot, hp.leg, hp.ground
        return [r.m_b, r.m_t, r.l, r.g, leg.k_l, leg.d_l, gr.k_g, gr.d_g, hp.E_in]

    if isinstance(params, HopParams):
        return np.array(one(params))
    return np.array([one(hp) for hp in params], dtype=float).reshape(-1, len(PARAM_NAMES))


def evaluate(function: ca.Function, theta: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """Evaluate a model Function column-wise over a batch: ``theta`` ``(N, 9)``, ``z`` ``(N, 4)``.

    Returns an ``(N, n_out)`` array of the (first) output, flattened column-major.
    """
    theta = np.atleast_2d(theta)
    n = theta.shape[0]
    mapped = function.map(n)
    args = [theta.T] if z is None else [np.atleast_2d(z).T, theta.T]
    return np.asarray(mapped(*args)).T.reshape(n, -1)


def affine_matrices(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A_flight, b_flight, A_stance, b_stance)`` for a batch ``theta`` ``(N, 9)``:
    shapes ``(N, 4, 4)`` and ``(N, 4)``, from the Jacobians of the CasADi vector fields."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    out = hopper_model().affine.map(n)(theta.T)
    a_f, b_f, a_s, b_s = (np.asarray(o) for o in out)
    # ca.vec is column-major: reshape each column to (4, 4) with order="F".
    A_f = a_f.T.reshape(n, 4, 4).transpose(0, 2, 1)
    A_s = a_s.T.reshape(n, 4, 4).transpose(0, 2, 1)
    return A_f, b_f.T.copy(), A_s, b_s.T.copy()


@cache
def _terms_layout() -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The names and row counts of the ``terms`` Function's outputs (asked of CasADi once: 29
    calls of ``size1_out`` took half of a one-run :func:`batch_terms`)."""
    f = hopper_model().terms
    return tuple(f.name_out()), tuple(f.size1_out(i) for i in range(f.n_out()))


def batch_terms(theta: np.ndarray) -> dict[str, np.ndarray]:
    """Every numeric piece the simulator needs, for a batch ``theta`` ``(N, 9)``, from one call
    of the model's ``terms`` Function (mapped over the batch).

    Keys: ``A_flight, A_stance`` ``(N, 4, 4)``; ``b_flight, b_stance`` ``(N, 4)``; for the guards
    and damper rates ``touchdown, liftoff, leg_rate, ground_rate``: ``<key>_w`` ``(N, 4)`` and
    ``<key>_w0`` ``(N,)`` (value ``w . z + w0``); ``leg_damping, ground_damping`` ``(N,)``; for the
    energies ``energy_flight, energy_stance, spring_flight, spring_stance, ground_spring``:
    ``<key>_H`` ``(N, 4, 4)``, ``<key>_h`` ``(N, 4)``, ``<key>_e0`` ``(N,)`` (value
    ``z.H.z/2 + h.z + e0``).
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    model = hopper_model()
    names, sizes = _terms_layout()
    mapped = model.terms_stacked.map(n)
    # Evaluate straight into a NumPy array (CasADi's buffer API; column-major (rows, N) data is a
    # C-contiguous (N, rows) array), avoiding the slow DM -> NumPy conversion.
    table = np.empty((n, sum(sizes)))
    theta_c = np.ascontiguousarray(theta)
    buf, evaluate_now = mapped.buffer()
    buf.set_arg(0, memoryview(theta_c))
    buf.set_res(0, memoryview(table))
    evaluate_now()
    result = {}
    start = 0
    for name, size in zip(names, sizes, strict=True):
        arr = table[:, start : start + size]
        start += size
        if arr.shape[1] == 16:
            arr = arr.reshape(n, 4, 4).transpose(0, 2, 1)  # column-major vec -> (N, 4, 4)
        elif arr.shape[1] == 1:
            arr = arr[:, 0]
        result[name] = np.ascontiguousarray(arr)
    return result


# ---------------------------------------------------------------------------------------------
# The robot's physics: contact and actuation as separate modes (docs/model.md, "robot physics").

#: State of the robot physics: the hopper's four plus the plate height ``r`` and velocity ``v_r``.
ROBOT_STATE_NAMES = ("x_b", "v_b", "x_t", "v_t", "r", "v_r")
#: Parameters of the robot physics: :data:`PARAM_NAMES` plus the plate mass ``m_p`` [kg].
ROBOT_PARAM_NAMES = PARAM_NAMES + ("m_p",)
#: Tendon states (the leg spring's rest length is ``l - p`` retracted, ``l`` released).
RETRACTED, RELEASED = 0, 1
#: Contact states of the robot physics.
FREE, CONTACT = 0, 1
#: The four modes, numbered ``2 * contact + tendon``.
ROBOT_MODES = ("free_retracted", "free_released", "contact_retracted", "contact_released")


@dataclass(frozen=True)
class RobotModel:
    """Symbols and ``casadi.Function``s of the robot physics (four affine modes).

    State ``z = [x_b, v_b, x_t, v_t, r, v_r]``, parameters ``theta`` in
    :data:`ROBOT_PARAM_NAMES` order. With ``p = sqrt(2 E_in / k_l)`` and the tendon's rest
    length ``L`` (``l - p`` retracted, ``l`` released)::

        F_l = k_l (L - (x_b - x_t)) - d_l (v_b - v_t),    F_g = -k_g x_t - d_g v_t
        free:     m_b v_b' = F_l - m_b g,   m_t v_t' = -F_l - m_t g
                  plate, massless (m_p = 0): k_g r + d_g r' = 0  (r' = -kappa r, kappa = k_g/d_g;
                  v_r' = -kappa v_r keeps v_r = r'; with d_g = 0 the plate stays where it is)
                  plate with mass:           r' = v_r,  m_p v_r' = -k_g r - d_g v_r
        contact:  (r, v_r) = (x_t, v_t);  m_b v_b' = F_l - m_b g,
                  (m_t + m_p) v_t' = -F_l + F_g - m_t g   (the plate's rest at 0 holds its weight)

    Guards: contact starts when ``x_t - r`` falls through 0; it ends when the plate's force on
    the toe ``F_c = F_g + m_p (F_l + m_t g - F_g) / (m_t + m_p)`` (``= F_g`` for a massless
    plate) falls through 0. At a contact start the toe and plate velocities merge (a plastic
    impact, ``v = (m_t v_t + m_p v_r) / (m_t + m_p)``, no loss with ``m_p = 0``).

    Functions (``(z, theta) -> ...``): ``f[mode]`` (vector fields, ``mode`` in
    :data:`ROBOT_MODES` order), ``contact_start``, ``contact_force[tendon]``, ``energy[tendon]``
    (kinetic + gravity from height 0 + leg spring at ``L`` + plate ``k_g r^2/2 + m_p v_r^2/2``),
    ``tendon_switch`` (the spring energy gained when the rest length goes from ``l - p`` to
    ``l``), ``impact`` and ``separate`` (the state maps at a contact start and end; the latter
    puts a massless plate on its relaxation, ``v_r = -kappa r``); ``terms_stacked`` (every
    numeric piece the simulator needs, see :func:`robot_terms`).
    """

    z: ca.SX
    theta: ca.SX
    f: tuple
    contact_start: ca.Function
    contact_force: tuple
    energy: tuple
    tendon_switch: ca.Function
    impact: ca.Function
    separate: ca.Function
    terms_stacked: ca.Function
    term_shapes: tuple  # (name, shape) of each piece of terms_stacked, in order


@cache
def robot_model() -> RobotModel:
    """Build the robot-physics model once (cached)."""
    n = len(ROBOT_STATE_NAMES)
    z = ca.SX.sym("z", n)
    theta = ca.SX.sym("theta", len(ROBOT_PARAM_NAMES))
    x_b, v_b, x_t, v_t, r, v_r = (z[i] for i in range(n))
    m_b, m_t, l, g, k_l, d_l, k_g, d_g, e_in, m_p = (
        theta[i] for i in range(len(ROBOT_PARAM_NAMES))
    )
    p = ca.sqrt(2 * e_in / k_l)
    rest = (l - p, l)  # RETRACTED, RELEASED
    leg_length = x_b - x_t
    leg_rate = v_b - v_t
    f_ground = -k_g * x_t - d_g * v_t
    massive = m_p > 0
    m_p_safe = ca.if_else(massive, m_p, 1.0)  # no division by zero in the unused branch
    kappa = ca.if_else(d_g > 0, k_g / ca.if_else(d_g > 0, d_g, 1.0), 0.0)
    plate_free = ca.vertcat(
        ca.if_else(massive, v_r, -kappa * r),
        ca.if_else(massive, (-k_g * r - d_g * v_r) / m_p_safe, -kappa * v_r),
    )
    m_toe = m_t + m_p

    fields_, forces, energies = [], [], []
    for tendon in (RETRACTED, RELEASED):
        f_leg = k_l * (rest[tendon] - leg_length) - d_l * leg_rate
        a_body = f_leg / m_b - g
        free = ca.vertcat(v_b, a_body, v_t, -f_leg / m_t - g, plate_free)
        a_toe = (-f_leg + f_ground - m_t * g) / m_toe
        contact = ca.vertcat(v_b, a_body, v_t, a_toe, v_t, a_toe)
        fields_.append((free, contact))
        forces.append(f_ground + m_p * (f_leg + m_t * g - f_ground) / m_toe)
        energies.append(
            0.5 * m_b * v_b**2
            + 0.5 * m_t * v_t**2
            + 0.5 * m_p * v_r**2
            + m_b * g * x_b
            + m_t * g * x_t
            + 0.5 * k_l * (rest[tendon] - leg_length) ** 2
            + 0.5 * k_g * r**2
        )
    f_modes = (fields_[0][0], fields_[1][0], fields_[0][1], fields_[1][1])
    for name, f in zip(ROBOT_MODES, f_modes, strict=True):
        if not ca.is_linear(f, z):  # pragma: no cover - a guard on future edits
            raise AssertionError(f"robot mode {name} is not affine in the state")
    switch = (
        0.5 * k_l * (rest[RELEASED] - leg_length) ** 2
        - 0.5 * k_l * (rest[RETRACTED] - leg_length) ** 2
    )
    v_merged = (m_t * v_t + m_p * v_r) / m_toe
    impact = ca.vertcat(x_b, v_b, x_t, v_merged, x_t, v_merged)
    separate = ca.vertcat(x_b, v_b, x_t, v_t, r, ca.if_else(massive, v_r, -kappa * r))
    zero = ca.SX.zeros(n)

    def fn(name, expr):
        return ca.Function(name, [z, theta], [expr], ["z", "theta"], [name])

    pieces: list[tuple[str, ca.SX, tuple]] = []

    def affine(key, expr):  # matrix (n, n) (column-major vec) and offset (n,)
        pieces.append((key + "_A", ca.vec(ca.jacobian(expr, z)), (n, n)))
        pieces.append((key + "_b", ca.substitute(expr, z, zero), (n,)))

    def linear(key, expr):  # w . z + w0
        pieces.append((key + "_w", ca.jacobian(expr, z).T, (n,)))
        pieces.append((key + "_w0", ca.substitute(expr, z, zero), ()))

    def quadratic(key, expr):  # z.H.z/2 + h.z + e0
        hess, grad = ca.hessian(expr, z)
        pieces.append((key + "_H", ca.vec(hess), (n, n)))
        pieces.append((key + "_h", ca.substitute(grad, z, zero), (n,)))
        pieces.append((key + "_e0", ca.substitute(expr, z, zero), ()))

    for name, f in zip(ROBOT_MODES, f_modes, strict=True):
        affine(name, f)
    affine("impact", impact)
    affine("separate", separate)
    linear("contact_start", x_t - r)
    linear("contact_force_retracted", forces[RETRACTED])
    linear("contact_force_released", forces[RELEASED])
    linear("leg_rate", leg_rate)
    linear("plate_rate", v_r)
    quadratic("energy_retracted", energies[RETRACTED])
    quadratic("energy_released", energies[RELEASED])
    quadratic("tendon_switch", switch)
    quadratic("plate_energy", 0.5 * k_g * r**2 + 0.5 * m_p * v_r**2)
    for key, expr in (("leg_damping", d_l), ("plate_damping", d_g), ("rest_retracted", l - p)):
        pieces.append((key, expr, ()))
    stacked = ca.Function(
        "robot_terms_stacked", [theta], [ca.densify(ca.vertcat(*(e for _, e, _ in pieces)))]
    )
    return RobotModel(
        z=z,
        theta=theta,
        f=tuple(fn("f_" + name, f) for name, f in zip(ROBOT_MODES, f_modes, strict=True)),
        contact_start=fn("contact_start", x_t - r),
        contact_force=tuple(
            fn(f"contact_force_{t}", forces[i]) for i, t in enumerate(("retracted", "released"))
        ),
        energy=tuple(
            fn(f"energy_{t}", energies[i]) for i, t in enumerate(("retracted", "released"))
        ),
        tendon_switch=fn("tendon_switch", switch),
        impact=fn("impact", impact),
        separate=fn("separate", separate),
        terms_stacked=stacked,
        term_shapes=tuple((name, shape) for name, _, shape in pieces),
    )


def robot_theta(params, plate_mass_kg: float | np.ndarray = 0.0) -> np.ndarray:
    """``(N, 10)`` robot-physics parameters (:data:`ROBOT_PARAM_NAMES`) from a ``ParamBatch``,
    a ``HopParams`` or a sequence of them, and the plate mass [kg] (scalar or per run)."""
    from hasta_ctrl.params import ParamBatch

    theta = (
        params.theta if isinstance(params, ParamBatch) else np.atleast_2d(theta_from_params(params))
    )
    m_p = np.broadcast_to(np.asarray(plate_mass_kg, dtype=float), (theta.shape[0],))
    return np.column_stack([theta, m_p])


_TERMS_CHUNK = 64


@lru_cache(maxsize=16)
def _mapped_robot_terms(n: int) -> ca.Function:
    return robot_model().terms_stacked.map(n)


def robot_terms(theta: np.ndarray) -> dict[str, np.ndarray]:
    """Every numeric piece of the robot physics for a batch ``theta`` ``(N, 10)``, from one
    evaluation of the model's stacked terms (mapped over the batch).

    Keys: per mode in :data:`ROBOT_MODES` and for the state maps ``impact``, ``separate``:
    ``<key>_A`` ``(N, 6, 6)`` and ``<key>_b`` ``(N, 6)`` (``z' = A z + b``, ``z+ = A z + b``);
    for the guards and rates ``contact_start``, ``contact_force_retracted``,
    ``contact_force_released``, ``leg_rate``, ``plate_rate``: ``<key>_w`` ``(N, 6)`` and
    ``<key>_w0`` ``(N,)``; for the quadratics ``energy_retracted``, ``energy_released``,
    ``tendon_switch``, ``plate_energy``: ``<key>_H`` ``(N, 6, 6)``, ``<key>_h``, ``<key>_e0``;
    and ``leg_damping``, ``plate_damping``, ``rest_retracted`` ``(N,)``.
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    n = theta.shape[0]
    model = robot_model()
    sizes = [math.prod(shape) for _, shape in model.term_shapes]
    table = np.empty((n, sum(sizes)))
    theta_c = np.ascontiguousarray(theta)
    # Evaluated in chunks of a cached mapped Function: building ``map(n)`` costs O(n) (0.2 s
    # for 5616 runs), a chunk's map is built once. Each column is evaluated on its own, so the
    # chunking changes no number.
    for lo in range(0, n, _TERMS_CHUNK):
        hi = min(n, lo + _TERMS_CHUNK)
        buf, evaluate_now = _mapped_robot_terms(hi - lo).buffer()
        buf.set_arg(0, memoryview(theta_c[lo:hi]))
        buf.set_res(0, memoryview(table[lo:hi]))
        evaluate_now()
    out, start = {}, 0
    for (name, shape), size in zip(model.term_shapes, sizes, strict=True):
        arr = table[:, start : start + size]
        start += size
        if len(shape) == 2:  # column-major vec -> (N, k, k)
            arr = arr.reshape(n, shape[1], shape[0]).transpose(0, 2, 1)
        elif not shape:
            arr = arr[:, 0]
        out[name] = np.ascontiguousarray(arr)
    return out
