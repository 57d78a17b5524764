"""The ``hasta`` command line: a thin layer that parses, calls the library and prints.

User errors (bad parameters, unreadable files, unwritable paths) end with one line on stderr
and exit status 2; set ``HASTA_DEBUG=1`` to see the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from hasta_ctrl.cli import calibration, identify, study

    parser = argparse.ArgumentParser(
        prog="hasta", description="Model, simulate and identify the HASTA hopper."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    study.register(sub)
    calibration.register(sub)
    identify.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"hasta {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, KeyError) as exc:
        if os.environ.get("HASTA_DEBUG"):
            raise
        msg = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        print(f"hasta {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
