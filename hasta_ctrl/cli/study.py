"""``hasta sweep`` and ``hasta reproduce`` (the paper study): parse, call the library, print."""

from __future__ import annotations

import sys
import time

from hasta_ctrl.cli.options import integer, number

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
        type=float,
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


def cmd_sweep(args) -> int:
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
    batch = grid_batch(_grid_from_args(args))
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
