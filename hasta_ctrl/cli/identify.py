"""``hasta identify``: leg damping and ground from tracked hopping videos (multiple shooting)."""

from __future__ import annotations

import sys
from pathlib import Path

from hasta_ctrl.cli.options import positive


def register(subparsers) -> None:
    """Add ``identify`` to the ``hasta`` parser."""
    p = subparsers.add_parser(
        "identify",
        help="identify d_l, k_g, d_g from a hopping trial (Tracker export) or a manifest",
        description=(
            "Fit the hybrid model (docs/model.md) to the body, toe and plate tracks of a hopping "
            "trial by multiple shooting and report d_l, k_g, d_g with 95 %% intervals. SOURCE is "
            "a Tracker export (then --k-l and --E-in are required) or a manifest CSV "
            "file,k_l,E_in,ground[,K_p,K_d] (paths relative to it; trials with the same ground "
            "share k_g, d_g, with the same k_l share d_l). Writes DIR/identified.json, "
            "DIR/fit.png and DIR/residuals.csv, only once everything succeeded."
        ),
    )
    p.add_argument("source", metavar="TRIAL|MANIFEST", help="Tracker export or manifest CSV")
    p.add_argument("--k-l", type=positive(), metavar="N/m", help="leg stiffness of the trial")
    p.add_argument("--E-in", type=positive(), metavar="J", help="nominal energy input per hop")
    p.add_argument(
        "--tracks",
        metavar="MAP",
        help="track names, e.g. body=mass A,toe=mass B,ground=plate (default body, leg, ground)",
    )
    p.add_argument("--prior", metavar="MAPPING", help="an emulator calibration's mapping.json")
    p.add_argument("--K-p", type=positive(), help="the emulator's K_p (with --prior)")
    p.add_argument("--K-d", type=positive(), help="the emulator's K_d (with --prior)")
    p.add_argument(
        "--robot-guards",
        action="store_true",
        help="the robot's lift-off: 150 ms after touchdown (default: leg length l)",
    )
    p.add_argument("--fit-E-in", action="store_true", help="also estimate E_in (+-20 %%)")
    p.add_argument(
        "--time-offsets",
        action="store_true",
        help="also estimate the toe and plate tracks' time offsets (rolling shutter)",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="profile-likelihood intervals for d_l and d_g (slower)",
    )
    p.add_argument(
        "--guess",
        metavar="START",
        help="start values, e.g. d_l=30,k_g=4000,d_g=40 (default Table I / the prior)",
    )
    p.add_argument("--m-b", type=positive(), help="body mass [kg] (default Table I)")
    p.add_argument("--m-t", type=positive(), help="toe mass [kg] (default Table I)")
    p.add_argument("--l", type=positive(), dest="leg_length", help="leg rest length [m]")
    p.add_argument("--no-figure", action="store_true", help="skip fit.png")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_identify)


def _is_manifest(path: Path) -> bool:
    if path.suffix.lower() != ".csv" or not path.is_file():
        return False
    try:
        with path.open(encoding="utf-8-sig") as fh:
            head = fh.readline()
    except (OSError, UnicodeDecodeError):
        return False
    cols = [c.strip() for c in head.split(",")]
    return "file" in cols and "k_l" in cols


def _parse_guess(text: str | None) -> dict | None:
    if not text:
        return None
    out = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--guess: expected NAME=NUMBER, got {item.strip()!r}") from None
        if not sep:
            raise ValueError(f"--guess: expected NAME=NUMBER, got {item.strip()!r}")
    return out


def cmd_identify(args) -> int:
    from hasta_ctrl.params import RobotParams
    from identification.identify import IdentifyOptions, TrialSpec, identify, read_manifest
    from identification.identify_output import write_outputs
    from identification.segment import parse_tracks

    source = Path(args.source)
    if not source.exists():
        raise FileNotFoundError(2, "no such trial or manifest", str(source))
    manifest = _is_manifest(source)
    if manifest:
        if args.k_l is not None or args.E_in is not None:
            raise ValueError("a manifest gives k_l and E_in per trial; drop --k-l and --E-in")
        if args.K_p is not None or args.K_d is not None:
            raise ValueError("a manifest gives K_p and K_d per trial; drop --K-p and --K-d")
        trials = read_manifest(source)
    else:
        if args.k_l is None or args.E_in is None:
            raise ValueError("a single trial needs --k-l and --E-in")
        if args.prior and (args.K_p is None or args.K_d is None):
            raise ValueError("--prior needs the trial's gains --K-p and --K-d")
        trials = [
            TrialSpec(
                str(source), args.k_l, args.E_in, "ground", args.K_p, args.K_d, name=source.name
            )
        ]
    if args.prior and not Path(args.prior).is_file():
        raise FileNotFoundError(2, "mapping not found", args.prior)
    robot_kw = {
        k: v
        for k, v in (("m_b", args.m_b), ("m_t", args.m_t), ("l", args.leg_length))
        if v is not None
    }
    options = IdentifyOptions(
        robot_guards=args.robot_guards,
        fit_E_in=args.fit_E_in,
        time_offsets=args.time_offsets,
        profile=args.profile,
        guess=_parse_guess(args.guess),
        robot=RobotParams(**robot_kw),
        tracks=parse_tracks(args.tracks),
    )
    result = identify(trials, options, mapping=args.prior, kind="manifest" if manifest else "trial")
    written = write_outputs(result, args.out, figures=not args.no_figure)
    print(result.summary())
    for w in result.solver.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    names = [str(p) for p in written if p.parent == Path(args.out)]
    print("wrote " + ", ".join(names))
    return 0
