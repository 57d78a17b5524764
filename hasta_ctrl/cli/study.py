"""``hasta sweep`` and ``hasta reproduce`` (the paper study): parse, call the library, print."""

from __future__ import annotations

import sys
import time

from hasta_ctrl.cli.options import integer, number

#: Most local Dask worker processes (``--workers``); each takes a chunk's memory (0.6 GB at the
#: default 5000 runs).
MAX_WORKERS = 64
#: Most runs per chunk (``--chunk-size``): the largest batch run in memory,
#: ``hasta_ctrl.study.chunked.IN_MEMORY_MAX_RUNS`` (about 4 GB peak; kept equal by a test; not
#: imported here so that ``hasta --help`` stays fast).
MAX_CHUNK_RUNS = 50_000

_AXES = (
    ("k_l", "--k-l"),
    ("d_l", "--d-l"),
    ("E_in", "--E-in"),
    ("k_g", "--k-g"),
    ("d_g", "--d-g"),
    ("h0", "--h0"),
    ("m_b", "--m-b"),
    ("m_t", "--m-t"),
    ("l", "--l"),
)


def register(subparsers) -> None:
    """Add the simulation subcommands to the ``hasta`` parser."""
    sweep = subparsers.add_parser(
        "sweep",
        help="steady-state apex for every run of a parameter grid",
        description="Simulate a grid (default: the paper's 5616 runs, Table I) and write one "
        "row per run. Axis values: 'a,b,c' or 'start:step:stop' (stop included); each value "
        "once. Negative values need no '=' (--k-l -3000,4000 reaches the parameter checks).",
    )
    sweep.add_argument("--grid", metavar="TOML", help="grid file (keys at top level or [grid])")
    for key, flag in _AXES:
        sweep.add_argument(flag, dest=key, metavar="VALUES", help=f"values of {key} (SI)")
    sweep.add_argument("--out", metavar="FILE", help="write the table (.csv or .parquet)")
    sweep.add_argument("--best-out", metavar="FILE", help="write the best-leg table")
    sweep.add_argument(
        "--physics",
        choices=("paper", "robot"),
        default="paper",
        help="paper: the paper's model (default); robot: contact and actuation as separate "
        "modes, a relaxing plate, the robot's touch sensor and 150 ms timer (docs/model.md)",
    )
    sweep.add_argument(
        "--plate-mass",
        type=number(low=0),
        default=0.0,
        metavar="KG",
        help="robot physics: the ground plate's mass (default 0: massless)",
    )
    sweep.add_argument(
        "--robot-guards",
        action="store_true",
        help="paper physics with the robot's guards: touch sensor and a 150 ms lift-off timer",
    )
    sweep.add_argument(
        "--apex-tol",
        type=number(low=0, low_open=True),
        default=1e-9,
        metavar="M",
        help="steady-state tolerance on 10 apexes [m] (default 1e-9)",
    )
    sweep.add_argument(
        "--max-hops",
        type=integer(low=10, high=100_000),
        default=300,
        help="hop limit, 10 to 100000 (default 300)",
    )
    sweep.add_argument(
        "--toe-clearance",
        action="store_true",
        help="also report the last hop's toe clearance, column last_toe_clearance_m (slower)",
    )
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
    _register_scale_out(sweep)
    sweep.set_defaults(func=cmd_sweep)

    rep = subparsers.add_parser(
        "reproduce",
        help="the paper's whole study: sweep, best legs, figures, report, emulator calibration",
    )
    rep.add_argument("--out", metavar="DIR", default="out", help="output folder (default out/)")
    rep.add_argument("--no-progress", action="store_true", help="no progress bars")
    rep.add_argument(
        "--calibration-pages",
        action="store_true",
        help="also draw the calibration's 15 pages of per-trial fits (calibration/trials_*.png; "
        "about 13 CPU seconds more)",
    )
    rep.set_defaults(func=cmd_reproduce)


def _grid_from_args(args):
    from hasta_ctrl.study.sweep import default_grid, load_grid, parse_values

    grid = load_grid(args.grid) if args.grid else default_grid()
    for key, _flag in _AXES:
        value = getattr(args, key)
        if value is not None:
            grid[key] = parse_values(key, value)
    return grid


def _register_scale_out(sweep) -> None:
    """The fixed-point method, sensitivities, chunks and Dask (``docs/return_map.md``)."""
    sweep.add_argument(
        "--method",
        choices=("simulate", "fixed-point"),
        default="simulate",
        help="simulate to the steady state (default) or solve for the orbit (return-map fixed "
        "points: the same statuses and apexes, several times faster, with Floquet multipliers and "
        "unstable orbits)",
    )
    sweep.add_argument(
        "--sensitivities",
        action="store_true",
        help="with --method fixed-point: add d apex / d theta columns for every parameter",
    )
    sweep.add_argument(
        "--dask",
        nargs="?",
        const="local",
        metavar="SCHEDULER_ADDRESS",
        help="run the chunks on Dask: a local cluster of --workers processes, or the scheduler "
        "at SCHEDULER_ADDRESS (tcp://host:port)",
    )
    sweep.add_argument(
        "--workers",
        type=integer(low=1, high=MAX_WORKERS),
        default=2,
        metavar="N",
        help=f"local Dask workers, 1 to {MAX_WORKERS} (default 2)",
    )
    sweep.add_argument(
        "--chunk-size",
        type=integer(low=1, high=MAX_CHUNK_RUNS),
        default=None,
        metavar="RUNS",
        help=f"runs per chunk, 1 to {MAX_CHUNK_RUNS} (default 5000; grids over "
        f"{MAX_CHUNK_RUNS} runs always run in chunks)",
    )
    sweep.add_argument(
        "--partitioned",
        action="store_true",
        help="write --out as a partitioned Parquet dataset: a folder, one file per chunk",
    )


def _chunked(args, grid) -> bool:
    """Whether ``hasta sweep`` runs through the chunked engine (any scale-out option, or a grid
    too large for one in-memory batch)."""
    from hasta_ctrl.study.chunked import IN_MEMORY_MAX_RUNS, Grid

    asked = args.method != "simulate" or args.sensitivities or args.dask is not None
    asked = asked or args.chunk_size is not None or args.partitioned
    return asked or Grid.from_mapping(grid).n_runs > IN_MEMORY_MAX_RUNS


def _sweep_in_chunks(args, grid) -> int:
    """``hasta sweep`` through :mod:`hasta_ctrl.study.chunked` (serial or on Dask)."""

    from hasta_ctrl.atomic import same_file
    from hasta_ctrl.progress import Progress
    from hasta_ctrl.sim.simulate import SimOptions
    from hasta_ctrl.study.chunked import (
        DEFAULT_CHUNK_RUNS,
        Grid,
        SweepJob,
        output_kind,
        plan,
        run_serial,
    )
    from hasta_ctrl.study.sweep import check_writable, write_table

    if args.method == "fixed-point" and (args.robot_guards or args.physics != "paper"):
        raise ValueError(
            "--method fixed-point needs the paper physics with its own guards "
            "(not --robot-guards or --physics robot)"
        )
    if args.partitioned and not args.out:
        raise ValueError("--partitioned needs --out (the dataset folder)")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.out and args.best_out and same_file(args.out, args.best_out):
        raise ValueError(
            f"--out {args.out} and --best-out {args.best_out} are the same file; "
            "give the two tables different names"
        )
    fmt = kind = None
    if args.out:
        fmt, kind = output_kind(args.out, args.partitioned)
    if args.best_out:
        check_writable(args.best_out)
    options = SimOptions(
        apex_tol_m=args.apex_tol,
        max_hops=args.max_hops,
        robot_guards=args.robot_guards,
        toe_clearance=args.toe_clearance,
        physics=args.physics,
        plate_mass_kg=args.plate_mass,
    )
    job = SweepJob(
        Grid.from_mapping(grid),
        method=args.method,
        options=options,
        sensitivities=args.sensitivities,
        fmt=fmt,
        best=bool(args.best_out),
    )
    chunk_runs = DEFAULT_CHUNK_RUNS if args.chunk_size is None else args.chunk_size
    checked = plan(job.grid, job, args.out, chunk_runs=chunk_runs)
    where = "serially" if args.dask is None else f"on Dask ({args.dask})"
    print(f"{checked.describe()}, {where}", file=sys.stderr)
    start = time.perf_counter()
    with Progress(checked.n_runs, "sweep", enabled=False if args.no_progress else None) as bar:
        if args.dask is None:
            summary = run_serial(checked, args.out, kind, progress=bar.update)
        else:
            from hasta_ctrl.study.dask_sweep import run_dask

            address = None if args.dask == "local" else args.dask
            summary = run_dask(
                checked, args.out, kind, bar.update, address=address, n_workers=args.workers
            )
    elapsed = time.perf_counter() - start
    print(f"{summary.n_runs} runs in {elapsed:.2f} s: {summary.counts_text()}")
    if args.dask is not None and summary.workers:
        peaks = ", ".join(
            f"{peak / 1e6:.0f} MB ({count} chunks)" for peak, count in summary.workers.values()
        )
        print(f"peak memory per worker: {peaks}")
    if summary.path is not None:
        print(f"wrote {summary.path}")
    if args.best_out:
        print(f"wrote {write_table(summary.best_leg_table(), args.best_out)}")
    if not args.out and not args.best_out and len(summary.preview):
        print(summary.preview.to_string(index=False))
    return 0


def cmd_sweep(args) -> int:
    grid = _grid_from_args(args)
    if _chunked(args, grid):
        return _sweep_in_chunks(args, grid)
    return _cmd_sweep_in_memory(args, grid)


def _cmd_sweep_in_memory(args, grid) -> int:
    from hasta_ctrl.atomic import same_file
    from hasta_ctrl.progress import Progress
    from hasta_ctrl.sim.simulate import SimOptions
    from hasta_ctrl.study.sweep import best_leg_table, check_writable, grid_batch, write_table

    for path in (args.out, args.best_out):
        if path:
            check_writable(path)
    if args.out and args.best_out and same_file(args.out, args.best_out):
        raise ValueError(
            f"--out {args.out} and --best-out {args.best_out} are the same file; "
            "give the two tables different names"
        )
    options = SimOptions(
        apex_tol_m=args.apex_tol,
        max_hops=args.max_hops,
        robot_guards=args.robot_guards,
        toe_clearance=args.toe_clearance,
        physics=args.physics,
        plate_mass_kg=args.plate_mass,
    )
    batch = grid_batch(grid)
    from hasta_ctrl.sim.simulate import simulate

    start = time.perf_counter()
    with Progress(len(batch), "sweep", enabled=False if args.no_progress else None) as bar:
        result = simulate(batch, options, progress=bar.set)
    frame = result.to_frame()
    elapsed = time.perf_counter() - start
    counts = frame["status"].value_counts()
    summary = ", ".join(f"{name} {count}" for name, count in counts.items())
    print(f"{len(frame)} runs in {elapsed:.2f} s: {summary}")
    if args.out:
        print(f"wrote {write_table(frame, args.out)}")
    if args.best_out:
        print(f"wrote {write_table(best_leg_table(frame), args.best_out)}")
    if not args.out and not args.best_out:
        ok = frame[frame["status"] == "ok"]
        if len(ok):
            print(
                ok.loc[:, ["k_l", "d_l", "E_in", "k_g", "d_g", "apex_m", "hops"]]
                .head(20)
                .to_string(index=False)
            )
    return 0


def cmd_reproduce(args) -> int:
    from hasta_ctrl.study.reproduce import reproduce

    report = reproduce(
        args.out, progress=not args.no_progress, calibration_pages=args.calibration_pages
    )
    print(report.summary())
    return 0 if report.ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the `hasta` command")
