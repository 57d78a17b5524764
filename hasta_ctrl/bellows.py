"""The bellows that set the leg stiffness: a first-order lag towards the setpoint, advanced per
control tick (``docs/closed-loop.md``).

``k' = (k_set - k) / tau``, solved exactly over a tick of length ``dt``:
``k <- k + (k_set - k) (1 - exp(-dt / tau))``, applied only while the bellows are *moving*,
``|k_set - k| > moving_tolerance * k_set`` (inside that band they stop where they are). The
time constant :data:`BELLOWS_TAU_S` (1.5 s) and the band :data:`BELLOWS_MOVING_TOLERANCE`
(0.2 % of the setpoint) are the project's one source for these numbers: the simulated robot
(``hasta adapt``) and the CAN bridge's Arduino emulation use the same arithmetic.
"""

from __future__ import annotations

import math

from hasta_ctrl.params import require_number

__all__ = ["BELLOWS_TAU_S", "BELLOWS_MOVING_TOLERANCE", "Bellows"]

#: Time constant of the bellows' first-order lag [s] (seconds, not milliseconds: the paper's
#: pneumatic bellows).
BELLOWS_TAU_S = 1.5
#: The bellows stop moving within this fraction of the setpoint.
BELLOWS_MOVING_TOLERANCE = 0.002


class Bellows:
    """The leg stiffness ``k_l`` [N/m] following its setpoint ``target`` with the lag above."""

    def __init__(
        self,
        k_l0: float,
        *,
        tau_s: float = BELLOWS_TAU_S,
        moving_tolerance: float = BELLOWS_MOVING_TOLERANCE,
    ):
        for name, v in (("k_l0", k_l0), ("tau_s", tau_s)):
            require_number("Bellows", name, v)
        if not (isinstance(moving_tolerance, int | float) and 0 <= moving_tolerance < 1):
            raise ValueError(
                f"Bellows moving_tolerance must be in [0, 1), got {moving_tolerance!r}"
            )
        self.k_l = float(k_l0)
        self.target = float(k_l0)
        self.tau_s = float(tau_s)
        self.moving_tolerance = float(moving_tolerance)

    @property
    def moving(self) -> bool:
        return abs(self.target - self.k_l) > self.moving_tolerance * self.target

    def set_target(self, k_l: float) -> None:
        """A new setpoint [N/m]; the bellows start moving at the next :meth:`step`."""
        if isinstance(k_l, bool) or not isinstance(k_l, int | float) or not math.isfinite(k_l):
            raise ValueError(f"a bellows setpoint must be a finite number, got {k_l!r}")
        if k_l <= 0:
            raise ValueError(f"a bellows setpoint must be positive, got {k_l!r}")
        self.target = float(k_l)

    def step(self, dt_s: float) -> bool:
        """Advance one tick of ``dt_s`` [s]; True when the stiffness changed."""
        if dt_s > 0 and self.moving:
            self.k_l += (self.target - self.k_l) * (1.0 - math.exp(-dt_s / self.tau_s))
            return True
        return False
