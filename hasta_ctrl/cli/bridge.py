"""``hasta fit-compression``, ``hasta decode-log`` and ``hasta can-check`` (the CAN bridge)."""

from __future__ import annotations

import argparse
import math
import sys

from hasta_ctrl.cli.options import integer, number, positive

#: The highest nominal (arbitration) bit rate of CAN, ISO 11898-1 [bit/s].
MAX_BITRATE = 1_000_000
#: A CAN-FD data phase above this [bit/s] no transceiver supports.
MAX_DATA_BITRATE = 16_000_000


def register(subparsers) -> None:
    """Add this package's subcommands to the ``hasta`` parser."""
    p = subparsers.add_parser(
        "fit-compression",
        help="fit the leg-compression table p = f_p(theta_m, k_l) into a LUT for the controller",
        description=(
            "Read a measured table (CSV: k_l [N/m], theta_m_rev [rev], p_m [m], one row per "
            "measurement), check it (every leg setting at least two angles, p strictly "
            "increasing in theta), fit a monotone PCHIP per leg setting and write the LUT "
            "(knots and slopes, JSON) that the hopping controller loads. Prints the ranges and "
            "a leave-one-out check of the table's density."
        ),
    )
    p.add_argument("table", metavar="TABLE.csv", help="the measured compression table")
    p.add_argument("--out", required=True, metavar="LUT.json", help="output LUT (JSON)")
    p.add_argument(
        "--check-E-in",
        type=positive(),
        metavar="J",
        help="also print the hold angle theta_m = f_p^-1(sqrt(2 E_in / k_l), k_l) per setting",
    )
    p.set_defaults(func=_fit_compression)

    d = subparsers.add_parser(
        "decode-log",
        help="decode a CAN log (BLF/ASC) of the robot bus into tables",
        description=(
            "Decode every frame of LOG (BLF or ASC, as written by the firmware bridge) with the "
            "robot's DBC and the moteus library: DIR/samples.csv (the sensor log: t, touch, "
            "leg_compression_m, pressures, ...; what hasta estimate reads), DIR/motor.csv "
            "(moteus commands and replies), DIR/arduino.csv, DIR/power.csv, DIR/heartbeat.csv, "
            "DIR/frames.csv (every frame: time, id, kind, decode error if any)."
        ),
    )
    d.add_argument("log", metavar="LOG", help="a .blf or .asc log")
    d.add_argument("--out", required=True, metavar="DIR", help="output folder")
    d.set_defaults(func=_decode_log)

    c = subparsers.add_parser(
        "can-check",
        help="bring-up check of the robot bus: moteus, Pico, Arduino, ESP32",
        description=(
            "Open the CAN bus with python-can (explicit options, then CAN_INTERFACE/CAN_CHANNEL/"
            "CAN_BITRATE, then ~/.canrc), stop the tendon motor, query it, listen for the "
            "robot's nodes for --seconds and print what each one sends. Exit 0 when every node "
            "answered, 2 (one line) when the bus cannot be opened or a node is missing."
        ),
    )
    _bus_options(c)
    c.add_argument(
        "--seconds",
        type=number(low=0, low_open=True, high=60),
        default=1.0,
        help="listening time, at most 60 s (default 1 s)",
    )
    c.add_argument(
        "--moteus-id",
        type=integer(low=1, high=31),
        default=1,
        help="moteus controller id, 1..31 (default 1)",
    )
    c.set_defaults(func=_can_check)


def _bus_options(p) -> None:
    p.add_argument("--interface", help="python-can interface (socketcan, pcan, gs_usb, ...)")
    p.add_argument("--channel", help="python-can channel (can0, PCAN_USBBUS1, ...)")
    p.add_argument(
        "--bitrate",
        type=integer(low=1, high=MAX_BITRATE),
        help=f"nominal bit rate [bit/s], at most {MAX_BITRATE} (if the adapter takes it)",
    )
    p.add_argument(
        "--data-bitrate",
        type=integer(low=1, high=MAX_DATA_BITRATE),
        help=f"CAN-FD data bit rate [bit/s], at most {MAX_DATA_BITRATE}",
    )
    p.add_argument(
        "--fd",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="CAN-FD (default: on, moteus needs it; or as python-can's config says)",
    )


def _fit_compression(args) -> int:
    from firmware_bridge.compression import CompressionMap

    lut = CompressionMap.from_table(args.table)
    if args.check_E_in is not None:
        E = args.check_E_in
        rows = []
        for c in lut.curves:
            p = math.sqrt(2 * E / c.k_l)
            rows.append(
                f"  k_l = {c.k_l:g} N/m: p = {p * 1e3:.3f} mm -> theta_m = "
                f"{lut.theta(p, c.k_l):.5f} rev"
            )
    lut.save(args.out)
    print(lut.summary())
    if args.check_E_in is not None:
        print(f"hold angles for E_in = {args.check_E_in:g} J:")
        print("\n".join(rows))
    print(f"wrote {args.out}")
    return 0


def _decode_log(args) -> int:
    import dataclasses

    from firmware_bridge.canlog import decode_log
    from hasta_ctrl.atomic import Staging

    decoded = decode_log(args.log)
    if not len(decoded.frames):
        raise ValueError(
            f"{args.log}: no CAN frame in it (empty, or not a log of the robot's bus); nothing "
            f"written to {args.out}"
        )
    names = [f.name for f in dataclasses.fields(decoded)]
    with Staging(args.out, label="--out") as stage:  # all tables or none
        for name in names:
            getattr(decoded, name).to_csv(stage.path / f"{name}.csv", index=False)
        stage.publish()
    print(decoded.summary())
    print(f"wrote {', '.join(n + '.csv' for n in names)} into {args.out}")
    return 0


def _can_check(args) -> int:
    from firmware_bridge.backend import BusConfig
    from firmware_bridge.bringup import check_bus

    cfg = BusConfig(
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        data_bitrate=args.data_bitrate,
        fd=args.fd,
    )
    report = check_bus(cfg, seconds=args.seconds, moteus_id=args.moteus_id)
    print(report.text())
    if not report.ok:
        print(f"hasta can-check: error: {report.problem}", file=sys.stderr)
        return 2
    return 0
