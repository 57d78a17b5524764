"""The ``hasta`` command line: a thin layer that parses, calls the library and prints.

User errors (bad parameters, unreadable files, unwritable paths, malformed command lines) end
with one line on stderr and exit status 2; set ``HASTA_DEBUG=1`` to see the traceback instead.
Ctrl-C (SIGINT) exits with 130 and SIGTERM with 143, each after one line on stderr; outputs
being staged are removed first (hasta_ctrl.atomic.Staging).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

__all__ = ["main", "build_parser", "HastaParser"]

#: Values such as ``-3000``, ``-3000,4000``, ``-1e3``, ``-5:1:5``, ``-inf`` are values, not options.
_NEGATIVE_VALUE = re.compile(r"^-(?:\d|\.\d)[\d.eE+\-,:]*$|^-(?:inf|nan)$", re.IGNORECASE)


class HastaParser(argparse.ArgumentParser):
    """``argparse`` keeping the command line's promise: a usage error is one line on stderr
    with a ``--help`` hint, exit 2; arguments that look like negative numbers or lists of them
    are taken as option values (``--k-l -3000,4000`` needs no ``=``). Every subcommand's parser
    is of this class (``add_subparsers`` makes its parsers of the parent's class)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_VALUE

    def error(self, message: str):
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    from hasta_ctrl.cli import adapt, bridge, calibration, estimate, identify, orbits, run, study

    parser = HastaParser(prog="hasta", description="Model, simulate and identify the HASTA hopper.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    study.register(sub)
    calibration.register(sub)
    orbits.register(sub)
    estimate.register(sub)
    identify.register(sub)
    adapt.register(sub)
    bridge.register(sub)
    run.register(sub)
    return parser


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:  # noqa: SLF001 - argparse keeps subparsers only here
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:  # noqa: SLF001
            return action.choices[name]


def main(argv: list[str] | None = None) -> int:
    from hasta_ctrl.atomic import (
        SIGINT_EXIT_STATUS,
        SIGTERM_EXIT_STATUS,
        Terminated,
        sigterm_as_interrupt,
    )

    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # reported by the subcommand's parser, which knows its own options
            _subparser(parser, args.command).error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help (0) or a usage error already printed (2)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        with sigterm_as_interrupt():
            return int(args.func(args) or 0)
    except Terminated:
        print(f"hasta {args.command}: terminated (SIGTERM)", file=sys.stderr)
        return SIGTERM_EXIT_STATUS
    except KeyboardInterrupt:
        print(f"hasta {args.command}: interrupted", file=sys.stderr)
        return SIGINT_EXIT_STATUS
    except (ValueError, OSError, KeyError) as exc:
        if os.environ.get("HASTA_DEBUG"):
            raise
        msg = str(exc) if not isinstance(exc, KeyError) else f"missing key {exc}"
        msg = " ".join(msg.split())  # one line, whatever the library's message holds
        print(f"hasta {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
