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

from dataclasses import dataclass
from functools import cache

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
    f = model.terms
    sizes = [f.size1_out(i) for i in range(f.n_out())]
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
    for name, size in zip(f.name_out(), sizes, strict=True):
        arr = table[:, start : start + size]
        start += size
        if arr.shape[1] == 16:
            arr = arr.reshape(n, 4, 4).transpose(0, 2, 1)  # column-major vec -> (N, 4, 4)
        elif arr.shape[1] == 1:
            arr = arr[:, 0]
        result[name] = np.ascontiguousarray(arr)
    return result
