"""``hasta estimate`` (ground estimate from a sensor log) and ``hasta select`` (leg stiffness for
an estimated ground): parse, call the library, print."""

from __future__ import annotations

import math
import sys

from hasta_ctrl.cli.options import non_negative, number, positive, value_list

#: Largest compression noise sd [m]: the leg's length scale (l = 0.0975 m); above it the noise
#: is the whole signal (and 1e300 overflowed the estimator).
MAX_NOISE_M = 0.1
#: Largest velocity process noise per hop [m/s] (hop velocities are about 1 m/s).
MAX_VELOCITY_NOISE_MPS = 10.0
#: Largest random-walk intensity of log k_g, log d_g [1/sqrt(s)] (10: a factor e^10 in a second).
MAX_WALK = 10.0
#: Most leg settings ``hasta select`` scores (each is simulated at 256 posterior points).
MAX_SETTINGS = 50


def register(subparsers) -> None:
    """Add ``estimate`` and ``select`` to the ``hasta`` parser."""
    from hasta_ctrl.closed_loop import DEFAULT_D_L, DEFAULT_E_IN

    p = subparsers.add_parser(
        "estimate",
        help="estimate the ground (k_g, d_g) stance by stance from a sensor log",
        description=(
            "Run the online ground estimator over LOG (CSV or Parquet with t, touch, "
            "leg_compression_m) for a known leg, and write one row per stance: hop, t_s (when "
            "the estimate became available), k_g, d_g, k_g_sd, d_g_sd and diagnostics. "
            "--physics robot (default: a log of the robot, or of hasta adapt's simulated "
            "robot): contact and tendon as separate modes, the tendon released at the "
            "touch-onset sample and retracted at the first sample 150 ms later, bounces and a "
            "relaxing plate. --physics paper: the paper's sticky stance, lift-off when the leg "
            "is back at l; with --robot-guards the stance ends with the retraction instead."
        ),
    )
    p.add_argument("log", metavar="LOG", help="the sensor log (.csv or .parquet)")
    p.add_argument("--k-l", type=positive(), required=True, metavar="N/m", help="leg stiffness")
    p.add_argument("--d-l", type=non_negative(), required=True, metavar="N*s/m", help="leg damping")
    p.add_argument(
        "--E-in", type=positive(), required=True, metavar="J", help="energy input per hop"
    )
    p.add_argument(
        "--physics",
        choices=("robot", "paper"),
        default="robot",
        help="the physics the log follows (default robot; see above)",
    )
    p.add_argument(
        "--robot-guards",
        action="store_true",
        help="paper physics only: the robot's tendon timer (released at the touchdown, the "
        "stance ending with the retraction 150 ms later); the robot physics always has it",
    )
    p.add_argument(
        "--noise",
        type=number(low=0, low_open=True, high=MAX_NOISE_M),
        default=3e-4,
        metavar="M",
        help=f"compression noise sd, at most {MAX_NOISE_M:g} m (3e-4 m)",
    )
    p.add_argument(
        "--velocity-noise",
        type=number(low=0, high=MAX_VELOCITY_NOISE_MPS),
        default=1e-5,
        metavar="M/S",
        help="process noise on the velocities per hop (1e-5 m/s suits exact simulated logs; "
        "raise it for a real robot, whose hops the model does not reproduce exactly; at most "
        f"{MAX_VELOCITY_NOISE_MPS:g})",
    )
    p.add_argument(
        "--walk",
        type=number(low=0, high=MAX_WALK),
        default=2e-5,
        metavar="1/sqrt(s)",
        help=f"random-walk intensity of log k_g and log d_g, at most {MAX_WALK:g} (2e-5)",
    )
    p.add_argument(
        "--k-l-column",
        metavar="NAME",
        help="the leg stiffness of each sample from this column of LOG (e.g. hasta adapt's "
        "k_l_actual, the bellows moving); --k-l is the stiffness before its first value",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="the estimates (.csv or .parquet)")
    p.add_argument("--plot", metavar="FILE", help="also draw the estimates (.png)")
    p.set_defaults(func=cmd_estimate)

    s = subparsers.add_parser(
        "select",
        help="the leg stiffness with the highest expected steady apex on an estimated ground",
        description=(
            "Score each leg setting over the ground posterior (exact simulator at 256 posterior "
            "points): expected steady apex where it hops and failure probability; print "
            "them and the choice (failure bound, 1 mm ties towards --current)."
        ),
    )
    s.add_argument("--k-g", type=positive(), required=True, metavar="N/m", help="ground stiffness")
    s.add_argument("--d-g", type=positive(), required=True, metavar="N*s/m", help="ground damping")
    s.add_argument("--k-g-sd", type=non_negative(), default=0.0, metavar="N/m", help="its sd (0)")
    s.add_argument("--d-g-sd", type=non_negative(), default=0.0, metavar="N*s/m", help="its sd (0)")
    s.add_argument(
        "--corr",
        type=number(low=-1, high=1, low_open=True, high_open=True),
        default=0.0,
        help="correlation of k_g and d_g, in (-1, 1) (0)",
    )
    s.add_argument(
        "--settings",
        metavar="VALUES",
        type=value_list(max_count=MAX_SETTINGS, what="leg setting"),
        help="leg settings [N/m]: 'a,b,c' or a range 'start:step:stop', at most "
        f"{MAX_SETTINGS} (default: the hardware's 3351,4279,5341)",
    )
    s.add_argument(
        "--d-l",
        type=non_negative(),
        default=DEFAULT_D_L,
        help=f"leg damping (Table I: {DEFAULT_D_L:g})",
    )
    s.add_argument(
        "--E-in",
        type=positive(),
        default=DEFAULT_E_IN,
        help=f"energy input (Table I's robot value: {DEFAULT_E_IN:g})",
    )
    s.add_argument(
        "--physics",
        choices=("robot", "paper"),
        default="robot",
        help="the simulator's physics for the steady apex (default robot)",
    )
    s.add_argument(
        "--robot-guards", action="store_true", help="paper physics only: the robot's guards"
    )
    s.add_argument(
        "--current", type=positive(), metavar="N/m", help="the current setting (for ties)"
    )
    s.add_argument(
        "--max-failure-prob",
        type=number(low=0, high=1),
        default=0.01,
        metavar="P",
        help="never choose a setting more likely than this to fail (0.01)",
    )
    s.set_defaults(func=cmd_select)


def cmd_estimate(args) -> int:
    import contextlib

    import numpy as np

    from hasta_ctrl.atomic import atomic_path
    from hasta_ctrl.estimator import EstimatorConfig, estimate
    from hasta_ctrl.sensorlog import read_sensor_log
    from hasta_ctrl.study.sweep import check_writable

    if args.physics == "robot" and args.robot_guards:
        raise ValueError(
            "--robot-guards applies to --physics paper only (the robot physics always has the "
            "robot's touch sensor and tendon timer)"
        )
    config = EstimatorConfig(
        k_l=args.k_l,
        d_l=args.d_l,
        E_in=args.E_in,
        physics=args.physics,
        robot_guards=args.robot_guards,
        noise_m=args.noise,
        velocity_noise_mps=args.velocity_noise,
        walk_k=args.walk,
        walk_d=args.walk,
    )
    check_writable(args.out)
    if args.plot:
        _check_png(args.plot)
    log = read_sensor_log(args.log)
    k_l = None
    if args.k_l_column:
        if args.k_l_column not in log.extra:
            raise ValueError(
                f"sensor log {args.log}: no column {args.k_l_column!r} (--k-l-column); columns: "
                + ", ".join(["t", "touch", "leg_compression_m", *log.extra])
            )
        try:
            k_l = np.asarray(log.extra[args.k_l_column], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(
                f"sensor log {args.log}: column {args.k_l_column!r} is not numeric"
            ) from None
        good = k_l[np.isfinite(k_l)]
        if good.size and not (good > 0).all():
            raise ValueError(
                f"sensor log {args.log}: column {args.k_l_column!r} has stiffnesses <= 0"
            )
    result = estimate(log, config, k_l=k_l)
    frame = result.to_frame()
    good = frame[frame["status"] == "ok"]
    if good.empty:
        reasons = "; ".join(sorted(set(frame["status"]))) or "no complete stance"
        raise ValueError(f"sensor log {args.log}: no stance could be estimated ({reasons})")
    with contextlib.ExitStack() as stack:
        tmp_out = stack.enter_context(atomic_path(args.out))
        if args.plot:
            tmp_png = stack.enter_context(atomic_path(args.plot))
            _plot(frame, tmp_png, args)
        if args.out.lower().endswith((".parquet", ".pq")):
            frame.to_parquet(tmp_out, index=False)
        else:
            frame.to_csv(tmp_out, index=False, float_format="%.9g")
    last = good.iloc[-1]
    print(
        f"{len(frame)} stances ({len(good)} estimated, {int(good['change'].sum())} terrain changes"
        f" detected); last at t = {last['t_s']:.3f} s: k_g = {last['k_g']:.1f} +- "
        f"{last['k_g_sd']:.1f} N/m, d_g = {last['d_g']:.2f} +- {last['d_g_sd']:.2f} N s/m"
    )
    rms = float(good["residual_rms_m"].median())
    if rms > 2.0 * args.noise:
        print(
            f"warning: the compression residuals (median RMS {rms * 1e3:.2f} mm) are "
            f"{rms / args.noise:.1f}x the noise: check the leg (--k-l, --d-l, --E-in), the "
            "physics (--physics, --robot-guards) and --noise",
            file=sys.stderr,
        )
    n_change = int(good["change"].sum())
    if len(good) >= 4 and n_change > len(good) / 2:
        print(
            f"warning: a terrain change was detected at {n_change} of {len(good)} stances: the "
            "model does not follow the log; check the physics (--physics, --robot-guards), the "
            "leg (--k-l, --d-l, --E-in) and --noise",
            file=sys.stderr,
        )
    skipped = frame[frame["status"] != "ok"]
    for _, row in skipped.iterrows():
        print(f"warning: stance {int(row['hop'])} skipped: {row['status']}", file=sys.stderr)
    named = [c for c in ("k_l_actual", "k_l") if c in log.extra]
    if named and not args.k_l_column and (len(skipped) or rms > 2.0 * args.noise):
        print(
            f"note: the log has a column {named[0]!r}; if the leg moved during it, pass "
            f"--k-l-column {named[0]}",
            file=sys.stderr,
        )
    print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    return 0


def _check_png(path: str) -> None:
    import os
    from pathlib import Path

    p = Path(path)
    if p.suffix.lower() != ".png":
        raise ValueError(f"cannot write {path}: the plot is a PNG file (.png)")
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise ValueError(f"cannot write {path}: it is a directory")
    if not parent.is_dir():
        raise ValueError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"cannot write {path}: folder {parent} is not writable")


def _plot(frame, path, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    good = frame[frame["status"] == "ok"]
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True, constrained_layout=True)
    for ax, name, unit in ((axes[0], "k_g", "N/m"), (axes[1], "d_g", "N s/m")):
        t, v, sd = good["t_s"], good[name], good[name + "_sd"]
        ax.fill_between(t, v - 1.96 * sd, v + 1.96 * sd, step="post", alpha=0.3, label="95 %")
        ax.step(t, v, where="post", label="estimate")
        for tc in good.loc[good["change"] == 1, "t_s"]:
            ax.axvline(tc, color="k", lw=0.8, ls=":")
        ax.set_ylabel(f"{name} [{unit}]")
    axes[0].legend(loc="best", fontsize="small")
    axes[1].set_xlabel("t [s] (estimate available at the end of each stance; dotted: change)")
    axes[0].set_title(
        f"ground estimate ({args.physics} physics), k_l = {args.k_l:g} N/m, d_l = {args.d_l:g} "
        f"N s/m, E_in = {args.E_in:g} J"
    )
    fig.savefig(path, format="png", dpi=120)
    plt.close(fig)


def cmd_select(args) -> int:
    from hasta_ctrl.selector import HARDWARE_SETTINGS, SimulatedApex, choose, score_settings

    settings = list(args.settings) if args.settings else list(HARDWARE_SETTINGS)
    sk, sd = args.k_g_sd / args.k_g, args.d_g_sd / args.d_g  # sd of the logs (delta method)
    mean = [math.log(args.k_g), math.log(args.d_g)]
    cov = [[sk * sk, args.corr * sk * sd], [args.corr * sk * sd, sd * sd]]
    if args.physics == "robot" and args.robot_guards:
        raise ValueError("--robot-guards applies to --physics paper only")
    model = SimulatedApex(
        d_l=args.d_l, E_in=args.E_in, robot_guards=args.robot_guards, physics=args.physics
    )
    scores = score_settings(mean, cov, settings, model)
    ch = choose(scores, current=args.current, max_failure_prob=args.max_failure_prob)
    print(
        f"ground k_g = {args.k_g:g} +- {args.k_g_sd:g} N/m, d_g = {args.d_g:g} +- {args.d_g_sd:g} "
        f"N s/m; leg d_l = {args.d_l:g} N s/m, E_in = {args.E_in:g} J; {args.physics} physics"
        + (", robot guards" if args.robot_guards else "")
    )
    print(f"{'k_l [N/m]':>10}  {'E[apex | ok] [mm]':>17}  {'P(fail)':>8}")
    for s in scores:
        mark = "  <- chosen" if s.k_l == ch.k_l else ("  (tie)" if s.k_l in ch.ties else "")
        print(f"{s.k_l:10.1f}  {s.expected_apex_m * 1e3:17.3f}  {s.failure_prob:8.3f}{mark}")
    if ch.admissible:
        print(
            f"choice: k_l = {ch.k_l:g} N/m (best {ch.best_k_l:g}; ties within 1 mm: "
            f"{', '.join(f'{k:g}' for k in ch.ties)}; failure bound {args.max_failure_prob:g})"
        )
    else:
        print(
            f"choice: k_l = {ch.k_l:g} N/m, the least likely to fail: no setting meets the "
            f"failure bound {args.max_failure_prob:g}"
        )
    return 0
