"""Benchmark: the paper's 5616-run sweep with the exact simulator vs scipy solve_ivp.

Prints, in one process: the exact simulator's time for the full grid (with the options of
``hasta sweep``: steady-state apex, no per-hop toe clearance); scipy ``solve_ivp`` (RK45, rtol
1e-6, atol 1e-9, touchdown/lift-off/apex events, the same steady-state rule) on a random sample
of the same runs; the wall time of the whole ``hasta sweep --out`` command (start-up included);
and the largest apex difference of the exact simulator against a tight-tolerance reference (DOP853,
rtol = atol = 1e-12, max_step 1 ms) on the sampled runs. The last two lines are
``speedup_vs_solve_ivp: <ratio of per-run throughput>`` and ``max_apex_diff_m: <value>``.

    python benchmarks/sweep.py [--sample 30] [--seed 0]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hasta_ctrl.sim.events import compiled_available
from hasta_ctrl.sim.reference import reference_run
from hasta_ctrl.sim.simulate import simulate
from hasta_ctrl.study.sweep import SWEEP_OPTIONS, default_grid, grid_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sample", type=int, default=30, help="runs for solve_ivp (>= 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats of the full grid")
    args = ap.parse_args()
    if args.sample < 30:
        ap.error("--sample must be at least 30")

    batch = grid_batch(default_grid())
    n = len(batch)
    simulate(grid_batch({k: v[:1] for k, v in default_grid().items()}))  # warm-up (model build)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        result = simulate(batch, SWEEP_OPTIONS)
        times.append(time.perf_counter() - t0)
    t_exact = min(times)
    kernel = "compiled" if compiled_available() else "NumPy"
    counts = {s: int((result.status == s).sum()) for s in sorted(set(result.status))}
    print(
        f"exact simulator ({kernel} event search, options of `hasta sweep`): {n} runs in "
        f"{t_exact:.3f} s (best of {args.repeats}: "
        f"{', '.join(f'{t:.3f}' for t in times)}) -> {n / t_exact:.0f} runs/s; statuses {counts}"
    )

    rng = np.random.default_rng(args.seed)
    sample = rng.choice(n, args.sample, replace=False)
    t0 = time.perf_counter()
    baseline = [
        reference_run(
            batch.run(int(i)),
            method="RK45",
            rtol=1e-6,
            atol=1e-9,
            max_step=np.inf,
            toe_clearance=False,
        )
        for i in sample
    ]
    t_base = time.perf_counter() - t0
    base_status = {s: sum(b.status == s for b in baseline) for s in {b.status for b in baseline}}
    print(
        f"solve_ivp RK45 (rtol 1e-6, atol 1e-9, events): {args.sample} runs in {t_base:.2f} s "
        f"-> {args.sample / t_base:.1f} runs/s; statuses {base_status}"
    )

    tight = [reference_run(batch.run(int(i))) for i in sample]
    diffs, base_diffs, mismatches = [], [], 0
    for i, ref, base in zip(sample, tight, baseline, strict=True):
        if ref.status != result.status[i]:
            mismatches += 1
        if ref.status == "ok" and result.status[i] == "ok":
            diffs.append(abs(result.apex_m[i] - ref.apex_m))
        if ref.status == "ok" and base.status == "ok":
            base_diffs.append(abs(base.apex_m - ref.apex_m))
    print(
        f"tight reference (DOP853, rtol=atol=1e-12): {len(diffs)} of {args.sample} sampled runs "
        f"ok in both; status mismatches: {mismatches}"
    )
    if base_diffs:
        print(f"solve_ivp RK45 baseline's own max apex error: {max(base_diffs):.3e} m")

    exe = shutil.which("hasta") or str(Path(sys.executable).with_name("hasta"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep.csv"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [exe, "sweep", "--out", str(out), "--no-progress"], capture_output=True, text=True
        )
        t_cmd = time.perf_counter() - t0
    if proc.returncode != 0:
        print(f"hasta sweep failed: {proc.stderr.strip()}")
    print(f"sweep_command_seconds: {t_cmd:.3f}  (`hasta sweep --out sweep.csv`, start-up included)")

    speedup = (n / t_exact) / (args.sample / t_base)
    print(f"speedup_vs_solve_ivp: {speedup:.0f}")
    print(f"max_apex_diff_m: {max(diffs) if diffs else float('nan'):.3e}")


if __name__ == "__main__":
    main()
