"""The physics seam of the simulated robot, and a playback implementation of it.

The simulated robot (``firmware_bridge.sim.robot``) never integrates anything itself: it asks a
:class:`Physics` object for the robot's state at the times its nodes sample, and tells it when
the tendon is released or retracted and what the leg is. The exact single-run plant of the robot
physics (``hasta_ctrl/sim/plant.py``, the four-mode contact/actuation model) is meant to fill
this seam; until then :class:`TrajectoryPhysics` plays back a run of the project's exact
simulator (``hasta_ctrl.sim.trajectory``, paper physics) sampled at the robot's 1 kHz.

Timing contract (what the simulated robot relies on):

- ``advance_to(t_end)`` moves the physics from its current time to ``t_end`` (>= the current
  time) and returns the contact events in ``(t, t_end]`` with their times; afterwards
  :meth:`state` is the state at ``t_end``. The robot calls it once per tick (1 ms), so the
  physics is always at the time of the sample the Pico is about to send.
- ``release()``, ``retract()`` and ``set_leg(k_l=, E_in=)`` act at the current time (between
  ``advance_to`` calls): the robot calls them when its tendon motor acts on a command, at the
  simulated time the command was applied.
- ``prepare_legs(legs)`` (optional): a hint, the legs ``(k_l, E_in)`` that ``set_leg`` is about
  to bring (the bellows' next values), so that a physics can build their constants ahead as one
  batch; it changes nothing a later call does (``PlantPhysics.prepare_legs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Physics", "PhysicsEvent", "PhysicsState", "TrajectoryPhysics", "PhysicsError"]


class PhysicsError(ValueError):
    """A request the physics cannot serve (e.g. a time past the end of a recorded run)."""


@dataclass(frozen=True)
class PhysicsState:
    """The robot at time ``t`` [s]: body and toe heights ``x_b, x_t`` [m] and velocities
    ``v_b, v_t`` [m/s] (vertical, up; the ground surface at rest is at 0), the ground plate's
    position ``r`` [m], ``contact`` (the toe on the plate) and the leg's compression
    ``leg_compression_m = l - (x_b - x_t)``."""

    t: float
    x_b: float
    v_b: float
    x_t: float
    v_t: float
    r: float
    contact: bool
    leg_compression_m: float


@dataclass(frozen=True)
class PhysicsEvent:
    """A contact event: ``kind`` is ``"contact_start"`` or ``"contact_end"`` at time ``t``."""

    t: float
    kind: str


@runtime_checkable
class Physics(Protocol):
    """What the simulated robot needs from the robot's physics (see the module docstring)."""

    @property
    def t(self) -> float: ...

    def state(self) -> PhysicsState: ...

    def advance_to(self, t_end: float) -> list[PhysicsEvent]: ...

    def release(self) -> None: ...

    def retract(self) -> None: ...

    def set_leg(self, *, k_l: float, E_in: float | None = None) -> None: ...


@dataclass(frozen=True)
class PhysicsCommand:
    """A command the physics received: ``kind`` (``release``, ``retract``, ``set_leg``), the time
    ``t`` [s] it was given at and, for ``set_leg``, the values."""

    t: float
    kind: str
    k_l: float = math.nan
    E_in: float = math.nan


class TrajectoryPhysics:
    """Playback of a recorded run on a uniform grid (the robot's tick).

    The motion is the recording: :meth:`release`, :meth:`retract` and :meth:`set_leg` are kept
    in :attr:`commands` (with their times) but do not change it. Contact events are reported at
    the first grid time in the new mode (a table knows no finer time). ``advance_to`` only
    accepts grid times within the recording and raises :class:`PhysicsError` past its end.
    """

    def __init__(self, t, x_b, v_b, x_t, v_t, contact, *, l: float, r=None):  # noqa: E741
        t = np.asarray(t, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise PhysicsError("a recorded run needs at least two samples")
        dt = np.diff(t)
        if not np.all(dt > 0) or np.ptp(dt) > 1e-9 * max(1.0, t[-1]):
            raise PhysicsError("a recorded run must be sampled on a uniform time grid")
        self._t = t
        self._dt = float(np.mean(dt))
        self._cols = {
            "x_b": np.asarray(x_b, float),
            "v_b": np.asarray(v_b, float),
            "x_t": np.asarray(x_t, float),
            "v_t": np.asarray(v_t, float),
        }
        self._contact = np.asarray(contact, dtype=bool)
        self._r = np.where(self._contact, self._cols["x_t"], 0.0) if r is None else np.asarray(r)
        self.l = float(l)
        self._i = 0
        self.commands: list[PhysicsCommand] = []

    @classmethod
    def from_params(cls, params, *, n_hops: int = 10, rate_hz: float = 1000.0):
        """A run of :func:`hasta_ctrl.sim.trajectory.trajectory` (exact samples of the paper
        physics) for ``params`` (a ``HopParams``) at ``rate_hz``."""
        from hasta_ctrl.sim.trajectory import trajectory

        traj = trajectory(params, n_hops=n_hops, rate_hz=rate_hz)
        return cls(
            traj["t"],
            traj["x_b"],
            traj["v_b"],
            traj["x_t"],
            traj["v_t"],
            traj["mode"].to_numpy() == 1,
            l=params.robot.l,
        )

    @property
    def t(self) -> float:
        return float(self._t[self._i])

    @property
    def dt(self) -> float:
        return self._dt

    @property
    def t_end(self) -> float:
        return float(self._t[-1])

    def state(self) -> PhysicsState:
        i = self._i
        c = self._cols
        return PhysicsState(
            t=float(self._t[i]),
            x_b=float(c["x_b"][i]),
            v_b=float(c["v_b"][i]),
            x_t=float(c["x_t"][i]),
            v_t=float(c["v_t"][i]),
            r=float(self._r[i]),
            contact=bool(self._contact[i]),
            leg_compression_m=float(self.l - (c["x_b"][i] - c["x_t"][i])),
        )

    def advance_to(self, t_end: float) -> list[PhysicsEvent]:
        j = int(round((t_end - self._t[0]) / self._dt))
        if j < self._i:
            raise PhysicsError(f"cannot go back in time to t = {t_end:g} s")
        if j >= self._t.size:
            raise PhysicsError(
                f"t = {t_end:g} s is past the end of the recorded run ({self.t_end:g} s)"
            )
        if abs(self._t[j] - t_end) > 1e-6 * self._dt:
            raise PhysicsError(f"t = {t_end:g} s is not on the recording's grid")
        seg = self._contact[self._i : j + 1]
        events = [
            PhysicsEvent(
                float(self._t[self._i + k + 1]), "contact_start" if seg[k + 1] else "contact_end"
            )
            for k in np.flatnonzero(seg[1:] != seg[:-1])
        ]
        self._i = j
        return events

    def release(self) -> None:
        self.commands.append(PhysicsCommand(self.t, "release"))

    def retract(self) -> None:
        self.commands.append(PhysicsCommand(self.t, "retract"))

    def set_leg(self, *, k_l: float, E_in: float | None = None) -> None:
        e = math.nan if E_in is None else float(E_in)
        self.commands.append(PhysicsCommand(self.t, "set_leg", float(k_l), e))
