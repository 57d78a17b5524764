"""``hasta calibrate-emulator`` and ``hasta ground-gains`` (ground-emulator calibration)."""

from __future__ import annotations

import sys

from hasta_ctrl.cli.options import number


def register(subparsers) -> None:
    """Add this package's subcommands to the ``hasta`` parser."""
    p = subparsers.add_parser(
        "calibrate-emulator",
        help="fit Tracker exports of released weights and map PD gains to (k_g, d_g)",
        description=(
            "Fit each trial of MANIFEST (CSV: file, m_w, K_p, K_d, repeat[, track, column, y0, "
            "length_scale]; paths relative to it; each trial once) to a damped oscillation and "
            "fit k_g = a_k K_p + b_k and d_g = a_d K_d + b_d. Writes fits.csv, mapping.json and "
            "PNG figures into --out, all or nothing, only once every fit is done."
        ),
    )
    p.add_argument("manifest", metavar="MANIFEST", help="the calibration manifest (CSV)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--r2-min",
        type=number(low=0, high=1),
        default=0.9,
        help="fits with a lower R^2 are left out of the maps, 0 to 1 (default 0.9)",
    )
    p.add_argument(
        "--outlier-threshold",
        type=number(low=0, low_open=True),
        default=3.0,
        help="studentized-residual limit for outliers, > 0 (default 3)",
    )
    p.set_defaults(func=_calibrate)

    g = subparsers.add_parser(
        "ground-gains",
        help="the PD gains to program for a wanted ground (k_g, d_g)",
        description="Invert a calibration's mapping.json: print K_p and K_d for (k_g, d_g). "
        "Gains a controller cannot use (negative, not finite) are an error (exit 2); gains "
        "outside the calibrated range are printed with a warning.",
    )
    g.add_argument("--mapping", required=True, metavar="FILE", help="mapping.json")
    g.add_argument(
        "--k-g",
        type=number(low=0, low_open=True),
        required=True,
        metavar="N/m",
        help="ground stiffness (> 0)",
    )
    g.add_argument(
        "--d-g",
        type=number(low=0),
        required=True,
        metavar="N*s/m",
        help="ground damping (>= 0)",
    )
    g.set_defaults(func=_ground_gains)


def _calibrate(args) -> int:
    from identification.calibration import run_calibration

    result = run_calibration(
        args.manifest,
        args.out,
        progress=not args.no_progress,
        figures=not args.no_figures,
        r2_min=args.r2_min,
        outlier_threshold=args.outlier_threshold,
    )
    for warning in result.warnings:
        print(f"hasta calibrate-emulator: warning: {warning}", file=sys.stderr)
    print(result.summary())
    print(
        f"wrote {args.out}/fits.csv and {args.out}/mapping.json"
        + ("" if args.no_figures else " and figures")
    )
    return 0


def _ground_gains(args) -> int:
    from identification.calibration import load_mapping

    mapping = load_mapping(args.mapping)  # negative or non-finite gains raise: exit 2
    K_p, K_d = mapping.gains_for(args.k_g, args.d_g)
    print(f"K_p = {K_p:.6g}")
    print(f"K_d = {K_d:.6g}")
    for warning in mapping.extrapolation(K_p, K_d):
        print(f"warning: {warning}", file=sys.stderr)
    return 0
