"""What the timing says about a timing fault of a real-time run: was the control loop held
(by the kernel, or from outside), did the loop itself take too long, or did a node (the
simulated robot) fall behind?

A silence or lateness fault (``pico_silent``, ``pico_late``, ``arduino_silent``,
``esp32_silent``, ``moteus_no_reply``; ``firmware_bridge.safety``) of a real-time run has
these possible causes: the control loop's own work (a step that long); the loop held while it
wanted to run, either waiting on the CPU's run queue (the kernel ran something else first:
under ``SCHED_FIFO`` a real-time thread of the same or a higher priority, as ``SCHED_FIFO``
does not preempt its equal, or every real-time thread of the CPU held at once because
together they had filled it for most of a second: Linux's real-time throttling,
``kernel.sched_rt_runtime_us``, 950 ms of every 1 s by default, holds them up to 50 ms) or
neither running nor waiting to run (the machine held from outside: on a virtual machine, the
hypervisor; or a call in the loop that blocked); or, with the loop on time, the node (on the
simulated robot, which shares the machine with the controller: the robot behind real time).

:func:`trip_timing` takes, in the :data:`WINDOW_S` before the fault, the loop's longest
step ``busy`` (a period's computation in the loop thread's CPU time), its longest hold
``held`` (a wake-up's lateness, or a step's wall time beyond its CPU time: the loop wanted to
run and did not) and its longest wait on the run queue ``queued`` (the timing rows'
``queued_s``, :class:`~firmware_bridge.clock.RunQueueWait`; NaN where the system does not
tell), and names the cause, against half the fault's bound ``B`` (the safety limit or the
moteus reply timeout): ``"loop"`` when ``busy >= B / 2`` (the loop's own work; its next
wake-up is late for that reason too), else ``"kernel"`` when ``queued >= B / 2``, else
``"machine"`` when ``held >= B / 2``, else ``"node"``: the frames were late or missing with
the loop on time (on the simulated robot, which injects no faults in real time, the robot
behind real time; its worst lateness over the run beside it).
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
    """``reason`` (its label), its bound ``bound_s``, the control loop's longest hold
    ``loop_held_s``, longest step ``loop_busy_s`` (CPU time) and longest wait on the run queue
    ``loop_queued_s`` (NaN: not known) in the :data:`WINDOW_S` before it, the simulated robot's
    worst lateness over the run ``robot_behind_s`` (NaN: not known), ``cause`` (``"loop"``,
    ``"kernel"``, ``"machine"`` or ``"node"``: the module docstring) and whether the robot is
    ``simulated``."""

    reason: str
    bound_s: float
    loop_held_s: float
    loop_busy_s: float
    robot_behind_s: float
    cause: str
    simulated: bool
    loop_queued_s: float = math.nan

    def sentence(self) -> str:
        """One line for ``hasta run``'s report."""
        held = f"{self.loop_held_s * 1e3:.1f} ms"
        behind = (
            f"; the simulated robot was at worst {self.robot_behind_s * 1e3:.1f} ms behind real "
            "time over the run"
            if math.isfinite(self.robot_behind_s)
            else ""
        )
        if self.cause == "loop":
            return (
                f"{self.reason}: a step of the control loop itself took "
                f"{self.loop_busy_s * 1e3:.1f} ms of CPU just before it{behind}"
            )
        if self.cause == "kernel":
            return (
                f"{self.reason}: the control loop waited {self.loop_queued_s * 1e3:.1f} ms to run "
                "just before it, the kernel running something else first (every real-time "
                "thread of the CPU held once together they had filled it: "
                "kernel.sched_rt_runtime_us; or a real-time thread of the same or a higher "
                f"priority){behind}"
            )
        if self.cause == "machine":
            return (
                f"{self.reason}: the control loop itself was held {held} just before it, neither "
                "running nor waiting to run: the whole machine was held from outside (on a "
                f"virtual machine, the hypervisor) or a call in the loop blocked{behind}"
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
    ``timing`` rows, :data:`~firmware_bridge.controller.TIMING_COLUMNS`, and ``config``);
    ``simulated``: on the simulated robot."""
    from firmware_bridge.controller import TIMING_COLUMNS

    wake, late, wall, cpu, queue = (
        TIMING_COLUMNS.index(c)
        for c in ("t_wake_s", "lateness_s", "compute_s", "compute_cpu_s", "queued_s")
    )
    state = controller.latch.state
    if controller.clock.lockstep or state is None:
        return None
    bound = _bound_s(state.reason, controller.config)
    if bound is None:
        return None
    rows = [r for r in controller.timing if state.t - WINDOW_S <= r[wake] <= state.t]
    held = max(
        (max(r[late], r[wall] - r[cpu]) for r in rows if math.isfinite(r[late] + r[wall] + r[cpu])),
        default=0.0,
    )
    busy = max((r[cpu] for r in rows if math.isfinite(r[cpu])), default=0.0)
    waits = [r[queue] for r in rows if math.isfinite(r[queue])]
    queued = max(waits) if waits else math.nan
    if busy >= 0.5 * bound:
        cause = "loop"
    elif queued >= 0.5 * bound:
        cause = "kernel"
    elif held >= 0.5 * bound:
        cause = "machine"
    else:
        cause = "node"
    return TripTiming(
        reason=state.reason.label,
        bound_s=float(bound),
        loop_held_s=float(max(held, 0.0)),
        loop_busy_s=float(max(busy, 0.0)),
        robot_behind_s=float(robot_behind_s),
        cause=cause,
        simulated=bool(simulated),
        loop_queued_s=float(queued),
    )
