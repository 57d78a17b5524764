"""``hasta adapt`` (the closed loop in simulation against every fixed setting): parse, call the
library (:mod:`hasta_ctrl.adapt`), write the outputs, print the summary."""

from __future__ import annotations

import argparse

from hasta_ctrl.cli.options import integer, number, value_list

#: Most hops ``hasta adapt`` runs: each scenario (the loop and every fixed setting) keeps its 1 kHz
#: sensor log in memory, about 0.5 s of samples per hop (10000 hops: some 5 million samples each).
MAX_HOPS = 10_000
#: Largest compression noise sd [m]: the leg's length scale (l = 0.0975 m).
MAX_NOISE_M = 0.1
#: Most leg settings: the loop runs once more with each one fixed.
MAX_SETTINGS = 10


def _ground(text: str) -> tuple:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(v > 0 and v < float("inf") for v in values):
        raise argparse.ArgumentTypeError(
            f"expected K_G,D_G (two positive numbers, N/m and N s/m), got {text!r}"
        )
    return values


_ground.__name__ = "ground"


def register(subparsers) -> None:
    """Add ``adapt`` to the ``hasta`` parser."""
    from hasta_ctrl.closed_loop import DEFAULT_D_L, DEFAULT_E_IN, DEFAULT_K_L0

    p = subparsers.add_parser(
        "adapt",
        help="the closed loop in simulation: estimator, selector and bellows on a ground that "
        "may switch, against every fixed setting",
        description=(
            "Run the simulated robot (the exact plant, the robot's controller on a 1 kHz grid, "
            "the sensor model with noise, the ground estimator, the stiffness selector, the "
            "bellows' 1.5 s lag; docs/closed-loop.md) on --ground, switching to --switch-to at "
            "hop --at-hop, and the same scenario with every fixed setting. Writes DIR/hops.csv "
            "(one row per hop), DIR/adapt.png, DIR/samples.csv (the sensor log) and "
            "DIR/summary.json, and prints the closed-loop targets and the apex regret."
        ),
    )
    p.add_argument("--ground", type=_ground, required=True, metavar="KG,DG", help="the ground")
    p.add_argument("--switch-to", type=_ground, metavar="KG,DG", help="the ground after the switch")
    p.add_argument(
        "--at-hop", type=integer(low=2, high=MAX_HOPS), metavar="N", help="first hop on --switch-to"
    )
    p.add_argument(
        "--hops",
        type=integer(low=1, high=MAX_HOPS),
        required=True,
        metavar="M",
        help=f"hops to run, 1 to {MAX_HOPS}",
    )
    p.add_argument(
        "--settings",
        metavar="VALUES",
        type=value_list(max_count=MAX_SETTINGS, what="leg setting"),
        help="leg settings [N/m]: 'a,b,c' or 'start:step:stop', at most "
        f"{MAX_SETTINGS} (default: the hardware's 3351,4279,5341)",
    )
    p.add_argument(
        "--physics",
        choices=("robot", "paper"),
        default="robot",
        help="robot (default: contact and tendon as separate modes, the robot's controller on "
        "the tick grid; it stands for the real robot) or paper (the paper's model and guards)",
    )
    p.add_argument(
        "--d-l",
        type=number(low=0),
        default=DEFAULT_D_L,
        metavar="N*s/m",
        help=f"leg damping (Table I: {DEFAULT_D_L:g})",
    )
    p.add_argument(
        "--E-in",
        type=number(low=0, low_open=True),
        default=DEFAULT_E_IN,
        metavar="J",
        help=f"energy input per hop, held as k_l moves (Table I's robot value: {DEFAULT_E_IN:g})",
    )
    p.add_argument(
        "--k-l0",
        type=number(low=0, low_open=True),
        default=DEFAULT_K_L0,
        metavar="N/m",
        help=f"the stiffness the robot starts with ({DEFAULT_K_L0:g})",
    )
    p.add_argument("--seed", type=integer(low=0, high=2**63 - 1), default=0, help="noise seed (0)")
    p.add_argument(
        "--noise",
        type=number(low=0, high=MAX_NOISE_M),
        default=3e-4,
        metavar="M",
        help=f"compression noise sd, at most {MAX_NOISE_M:g} m (3e-4)",
    )
    p.add_argument(
        "--bellows-tau",
        type=number(low=0, low_open=True),
        metavar="S",
        help="the bellows' time constant (default 1.5 s, the shared constant)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_adapt)


def cmd_adapt(args) -> int:
    import json

    from hasta_ctrl.adapt import AdaptScenario, run_adapt
    from hasta_ctrl.atomic import Staging
    from hasta_ctrl.selector import HARDWARE_SETTINGS

    settings = args.settings or tuple(HARDWARE_SETTINGS)
    scenario = AdaptScenario(
        ground=args.ground,
        hops=args.hops,
        switch_to=args.switch_to,
        at_hop=args.at_hop,
        settings=settings,
        physics=args.physics,
        d_l=args.d_l,
        E_in=args.E_in,
        k_l0=args.k_l0,
        seed=args.seed,
        noise_m=args.noise,
        bellows_tau_s=args.bellows_tau,
    )
    with Staging(args.out, label="--out") as stage:
        report = run_adapt(scenario)
        if not len(report.adaptive.hops):  # nothing to report, compare or draw
            raise ValueError(
                f"the closed loop completed no hop on the ground {args.ground[0]:g} N/m, "
                f"{args.ground[1]:g} N s/m: {report.adaptive.status}; nothing written"
            )
        s = stage.path
        report.hops_frame().to_csv(s / "hops.csv", index=False, float_format="%.9g")
        report.adaptive.samples_frame().to_csv(s / "samples.csv", index=False, float_format="%.9g")
        (s / "summary.json").write_text(
            json.dumps(report.summary(), indent=1, default=float) + "\n", encoding="utf-8"
        )
        report.plot(s / "adapt.png")
        stage.publish()
    for line in report.summary_lines():
        print(line)
    print(f"wrote {args.out}/hops.csv, adapt.png, samples.csv and summary.json")
    return 0
