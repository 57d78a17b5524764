"""Benchmark: the hopping controller's loop in real time on the simulated robot bus, with the
real physics (the exact plant) and the ground estimator and stiffness selector in the loop.

The headline arrangement is ``hasta run --backend sim --clock realtime --cpus 0 --plant inline
--robot-rt-priority 40``: the controller (1 kHz) and the selector (the robot physics' apex
table) in this process, the estimator in a process of its own (``ProcessEstimator``, nice 10),
the simulated robot (Pico at 1 kHz, Arduino 50 Hz, ESP32 100 Hz, the moteus emulation
answering every command, and its plant, the robot physics, in its bus thread) in its own
process (``python -m firmware_bridge.sim.serve``) on a ``hasta_ipc`` bus (a Unix socket); all
of it on one CPU (``--cpus``), the control loop under ``SCHED_FIFO`` 50 and the robot's bus
thread at 40 (it waits while the loop runs; its bus hub's relay at 41), where the system
permits it (``--rt-priority``; this machine runs as root). On this virtual machine the
hypervisor takes a fifth of the time once both CPUs are busy, little while one is
(docs/firmware-bridge.md, "Real time"). The baseline beside it is ``hasta run``'s default
arrangement: both CPUs, the plant in a process of its own (``ProcessPhysics``, at 49), the
robot's bus thread at the loop's 50. It prints, per arrangement:

- the control period's jitter ``|period - 1 ms|`` (p50, p99, max) and the wake-up lateness;
- the computation per period and the moteus round trip (wall clock; the motor is exchanged with
  when its command changes and every 4 ms otherwise);
- the frame rate on the bus (every frame the controller logged, per second);
- the CPU used by the controller's process and, beside it, by the robot's process (its bus
  thread: nodes, moteus emulation, hub; not its start-up) and by the estimator's process, in %
  of one core over the run;
- any safe-state trip (a late period or a late reply trips the 10 ms moteus reply timeout: the
  run then ends 0.5 s later, as ``hasta run`` does), and for a timing fault whether the whole
  machine was held or the robot fell behind (``firmware_bridge.trip_timing``);
- the simulated robot's ticks: how many reported an older state (a plant of its own process
  late) and how many began over 1 ms after they were due (the robot behind real time; it
  catches up, tick after tick), and the latest;
- the share of the CPUs' time the hypervisor took meanwhile (``steal`` in ``/proc/stat``: on a
  virtual machine no priority inside it helps against that).

Side by side, in this process one after the other: the timers alone (an empty 1 kHz loop: the
machine's scheduling noise floor, and the CPU the timer itself costs; the thread timer with
ordinary and ``SCHED_FIFO`` scheduling, the timerfd, which the controller uses on Linux, and
asyncio's); the controller alone against a robot that plays back a
recorded run (no estimator, a physics that costs nothing; both CPUs); the default arrangement
with ordinary scheduling (``--rt-priority 0``) and with ``SCHED_FIFO`` (the baselines); on one
CPU, the paper physics with a ground switch (the estimator fits every stance, the selector
changes the stiffness, the bellows move the plant's leg); and the headline. The last lines are
``period_jitter_p99_ms`` (target <= 1 ms), ``frame_rate_hz`` and ``cpu_percent`` (the
controller's process) of the headline.

    python benchmarks/can_loop.py [--seconds 10] [--rt-priority 50] [--cpus 0]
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

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def steal_s() -> float:
    """CPU seconds the hypervisor has taken from this machine's CPUs so far (``steal`` in
    ``/proc/stat``; NaN elsewhere): time no process here could run, whatever its priority."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def stats_ms(a) -> str:
    a = np.asarray(a, dtype=float) * 1e3
    a = a[np.isfinite(a)]
    if a.size == 0:
        return "no data"
    return f"p50 {np.quantile(a, 0.5):.3f}, p99 {np.quantile(a, 0.99):.3f}, max {a.max():.3f} ms"


def empty_loop(timer: str, seconds: float) -> tuple[np.ndarray, float]:
    """Periods of a 1 kHz loop that does nothing but sleep to its schedule, and the CPU it used
    (a fraction of one core)."""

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

    c0, w0 = cpu_seconds(), time.perf_counter()
    per = asyncio.run(run())
    return per, (cpu_seconds() - c0) / (time.perf_counter() - w0)


def controller_vs_robot_process(
    lut, timer: str, seconds: float, log_dir: Path, rt_priority: int
) -> dict:
    """The controller here, the playback robot in a child process on a ``hasta_ipc`` bus."""
    import subprocess
    import sys

    from firmware_bridge.backend import BusConfig, CanBackend
    from firmware_bridge.canlog import ProcessFrameLog
    from firmware_bridge.clock import realtime_scheduling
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
            "--physics",
            "playback",
            "--n-hops",
            str(int(seconds / 0.2) + 40),
            "--rt-priority",
            str(rt_priority),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        if child.stdout.readline().strip() != "READY":
            raise RuntimeError("the robot process did not start")
        clock = RealtimeClock(timer=timer)
        backend = CanBackend(BusConfig(interface="hasta_ipc", channel=sock), clock=clock).open()
        log = ProcessFrameLog(log_dir / f"ipc-{timer}.blf")  # as hasta run in real time
        ctl = HoppingController(backend, lut, ControllerConfig(E_in=0.97, k_l=4279.0), log=log)
        cpu0, wall0 = cpu_seconds(), time.perf_counter()
        try:
            with realtime_scheduling(rt_priority) as how:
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
    r = summarize(ctl, clock.timer + ", robot in its own process", wall, cpu)
    r["scheduling"] = how
    return r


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
    cpu = f"CPU {100 * r['cpu'] / r['wall']:.0f} % of one core (this process)"
    for key, who in (("robot_cpu", "robot's"), ("estimator_cpu", "estimator's")):
        if np.isfinite(r.get(key, np.nan)):
            cpu += f", {100 * r[key] / r['wall']:.0f} % ({who})"
    print(
        f"controller, timer={r['timer']}: {r['steps']} periods ({r['missed']} missed), "
        f"{r['hops']} hops, {r['frames'] / r['wall']:.0f} frames/s, {cpu}; scheduling "
        f"{r.get('scheduling', '?')}"
    )
    print(f"  period jitter {stats_ms(r['jitter'])}")
    print(f"  wake-up lateness {stats_ms(r['lateness'])}")
    print(f"  computation per period {stats_ms(r['compute'])}")
    print(f"  moteus round trip {stats_ms(r['rtt'])}")
    print(f"  safe-state trips: {trips or 'none'}")
    if r.get("trip_timing") is not None:
        print(f"  timing at the trip, {r['trip_timing'].sentence()}")
    if "backlog" in r:
        est, log = r["backlog"]
        print(
            f"  waited for the estimator's / the frame log's process at most: {est / 1e3:.0f} / "
            f"{log / 1e3:.0f} kB (sent later, without holding the loop)"
        )
    if np.isfinite(r.get("steal", np.nan)):
        share = 100 * r["steal"] / (r["span"] * os.cpu_count())
        print(f"  stolen by the hypervisor meanwhile: {share:.1f} % of the CPUs' time")


def plant_run(
    lut,
    table,
    seconds: float,
    log_dir: Path,
    *,
    physics: str,
    switch,
    rt,
    cpus=None,
    plant="process",
    robot_rt=None,
) -> dict:
    """``hasta run --backend sim --clock realtime`` for about ``seconds``: the robot and the
    estimator in processes of their own, the selector here; ``cpus``, ``plant`` and
    ``robot_rt`` as ``--cpus``, ``--plant`` and ``--robot-rt-priority``."""
    from firmware_bridge.session import RunSpec, run_session, session_trip_timing

    spec = RunSpec(
        backend="sim",
        clock="realtime",
        physics=physics,
        hops=max(2, int(seconds / 0.22)),
        k_l0=5341.0 if switch is not None else 4279.0,
        ground=(2401.7, 53.3) if switch is not None else (4420.0, 35.2),
        switch=switch,
        apex_grid=table.apex_m.shape[1],
        rt_priority=rt,
        robot_rt_priority=robot_rt,
        plant=plant,
        cpus=cpus,
    )
    s = run_session(
        spec, log_dir / f"plant-{physics}.blf", lut=lut, table=table, handle_signals=False
    )
    where = "in its own process" if plant == "process" else "in the robot's bus thread"
    label = (
        f"{s.controller.clock.timer}, robot in its own process (its {physics} physics plant "
        f"{where}), estimator + selector"
    )
    r = summarize(s.controller, label, s.wall_s, s.cpu_s)
    r["scheduling"] = (
        f"{s.scheduling}, the robot's {spec.robot_priority or 'ordinary'}; {s.placement}"
    )
    r["late"], r["max_late"] = s.robot_late_ticks, s.robot_max_tick_lateness_s
    r["trip_timing"] = session_trip_timing(s)
    # the robot's process over the run only (its start-up, ~0.5 s of imports, and its end are
    # not the cost of running the robot); the estimator's from its start to its end
    r["robot_cpu"] = s.robot_cpu_s
    r["estimator_cpu"] = s.estimator_cpu_s
    r["backlog"] = (s.estimator_backlog_peak_bytes, s.log_backlog_peak_bytes)
    r["changes"] = sum(e["kind"] == "stiffness" for e in s.controller.events)
    r["stances"] = len(s.controller.estimates)
    r["ticks"], r["stale"] = s.robot_ticks, s.robot_stale_ticks
    r["legs"], r["leg_hits"] = s.robot_leg_updates, s.robot_leg_forecast_hits
    # the estimates against the simulated ground (no switch: from the 6th stance on)
    if switch is None:
        ok = [e for e in s.controller.estimates[5:] if e["status"] == "ok"]
        if ok:
            r["k_g_err"] = float(np.median([e["k_g"] / spec.ground[0] - 1 for e in ok]))
            r["d_g_err"] = float(np.median([e["d_g"] / spec.ground[1] - 1 for e in ok]))
            r["nis"] = float(np.median([e["nis"] for e in s.controller.estimates[5:]]))
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run [s]")
    ap.add_argument(
        "--rt-priority", type=int, default=50, help="SCHED_FIFO priority of the loops (0: none)"
    )
    ap.add_argument(
        "--cpus", default="0", help="the one-CPU arrangement's CPU (as hasta run --cpus)"
    )
    args = ap.parse_args()
    from firmware_bridge.adapters import apex_table
    from firmware_bridge.clock import realtime_scheduling
    from firmware_bridge.sim.plant_physics import GroundSwitch

    lut = CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")
    import tempfile

    load = os.getloadavg()
    print(
        f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} (1 min) at the start; "
        "runs one after the other; after a safe-state trip a run ends 0.5 s later"
    )
    t0 = time.perf_counter()
    tables = {
        ph: apex_table((3351.0, 4279.0, 5341.0), physics=ph, d_l=35.0, E_in=0.97, n=25)
        for ph in ("robot", "paper")
    }
    print(f"apex tables (2 x 1875 runs) built in {time.perf_counter() - t0:.1f} s")
    # the timers side by side (RealtimeClock: "auto" is the timerfd where there is one)
    loops = [("thread", 0), ("thread", args.rt_priority), ("timerfd", args.rt_priority)]
    loops += [("asyncio", 0)]
    probe = RealtimeClock()
    have_timerfd = probe.timer == "timerfd"
    probe.close()
    for timer, rt in loops:
        if timer == "timerfd" and not have_timerfd:
            continue  # not on this system
        with realtime_scheduling(rt) as how:
            per, used = empty_loop(timer, min(2.0, args.seconds))
        print(
            f"empty 1 kHz loop, timer={timer}, {how}: period jitter "
            f"{stats_ms(np.abs(per - 0.001))}, CPU {100 * used:.0f} % of one core"
        )
    runs = []

    def measured(fn, *a, **kw) -> dict:
        s0, w0 = steal_s(), time.perf_counter()
        r = fn(*a, **kw)
        r["steal"], r["span"] = steal_s() - s0, time.perf_counter() - w0
        runs.append(r)
        return r

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = measured(
            controller_vs_robot_process, lut, "auto", args.seconds, tmp, args.rt_priority
        )
        base["timer"] = base["timer"].split(",")[0] + ", playback robot in its own process, "
        base["timer"] += "no estimator"
        plain = measured(
            plant_run, lut, tables["robot"], args.seconds, tmp, physics="robot", switch=None, rt=0
        )
        plain["timer"] += " (baseline: ordinary scheduling)"
        rt = args.rt_priority
        both = measured(
            plant_run, lut, tables["robot"], args.seconds, tmp, physics="robot", switch=None, rt=rt
        )
        both["timer"] += " (baseline: both CPUs, the robot at the loop's priority)"
        # the headline: everything on one CPU, the plant in the robot's bus thread, the robot
        # below the loop (hasta run --cpus 0 --plant inline --robot-rt-priority 40)
        one_cpu = {"cpus": args.cpus, "plant": "inline", "robot_rt": max(rt - 10, 1) if rt else 0}
        measured(
            plant_run,
            lut,
            tables["paper"],
            args.seconds,
            tmp,
            physics="paper",
            switch=GroundSwitch(3, 4420.0, 71.4),
            rt=rt,
            **one_cpu,
        )
        best = measured(
            plant_run,
            lut,
            tables["robot"],
            args.seconds,
            tmp,
            physics="robot",
            switch=None,
            rt=rt,
            **one_cpu,
        )
    for r in runs:
        report(r)
        if "stances" in r:
            print(f"  {r['stances']} stances estimated, {r['changes']} stiffness change(s)")
            if r.get("ticks"):
                print(
                    f"  the robot's ticks: {r['ticks']}, of which {r['stale']} "
                    f"({r['stale'] / r['ticks']:.0%}) reported an older state (its plant late), "
                    f"{r['late']} ({r['late'] / r['ticks']:.0%}) began over 1 ms late (the "
                    f"latest {1e3 * r['max_late']:.1f} ms late)"
                )
            if r.get("legs"):
                print(
                    f"  the stiffness changes to the robot's plant: {r['legs']}, of which "
                    f"{r['leg_hits']} prepared ahead in a batch (the robot's leg forecast)"
                )
            if "k_g_err" in r:
                print(
                    f"  estimates from the 6th stance, median error vs the simulated ground: k_g "
                    f"{r['k_g_err']:+.2%}, d_g {r['d_g_err']:+.2%}; NIS median {r['nis']:.1f}"
                )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    print(f"period_jitter_p99_ms: {np.quantile(best['jitter'], 0.99) * 1e3:.3f}")
    print(f"frame_rate_hz: {best['frames'] / best['wall']:.0f}")
    print(f"cpu_percent: {100 * best['cpu'] / best['wall']:.0f}")


if __name__ == "__main__":
    main()
