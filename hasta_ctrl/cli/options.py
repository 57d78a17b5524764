"""Validated numeric option types for ``argparse`` (``type=``): a bad value is a usage error
(one line naming the option, exit 2) before any work starts, never a silently odd run."""

from __future__ import annotations

import argparse
import math

__all__ = ["number", "integer"]


def number(*, low: float | None = None, high: float | None = None, low_open: bool = False):
    """A finite float in ``[low, high]`` (``(low, high]`` with ``low_open``); NaN and inf are
    refused. Use as ``type=number(low=0, low_open=True)`` for a positive number."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (value <= low if low_open else value < low):
            rule = f"greater than {low:g}" if low_open else f"at least {low:g}"
            raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high:g}, got {text!r}")
        return value

    parse.__name__ = "number"  # argparse names the type in its messages
    return parse


def integer(*, low: int, high: int):
    """An integer in ``[low, high]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be between {low} and {high}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse
