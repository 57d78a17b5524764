"""The simulated backend: the controller's side of a ``hasta_virtual`` bus shared with a
:class:`~firmware_bridge.sim.robot.SimRobot`.

The controller sees exactly what :class:`~firmware_bridge.backend.CanBackend` gives it on a real
bus (it *is* a ``CanBackend`` on the ``hasta_virtual`` interface); what this adds is the robot
and, in lockstep, the world the :class:`~firmware_bridge.clock.LockstepClock` drives:
``service`` and ``tick`` are the robot's, and ``before_tick`` stamps every frame still waiting
for the controller with the current simulated time (the time it was sent: the world has not
moved since), so a lockstep log carries simulated times, exactly.
"""

from __future__ import annotations

import itertools
import os

from firmware_bridge.backend import BusConfig, CanBackend
from firmware_bridge.clock import LockstepClock, RealtimeClock

__all__ = ["SimBackend", "unique_channel"]

_counter = itertools.count()


def unique_channel(prefix: str = "hasta-sim") -> str:
    """A channel name no other bus in this process uses."""
    return f"{prefix}-{os.getpid()}-{next(_counter)}"


class SimBackend(CanBackend):
    """The controller's bus with ``robot_factory(channel)`` on the other end.

    ``clock`` is a :class:`LockstepClock` (the robot runs when the controller waits) or a
    :class:`RealtimeClock` (the robot runs from its own thread on the wall clock).
    """

    def __init__(
        self, robot_factory, *, clock=None, channel: str | None = None, moteus_id: int = 1
    ):
        self.channel = channel or unique_channel()
        clock = clock or LockstepClock()
        super().__init__(
            BusConfig(interface="hasta_virtual", channel=self.channel, fd=True),
            clock=clock,
            moteus_id=moteus_id,
        )
        self._robot_factory = robot_factory
        self.robot = None
        self._pending: list = []

    def open(self) -> SimBackend:
        super().open()
        self.robot = self._robot_factory(self.channel)
        if isinstance(self.clock, LockstepClock):
            self.clock.attach(self)
        elif isinstance(self.clock, RealtimeClock):
            self.robot.start()
        return self

    # ------------------------------------------------------------- World (lockstep)
    def service(self) -> int:
        return self.robot.service()

    def before_tick(self) -> None:
        t = self.clock.now()
        for msg in super().drain():
            msg.timestamp = t
            self._pending.append(msg)

    def tick(self, t: float) -> None:
        self.robot.tick(t)

    # --------------------------------------------------------------------- bus
    def drain(self) -> list:
        if not self.clock.lockstep:
            if self.robot is not None and self.robot.error is not None:
                raise RuntimeError(f"the simulated robot stopped: {self.robot.error}")
            return super().drain()
        out, self._pending = self._pending, []
        t = self.clock.now()
        for msg in super().drain():
            msg.timestamp = t
            out.append(msg)
        return out

    def close(self) -> None:
        if self.robot is not None:
            self.robot.close()
        super().close()
