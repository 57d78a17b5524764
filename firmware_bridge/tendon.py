"""The tendon motor, through the moteus library: ``moteus.Controller`` on an explicit transport.

Every command is a position-mode command with a ``watchdog_timeout`` (the controller latches
its TIMEOUT mode if the next one does not come in time) and a query of mode, position,
velocity, torque, voltage, temperature and fault (the library's default query). Each exchange
is bounded by a reply timeout through the clock (``clock.transact``): a missing or late reply
raises :class:`MotorReplyTimeout` instead of blocking the control loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["MotorReplyError", "MotorReplyTimeout", "MotorState", "TendonMotor"]

# moteus.Mode values used here.
MODE_STOPPED, MODE_FAULT, MODE_POSITION, MODE_TIMEOUT = 0, 1, 10, 11
MODE_NAMES = {
    0: "stopped",
    1: "fault",
    2: "enabling",
    3: "calibrating",
    4: "calibration complete",
    5: "pwm",
    6: "voltage",
    7: "voltage foc",
    8: "voltage dq",
    9: "current",
    10: "position",
    11: "timeout",
    12: "zero velocity",
    13: "stay within",
    14: "measure inductance",
    15: "brake",
}


class MotorReplyTimeout(TimeoutError):
    """The moteus controller did not answer within the reply timeout."""


class MotorReplyError(ValueError):
    """A reply that lacks the queried registers."""


@dataclass(frozen=True)
class MotorState:
    """A moteus reply: ``mode`` (``moteus.Mode``), output ``position_rev`` [rev],
    ``velocity_rev_s`` [rev/s], ``torque_nm`` [N m], ``voltage_v`` [V], ``temperature_c`` [C],
    ``fault`` (the fault register: a fault code in FAULT mode, else 0 or a limit code)."""

    mode: int
    position_rev: float
    velocity_rev_s: float
    torque_nm: float
    voltage_v: float
    temperature_c: float
    fault: int

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, f"mode {self.mode}")

    @classmethod
    def from_result(cls, result) -> MotorState:
        from moteus import Register

        values = getattr(result, "values", None) or {}
        try:
            return cls(
                mode=int(values[Register.MODE]),
                position_rev=float(values[Register.POSITION]),
                velocity_rev_s=float(values[Register.VELOCITY]),
                torque_nm=float(values[Register.TORQUE]),
                voltage_v=float(values.get(Register.VOLTAGE, math.nan)),
                temperature_c=float(values.get(Register.TEMPERATURE, math.nan)),
                fault=int(values.get(Register.FAULT, 0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MotorReplyError(f"moteus reply without {exc} ({result!r})") from None


class TendonMotor:
    """The tendon's moteus controller ``moteus_id`` on ``transport`` (a ``moteus.PythonCan``
    or any moteus transport); ``clock`` bounds each exchange (:mod:`firmware_bridge.clock`).

    ``max_torque_nm`` caps every position command; ``watchdog_timeout_s`` is sent with every
    command; ``reply_timeout_s`` is how long an exchange may take.
    """

    def __init__(
        self,
        transport,
        clock,
        *,
        moteus_id: int = 1,
        source_can_id: int = 0,
        max_torque_nm: float = 2.0,
        watchdog_timeout_s: float = 0.05,
        reply_timeout_s: float = 0.005,
    ):
        import moteus

        for name, v in (
            ("max_torque_nm", max_torque_nm),
            ("watchdog_timeout_s", watchdog_timeout_s),
            ("reply_timeout_s", reply_timeout_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        self.controller = moteus.Controller(
            id=moteus_id, transport=transport, source_can_id=source_can_id
        )
        self.moteus_id = moteus_id
        self.clock = clock
        self.max_torque_nm = float(max_torque_nm)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self._last_key = None
        self._last_cmd = None
        self._stop_cmd = self.controller.make_stop(query=True)
        self._query_cmd = self.controller.make_query()

    async def _exchange(self, command) -> MotorState:
        try:
            result = await self.clock.transact(
                self.controller.execute(command), self.reply_timeout_s
            )
        except TimeoutError:
            raise MotorReplyTimeout(
                f"no reply from moteus {self.moteus_id} within {self.reply_timeout_s * 1e3:g} ms"
            ) from None
        if result is None:
            raise MotorReplyError(f"moteus {self.moteus_id} sent no reply frame")
        return MotorState.from_result(result)

    def position_command(
        self,
        position_rev: float,
        *,
        velocity_limit: float | None = None,
        accel_limit: float | None = None,
        kp_scale: float = 1.0,
        kd_scale: float = 1.0,
        max_torque_nm: float | None = None,
    ):
        """The moteus command (built by the library) to go to ``position_rev`` and hold it at
        zero velocity; with ``velocity_limit`` [rev/s] and/or ``accel_limit`` [rev/s^2] the
        controller's trajectory planner limits the move (None: as fast as the gains allow)."""
        if not math.isfinite(position_rev):
            raise ValueError(f"position must be finite, got {position_rev!r}")
        tmax = (
            self.max_torque_nm if max_torque_nm is None else min(max_torque_nm, self.max_torque_nm)
        )
        return self.controller.make_position(
            position=float(position_rev),
            velocity=0.0,
            kp_scale=kp_scale,
            kd_scale=kd_scale,
            maximum_torque=tmax,
            watchdog_timeout=self.watchdog_timeout_s,
            velocity_limit=velocity_limit,
            accel_limit=accel_limit,
            query=True,
        )

    async def hold(self, position_rev: float, **kwargs) -> MotorState:
        """Position mode at ``position_rev`` [rev], velocity 0, with the watchdog; the reply.
        The command the library builds is kept and sent again while the arguments stay."""
        key = (position_rev, tuple(sorted(kwargs.items())))
        if self._last_key != key:
            self._last_cmd = self.position_command(position_rev, **kwargs)
            self._last_key = key
        return await self._exchange(self._last_cmd)

    async def stop(self) -> MotorState:
        """Stop mode (driver off; also clears a fault or the timeout latch); the reply."""
        return await self._exchange(self._stop_cmd)

    async def query(self) -> MotorState:
        """Only the query (does not feed the watchdog)."""
        return await self._exchange(self._query_cmd)
