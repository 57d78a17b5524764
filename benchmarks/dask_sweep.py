"""Benchmark: a 1e6-run grid on a 2-worker Dask LocalCluster beside the serial rate.

Plans a grid of ``--runs`` runs (default 1e6: k_l 10 x d_l 5 x E_in 5 x k_g 80 x d_g 50 values
around Table I's) in chunks of ``--chunk-size`` with the chunked engine
(:mod:`hasta_ctrl.study.chunked`), then, in one process:

* serial: every ``1/--serial-fraction``-th chunk run here, one after the other, before the Dask
  run, and another half as many chunks after it (the serial rate is measured on these strided
  samples of the same chunks, not on the whole grid, to keep the run short; the chunks are
  spread over the grid, so their runs are representative; the second sample shows how much the
  machine's load changed meanwhile, and the rate used is that of both samples);
* Dask: all chunks on a ``distributed.LocalCluster`` (``--workers`` processes, one thread each,
  127.0.0.1, no dashboard; started before the clock starts), written as a partitioned Parquet
  dataset into a temporary folder by this process;
* checks: the dataset has every run, and the sampled chunks' part files are byte for byte the
  serial chunks' Parquet;
* memory: the peak resident memory of each worker process (and of this one, which only writes).

The last lines are ``serial_runs_per_s``, ``dask_runs_per_s``, ``scaling_efficiency`` (Dask rate
over workers x serial rate) and ``worker_peak_rss_mb`` (the largest worker's peak).

    python benchmarks/dask_sweep.py [--runs 1e6] [--workers 2] [--chunk-size 5000]
                                    [--method simulate] [--serial-fraction 0.2]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np


def grid_for(runs: int) -> dict:
    """About ``runs`` runs around Table I's ranges (10 x 5 x 5 x 80 x 50 for 1e6)."""
    scale = (runs / 1e6) ** (1 / 5)
    n = [max(1, round(v * scale)) for v in (10, 5, 5, 80, 50)]
    return {
        "k_l": np.linspace(3000, 5000, n[0]),
        "d_l": np.linspace(30, 40, n[1]),
        "E_in": np.linspace(1.0, 2.25, n[2]),
        "k_g": np.linspace(2400, 5400, n[3]),
        "d_g": np.linspace(15, 75, n[4]),
    }


def main() -> None:
    from hasta_ctrl.sim.simulate import SimOptions
    from hasta_ctrl.study.chunked import Grid, SweepJob, plan, run_chunk
    from hasta_ctrl.study.dask_sweep import dask_client, run_dask

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=float, default=1e6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk-size", type=int, default=5_000)
    ap.add_argument("--method", choices=("simulate", "fixed-point"), default="simulate")
    ap.add_argument("--serial-fraction", type=float, default=0.2)
    ap.add_argument("--memory-limit", default="4GiB", help="per Dask worker")
    args = ap.parse_args()

    grid = Grid.from_mapping(grid_for(int(args.runs)))
    job = SweepJob(grid, method=args.method, options=SimOptions(toe_clearance=False), fmt="parquet")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sweep.parquet"
        checked = plan(grid, job, out, chunk_runs=args.chunk_size)
        n, chunks = checked.n_runs, checked.chunks
        stride = max(1, round(1 / args.serial_fraction))
        sample = list(range(0, len(chunks), stride))
        print(
            f"grid: {n} runs ({' x '.join(map(str, grid.shape))}), {len(chunks)} chunks of "
            f"{args.chunk_size}, method {args.method}"
        )

        run_chunk(job, 0, min(10, n))  # warm-up: model and kernels built outside the clock
        t0 = time.perf_counter()
        serial = {i: run_chunk(job, *chunks[i]) for i in sample}
        t_serial = time.perf_counter() - t0
        serial_runs = sum(chunks[i][1] - chunks[i][0] for i in sample)
        serial_rate = serial_runs / t_serial
        serial_cpu = sum(r.cpu_seconds for r in serial.values()) / serial_runs
        print(
            f"serial: {len(sample)} of {len(chunks)} chunks (every {stride}th), {serial_runs} "
            f"runs in {t_serial:.1f} s -> {serial_rate:.0f} runs/s"
        )

        with dask_client(n_workers=args.workers, memory_limit=args.memory_limit) as client:
            threads = sum(client.nthreads().values())
            t0, c0 = time.perf_counter(), time.process_time()
            done = [0]
            summary = run_dask(checked, out, "dataset", done.append, client=client)
            t_dask, c_client = time.perf_counter() - t0, time.process_time() - c0
        dask_rate = n / t_dask
        dask_cpu = summary.cpu_seconds / n
        print(f"this process during the Dask run (receives and writes): {c_client:.1f} s CPU")
        # The serial rate once more, on other chunks: the machine's load may have changed.
        later = list(range(stride // 2, len(chunks), 2 * stride))
        t0 = time.perf_counter()
        for i in later:
            run_chunk(job, *chunks[i])
        t_later = time.perf_counter() - t0
        later_runs = sum(chunks[i][1] - chunks[i][0] for i in later)
        later_rate = later_runs / t_later
        print(
            f"serial again after Dask: {len(later)} chunks, {later_runs} runs in {t_later:.1f} s "
            f"-> {later_rate:.0f} runs/s"
        )
        serial_rate = (serial_runs + later_runs) / (t_serial + t_later)
        print(
            f"dask: {args.workers} workers x 1 thread ({threads} threads), {n} runs in "
            f"{t_dask:.1f} s -> {dask_rate:.0f} runs/s; statuses {dict(summary.counts)}"
        )

        import pyarrow.parquet as pq

        parts = sorted(out.glob("part-*.parquet"))
        rows = sum(pq.ParquetFile(p).metadata.num_rows for p in parts)
        same = all(
            (out / f"part-{i:06d}.parquet").read_bytes() == serial[i].payload for i in sample
        )
        print(
            f"dataset: {len(parts)} parts, {rows} rows (all runs: {rows == n}); sampled chunks "
            f"byte-identical to the serial run: {same}"
        )
        size = sum(p.stat().st_size for p in parts)
        est = checked.table_bytes / 1e6
        print(f"dataset size {size / 1e6:.1f} MB; the plan estimated {est:.1f} MB")

    peaks = {pid: peak for pid, (peak, _) in summary.workers.items()}
    for pid, (peak, count) in sorted(summary.workers.items()):
        print(f"worker pid {pid}: {count} chunks, peak resident memory {peak / 1e6:.0f} MB")
    client_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        f"this process (plans, writes; ran the serial sample too): peak {client_peak / 1e6:.0f} MB"
    )
    print(
        f"CPU per run: serial {serial_cpu * 1e3:.3f} ms, Dask workers {dask_cpu * 1e3:.3f} ms "
        f"(ratio {serial_cpu / dask_cpu:.2f}: the work itself is the same; a lower wall-clock "
        "efficiency means the workers did not get a core each)"
    )
    load = os.getloadavg()
    cores = os.cpu_count()
    print(f"load average at the end: {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} on {cores} cores")
    efficiency = dask_rate / (args.workers * serial_rate)
    print("(the machine may be shared: rates are noisy; serial and Dask ran in the same process)")
    print(f"serial_runs_per_s: {serial_rate:.0f}  (both serial samples)")
    print(f"dask_runs_per_s: {dask_rate:.0f}")
    print(f"scaling_efficiency: {efficiency:.2f}")
    print(f"worker_peak_rss_mb: {max(peaks.values()) / 1e6 if peaks else math.nan:.0f}")


if __name__ == "__main__":
    main()
