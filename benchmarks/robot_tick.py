"""Benchmark: the simulated robot's own work per simulated second (``SimRobot.tick`` plus
``service``), the reference code path and the current one side by side in one process.

A lockstep closed loop (``hasta run --backend sim --clock lockstep``: the default robot of
``python -m firmware_bridge.sim.serve``, the robot physics) runs ``--repeats`` times with each
path, interleaved. Timed: the calls of ``SimRobot.tick`` and ``SimRobot.service``, minus the
time spent in the physics' own calls within them (``advance_to``, ``state``, ``release``,
``retract``, ``set_leg``: in real time the plant runs in a process of its own), as CPU time of
the thread (``time.thread_time``) and wall time. The reference path is the moteus emulation's
per-substep ``_step`` (``MoteusEmulator._fast = False``); the current path its position-mode
loop. Both runs must give the same hops (checked, printed). Prints per path the best of the
repeats in microseconds per tick and milliseconds per simulated second, and the ratio.

    python benchmarks/robot_tick.py [--hops 6] [--repeats 3]

``--path current`` times the current path alone (for a before/after across commits, where
the reference switch does not exist).
"""

from __future__ import annotations

import argparse
import time


class _Timer:
    """Thread-CPU and wall time inside the robot's calls, less the physics' calls in them."""

    def __init__(self):
        self.cpu = self.wall = 0.0
        self.ticks = 0
        self.depth = 0

    def wrap(self, fn, *, robot: bool, count: bool = False):
        timer = self

        def timed(*a, **kw):
            if not robot and timer.depth == 0:
                return fn(*a, **kw)  # a physics call outside the robot's calls
            c0, w0 = time.thread_time(), time.perf_counter()
            timer.depth += 1
            try:
                return fn(*a, **kw)
            finally:
                timer.depth -= 1
                dc, dw = time.thread_time() - c0, time.perf_counter() - w0
                sign = 1.0 if robot else -1.0
                if robot and timer.depth > 0:
                    sign = 0.0  # nested (service inside tick): counted by the outer call
                timer.cpu += sign * dc
                timer.wall += sign * dw
                if count:
                    timer.ticks += 1

        return timed


def run_once(hops: int, fast: bool | None, seed: int):
    """One lockstep run; ``(cpu_s, wall_s, ticks, hop_table)``. ``fast``: the moteus
    emulation's switch (None: leave it, for code without it)."""
    from firmware_bridge.session import RunSpec, hop_table, run_session
    from firmware_bridge.sim import moteus_emu, plant_physics, robot

    timer = _Timer()
    saved = []

    def patch(cls, name, **kw):
        orig = getattr(cls, name)
        saved.append((cls, name, orig))
        setattr(cls, name, timer.wrap(orig, **kw))

    patch(robot.SimRobot, "tick", robot=True, count=True)
    patch(robot.SimRobot, "service", robot=True)
    for name in ("advance_to", "state", "release", "retract", "set_leg"):
        patch(plant_physics.PlantPhysics, name, robot=False)
    old_fast = getattr(moteus_emu.MoteusEmulator, "_fast", None)
    if fast is not None:
        moteus_emu.MoteusEmulator._fast = fast
    try:
        spec = RunSpec(backend="sim", clock="lockstep", hops=hops, seed=seed)
        session = run_session(spec, None, handle_signals=False)
    finally:
        for cls, name, orig in saved:
            setattr(cls, name, orig)
        if old_fast is not None:
            moteus_emu.MoteusEmulator._fast = old_fast
    return timer.cpu, timer.wall, timer.ticks, hop_table(session)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hops", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--path", choices=("both", "current"), default="both")
    args = ap.parse_args()

    paths = {"reference": False, "current": True} if args.path == "both" else {"current": None}
    run_once(2, None, args.seed)  # warm-up: imports, the DBC, the apex table
    best = {p: (float("inf"), float("inf"), 0) for p in paths}
    tables = {}
    for _ in range(args.repeats):
        for name, fast in paths.items():
            cpu, wall, ticks, table = run_once(args.hops, fast, args.seed)
            tables[name] = table
            if cpu < best[name][0]:
                best[name] = (cpu, min(wall, best[name][1]), ticks)
            else:
                best[name] = (best[name][0], min(wall, best[name][1]), best[name][2])
    print(f"lockstep closed loop, {args.hops} hops, seed {args.seed}, best of {args.repeats}")
    for name, (cpu, wall, ticks) in best.items():
        print(
            f"{name:>9}: {ticks} ticks, CPU {cpu / ticks * 1e6:7.1f} us/tick "
            f"({cpu / ticks * 1e6:.0f} ms per simulated s), wall {wall / ticks * 1e6:7.1f} us/tick"
        )
    if len(paths) == 2:
        import pandas as pd

        same = tables["reference"].equals(tables["current"])
        try:
            pd.testing.assert_frame_equal(tables["reference"], tables["current"], check_exact=True)
        except AssertionError:
            same = False
        print(f"same hops: {same}")
        ratio = best["current"][0] / best["reference"][0]
        print(f"current_over_reference_cpu: {ratio:.3f}")


if __name__ == "__main__":
    main()
