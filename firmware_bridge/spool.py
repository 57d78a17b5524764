"""A tendon spool with a growing radius in series with the leg: the physics behind the
leg-compression table ``p = f_p(theta_m, k_l)``.

The tendon winds onto the motor's spool from the angle ``theta_0`` where it becomes taut. Each
turn lays the tendon over the previous one, so the radius grows with the wound angle
``u = theta_m - theta_0`` [rev]::

    r(u) = r_0 + h u                      (h: radius growth per turn)
    s(u) = 2 pi (r_0 u + h u^2 / 2)       (tendon wound in, the integral of 2 pi r du)

The tendon and the frame that carries it stretch (stiffness ``k_t``) in series with the leg
spring ``k_l``. With the leg free (in flight, tendon taut) the tension is the same in both,
``k_l c = k_t (s - c)``, so the leg is compressed by::

    c(theta_m, k_l) = s(u) k_t / (k_t + k_l)        (u > 0; 0 while the tendon is slack)

which is why the pre-compression depends on both the motor angle and the leg stiffness. When the
leg's compression ``c_leg`` is set by something else (the ground in stance), the tendon carries
``T = k_t max(0, s(u) - c_leg)`` and the motor sees the load torque ``r(u) T``.

The defaults are plausible for HASTA, not measured: the paper's 7.5 mm pulley, a 0.5 mm thick
tendon (one layer per turn) and ``k_t = 60 kN/m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SpoolModel"]


@dataclass(frozen=True)
class SpoolModel:
    """Spool radius ``r0_m`` at the taut angle ``theta_taut_rev``, radius growth
    ``growth_m_per_rev`` per turn, tendon/frame stiffness ``k_t_n_per_m``."""

    r0_m: float = 0.0075
    growth_m_per_rev: float = 0.0005
    k_t_n_per_m: float = 60000.0
    theta_taut_rev: float = 0.0

    def __post_init__(self):
        for name in ("r0_m", "k_t_n_per_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.growth_m_per_rev) and self.growth_m_per_rev >= 0):
            raise ValueError(f"growth_m_per_rev must be >= 0, got {self.growth_m_per_rev!r}")
        if not math.isfinite(self.theta_taut_rev):
            raise ValueError(f"theta_taut_rev must be finite, got {self.theta_taut_rev!r}")

    def radius_m(self, theta_rev: float) -> float:
        """``r(u)`` [m]; ``r_0`` while the tendon is slack."""
        u = max(0.0, theta_rev - self.theta_taut_rev)
        return self.r0_m + self.growth_m_per_rev * u

    def wound_m(self, theta_rev: float) -> float:
        """Tendon wound in beyond the taut point, ``s(u)`` [m] (0 while slack)."""
        u = max(0.0, theta_rev - self.theta_taut_rev)
        return 2.0 * math.pi * (self.r0_m * u + 0.5 * self.growth_m_per_rev * u * u)

    def compression_m(self, theta_rev: float, k_l: float) -> float:
        """Leg compression of the free leg held by the tendon, ``c = s k_t / (k_t + k_l)``."""
        return self.wound_m(theta_rev) * self.k_t_n_per_m / (self.k_t_n_per_m + k_l)

    def tension_n(self, theta_rev: float, leg_compression_m: float) -> float:
        """Tendon tension when the leg is compressed by ``leg_compression_m`` [N]."""
        return self.k_t_n_per_m * max(0.0, self.wound_m(theta_rev) - leg_compression_m)

    def load_torque_nm(self, theta_rev: float, leg_compression_m: float) -> float:
        """Torque the tendon puts on the motor shaft, ``r(u) T`` [N m] (unwinding direction).

        :meth:`radius_m` times :meth:`tension_n`, written out in one call (the moteus
        emulation asks for it every 100 us substep): the same operations, the same numbers
        (``max(0.0, x)`` as ``x if x > 0.0 else 0.0``, what the builtin returns)."""
        u = theta_rev - self.theta_taut_rev
        if not u > 0.0:
            u = 0.0
        r0, growth = self.r0_m, self.growth_m_per_rev
        stretch = 2.0 * math.pi * (r0 * u + 0.5 * growth * u * u) - leg_compression_m
        if not stretch > 0.0:
            stretch = 0.0
        return (r0 + growth * u) * (self.k_t_n_per_m * stretch)
