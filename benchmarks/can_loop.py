"""Benchmark: the hopping controller's loop in real time on the simulated robot bus.

Runs the controller (1 kHz) in real time for ``--seconds`` against the simulated robot (Pico at
1 kHz, Arduino 50 Hz, ESP32 100 Hz, the moteus emulation answering every command) running in its
own process (``python -m firmware_bridge.sim.serve``) on a ``hasta_ipc`` bus (a Unix socket), as
the real boards are not on the Pi; and prints:

- the control period's jitter ``|period - 1 ms|`` (p50, p99, max) and the wake-up lateness;
- the computation per period and the moteus round trip (wall clock; the motor is exchanged with
  when its command changes and every 4 ms otherwise);
- the frame rate on the bus (every frame the controller logged, per second);
- the CPU used by the whole process (controller, robot thread, logging), in % of one core;
- any safe-state trip (on a loaded machine a late period can trip the 5 ms moteus timeout).

Side by side: both timers alone (an empty 1 kHz loop: the machine's scheduling noise floor),
and the controller with the robot in its own process but plain ``asyncio.sleep`` timing instead
of the clock's timer thread, and with the robot as a thread of the controller's process (the
in-process ``hasta_virtual`` bus the tests use). The last lines are ``period_jitter_p99_ms:
<value>`` (the target is <= 1 ms), ``frame_rate_hz: <value>`` and ``cpu_percent: <value>`` (the
controller's process) for the robot in its own process and the default timer.

    python benchmarks/can_loop.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import time
from pathlib import Path

import numpy as np

from firmware_bridge.clock import RealtimeClock
from firmware_bridge.compression import CompressionMap
from firmware_bridge.controller import ControllerConfig
from firmware_bridge.sim.harness import run_controller
from firmware_bridge.sim.physics import TrajectoryPhysics
from hasta_ctrl.params import HopParams

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def stats_ms(a) -> str:
    a = np.asarray(a, dtype=float) * 1e3
    a = a[np.isfinite(a)]
    if a.size == 0:
        return "no data"
    return f"p50 {np.quantile(a, 0.5):.3f}, p99 {np.quantile(a, 0.99):.3f}, max {a.max():.3f} ms"


def empty_loop(timer: str, seconds: float) -> np.ndarray:
    """Periods of a 1 kHz loop that does nothing but sleep to its schedule."""

    async def run():
        clock = RealtimeClock(timer=timer)
        t0 = clock.now()
        wakes = []
        k = 0
        while clock.now() - t0 < seconds:
            await clock.sleep_until(t0 + k * 0.001)
            wakes.append(clock.now())
            k += 1
        clock.close()
        return np.diff(wakes)

    return asyncio.run(run())


def controller_run(physics_params, lut, timer: str, seconds: float, log_dir: Path) -> dict:
    phys = TrajectoryPhysics.from_params(physics_params, n_hops=int(seconds / 0.2) + 20)
    cpu0, wall0 = cpu_seconds(), time.perf_counter()
    run = run_controller(
        phys,
        lut,
        config=ControllerConfig(E_in=0.97, k_l=4279.0),
        clock="realtime",
        timer=timer,
        duration_s=seconds,
        log_path=log_dir / f"{timer}.blf",
    )
    wall = time.perf_counter() - wall0
    cpu = cpu_seconds() - cpu0
    return summarize(run.controller, timer + ", robot as a thread", wall, cpu)


def controller_vs_robot_process(lut, timer: str, seconds: float, log_dir: Path) -> dict:
    """The controller here, the robot in a child process on a ``hasta_ipc`` bus."""
    import subprocess
    import sys

    from firmware_bridge.backend import BusConfig, CanBackend
    from firmware_bridge.canlog import FrameLog
    from firmware_bridge.controller import HoppingController

    sock = str(log_dir / f"bus-{timer}.sock")
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "firmware_bridge.sim.serve",
            "--socket",
            sock,
            "--seconds",
            str(seconds + 30),
            "--n-hops",
            str(int(seconds / 0.2) + 40),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        if child.stdout.readline().strip() != "READY":
            raise RuntimeError("the robot process did not start")
        clock = RealtimeClock(timer=timer)
        backend = CanBackend(BusConfig(interface="hasta_ipc", channel=sock), clock=clock).open()
        log = FrameLog(log_dir / f"ipc-{timer}.blf")
        ctl = HoppingController(backend, lut, ControllerConfig(E_in=0.97, k_l=4279.0), log=log)
        cpu0, wall0 = cpu_seconds(), time.perf_counter()
        try:
            asyncio.run(ctl.run(duration_s=seconds))
        finally:
            wall = time.perf_counter() - wall0
            cpu = cpu_seconds() - cpu0
            log.close()
            backend.close()
            clock.close()
    finally:
        child.terminate()
        child.wait(10)
    return summarize(ctl, timer + ", robot in its own process", wall, cpu)


def summarize(ctl, label: str, wall: float, cpu: float) -> dict:
    tf = ctl.timing_frame()
    tf = tf[tf["phase"] != "startup"]
    per = tf["period_s"].to_numpy(dtype=float)
    per = per[np.isfinite(per)]
    return {
        "timer": label,
        "wall": wall,
        "cpu": cpu,
        "frames": ctl.frames_seen,
        "steps": len(tf),
        "jitter": np.abs(per - 0.001),
        "lateness": tf["lateness_s"],
        "compute": tf["compute_s"],
        "rtt": tf["moteus_rtt_s"],
        "hops": int(sum(h.complete for h in ctl.hops)),
        "missed": ctl.missed_periods,
        "trips": [s for s in ctl.latch.history if s.reason.label != "shutdown"],
    }


def report(r: dict) -> None:
    trips = ", ".join(f"{s.reason.label} at {s.t:.3f} s ({s.detail})" for s in r["trips"])
    print(
        f"controller, timer={r['timer']}: {r['steps']} periods ({r['missed']} missed), "
        f"{r['hops']} hops, {r['frames'] / r['wall']:.0f} frames/s, CPU "
        f"{100 * r['cpu'] / r['wall']:.0f} % of one core (this process)"
    )
    print(f"  period jitter {stats_ms(r['jitter'])}")
    print(f"  wake-up lateness {stats_ms(r['lateness'])}")
    print(f"  computation per period {stats_ms(r['compute'])}")
    print(f"  moteus round trip {stats_ms(r['rtt'])}")
    print(f"  safe-state trips: {trips or 'none'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each run [s]")
    args = ap.parse_args()
    lut = CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)
    import tempfile

    load = os.getloadavg()
    print(
        f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} (1 min) at the start; "
        "runs one after the other; a safe-state trip does not end a run (the loop keeps "
        "draining, logging, decoding and commanding the stop, nearly the same work)"
    )
    for timer in ("thread", "asyncio"):
        per = empty_loop(timer, min(2.0, args.seconds))
        print(f"empty 1 kHz loop, timer={timer}: period jitter {stats_ms(np.abs(per - 0.001))}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = [
            controller_vs_robot_process(lut, "asyncio", args.seconds, tmp),
            controller_run(hp, lut, "thread", args.seconds, tmp),
            controller_vs_robot_process(lut, "thread", args.seconds, tmp),
        ]
    for r in runs:
        report(r)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    best = runs[-1]
    print(f"period_jitter_p99_ms: {np.quantile(best['jitter'], 0.99) * 1e3:.3f}")
    print(f"frame_rate_hz: {best['frames'] / best['wall']:.0f}")
    print(f"cpu_percent: {100 * best['cpu'] / best['wall']:.0f}")


if __name__ == "__main__":
    main()
