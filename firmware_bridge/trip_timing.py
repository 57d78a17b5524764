"""What the timing says about a timing fault of a real-time run: was the machine held, or did
the simulated robot fall behind?

A silence or lateness fault (``pico_silent``, ``pico_late``, ``arduino_silent``,
``esp32_silent``, ``moteus_no_reply``; ``firmware_bridge.safety``) of a real-time run has two
possible causes on the simulated robot, which shares the machine with the controller: the
whole machine held (every process stopped: on a virtual machine, the hypervisor; the frames
are late because nothing ran), or the robot alone behind real time (its ticks began late: the
controller, or what else runs, had its CPU). The control loop's own wake-ups tell them apart:
under ``SCHED_FIFO`` the loop runs ahead of everything else here, so it is late only when the
machine is held (under ordinary scheduling, also when other processes have the CPU).

:func:`trip_timing` takes the loop's longest wake-up lateness ``held`` in the
:data:`WINDOW_S` before the fault and calls the cause ``"machine"`` when ``held`` is at least
half the fault's bound ``B`` (the safety limit or the moteus reply timeout), else
``"node"``: the frames were late or missing with the loop on time (on the simulated robot,
which injects no faults in real time, the robot behind real time; its worst lateness over the
run beside it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from firmware_bridge.safety import SafeReason

__all__ = ["TripTiming", "WINDOW_S", "trip_timing"]

#: How far before the fault the loop's wake-ups are looked at [s] (the longest bound, 60 ms,
#: and some).
WINDOW_S = 0.100


@dataclass(frozen=True)
class TripTiming:
    """``reason`` (its label), its bound ``bound_s``, the control loop's longest wake-up
    lateness ``loop_held_s`` in the :data:`WINDOW_S` before it, the simulated robot's worst
    lateness over the run ``robot_behind_s`` (NaN: not known), ``cause``: ``"machine"``
    (``loop_held_s >= bound_s / 2``) or ``"node"``, and whether the robot is ``simulated``."""

    reason: str
    bound_s: float
    loop_held_s: float
    robot_behind_s: float
    cause: str
    simulated: bool

    def sentence(self) -> str:
        """One line for ``hasta run``'s report."""
        held = f"{self.loop_held_s * 1e3:.1f} ms"
        behind = (
            f"; the simulated robot was at worst {self.robot_behind_s * 1e3:.1f} ms behind real "
            "time over the run"
            if math.isfinite(self.robot_behind_s)
            else ""
        )
        if self.cause == "machine":
            return (
                f"{self.reason}: the control loop itself woke {held} late just before it: the "
                f"whole machine was held (on a virtual machine, most likely the hypervisor){behind}"
            )
        on_time = (
            f"{self.reason}: the control loop was on time (at most {held} late just before it)"
        )
        if not self.simulated:
            return f"{on_time}: the node's frames were late or missing (the node, or the bus)"
        return (
            f"{on_time}{behind}: the simulated robot fell behind real time, sharing the "
            "machine with the controller (docs/firmware-bridge.md, 'Real time')"
        )

    def to_json(self) -> dict:
        return asdict(self)


def _bound_s(reason: SafeReason, config) -> float | None:
    lim = config.safety
    return {
        SafeReason.PICO_SILENT: lim.pico_timeout_s,
        SafeReason.PICO_LATE: lim.pico_max_age_s,
        SafeReason.ARDUINO_SILENT: lim.arduino_timeout_s,
        SafeReason.ESP32_SILENT: lim.esp32_timeout_s,
        SafeReason.MOTEUS_NO_REPLY: config.reply_timeout_s,
    }.get(reason)


def trip_timing(
    controller, *, simulated: bool, robot_behind_s: float = math.nan
) -> TripTiming | None:
    """The :class:`TripTiming` of a real-time run's latched timing fault; None when the run is
    in lockstep, did not trip, or tripped for another reason. ``controller``: a
    :class:`~firmware_bridge.controller.HoppingController` after its run (its ``latch``,
    ``timing`` rows ``(t_sched, now, lateness, ...)`` and ``config``); ``simulated``: on the
    simulated robot."""
    state = controller.latch.state
    if controller.clock.lockstep or state is None:
        return None
    bound = _bound_s(state.reason, controller.config)
    if bound is None:
        return None
    held = [
        row[2]
        for row in controller.timing
        if state.t - WINDOW_S <= row[1] <= state.t and math.isfinite(row[2])
    ]
    loop_held = max(held, default=0.0)
    return TripTiming(
        reason=state.reason.label,
        bound_s=float(bound),
        loop_held_s=float(max(loop_held, 0.0)),
        robot_behind_s=float(robot_behind_s),
        cause="machine" if loop_held >= 0.5 * bound else "node",
        simulated=bool(simulated),
    )
