"""Run the controller against the simulated robot: the wiring, in one place.

:func:`run_controller` builds a :class:`~firmware_bridge.sim.backend.SimBackend` around a
:class:`~firmware_bridge.sim.robot.SimRobot` with the given physics and faults, runs a
:class:`~firmware_bridge.controller.HoppingController` on it (lockstep or real time), logs every
frame, and returns everything for inspection. With
:class:`~firmware_bridge.sim.physics.TrajectoryPhysics` the robot plays back a recorded run: the
nodes, the protocol, the timing and the safety are real, the motion does not answer the tendon
(that needs the robot plant; see ``docs/firmware-bridge.md``).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from pathlib import Path

from firmware_bridge.canlog import FrameLog
from firmware_bridge.clock import LockstepClock, RealtimeClock
from firmware_bridge.controller import ControllerConfig, HoppingController
from firmware_bridge.sim.backend import SimBackend
from firmware_bridge.sim.faults import FaultInjector
from firmware_bridge.sim.robot import RobotConfig, SimRobot

__all__ = ["SimRun", "run_controller"]


@dataclass
class SimRun:
    controller: HoppingController
    backend: SimBackend
    robot: SimRobot
    faults: FaultInjector
    log_path: Path | None


def run_controller(
    physics,
    lut,
    *,
    config: ControllerConfig | None = None,
    robot_config: RobotConfig | None = None,
    faults=(),
    seed: int = 0,
    clock: str = "lockstep",
    hops: int | None = None,
    duration_s: float | None = None,
    log_path: str | Path | None = None,
    channel: str | None = None,
    before=None,
    timer: str = "thread",
    **controller_kwargs,
) -> SimRun:
    """Run the controller on the simulated robot (see the module docstring).

    ``faults`` are :class:`~firmware_bridge.sim.faults.FaultSpec`; ``seed`` seeds the faults;
    ``before(backend)`` (optional) runs once the bus is open, before the controller starts.
    """
    injector = FaultInjector(tuple(faults), seed=seed)
    rcfg = robot_config or RobotConfig()
    clk = LockstepClock(rcfg.tick_s) if clock == "lockstep" else RealtimeClock(timer=timer)
    if clock not in ("lockstep", "realtime"):
        raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
    holder = {}

    def factory(ch):
        holder["robot"] = SimRobot(physics, ch, config=rcfg, faults=injector)
        return holder["robot"]

    backend = SimBackend(factory, clock=clk, channel=channel).open()
    log = FrameLog(log_path) if log_path is not None else None
    try:
        if before is not None:
            before(backend)
        ctl = HoppingController(backend, lut, config, log=log, **controller_kwargs)
        asyncio.run(ctl.run(hops=hops, duration_s=duration_s))
    finally:
        if log is not None:
            log.close()
        backend.close()
        if isinstance(clk, RealtimeClock):
            clk.close()
    return SimRun(
        ctl, backend, holder["robot"], injector, Path(log_path) if log_path is not None else None
    )
