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
``rho h`` stays below 1 (matrix; remainder below 1e-17) and 2 (state steps; below 4e-10 at the
bounds' corners, ~1e-15 at typical parameters); :func:`check_transitions` compares both with
``scipy.linalg.expm`` at the solution.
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
_MATRIX_RHO_H = 1.0
_VECTOR_RHO_H = 2.0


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
    """How the transitions are evaluated for frame steps up to ``dt`` [s] and eigenvalues up to
    ``rho`` [1/s]: ``squarings`` of the frame transition; sub-steps of a state step of up to
    one frame (``n_short``) and up to two frames (``n_long``)."""

    dt: float
    rho: float
    squarings: int
    n_short: int
    n_long: int


def taylor_plan(theta_corners: np.ndarray, dt: float) -> TaylorPlan:
    """The plan for every ``theta`` (rows of ``theta_corners``, e.g. the corners of the
    parameters' bounds) and frame steps up to ``dt``: ``rho`` is the largest eigenvalue
    modulus of either mode. ``rho`` is rounded up to a power of 2^(1/4) so that nearby trials
    share a plan (and its compiled functions)."""
    from hasta_ctrl.model import affine_matrices

    A_f, _, A_s, _ = affine_matrices(np.atleast_2d(theta_corners))
    rho = float(max(np.abs(np.linalg.eigvals(A)).max() for A in (A_f, A_s)))
    rho = float(2.0 ** (math.ceil(4.0 * math.log2(rho)) / 4.0))
    s = max(0, math.ceil(math.log2(max(rho * dt / _MATRIX_RHO_H, 1e-300))))
    n_short = max(1, math.ceil(rho * dt / _VECTOR_RHO_H))
    n_long = max(1, math.ceil(2.0 * rho * dt / _VECTOR_RHO_H))
    return TaylorPlan(dt=float(dt), rho=rho, squarings=s, n_short=n_short, n_long=n_long)


def frame_transition(A, b, h, plan: TaylorPlan):
    """``(Phi, c)`` with ``z(t + h) = Phi z(t) + c`` for a step ``0 < h <= plan.dt``
    (``A``, ``b`` and ``h`` may be symbolic)."""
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


def state_step(A, b, z, h, n_sub: int):
    """``z(t + h)`` from ``z(t)`` in the affine mode ``(A, b)`` in ``n_sub`` Taylor sub-steps
    (``h`` may be symbolic and negative; see :class:`TaylorPlan` for ``n_sub``)."""
    h_sub = h / n_sub
    for _ in range(n_sub):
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


def check_transitions(theta: np.ndarray, plan: TaylorPlan) -> float:
    """Largest error of the Taylor transitions against ``scipy.linalg.expm`` at ``theta``
    (both modes; the frame transition at ``plan.dt``, state steps of ``dt`` and ``2 dt``),
    relative to the largest entry (at least 1)."""
    import scipy.linalg

    th = ca.DM(np.asarray(theta, float))
    modes = affine_sym(th)
    worst = 0.0
    z0 = np.array([0.1, 0.5, -0.01, -0.5])
    for mode in (FLIGHT, STANCE):
        A = np.array(modes[mode][0])
        b = np.array(modes[mode][1]).ravel()
        M = np.zeros((5, 5))
        M[:4, :4], M[:4, 4] = A, b
        Asx, bsx = ca.SX(A), ca.SX(b)
        ref = scipy.linalg.expm(M * plan.dt)
        Phi, c = frame_transition(Asx, bsx, plan.dt, plan)
        got = np.array(ca.evalf(ca.horzcat(Phi, c)))
        worst = max(worst, np.abs(got - ref[:4, :]).max() / max(np.abs(ref[:4, :]).max(), 1.0))
        for h, n_sub in (
            (plan.dt, plan.n_short),
            (2 * plan.dt, plan.n_long),
            (-plan.dt, plan.n_short),
        ):
            ref = scipy.linalg.expm(M * h)
            zz = np.array(ca.evalf(state_step(Asx, bsx, ca.SX(z0), h, n_sub))).ravel()
            want = ref[:4, :4] @ z0 + ref[:4, 4]
            worst = max(worst, np.abs(zz - want).max() / max(np.abs(want).max(), 1.0))
    return worst


def theta_index(name: str) -> int:
    """Position of a parameter in the model's ``theta``."""
    return PARAM_NAMES.index(name)
