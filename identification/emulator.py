"""Five-bar linkage of the ground emulator: plate height, its Jacobian and the motor torque.

The plate rides a vertical rail and is driven through a symmetric five-bar linkage with crank
length ``l1`` and coupler length ``l2`` (paper, Sec. III-B). With the motor angle ``theta``
[rad] the plate height [m] is

    r_g(theta) = -l1 cos(theta) + sqrt(-l1^2/2 + l2^2 + (l1^2/2) cos(2 theta))
               = -l1 cos(theta) + sqrt(l2^2 - l1^2 sin^2(theta)),

its Jacobian is

    dr_g/dtheta = l1 sin(theta) - l1^2 sin(theta) cos(theta) / sqrt(l2^2 - l1^2 sin^2(theta)),

and the PD controller's force ``F = K_p dr + K_d dr_dot`` becomes the motor torque
``tau_m = F dr_g/dtheta`` [N m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FiveBar"]


@dataclass(frozen=True)
class FiveBar:
    """The emulator's five-bar linkage with crank ``l1`` [m] and coupler ``l2`` [m].

    Angles where ``l2^2 - l1^2 sin^2(theta) <= 0`` (the coupler cannot reach the rail) are
    outside the linkage's workspace and raise :class:`ValueError`.
    """

    l1: float
    l2: float

    def __post_init__(self) -> None:
        for name in ("l1", "l2"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"FiveBar: link length {name} must be positive and finite, got {value!r}"
                )

    def _root(self, theta) -> np.ndarray:
        th = np.asarray(theta, dtype=float)
        arg = -(self.l1**2) / 2 + self.l2**2 + (self.l1**2 / 2) * np.cos(2 * th)
        bad = ~(arg > 0)
        if np.any(bad):
            first = float(np.ravel(th)[np.flatnonzero(np.ravel(bad))[0]])
            raise ValueError(
                f"FiveBar(l1={self.l1}, l2={self.l2}): angle {first!r} rad is outside the "
                "workspace (l2^2 - l1^2 sin^2(theta) must be positive)"
            )
        return np.sqrt(arg)

    def r_g(self, theta):
        """Plate height r_g [m] at motor angle ``theta`` [rad] (scalar or array)."""
        th = np.asarray(theta, dtype=float)
        out = -self.l1 * np.cos(th) + self._root(th)
        return float(out) if out.ndim == 0 else out

    def dr_dtheta(self, theta):
        """The Jacobian dr_g/dtheta [m/rad] at ``theta`` [rad] (analytic)."""
        th = np.asarray(theta, dtype=float)
        root = self._root(th)
        out = self.l1 * np.sin(th) - self.l1**2 * np.sin(th) * np.cos(th) / root
        return float(out) if out.ndim == 0 else out

    def motor_torque(self, theta, dr, dr_dot, K_p, K_d):
        """Motor torque tau_m = (K_p dr + K_d dr_dot) dr_g/dtheta [N m].

        ``dr`` is the plate's position error [m], ``dr_dot`` its velocity [m/s]; the gains are
        the PD controller's (N/m and N s/m when the force is in newtons).
        """
        force = np.asarray(K_p, float) * np.asarray(dr, float) + np.asarray(K_d, float) * (
            np.asarray(dr_dot, float)
        )
        out = force * np.asarray(self.dr_dtheta(theta))
        return float(out) if np.ndim(out) == 0 else out
