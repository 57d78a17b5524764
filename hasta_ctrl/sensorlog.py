"""The robot's sensor log: reading, validating and writing it (format: ``docs/estimator.md``).

A log is a table (CSV or Parquet), one row per sample, sorted by time, with at least

=====================  ====  ==============================================================
``t``                  s     sample time (increasing; need not start at 0; gaps allowed)
``touch``              0/1   toe touch sensor
``leg_compression_m``  m     ``l - (x_b - x_t)`` from the calibrated bellows pressure
=====================  ====  ==============================================================

Other columns are carried along untouched. A missing sample is an absent row or an empty cell;
isolated empty cells are allowed, but a run of them longer than ``max_missing_s`` is not (the
estimator would have to guess a whole phase). Every problem raises :class:`SensorLogError`
(a ``ValueError``) with one line naming the file and what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hasta_ctrl.atomic import atomic_path

__all__ = [
    "LOG_COLUMNS",
    "SensorLogError",
    "Sample",
    "SensorLog",
    "read_sensor_log",
    "validate_arrays",
    "write_sensor_log",
]

#: The columns every sensor log has.
LOG_COLUMNS = ("t", "touch", "leg_compression_m")

#: Longest run of missing (empty) ``touch`` or ``leg_compression_m`` cells accepted [s].
MAX_MISSING_S = 0.02


class SensorLogError(ValueError):
    """A sensor log that cannot be used (missing columns, bad types, time not increasing...)."""


@dataclass(frozen=True)
class Sample:
    """One sensor sample: time ``t_s`` [s], ``touch`` (True: toe on the ground) and
    ``leg_compression_m`` [m] (``l - (x_b - x_t)``; NaN when the cell was empty)."""

    t_s: float
    touch: bool
    leg_compression_m: float


@dataclass(frozen=True)
class SensorLog:
    """A validated log: float arrays ``t_s``, ``leg_compression_m`` (NaN where missing) and
    ``touch`` (float: 1.0, 0.0 or NaN where missing), plus any other columns in ``extra``."""

    t_s: np.ndarray
    touch: np.ndarray
    leg_compression_m: np.ndarray
    extra: dict = field(default_factory=dict)
    source: str = "<arrays>"

    def __len__(self) -> int:
        return len(self.t_s)

    def samples(self):
        """The samples in order, as :class:`Sample` objects (missing touch cells skipped)."""
        for t, touch, c in zip(
            self.t_s.tolist(), self.touch.tolist(), self.leg_compression_m.tolist(), strict=True
        ):
            if touch != touch:  # NaN: the touch state is unknown, the sample is unusable
                continue
            yield Sample(t, touch > 0.5, c)

    def to_frame(self):
        import pandas as pd

        data = {
            "t": self.t_s,
            "touch": pd.array(
                [None if v != v else int(v) for v in self.touch.tolist()], dtype="Int64"
            ),
            "leg_compression_m": self.leg_compression_m,
        }
        data.update(self.extra)
        return pd.DataFrame(data)


def _fail(source: str, what: str):
    raise SensorLogError(f"sensor log {source}: {what}")


def validate_arrays(
    t,
    touch,
    leg_compression_m,
    *,
    extra: dict | None = None,
    source: str = "<arrays>",
    max_missing_s: float = MAX_MISSING_S,
) -> SensorLog:
    """Check and convert the three columns; raises :class:`SensorLogError`.

    Rules: at least two rows; ``t`` numeric, finite and strictly increasing; ``touch`` 0, 1
    or empty; ``leg_compression_m`` numeric (finite or empty); no run of empty cells in
    ``touch`` or ``leg_compression_m`` longer than ``max_missing_s``; at least one stance
    (a touch onset after a sample with the toe in the air).
    """
    cols = {"t": t, "touch": touch, "leg_compression_m": leg_compression_m}
    arrays = {}
    for name, values in cols.items():
        arr = np.asarray(values)
        if arr.dtype == bool:
            arr = arr.astype(float)
        if arr.dtype.kind not in "iuf":
            try:
                arr = np.array(
                    [np.nan if v is None or (isinstance(v, float) and v != v) else v for v in arr],
                    dtype=float,
                )
            except (TypeError, ValueError):
                bad = next(v for v in arr if not _is_number(v))
                _fail(source, f"column {name!r} must be numeric, found {bad!r}")
        arrays[name] = arr.astype(float).ravel()
    n = len(arrays["t"])
    if n < 2:
        _fail(source, f"needs at least two samples, has {n}")
    t_s = arrays["t"]
    if not np.isfinite(t_s).all():
        i = int(np.flatnonzero(~np.isfinite(t_s))[0])
        _fail(source, f"time 't' must be finite in every row, row {i} is {float(t_s[i])!r}")
    dt = np.diff(t_s)
    if (dt <= 0).any():
        i = int(np.flatnonzero(dt <= 0)[0])
        _fail(
            source,
            f"time 't' must be strictly increasing, row {i + 1} ({float(t_s[i + 1])!r}) follows "
            f"row {i} ({float(t_s[i])!r})",
        )
    touch_a = arrays["touch"]
    known = np.isfinite(touch_a)
    bad = known & (touch_a != 0) & (touch_a != 1)
    if bad.any() or np.isinf(touch_a).any():
        i = int(np.flatnonzero(bad | np.isinf(touch_a))[0])
        _fail(source, f"column 'touch' must be 0 or 1, row {i} is {float(touch_a[i])!r}")
    comp = arrays["leg_compression_m"]
    if np.isinf(comp).any():
        i = int(np.flatnonzero(np.isinf(comp))[0])
        _fail(source, f"column 'leg_compression_m' must be finite or empty, row {i} is inf")
    for name, arr in (("touch", touch_a), ("leg_compression_m", comp)):
        missing = ~np.isfinite(arr)
        if missing.any():
            start, stop = _longest_run(missing)
            t0 = t_s[start - 1] if start > 0 else t_s[start]
            t1 = t_s[stop] if stop < n else t_s[stop - 1]
            if t1 - t0 > max_missing_s or missing.all():
                _fail(
                    source,
                    f"column {name!r} is empty for {stop - start} rows in a row (rows {start}"
                    f"-{stop - 1}, t = {t_s[start]:.6g}..{t_s[stop - 1]:.6g} s), longer than "
                    f"{max_missing_s * 1e3:g} ms",
                )
    on = touch_a[known] > 0.5
    if not (on[1:] & ~on[:-1]).any():
        _fail(source, "has no stance (no touch onset after a sample with the toe in the air)")
    return SensorLog(
        t_s=t_s, touch=touch_a, leg_compression_m=comp, extra=dict(extra or {}), source=source
    )


def _is_number(v) -> bool:
    if v is None or isinstance(v, bool):
        return v is None
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return True


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of True in ``mask``."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    starts, stops = edges[::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def read_sensor_log(path: str | Path, *, max_missing_s: float = MAX_MISSING_S) -> SensorLog:
    """Read and validate a CSV (``.csv``, or anything not Parquet) or Parquet (``.parquet``,
    ``.pq``) sensor log; raises :class:`SensorLogError` with one line for any problem."""
    import pandas as pd

    path = Path(path)
    source = str(path)
    if not path.is_file():
        _fail(source, "file not found")
    if path.stat().st_size == 0:
        _fail(source, "the file is empty")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            frame = pd.read_parquet(path)
        else:
            frame = pd.read_csv(path, comment="#", skipinitialspace=True)
    except pd.errors.EmptyDataError:
        _fail(source, "the file is empty")
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        _fail(source, f"cannot read it ({type(exc).__name__}: {str(exc).splitlines()[0]})")
    except Exception as exc:  # pyarrow raises its own error types for corrupt files
        _fail(source, f"cannot read it ({type(exc).__name__}: {str(exc).splitlines()[0]})")
    frame.columns = [str(c).strip() for c in frame.columns]
    missing = [c for c in LOG_COLUMNS if c not in frame.columns]
    if missing:
        _fail(
            source,
            f"missing column(s) {', '.join(missing)} (a log needs {', '.join(LOG_COLUMNS)}; "
            f"found {', '.join(frame.columns) or 'none'})",
        )
    if len(frame) == 0:
        _fail(source, "has a header but no samples")
    extra = {c: frame[c].to_numpy() for c in frame.columns if c not in LOG_COLUMNS}
    return validate_arrays(
        _column(frame, "t", source),
        _column(frame, "touch", source),
        _column(frame, "leg_compression_m", source),
        extra=extra,
        source=source,
        max_missing_s=max_missing_s,
    )


def _column(frame, name: str, source: str) -> np.ndarray:
    import pandas as pd

    col = frame[name]
    if pd.api.types.is_bool_dtype(col):
        return col.astype(float).to_numpy()
    if pd.api.types.is_numeric_dtype(col):
        return col.astype(float).to_numpy()
    numeric = pd.to_numeric(col, errors="coerce")
    bad = numeric.isna() & col.notna() & (col.astype(str).str.strip() != "")
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        _fail(source, f"column {name!r} must be numeric, row {i} is {col.iloc[i]!r}")
    return numeric.astype(float).to_numpy()


def write_sensor_log(frame, path: str | Path) -> Path:
    """Write a log table atomically as CSV or Parquet (by suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if path.suffix.lower() in (".parquet", ".pq"):
            frame.to_parquet(tmp, index=False)
        else:
            frame.to_csv(tmp, index=False, float_format="%.9g")
    return path
