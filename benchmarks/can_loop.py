"""Benchmark: the hopping controller's loop in real time on the simulated robot bus.

Runs the controller (1 kHz) against the simulated robot (its own thread: Pico at 1 kHz, Arduino
50 Hz, ESP32 100 Hz, the moteus emulation answering every command) on an in-process bus, in real
time, for ``--seconds``, and prints:

- the control period's jitter ``|period - 1 ms|`` (p50, p99, max) and the wake-up lateness;
- the computation per period and the moteus round trip (wall clock; the motor is exchanged with
  when its command changes and every 4 ms otherwise);
- the frame rate on the bus (every frame the controller logged, per second);
- the CPU used by the whole process (controller, robot thread, logging), in % of one core;
- any safe-state trip (on a loaded machine a late period can trip the 5 ms moteus timeout).

Side by side, in the same process: the same run with plain ``asyncio.sleep`` timing instead of
the clock's timer thread, and both timers alone (an empty 1 kHz loop: the machine's scheduling
noise floor). The last lines are ``period_jitter_p99_ms: <value>`` (the target is <= 1 ms),
``frame_rate_hz: <value>`` and ``cpu_percent: <value>`` for the controller with the default
timer.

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
    ctl = run.controller
    tf = ctl.timing_frame()
    # Every period after start-up (a safe state keeps the same loop: drain, log, stop, query).
    tf = tf[tf["phase"] != "startup"]
    per = tf["period_s"].to_numpy(dtype=float)
    per = per[np.isfinite(per)]
    return {
        "timer": timer,
        "wall": wall,
        "cpu": cpu,
        "frames": ctl.frames_seen,
        "steps": len(tf),
        "jitter": np.abs(per - 0.001),
        "lateness": tf["lateness_s"],
        "compute": tf["compute_s"],
        "rtt": tf["moteus_rtt_s"],
        "hops": int(sum(h.complete for h in ctl.hops)),
        "trips": [s for s in ctl.latch.history if s.reason.label != "shutdown"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each run [s]")
    args = ap.parse_args()
    lut = CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)
    import tempfile

    print(
        "machine note: the numbers depend on the load of this machine; "
        "all runs below are in one process, one after the other"
    )
    for timer in ("thread", "asyncio"):
        per = empty_loop(timer, min(2.0, args.seconds))
        print(f"empty 1 kHz loop, timer={timer}: period jitter {stats_ms(np.abs(per - 0.001))}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for timer in ("asyncio", "thread"):
            r = controller_run(hp, lut, timer, args.seconds, Path(tmp))
            results[timer] = r
            trips = (
                ", ".join(f"{s.reason.label} at {s.t:.3f} s ({s.detail})" for s in r["trips"])
                or "none"
            )
            print(
                f"controller, timer={timer}: {r['steps']} periods, {r['hops']} hops, "
                f"{r['frames'] / r['wall']:.0f} frames/s, CPU {100 * r['cpu'] / r['wall']:.0f} %"
                f" of one core"
            )
            print(f"  period jitter {stats_ms(r['jitter'])}")
            print(f"  wake-up lateness {stats_ms(r['lateness'])}")
            print(f"  computation per period {stats_ms(r['compute'])}")
            print(f"  moteus round trip {stats_ms(r['rtt'])}")
            print(f"  safe-state trips: {trips}")
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    best = results["thread"]
    print(f"period_jitter_p99_ms: {np.quantile(best['jitter'], 0.99) * 1e3:.3f}")
    print(f"frame_rate_hz: {best['frames'] / best['wall']:.0f}")
    print(f"cpu_percent: {100 * best['cpu'] / best['wall']:.0f}")


if __name__ == "__main__":
    main()
