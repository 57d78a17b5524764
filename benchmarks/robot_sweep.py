"""Benchmark: ``hasta sweep --physics robot`` on the paper's 5616-run grid against the paper
physics, side by side in one process (the target: the robot physics within 2x).

Prints, for each physics, the best of ``--repeats`` timings of the exact simulator on the full
grid with the options of ``hasta sweep`` (wall and CPU time, the two interleaved so that a busy
machine affects both alike), the statuses, and the wall time of the whole command
``hasta sweep [--physics robot] --out sweep.csv`` (start-up included). The last lines are
``robot_over_paper_wall: <ratio>``, ``robot_over_paper_cpu: <ratio>`` and
``robot_over_paper_command: <ratio>``.

    python benchmarks/robot_sweep.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hasta_ctrl.sim.events import compiled_available
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study.sweep import default_grid, grid_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per physics")
    args = ap.parse_args()

    batch = grid_batch(default_grid())
    options = {p: SimOptions(physics=p, toe_clearance=False) for p in ("paper", "robot")}
    for o in options.values():  # warm-up: build the models, load the kernels
        simulate(batch.run(0), o)
    wall = {p: [] for p in options}
    cpu = {p: [] for p in options}
    statuses = {}
    for _ in range(args.repeats):
        for p, o in options.items():
            t0, c0 = time.perf_counter(), time.process_time()
            result = simulate(batch, o)
            wall[p].append(time.perf_counter() - t0)
            cpu[p].append(time.process_time() - c0)
            statuses[p] = {str(s): int((result.status == s).sum()) for s in set(result.status)}
    kernel = "compiled" if compiled_available() else "NumPy"
    for p in options:
        print(
            f"{p:5s} physics ({kernel} kernels, options of `hasta sweep`): {len(batch)} runs, "
            f"best of {args.repeats}: wall {min(wall[p]):.3f} s "
            f"({', '.join(f'{t:.3f}' for t in wall[p])}), CPU {min(cpu[p]):.3f} s; "
            f"statuses {statuses[p]}"
        )

    exe = shutil.which("hasta") or str(Path(sys.executable).with_name("hasta"))
    command = {}
    with tempfile.TemporaryDirectory() as tmp:
        for p in options:
            best = float("inf")
            for _ in range(args.repeats):
                out = Path(tmp) / f"{p}.csv"
                cmd = [exe, "sweep", "--physics", p, "--out", str(out), "--no-progress"]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, capture_output=True, text=True)
                best = min(best, time.perf_counter() - t0)
                if proc.returncode != 0:
                    print(f"`{' '.join(cmd[1:])}` failed: {proc.stderr.strip()}")
            command[p] = best
            print(f"`hasta sweep --physics {p} --out {p}.csv`: {best:.3f} s (start-up included)")

    print(f"robot_over_paper_wall: {min(wall['robot']) / min(wall['paper']):.2f}")
    print(f"robot_over_paper_cpu: {min(cpu['robot']) / min(cpu['paper']):.2f}")
    print(f"robot_over_paper_command: {command['robot'] / command['paper']:.2f}")


if __name__ == "__main__":
    main()
