"""``hasta orbit``, ``hasta optimal-leg`` and ``hasta sensitivity-map``: the return-map tools
(``docs/return_map.md``). Parse, call the library, print."""

from __future__ import annotations

import math
import sys
import time

from hasta_ctrl.cli.options import number

#: Most ground profiles one ``hasta optimal-leg`` solves (each takes about 13 simulated runs in
#: one batch and some 20 ms; 20000 profiles are some 260000 runs, several minutes).
MAX_PROFILES = 20_000


def register(subparsers) -> None:
    """Add the return-map subcommands to the ``hasta`` parser."""
    from hasta_ctrl.cli.study import _AXES

    orb = subparsers.add_parser(
        "orbit",
        help="one run's periodic orbit: fixed point, Floquet multipliers, exact sensitivities",
        description="Solve one run's hop for its fixed point (Newton on the return map) and "
        "print its status, orbit, multipliers and d apex / d theta for every parameter.",
    )
    for key, flag in _AXES:
        orb.add_argument(flag, dest=key, type=number(), metavar="VALUE", help=f"{key} (SI)")
    orb.set_defaults(func=cmd_orbit)

    opt = subparsers.add_parser(
        "optimal-leg",
        help="the continuous optimal leg stiffness k_l* per ground profile, and its gain",
        description="Maximise the steady apex over a continuous leg stiffness range (default the "
        "hardware's 3351-5341 N/m) with exact gradients, for every ground profile; compare with "
        "the best of the hardware's three settings. Axis values: 'a,b,c' or 'start:step:stop'.",
    )
    opt.add_argument(
        "--k-g", metavar="VALUES", default="2400:200:5400", help="default 2400:200:5400"
    )
    opt.add_argument("--d-g", metavar="VALUES", default="15:5:75", help="default 15:5:75")
    opt.add_argument("--d-l", metavar="VALUES", default="35", help="leg damping (default 35)")
    opt.add_argument(
        "--E-in", metavar="VALUES", default="0.97", help="energy per hop (default 0.97 J)"
    )
    opt.add_argument(
        "--k-l-range",
        metavar="LOW:HIGH",
        default="3351:5341",
        help="leg stiffness range [N/m] (default the hardware's 3351:5341)",
    )
    opt.add_argument("--out", metavar="FILE", help="write the table (.csv or .parquet)")
    opt.add_argument("--figures", metavar="DIR", help="write the map figures into DIR")
    opt.set_defaults(func=cmd_optimal_leg)

    sen = subparsers.add_parser(
        "sensitivity-map",
        help="which parameter matters most where: exact d apex / d theta over a grid",
        description="Solve every run of a grid (default Table I's) for its fixed point with "
        "exact sensitivities, or read such a table (hasta sweep --method fixed-point "
        "--sensitivities), and draw which parameter moves the steady apex most.",
    )
    sen.add_argument("--table", metavar="FILE", help="a sweep table with dapex_d* columns")
    sen.add_argument("--grid", metavar="TOML", help="grid file (keys at top level or [grid])")
    for key, flag in _AXES:
        sen.add_argument(flag, dest=key, metavar="VALUES", help=f"values of {key} (SI)")
    sen.add_argument("--figures", metavar="DIR", required=True, help="output folder")
    sen.add_argument("--out", metavar="FILE", help="also write the computed table")
    sen.set_defaults(func=cmd_sensitivity_map)


def cmd_orbit(args) -> int:
    import numpy as np

    from hasta_ctrl.cli.study import _AXES
    from hasta_ctrl.model import PARAM_NAMES
    from hasta_ctrl.params import HopParams
    from hasta_ctrl.study.fixed_point import find_orbits

    values = {k: getattr(args, k) for k, _ in _AXES if getattr(args, k) is not None}
    hp = HopParams.from_values(**values)
    o = find_orbits(hp, sensitivities=True)
    given = ", ".join(f"{k} = {v:g}" for k, v in hp.flat().items())
    print(given)
    print(f"status {o.status[0]} (decided by {o.decided_by[0]}), orbit {o.orbit[0]}")
    if o.status[0] == "ok":
        print(f"steady apex {o.apex_m[0] * 1e3:.9f} mm, reached at hop {o.hops[0]}")
    if o.orbit[0].startswith("period_"):
        cyc = ", ".join(f"{a * 1e3:.6f}" for a in o.orbit_cycle_apexes[0])
        rho = o.orbit_mu_abs_max[0]
        print(f"period-{o.orbit_period[0]} orbit: apexes {cyc} mm, |mu|max {rho:.6g}")
    if np.isfinite(o.fixed_point_apex_m[0]):
        u = o.u[0]
        print(
            f"period-1 fixed point (lift-off): x_t = {u[0]:.9g} m, v_b = {u[1]:.9g} m/s, "
            f"v_t = {u[2]:.9g} m/s; apex {o.fixed_point_apex_m[0] * 1e3:.9f} mm; flight "
            f"{o.flight_duration_s[0]:.9f} s, stance {o.stance_duration_s[0]:.9f} s"
        )
        mu = "  ".join(f"{m.real:+.6g}{m.imag:+.6g}j" for m in o.multipliers[0])
        state = "stable" if abs(o.multipliers[0, 0]) < 1 else "unstable"
        print(f"Floquet multipliers ({state}): {mu}")
        print(f"{'parameter':>10} {'value':>12} {'d apex/d theta':>16} {'per +1 %':>12}")
        flat = hp.flat()
        for j, name in enumerate(PARAM_NAMES):
            v, d = flat[name], o.sensitivity[0, j]
            print(f"{name:>10} {v:12.6g} {d:16.6g} {d * v / 100 * 1e3:10.6f} mm")
    else:
        print("no period-1 fixed point found")
    return 0


def _range(text: str) -> tuple[float, float]:
    parts = text.split(":")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--k-l-range must be LOW:HIGH in N/m, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(
            f"--k-l-range must be LOW:HIGH with 0 < LOW < HIGH (finite, N/m), got {text!r}"
        )
    return lo, hi


def cmd_optimal_leg(args) -> int:
    import numpy as np

    from hasta_ctrl.progress import Progress
    from hasta_ctrl.study.optimal_leg import optimal_leg_map
    from hasta_ctrl.study.sweep import check_writable, parse_values, write_table

    if args.out:
        check_writable(args.out)
    axes = [parse_values(k, getattr(args, k)) for k in ("k_g", "d_g", "d_l", "E_in")]
    profiles = math.prod(len(a) for a in axes)  # counted before the mesh is allocated
    if profiles > MAX_PROFILES:
        raise ValueError(
            f"--k-g x --d-g x --d-l x --E-in make {profiles:.6g} ground profiles; optimal-leg "
            f"solves at most {MAX_PROFILES} (about 13 simulated runs each): use coarser axes"
        )
    lo, hi = _range(args.k_l_range)
    mesh = [m.ravel() for m in np.meshgrid(*axes, indexing="ij")]
    start = time.perf_counter()
    with Progress(1, "optimal-leg", enabled=False) as bar:
        res = optimal_leg_map(*mesh, (lo, hi))
        bar.update()
    table = res.to_frame()
    kinds = table["kind"].value_counts()
    print(
        f"{len(table)} ground profiles in {time.perf_counter() - start:.1f} s: "
        + ", ".join(f"{k} {v}" for k, v in kinds.items())
    )
    hop = table["kind"] != "none"
    if hop.any():
        gain = table.loc[hop, "gain_m"] * 1e3
        print(
            f"k_l* from {table.loc[hop, 'k_l_star'].min():.1f} to "
            f"{table.loc[hop, 'k_l_star'].max():.1f} N/m; apex gained over the best hardware "
            f"setting: median {np.nanmedian(gain):.4f} mm, max {np.nanmax(gain):.4f} mm"
        )
    if args.figures:
        from hasta_ctrl.study.orbit_figures import optimal_leg_maps

        _publish_figures(args.figures, lambda d: optimal_leg_maps(table, d), args.out, table)
    elif args.out:
        print(f"wrote {write_table(table, args.out)}")
    if not args.out and not args.figures:
        cols = ["k_g", "d_g", "k_l_star", "apex_star_m", "kind", "best_setting_k_l", "gain_m"]
        print(table.loc[:, cols].head(20).to_string(index=False))
    return 0


#: The maps draw one figure per d_l, one panel per (k_l, E_in) and one cell per (k_g, d_g).
MAX_MAP_FIGURES = 32
MAX_MAP_PANELS = 64
MAX_MAP_CELLS = 1_000_000
_MAP_AXES = ("k_l", "d_l", "E_in", "k_g", "d_g")


def _check_map_sizes(counts: dict, what: str) -> None:
    """Refuse maps too large to draw (``counts``: distinct values per axis), before any work."""
    n = {k: int(counts.get(k, 1)) for k in _MAP_AXES}
    for size, limit, text in (
        (n["d_l"], MAX_MAP_FIGURES, "values of d_l (one figure each)"),
        (n["k_l"] * n["E_in"], MAX_MAP_PANELS, "k_l x E_in panels per figure"),
        (n["k_g"] * n["d_g"], MAX_MAP_CELLS, "k_g x d_g cells per panel"),
    ):
        if size > limit:
            raise ValueError(f"{what} has {size} {text}; a sensitivity map draws at most {limit}")


def _check_map_table(frame, name: str) -> None:
    """A sweep table the maps can draw: the five study axes and the sensitivities numeric, the
    axes finite, some ``ok`` run, and not too many figures, panels or cells."""
    import numpy as np
    import pandas as pd

    from hasta_ctrl.study.sensitivity import SENSITIVITY_COLUMNS

    for col in ("status", *_MAP_AXES):
        if col not in frame.columns:
            raise ValueError(
                f"{name}: no column {col!r} (a table of hasta sweep --method "
                "fixed-point --sensitivities has it)"
            )
    if frame.empty:
        raise ValueError(f"{name}: no rows")
    for col in (*_MAP_AXES, *SENSITIVITY_COLUMNS):
        if not pd.api.types.is_numeric_dtype(frame[col]):
            raise ValueError(f"{name}: column {col!r} is not numeric")
    for col in _MAP_AXES:
        if not np.isfinite(frame[col].to_numpy()).all():
            raise ValueError(f"{name}: column {col!r} has values that are not finite")
    if not (frame["status"] == "ok").any():
        raise ValueError(f"{name}: no run with status 'ok': nothing to draw")
    _check_map_sizes({k: frame[k].nunique() for k in _MAP_AXES}, name)


def cmd_sensitivity_map(args) -> int:
    from hasta_ctrl.study.orbit_figures import dominant_parameter_maps, effect_maps
    from hasta_ctrl.study.sensitivity import SENSITIVITY_COLUMNS
    from hasta_ctrl.study.sweep import check_writable

    if args.out:
        check_writable(args.out)
    if args.table:
        from pathlib import Path

        import pandas as pd

        parquet = (
            Path(args.table).suffix.lower() in (".parquet", ".pq") or Path(args.table).is_dir()
        )
        try:
            frame = pd.read_parquet(args.table) if parquet else pd.read_csv(args.table)
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read the table {args.table}: {exc}") from None
        missing = [c for c in SENSITIVITY_COLUMNS if c not in frame.columns]
        if missing:
            raise ValueError(
                f"{args.table} has no sensitivity columns ({missing[0]}, ...): make it with "
                "hasta sweep --method fixed-point --sensitivities"
            )
        _check_map_table(frame, args.table)
    else:
        from hasta_ctrl.cli.study import _grid_from_args
        from hasta_ctrl.study.chunked import Grid, SweepJob, plan

        mapping = _grid_from_args(args)
        _check_map_sizes({k: len(v) for k, v in mapping.items()}, "the grid")
        grid = Grid.from_mapping(mapping)
        job = SweepJob(grid, method="fixed-point", sensitivities=True)
        plan(grid, job)
        if grid.n_runs > 200_000:
            raise ValueError(
                f"the grid has {grid.n_runs} runs; a sensitivity map takes at most 200000 (use "
                "hasta sweep --method fixed-point --sensitivities --out, then --table)"
            )
        start = time.perf_counter()
        frame = job.frame(0, grid.n_runs)
        print(f"{len(frame)} runs solved in {time.perf_counter() - start:.1f} s")

    def draw(folder):
        return [*dominant_parameter_maps(frame, folder), effect_maps(frame, folder)]

    _publish_figures(args.figures, draw, args.out, frame)
    return 0


def _publish_figures(folder: str, draw, out: str | None, table) -> None:
    """``draw(staging_folder)`` into a staging folder, write ``table`` to ``out`` (if given),
    then publish the figures into ``folder``: a failure on the way leaves ``folder`` as it was
    and ``out`` unwritten (``hasta_ctrl.atomic.Staging``)."""
    from pathlib import Path

    from hasta_ctrl.atomic import Staging
    from hasta_ctrl.study.sweep import write_table

    with Staging(folder, label="--figures") as stage:
        paths = [Path(p).relative_to(stage.path) for p in draw(stage.path)]
        if out:
            print(f"wrote {write_table(table, out)}")
        stage.publish()
    for path in paths:
        print(f"wrote {Path(folder) / path}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the `hasta` command")
