"""Benchmark: ``hasta reproduce`` as a user runs it, and the seconds of each of its stages.

Prints, in one process:

* the installed ``hasta reproduce --out TMP --no-progress`` command run as a subprocess into a
  new temporary folder (interpreter start-up included): wall seconds, and CPU seconds of the
  command and its figure workers (user + system, from ``getrusage(RUSAGE_CHILDREN)``); best of
  ``--repeats`` runs;
* with ``--baseline SRC``: the same command from another source tree (e.g. ``git archive`` of an
  earlier commit, with the compiled ``hasta_ctrl/sim/_march*.so`` copied in), run with this
  interpreter, alternating with the runs above so both see the same machine load;
* the stages of one in-process :func:`hasta_ctrl.study.reproduce.reproduce` call (sweep, phase
  portrait, claims, figures, calibration fits, calibration figures, report): wall seconds and
  CPU seconds (``time.process_time`` of each process that ran it, summed). The figure stages
  run in worker processes beside the main process, so their wall times overlap;
* last, ``reproduce_seconds: <best wall of the command>``.

The machine's load average is printed first: on a shared machine wall times are inflated, CPU
seconds much less so.

    python benchmarks/reproduce.py [--repeats 3] [--pages] [--baseline SRC]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _hasta() -> list[str]:
    exe = Path(sys.executable).with_name("hasta")
    if exe.is_file():
        return [str(exe)]
    found = shutil.which("hasta")
    if not found:
        sys.exit("benchmarks/reproduce.py: the `hasta` command is not installed (pip install -e .)")
    return [found]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], env=None, pages: bool = False) -> tuple[float, float]:
    """Wall and CPU seconds of one ``reproduce`` command into a fresh temporary folder."""
    with tempfile.TemporaryDirectory(prefix="bench-reproduce-") as tmp:
        out = Path(tmp) / "out"
        args = [*cmd, "reproduce", "--out", str(out), "--no-progress"]
        if pages:
            args.append("--calibration-pages")
        c0, t0 = _children_cpu(), time.perf_counter()
        proc = subprocess.run(args, env=env, cwd=tmp, capture_output=True, text=True)
        wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
        if proc.returncode != 0:
            sys.exit(f"{' '.join(args)} exited {proc.returncode}:\n{proc.stderr}{proc.stdout}")
        n_png = len(list((out / "figures").glob("*.png")))
        if not (out / "report.md").is_file() or n_png < 9:
            sys.exit(f"{' '.join(args)} wrote an incomplete folder ({n_png} figures)")
    return wall, cpu


def _fmt(runs) -> str:
    walls = [w for w, _ in runs]
    best = min(range(len(runs)), key=lambda i: walls[i])
    return (
        f"wall {walls[best]:.2f} s, CPU {runs[best][1]:.2f} s "
        f"(all runs: {', '.join(f'{w:.2f}/{c:.2f}' for w, c in runs)} s wall/CPU)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of the command (>= 1)")
    ap.add_argument("--pages", action="store_true", help="with --calibration-pages")
    ap.add_argument("--baseline", metavar="SRC", help="also time this source tree's command")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count()
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"machine: {cores} cores, load average {load} (a busy machine inflates wall times)")

    cmd = _hasta()
    base_cmd = base_env = None
    if args.baseline:
        src = Path(args.baseline).resolve()
        if not (src / "hasta_ctrl" / "cli" / "__init__.py").is_file():
            sys.exit(f"--baseline {src}: not a hasta-ctrl source tree")
        if not list((src / "hasta_ctrl" / "sim").glob("_march*.so")):
            print(f"warning: {src} has no compiled _march extension (NumPy kernels, slower sweep)")
        base_cmd = [sys.executable, "-c", "import sys; from hasta_ctrl.cli import main; "
                    "sys.exit(main())"]  # fmt: skip
        base_env = dict(os.environ, PYTHONPATH=str(src))
    ours, base = [], []
    for _ in range(args.repeats):
        ours.append(_run(cmd, pages=args.pages))
        if base_cmd:
            base.append(_run(base_cmd, env=base_env, pages=False))
    print(
        f"hasta reproduce{' --calibration-pages' if args.pages else ''} (installed command, "
        f"start-up included), best of {args.repeats}:"
    )
    print(f"  this tree: {_fmt(ours)}")
    if base:
        print(f"  baseline {args.baseline}: {_fmt(base)}")
        print(f"  speed-up (best wall): {min(w for w, _ in base) / min(w for w, _ in ours):.1f}x")

    from hasta_ctrl.study.reproduce import reproduce

    with tempfile.TemporaryDirectory(prefix="bench-reproduce-") as tmp:
        c0, k0, t0 = time.process_time(), _children_cpu(), time.perf_counter()
        report = reproduce(Path(tmp) / "out", progress=False, calibration_pages=args.pages)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0 + _children_cpu() - k0
    if not report.ok:
        sys.exit(f"in-process reproduce failed: {report.errors}")
    print(f"stages of one in-process reproduce() (total wall {wall:.2f} s, CPU {cpu:.2f} s):")
    print(f"  {'stage':26} {'wall [s]':>9} {'CPU [s]':>9}")
    for name, st in report.stages.items():
        w = "" if st.wall_s != st.wall_s else f"{st.wall_s:.2f}"
        print(f"  {name:26} {w:>9} {st.cpu_s:9.2f}")
    print(f"reproduce_seconds: {min(w for w, _ in ours):.2f}")


if __name__ == "__main__":
    main()
