"""Exact sensitivities of the steady apex to every parameter (implicit function theorem).

At a fixed point ``u* = P(u*; theta)`` of the lift-off return map (``u = (x_t, v_b, v_t)``,
``theta`` in :data:`hasta_ctrl.model.PARAM_NAMES` order) with no multiplier equal to 1::

    du*/dtheta = (I - dP/du)^-1 dP/dtheta
    d apex*/dtheta = d apex/du . du*/dtheta + d apex/dtheta

where ``dP/dtheta`` and ``d apex/dtheta`` are taken at fixed ``u`` (the section's own
``x_b = x_t + l`` included) from :class:`hasta_ctrl.sim.return_map.HopMap`. The release height
``h0`` does not enter (it only selects which orbit is reached).

:func:`percent_effects` turns them into ``theta_k / 100 . d apex*/d theta_k``, the apex change
[m] for a 1 % change of each parameter, which compares parameters of different units (and,
unlike the elasticities ``theta_k / apex* . d apex*/d theta_k`` of :func:`elasticities`, stays
meaningful where the apex is near 0: it is measured from the leg's rest length).
"""

from __future__ import annotations

import numpy as np

from hasta_ctrl.model import PARAM_NAMES
from hasta_ctrl.sim.return_map import HopMap

__all__ = [
    "apex_sensitivities",
    "elasticities",
    "percent_effects",
    "SENSITIVITY_COLUMNS",
    "sensitivity_column",
]


def sensitivity_column(name: str) -> str:
    """Table column of ``d apex / d name`` (units: m per the parameter's SI unit)."""
    return f"dapex_d{name}"


#: Sweep-table columns of the sensitivities, in :data:`PARAM_NAMES` order.
SENSITIVITY_COLUMNS = tuple(sensitivity_column(k) for k in PARAM_NAMES)


def apex_sensitivities(m: HopMap, idx: np.ndarray, u_star: np.ndarray) -> np.ndarray:
    """``d apex*/d theta`` ``(n, 9)`` at the fixed points ``u_star`` ``(n, 3)`` of runs ``idx``.

    Rows whose hop fails at ``u_star`` or whose ``I - dP/du`` is singular are NaN.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        idx = np.asarray(idx)
        h = m.hop(idx, m.embed(idx, u_star), jacobian=True)
        ap = m.apex(h, theta=True)
        d_embed = m.embed_theta(idx)  # dz0/dtheta at fixed u
        p_theta = m.param_jacobian(h) + h.jac @ d_embed  # (n, 4, 9)
        rows = [2, 1, 3]
        J_u = m.reduce_jacobian(h.jac)
        out = np.full((idx.size, len(PARAM_NAMES)), np.nan)
        good = h.ok & ~ap.stuck & np.isfinite(p_theta).all(axis=(1, 2))
        good &= np.isfinite(J_u).all(axis=(1, 2))
        if not good.any():
            return out
        g = np.flatnonzero(good)
        A = np.eye(3) - J_u[g]
        try:
            du = np.linalg.solve(A, p_theta[g][:, rows, :])
        except np.linalg.LinAlgError:
            du = np.full((g.size, 3, len(PARAM_NAMES)), np.nan)
            for j, i in enumerate(g):
                try:
                    du[j] = np.linalg.solve(A[j], p_theta[i][rows, :])
                except np.linalg.LinAlgError:
                    pass
        dz = ap.d_z0[g]
        grad_u = np.column_stack([dz[:, 0] + dz[:, 2], dz[:, 1], dz[:, 3]])
        direct = ap.d_theta[g] + np.einsum("ni,nip->np", ap.d_z0[g], d_embed[g])
        out[g] = direct + np.einsum("ni,nip->np", grad_u, du)
        return out


def percent_effects(frame, names=None):
    """``theta_k / 100 . d apex / d theta_k``: the apex change [m] for a 1 % change of each
    parameter in ``names`` (default all nine), from a sweep table with sensitivity columns; a
    DataFrame with one column per name."""
    import pandas as pd

    names = list(PARAM_NAMES if names is None else names)
    return pd.DataFrame(
        {k: frame[k] * frame[sensitivity_column(k)] / 100.0 for k in names}, index=frame.index
    )


def elasticities(frame, names=None):
    """``theta_k / apex . d apex / d theta_k`` for the parameters ``names`` (default all nine) of a
    sweep table with sensitivity columns; a DataFrame with one column per name."""
    import pandas as pd

    names = list(PARAM_NAMES if names is None else names)
    apex = frame["fixed_point_apex_m"] if "fixed_point_apex_m" in frame else frame["apex_m"]
    return pd.DataFrame(
        {k: frame[k] * frame[sensitivity_column(k)] / apex for k in names}, index=frame.index
    )
