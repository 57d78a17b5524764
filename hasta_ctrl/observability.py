"""Which of ``k_g``, ``d_g`` the robot's sensors see (the result is in ``docs/estimator.md``).

Augmented state ``[x_b, v_b, x_t, v_t, log k_g, log d_g]`` with the ground constant, output the
leg compression ``c = l - (x_b - x_t)``.

* Frozen linearization (python-control ``obsv``): at a point of the stance,
  ``A_aug = [[A_s, df/dlog(k_g, d_g)], [0, 0]]`` with both Jacobians from the CasADi model.
  Rank 4 of 6. The two ground columns are ``-k_g x_t / m_t e_4`` and ``-d_g v_t / m_t e_4``:
  parallel, so only the ground *force* ``F_g = -k_g x_t - d_g v_t`` could show (one null
  direction: ``k_g x_t dlog k_g + d_g v_t dlog d_g = 0``); and a constant change of that force
  is balanced by a rigid shift of body and toe that leaves the leg compression unchanged (the
  second null direction: equal ``x_b`` and ``x_t`` parts). In flight the rank is 2 (the leg
  oscillator only: neither the centre of mass nor the ground).
* Along a stance (the linear time-varying system sampled at the sensor rate): the stacked
  sensitivities of all compression samples to the touchdown state and the ground have full
  rank 6. The touchdown fixes the toe's absolute position (``x_t = 0``), and ``x_t`` and
  ``v_t`` are not proportional over a stance (the toe sinks, stops and rises), which separates
  ``k_g`` from ``d_g``. The Fisher information with the sensor noise gives the Cramer-Rao bound
  of one stance's compression samples on ``k_g`` and ``d_g`` (the filter has more: the touch
  edges' timing and the flight after the lift-off, whose leg oscillation depends on the ground).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ObservabilityReport", "observability_report"]


@dataclass(frozen=True)
class ObservabilityReport:
    """Ranks (of 6), the frozen stance model's unobservable direction in
    ``(log k_g, log d_g)`` (with the state part), the time-varying singular values, and the
    one-stance Cramer-Rao bounds (relative standard deviations of ``k_g`` and ``d_g``) with the
    touchdown state unknown and known."""

    stance_rank: int
    flight_rank: int
    stance_null_vector: tuple
    stance_point: tuple
    ltv_rank: int
    ltv_singular_values: tuple
    stance_samples: int
    crb_k_rel: float
    crb_d_rel: float
    crb_k_rel_state_known: float
    crb_d_rel_state_known: float

    def lines(self) -> list:
        x_t, v_t = self.stance_point
        nv = self.stance_null_vector
        return [
            f"frozen stance point (x_t = {x_t * 1e3:.2f} mm, v_t = {v_t:+.3f} m/s): obsv rank "
            f"{self.stance_rank} of 6; unobservable direction (x_b, v_b, x_t, v_t, log k_g, log "
            f"d_g) = ({', '.join(f'{v:+.3g}' for v in nv)})",
            f"flight: obsv rank {self.flight_rank} of 6 (leg oscillator only)",
            f"along one stance ({self.stance_samples} samples): rank {self.ltv_rank} of 6, "
            f"singular values {', '.join(f'{s:.3g}' for s in self.ltv_singular_values)}",
            f"one-stance Cramer-Rao bound: k_g {100 * self.crb_k_rel:.3f} %, d_g "
            f"{100 * self.crb_d_rel:.3f} % (touchdown velocities and body height unknown); k_g "
            f"{100 * self.crb_k_rel_state_known:.3f} %, d_g {100 * self.crb_d_rel_state_known:.3f}"
            " % (state known)",
        ]


def observability_report(
    *,
    k_l: float = 4300.0,
    d_l: float = 35.0,
    E_in: float = 1.5,
    k_g: float = 4400.0,
    d_g: float = 35.0,
    robot_guards: bool = False,
    rate_hz: float = 1000.0,
    noise_m: float = 3e-4,
    hops: int = 12,
) -> ObservabilityReport:
    """The analysis at the stance of hop ``hops`` of a run released from rest (near steady)."""
    import casadi as ca
    import control

    from hasta_ctrl.estimator import EstimatorConfig
    from hasta_ctrl.model import hopper_model
    from hasta_ctrl.params import HopParams
    from hasta_ctrl.process_model import leg_models
    from hasta_ctrl.synthlog import PaperPhysics

    hp = HopParams.from_values(k_l=k_l, d_l=d_l, E_in=E_in, k_g=k_g, d_g=d_g)
    physics = PaperPhysics(robot_guards=robot_guards)
    run = physics.run(hp, physics.release_state(hp), 0.0, hops)
    if run.status != "ok":
        raise ValueError(f"the run does not hop ({run.status}); pick another leg or ground")
    stance = run.segments[-1]
    z_td = stance.phase.state(np.zeros(1))[0]
    T = stance.t1_s - stance.t0_s

    model = hopper_model()
    r = hp.robot
    theta = np.array([r.m_b, r.m_t, r.l, r.g, k_l, d_l, k_g, d_g, E_in])
    # d f_stance / d(k_g, d_g) from CasADi, times (k_g, d_g) for the log parameters
    jac_theta = ca.Function(
        "jt", [model.z, model.theta], [ca.jacobian(model.f_stance_expr, model.theta)]
    )
    A_s = np.asarray(model.jac_stance(z_td, theta))
    A_f = np.asarray(model.jac_flight(z_td, theta))
    C = np.array([[-1.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    # a mid-stance point (toe sunk and moving), where both ground terms are non-zero
    z_mid = stance.phase.state(np.array([0.2 * T]))[0]
    Jt = np.asarray(jac_theta(z_mid, theta))
    B = Jt[:, [6, 7]] * np.array([k_g, d_g])[None, :]
    A_aug = np.zeros((6, 6))
    A_aug[:4, :4], A_aug[:4, 4:] = A_s, B
    O = control.obsv(A_aug, C)
    stance_rank, null = _rank_and_null(O)
    F_aug = np.zeros((6, 6))
    F_aug[:4, :4] = A_f
    flight_rank, _ = _rank_and_null(control.obsv(F_aug, C))

    # along the stance: sensitivities of the samples to (z_td, log k_g, log d_g), central
    # differences of the exact closed form (the estimator's own stance solution)
    cfg = EstimatorConfig(k_l=k_l, d_l=d_l, E_in=E_in)
    m = leg_models(hp.robot, [cfg.leg], "paper")[0]
    s = np.arange(1, math.floor(T * rate_hz) + 1) / rate_hz
    s = s[s < T]
    w0 = np.concatenate([z_td, [math.log(k_g), math.log(d_g)]])
    steps = np.array([1e-6, 1e-5, 1e-6, 1e-5, 1e-5, 1e-5])
    W = np.vstack([w0 + np.diag(steps), w0 - np.diag(steps)])
    ph = m.stance(W[:, 4], W[:, 5], W[:, :4])
    c = ph.values(np.array([-1.0, 0.0, 1.0, 0.0]), r.l, np.broadcast_to(s, (12, len(s))))
    J = ((c[:6] - c[6:]) / (2 * steps[:, None])).T  # (samples, 6)
    sv = np.linalg.svd(J, compute_uv=False)
    ltv_rank = int(np.sum(sv > sv[0] * 1e-9))
    info = J.T @ J / noise_m**2
    # the touchdown is where x_t = 0: the unknowns are x_b, v_b, v_t and the ground
    free = [0, 1, 3, 4, 5]
    cov = np.linalg.inv(info[np.ix_(free, free)])[3:, 3:]
    cov_known = np.linalg.inv(info[4:, 4:])
    return ObservabilityReport(
        stance_rank=stance_rank,
        flight_rank=flight_rank,
        stance_null_vector=tuple(float(v) for v in null),
        stance_point=(float(z_mid[2]), float(z_mid[3])),
        ltv_rank=ltv_rank,
        ltv_singular_values=tuple(float(v) for v in sv),
        stance_samples=len(s),
        crb_k_rel=math.sqrt(cov[0, 0]),
        crb_d_rel=math.sqrt(cov[1, 1]),
        crb_k_rel_state_known=math.sqrt(cov_known[0, 0]),
        crb_d_rel_state_known=math.sqrt(cov_known[1, 1]),
    )


def _rank_and_null(O: np.ndarray):
    """Numerical rank of an observability matrix (rows and columns scaled to unit norm first:
    the rows ``C A^k`` grow like ``|lambda|^k``, and the rank does not depend on the scaling)
    and its null direction in the original coordinates."""
    rows = np.linalg.norm(O, axis=1)
    Or = O / np.where(rows > 0, rows, 1.0)[:, None]
    cols = np.linalg.norm(Or, axis=0)
    On = Or / np.where(cols > 0, cols, 1.0)[None, :]
    _, sv, Vt = np.linalg.svd(On)
    rank = int(np.sum(sv > sv[0] * 1e-8))
    null = Vt[-1] / np.where(cols > 0, cols, 1.0)
    return rank, null / np.abs(null).max()


if __name__ == "__main__":  # pragma: no cover - prints the numbers of docs/estimator.md
    for guards in (False, True):
        print("robot guards" if guards else "paper schedule")
        for line in observability_report(robot_guards=guards).lines():
            print("  " + line)
