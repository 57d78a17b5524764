"""Validated numeric option types for ``argparse`` (``type=``): a bad value is a usage error
(one line naming the option, exit 2) before any work starts, never a silently odd run."""

from __future__ import annotations

import argparse
import math

__all__ = ["number", "integer", "positive", "non_negative", "value_list"]


def _shown(text: str) -> str:
    """``text`` for a message: quoted, long values (a 401-digit integer) cut short."""
    return (
        repr(text)
        if len(text) <= 40
        else repr(text[:20] + "..." + text[-8:]) + f" ({len(text)} characters)"
    )


def number(
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
):
    """A finite float in ``[low, high]`` (``(low, ...`` with ``low_open``, ``..., high)`` with
    ``high_open``); NaN and inf are refused. Use as ``type=number(low=0, low_open=True)`` for a
    positive number."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {_shown(text)}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {_shown(text)}")
        if low is not None and (value <= low if low_open else value < low):
            rule = f"greater than {low:g}" if low_open else f"at least {low:g}"
            raise argparse.ArgumentTypeError(f"must be {rule}, got {_shown(text)}")
        if high is not None and (value >= high if high_open else value > high):
            rule = f"less than {high:g}" if high_open else f"at most {high:g}"
            raise argparse.ArgumentTypeError(f"must be {rule}, got {_shown(text)}")
        return value

    parse.__name__ = "number"  # argparse names the type in its messages
    return parse


def integer(*, low: int, high: int):
    """An integer in ``[low, high]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {_shown(text)}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"must be between {low} and {high}, got {_shown(text)}"
            )
        return value

    parse.__name__ = "integer"
    return parse


def positive() -> callable:
    """A finite number > 0 (a stiffness, a mass, an energy, a noise level)."""
    return number(low=0, low_open=True)


def non_negative() -> callable:
    """A finite number >= 0 (a damping, a standard deviation)."""
    return number(low=0)


def value_list(*, max_count: int, what: str = "value"):
    """Distinct finite positive numbers: ``'a,b,c'`` or ``'start:step:stop'`` (stop included),
    at most ``max_count`` of them, counted before anything is built (``3000:1e-9:6000`` is
    refused, not enumerated). Returns a tuple of floats in the order given."""

    def parse(text: str) -> tuple[float, ...]:
        ranged = ":" in text
        parts = [p.strip() for p in text.split(":" if ranged else ",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if not values or (ranged and len(values) != 3):
            raise argparse.ArgumentTypeError(
                f"expected 'a,b,c' or 'start:step:stop' ({what}s), got {_shown(text)}"
            )
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise argparse.ArgumentTypeError(
                f"every {what} must be a finite number > 0, got {_shown(text)}"
            )
        if ranged:
            start, step, stop = values
            if stop < start:
                raise argparse.ArgumentTypeError(f"needs stop >= start, got {_shown(text)}")
            count = (stop - start) / step + 1e-9 + 1  # a float: 1:1e-300:1e300 is inf
            if count >= max_count + 1:
                raise argparse.ArgumentTypeError(
                    f"{_shown(text)} makes {count:.6g} {what}s; at most {max_count}"
                )
            values = [start + step * i for i in range(math.floor(count))]
        if len(values) > max_count:
            raise argparse.ArgumentTypeError(f"{len(values)} {what}s; at most {max_count}")
        if len(set(values)) != len(values):
            raise argparse.ArgumentTypeError(f"a {what} appears twice in {_shown(text)}")
        return tuple(values)

    parse.__name__ = "value list"
    return parse
