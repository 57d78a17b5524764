"""The hybrid model as the identification sees it: a table of modes and guards from the CasADi
model, and exact, symbolic transitions of its affine modes.

Everything here is taken from :mod:`hasta_ctrl.model` (``docs/model.md``): the vector fields
``z' = A(theta) z + b(theta)`` (``model.affine``), the guards (``model.guard_touchdown``,
``model.guard_liftoff``), and the ground's force law. Nothing is retyped.

**Modes and guards** are a small table (:class:`HybridSpec`): each :class:`Mode` names its model
mode and what the ground plate does in it; each :class:`Guard` says which switch ends a mode, as
a zero of a model function crossed in a direction (``"state"``) or a timer after an earlier
switch (``"timer"``, the robot's 150 ms lift-off). :func:`paper_spec` is the paper physics with
the model's own guards (the default) or the robot's guards. Another mode sequence (e.g. contact
and tendon as separate modes) is another table; the problem builder only reads the table.

**The plate** (massless) follows the toe in stance. In flight it relaxes, ``F_g(r, r') = 0``. The
ground force is read off the model: the toe rows of the stance and flight vector fields differ
by ``F_g / m_t`` plus a constant (the rest-length switch), so
``dF_g/dx_t = m_t (A_s - A_f)[3, 2] = -k_g`` and ``dF_g/dv_t = m_t (A_s - A_f)[3, 3] = -d_g``, and
the plate obeys ``r' = -lambda_g r`` with ``lambda_g = (A_s - A_f)[3, 2] / (A_s - A_f)[3, 3]``
(``= k_g / d_g``): ``r(t) = r_lo exp(-lambda_g (t - t_lo))`` from its lift-off value.

**Transitions.** Over a step ``h`` an affine mode maps ``z`` to ``Phi(h) z + c(h)`` with
``[[Phi, c], [0, 1]] = expm(h [[A, b], [0, 0]])``. CasADi has no symbolic ``expm`` here, so it
is its Taylor series, exact to rounding: :func:`frame_transition` evaluates the matrix series
(degree :data:`MATRIX_TERMS`, after ``2^-s`` scaling and ``s`` squarings) for a fixed step (a
frame), and :func:`state_step` the series applied to a state
(``z + sum_k h^k / k! A^(k-1) (A z + b)``, :data:`VECTOR_TERMS` terms, ``n_sub`` sub-steps)
for a step that is an unknown (to or from a switch). ``s`` and ``n_sub`` are chosen from the
largest eigenvalue modulus ``rho`` the parameters' bounds allow (:func:`taylor_plan`), so that
``rho h`` stays below 0.5 (matrix) and 1.0 (state steps), where the remainders are below 1e-15
of the state; :func:`check_transitions` compares both with ``scipy.linalg.expm``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from hasta_ctrl.model import FLIGHT, PARAM_NAMES, STANCE, hopper_model

__all__ = [
    "Mode",
    "Guard",
    "HybridSpec",
    "paper_spec",
    "TaylorPlan",
    "taylor_plan",
    "affine_sym",
    "frame_transition",
    "state_step",
    "check_transitions",
    "MATRIX_TERMS",
    "VECTOR_TERMS",
]

MATRIX_TERMS = 18
VECTOR_TERMS = 16
_MATRIX_RHO_H = 0.5
_VECTOR_RHO_H = 1.0


@dataclass(frozen=True)
class Mode:
    """A mode of the hybrid model: ``name``, the model's mode index (``FLIGHT``/``STANCE``) and
    what the plate does: ``"toe"`` (moves with the toe) or ``"relax"`` (massless, relaxing)."""

    name: str
    model_mode: int
    plate: str


@dataclass(frozen=True)
class Guard:
    """The switch from mode ``source`` to mode ``target``.

    ``kind="state"``: ``function(z, theta)`` (a model Function) crosses zero with the sign
    ``direction`` of its time derivative. ``kind="timer"``: the switch comes ``delay_s`` after
    the switch named ``after`` (the one that entered ``source``); if that switch is before the
    recording, the time is free.
    """

    name: str
    source: str
    target: str
    kind: str
    function: ca.Function | None = None
    direction: int = 0
    delay_s: float | None = None
    after: str | None = None


@dataclass(frozen=True)
class HybridSpec:
    """Modes (cycled in order) and the guard out of each."""

    name: str
    modes: tuple[Mode, ...]
    guards: tuple[Guard, ...]

    def mode(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(name)

    def guard_from(self, source: str) -> Guard:
        for g in self.guards:
            if g.source == source:
                return g
        raise KeyError(source)

    def next_mode(self, name: str) -> str:
        return self.guard_from(name).target


@cache
def paper_spec(robot_guards: bool = False, liftoff_delay_s: float = 0.150) -> HybridSpec:
    """The paper physics (docs/model.md): flight and a sticky stance. Touchdown: ``x_t``
    crosses 0 downward. Lift-off: the leg length reaches ``l`` while extending, or (robot
    guards) a timer ``liftoff_delay_s`` after touchdown. The rest-length switch is in the modes'
    vector fields (flight ``l - p``, stance ``l``)."""
    m = hopper_model()
    touchdown = Guard(
        "touchdown",
        "flight",
        "stance",
        "state",
        function=m.guard_touchdown,
        direction=m.touchdown_direction,
    )
    if robot_guards:
        liftoff = Guard(
            "liftoff",
            "stance",
            "flight",
            "timer",
            delay_s=float(liftoff_delay_s),
            after="touchdown",
        )
    else:
        liftoff = Guard(
            "liftoff",
            "stance",
            "flight",
            "state",
            function=m.guard_liftoff,
            direction=m.liftoff_direction,
        )
    return HybridSpec(
        name="paper-robot-guards" if robot_guards else "paper",
        modes=(Mode("flight", FLIGHT, "relax"), Mode("stance", STANCE, "toe")),
        guards=(touchdown, liftoff),
    )


def affine_sym(theta) -> dict[int, tuple]:
    """``{FLIGHT: (A, b), STANCE: (A, b)}`` (4 x 4 and 4 x 1) for a symbolic or numeric
    ``theta`` (9 entries, :data:`hasta_ctrl.model.PARAM_NAMES` order), plus the plate's
    relaxation rate under the key ``"plate_rate"`` (see the module docstring)."""
    a_f, b_f, a_s, b_s = hopper_model().affine(theta)
    A_f, A_s = ca.reshape(a_f, 4, 4), ca.reshape(a_s, 4, 4)
    diff = A_s - A_f
    return {
        FLIGHT: (A_f, b_f),
        STANCE: (A_s, b_s),
        "plate_rate": diff[3, 2] / diff[3, 3],
    }


@dataclass(frozen=True)
class TaylorPlan:
    """Squarings ``s`` for the frame transition and sub-steps ``n_sub`` for state steps, for
    steps up to ``h_max`` [s] with eigenvalues up to ``rho`` [1/s]."""

    h_max: float
    rho: float
    squarings: int
    n_sub: int


def taylor_plan(theta_corners: np.ndarray, h_max: float) -> TaylorPlan:
    """The plan for every ``theta`` (rows of ``theta_corners``, e.g. the corners of the bounds)
    and steps up to ``h_max``: ``rho`` is the largest eigenvalue modulus of both modes."""
    from hasta_ctrl.model import affine_matrices

    A_f, _, A_s, _ = affine_matrices(np.atleast_2d(theta_corners))
    rho = float(max(np.abs(np.linalg.eigvals(A)).max() for A in (A_f, A_s)))
    s = max(0, math.ceil(math.log2(max(rho * h_max / _MATRIX_RHO_H, 1e-300))))
    n_sub = max(1, math.ceil(rho * h_max / _VECTOR_RHO_H))
    return TaylorPlan(h_max=float(h_max), rho=rho, squarings=s, n_sub=n_sub)


def frame_transition(A, b, h: float, plan: TaylorPlan):
    """``(Phi, c)`` with ``z(t + h) = Phi z(t) + c`` (symbolic in ``A``, ``b``; ``h`` fixed)."""
    n = A.shape[0]
    scale = h / 2**plan.squarings
    M = ca.vertcat(ca.horzcat(A * scale, b * scale), ca.SX.zeros(1, n + 1))
    eye = ca.SX.eye(n + 1)
    E = eye
    for k in range(MATRIX_TERMS, 0, -1):
        E = eye + ca.mtimes(M, E) / k
    for _ in range(plan.squarings):
        E = ca.mtimes(E, E)
    return E[:n, :n], E[:n, n]


def state_step(A, b, z, h, plan: TaylorPlan):
    """``z(t + h)`` from ``z(t)`` in the affine mode ``(A, b)``; ``h`` may be symbolic, with
    ``|h| <= plan.h_max``."""
    h_sub = h / plan.n_sub
    for _ in range(plan.n_sub):
        v = ca.mtimes(A, z) + b
        out = z
        coef = 1.0
        for k in range(1, VECTOR_TERMS + 1):
            coef = coef * h_sub / k
            out = out + coef * v
            if k < VECTOR_TERMS:
                v = ca.mtimes(A, v)
        z = out
    return z


def check_transitions(theta: np.ndarray, plan: TaylorPlan, frame_h: float | None) -> float:
    """Largest relative error of the Taylor transitions against ``scipy.linalg.expm`` at
    ``theta`` (both modes; the frame step and state steps of ``h_max`` and ``h_max / 3``)."""
    import scipy.linalg

    th = ca.DM(np.asarray(theta, float))
    modes = affine_sym(th)
    worst = 0.0
    for mode in (FLIGHT, STANCE):
        A = np.array(modes[mode][0])
        b = np.array(modes[mode][1]).ravel()
        M = np.zeros((5, 5))
        M[:4, :4], M[:4, 4] = A, b
        Asx, bsx = ca.SX(A), ca.SX(b)
        z0 = np.array([0.1, 0.5, -0.01, -0.5])
        for h in [x for x in (frame_h, plan.h_max, plan.h_max / 3) if x]:
            ref = scipy.linalg.expm(M * h)
            if h == frame_h:
                Phi, c = frame_transition(Asx, bsx, h, plan)
                got = np.array(ca.evalf(ca.horzcat(Phi, c)))
                err = np.abs(got - ref[:4, :]).max() / max(np.abs(ref[:4, :]).max(), 1.0)
                worst = max(worst, err)
            zz = np.array(ca.evalf(state_step(Asx, bsx, ca.SX(z0), h, plan))).ravel()
            want = ref[:4, :4] @ z0 + ref[:4, 4]
            worst = max(worst, np.abs(zz - want).max() / max(np.abs(want).max(), 1.0))
    return worst


def theta_index(name: str) -> int:
    """Position of a parameter in the model's ``theta``."""
    return PARAM_NAMES.index(name)
