"""Read and write the text exports of Tracker (physlets.org/tracker).

Tracker's exports vary by version, export path and locale. :func:`read_tracker` accepts:

* **new exporter** (File > Export > Data, Tracker >= 6.0.8): an optional ``#multi:`` line
  (more than one track), a track-name row that starts with a delimiter and places each name
  (spaces kept, ``mass A``) above the first column of its track, a column-name row ``t x y ...``
  with a trailing delimiter, then one data row per frame::

      \\tmass A\\t\\t\\t
      t\\tx\\ty\\tframe\\t
      0.000\\t4.818E-3\\t-1.606E-3\\t0

* **old exporter** (<= 6.0.7): line 1 is the track name with underscores (``mass_A``), no
  delimiter; line 2 the column names, no trailing delimiter;
* **data-table copy**: ``\\tmass_C`` (or just ``mass_C``), then the column names;
* **names only**: a column-name row (``t x y``) and no track row; the track is named after the
  file stem;
* **headerless**: data rows only; the track is named after the file stem and the columns
  ``t, c1, c2, ...`` (the file does not say what they are, so no ``x``/``y`` is guessed);
* **several tracks each with its own t** (hand-assembled): every ``t`` in the column-name row
  starts a track; an optional track row above names them (else ``<stem> 1``, ``<stem> 2``...).
  The tracks are aligned on time (outer join, sorted; NaN where a track has no sample).

Delimiter (tab, ``;``, ``,``, a single space, or runs of spaces for aligned columns) and decimal
separator (``.`` or ``,``) are detected by trying each candidate in turn and keeping the first
under which the header is well formed and every data cell is a number or empty; when all fail,
the message comes from the candidate that read furthest (then: that saw the most columns). A
comma as both delimiter and decimal separator (Tracker writes that in comma-decimal locales) is
read when every number has full precision (``−1,555276E1``: the pieces pair up one way only);
otherwise it is refused. A column-name row aligned with spaces over delimited data rows
(``t       x       y`` over tab-separated rows) is split on the spaces, and blank lines before
the header are skipped. Cells may use E-notation (``1.352E3``), the U+2212 minus,
surrounding spaces; an empty cell (or ``NaN``) is NaN, never 0; a row may stop early (the rest is
NaN) or carry extra empty cells. UTF-8 with or without BOM, LF/CRLF/CR line endings and blank
lines at the end are accepted. Times must be finite and strictly increasing (a duplicate or
unsorted time is an error; when times repeat because they were written with too few digits, the
message says so). Anything else raises :class:`TrackerFormatError` naming the file and
the 1-based line.

:func:`write_tracker` writes those layouts (used by tests and by the synthetic-data generator).
Values are written as they are; no unit conversion is done anywhere.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["TrackerFormatError", "read_tracker", "write_tracker", "LAYOUTS", "NUMBER_FORMATS"]

LAYOUTS = ("new", "old", "table", "names-only", "headerless")
NUMBER_FORMATS = ("full", "formatted", "repr")

_MINUS = "\u2212"
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
_WS = None  # sentinel delimiter: runs of spaces (aligned columns)
# (delimiter, decimal) candidates, in order of preference.
_CANDIDATES: tuple[tuple[str | None, str], ...] = (
    ("\t", "."),
    ("\t", ","),
    (";", ","),
    (";", "."),
    (",", "."),
    (",", ","),  # comma for both (seen in real exports): full-precision numbers only, see _split
    (" ", "."),
    (" ", ","),
    (_WS, "."),
    (_WS, ","),
)


class TrackerFormatError(ValueError):
    """A file is not a readable Tracker export; the message names the file and the line."""


class _Fail(Exception):
    """Internal: a candidate (delimiter, decimal) failed at a 1-based line."""

    def __init__(self, line: int, what: str) -> None:
        super().__init__(what)
        self.line = line
        self.what = what
        self.progress = line
        # columns this candidate saw: of two candidates that got as far, the one seeing more wins
        self.ncols = 0


# --------------------------------------------------------------------------------------- reading


def read_tracker(path: str | os.PathLike) -> pd.DataFrame:
    """Read a Tracker text export into a frame indexed by ``t`` [s].

    Columns are a MultiIndex ``(track, variable)`` with the names exactly as the file writes them;
    values are float64 with NaN for empty cells. Raises :class:`TrackerFormatError` for anything
    that is not a Tracker export, :class:`FileNotFoundError` if ``path`` does not exist.
    """
    path = Path(os.fspath(path))
    if path.exists() and not path.is_file():  # a folder, a device, a FIFO: never read forever
        raise TrackerFormatError(f"{path}: line 1: not a regular file")
    try:
        raw = path.read_bytes()
    except FileNotFoundError as exc:
        raise FileNotFoundError(exc.errno, "Tracker file not found", str(path)) from None
    lines = _decode(raw, path)
    start = 0
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise TrackerFormatError(f"{path}: line 1: file is empty (no header and no data rows)")
    start = _skip_blank(lines, 0)  # blank lines before the header carry nothing
    if lines[start].startswith("#") and lines[start].rstrip(" \t;,").lower() == "#multi:":
        start = _skip_blank(lines, start + 1)
        if start >= len(lines):
            raise TrackerFormatError(f"{path}: line 2: no header and no data after '#multi:'")
    has_tab = any("\t" in line for line in lines)
    best: _Fail | None = None
    for delim, decimal in _CANDIDATES:
        if (delim in (" ", _WS) and has_tab) or (delim is _WS and not _aligned(lines, start)):
            continue
        try:
            return _parse(lines, start, delim, decimal, path.stem)
        except _Fail as fail:
            if best is None or (fail.progress, fail.ncols) > (best.progress, best.ncols):
                best = fail
    assert best is not None
    raise TrackerFormatError(f"{path}: line {best.line}: {best.what}")


def _decode(raw: bytes, path: Path) -> list[str]:
    """UTF-8 (optional BOM) bytes to lines without line endings; garbage raises."""
    nul = raw.find(b"\x00")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise TrackerFormatError(f"{path}: line {line}: binary data (NUL byte), not a text export")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        bad = raw[exc.start : exc.start + 1].hex()
        raise TrackerFormatError(
            f"{path}: line {line}: not UTF-8 text (byte 0x{bad} at offset {exc.start})"
        ) from None
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    for i, line in enumerate(lines):
        m = _CONTROL.search(line)
        if m:
            raise TrackerFormatError(
                f"{path}: line {i + 1}: control character U+{ord(m.group()):04X}, not a text export"
            )
    return lines


def _aligned(lines: list[str], start: int) -> bool:
    """Whether runs of spaces may be read as one delimiter (names aligned with spaces).

    Only if the column-name row shows alignment (a run of spaces between names, or leading
    spaces), or there is no column-name row at all; a single-spaced header means one space is
    one delimiter and two spaces hold an empty cell.
    """
    for line in lines[start : start + 2]:
        if line.split()[:1] == ["t"]:
            return line.startswith(" ") or re.search(r"\S {2,}\S", line) is not None
    return True


def _skip_blank(lines: list[str], k: int) -> int:
    while k < len(lines) and not lines[k].strip():
        k += 1
    return k


def _split(line: str, delim: str | None) -> list[str]:
    if delim is _WS:
        return line.split()
    return [c.strip() for c in line.split(delim)]


def _names(lines: list[str], k: int, delim: str | None) -> list[str]:
    """The cells of line ``k`` read as a column-name row: split on the delimiter, or on runs of
    spaces when the row holds no delimiter (nor tab) but the row below does (names aligned
    with spaces over delimited data rows)."""
    line = lines[k]
    if delim is not _WS and delim != " " and delim not in line and "\t" not in line:
        below = _skip_blank(lines, k + 1)
        if len(line.split()) > 1 and below < len(lines) and delim in lines[below]:
            return line.split()
    return _split(line, delim)


_FULL_MANTISSA = re.compile(r"[+\-\u2212]?\d")
_FULL_REST = re.compile(r"\d+[eE][+\-\u2212]?\d+")


def _split_data(line: str, delim: str | None, decimal: str, k: int) -> list[str]:
    """The cells of a data row. With a comma as both delimiter and decimal separator (Tracker
    writes that in comma-decimal locales when the comma delimiter is chosen) a number is two
    comma-separated pieces, which is unambiguous only for full-precision numbers
    (``−1,555276E1``: one digit, the comma, digits, an exponent) and empty cells; anything else
    fails this candidate."""
    if not (delim == "," and decimal == ","):
        return _split(line, delim)
    pieces = [p.strip() for p in line.split(",")]
    cells, i = [], 0
    while i < len(pieces):
        if not pieces[i]:
            cells.append("")
            i += 1
        elif (
            i + 1 < len(pieces)
            and _FULL_MANTISSA.fullmatch(pieces[i])
            and _FULL_REST.fullmatch(pieces[i + 1])
        ):
            cells.append(f"{pieces[i]},{pieces[i + 1]}")
            i += 2
        else:
            raise _Fail(
                k + 1, f"cannot split {pieces[i]!r}: a comma is both delimiter and decimal comma"
            )
    return cells


def _fmt(value) -> str:
    """A number for a message, as Python writes it (never a numpy repr)."""
    return repr(float(value))


def _number(cell: str, decimal: str) -> float | None:
    """The value of a stripped cell: float, NaN for empty/NaN, None if not a number."""
    if not cell:
        return np.nan
    if decimal == ",":
        if "." in cell:
            return None
        cell = cell.replace(",", ".")
    cell = cell.replace(_MINUS, "-")
    if _NUMBER.fullmatch(cell):
        return float(cell)
    if cell.lower() == "nan":
        return np.nan
    return None


def _parse(lines: list[str], start: int, delim: str | None, decimal: str, stem: str):
    """Parse under one (delimiter, decimal) candidate; raise _Fail on the first problem."""
    # -- header: a column-name row starting with 't' on the first or second line
    names_at = None
    second = _skip_blank(lines, start + 1)  # a blank line may separate track and name rows
    for k in (start, second):
        if k < len(lines) and _names(lines, k, delim)[:1] == ["t"]:
            names_at = k
            break
    if names_at is None:
        first = _split(lines[start], delim)
        if not any(c and _number(c, decimal) is not None for c in first):
            for k in (start, second):
                cells = [c for c in _names(lines, k, delim) if c] if k < len(lines) else []
                nxt = _skip_blank(lines, k + 1)
                below = _split(lines[nxt], delim) if nxt < len(lines) else []
                if (
                    len(cells) > 1
                    and all(_number(c, decimal) is None for c in cells)
                    and any(c and _number(c, decimal) is not None for c in below)
                ):
                    shown = ", ".join(cells[:6]) + (", ..." if len(cells) > 6 else "")
                    raise _Fail(
                        k + 1,
                        f"column names {shown} but no time column 't' first (export the "
                        "track with its t column)",
                    )
            shown = lines[start] if len(lines[start]) <= 40 else lines[start][:40] + "..."
            raise _Fail(
                start + 1,
                f"expected a column-name row starting with 't' or numeric data, found {shown!r}",
            )
        names = None
        track_cells = None
        data_at = start
    else:
        names = _names(lines, names_at, delim)
        while names and not names[-1]:
            names.pop()
        for j, name in enumerate(names):
            if not name:
                raise _Fail(names_at + 1, f"empty column name in column {j + 1}")
        track_cells = _split(lines[start], delim) if names_at > start else None
        data_at = names_at + 1
    if data_at >= len(lines):
        raise _Fail(data_at + 1, "no data rows after the header")

    # -- data rows
    rows: list[list[float]] = []
    ncols = len(names) if names is not None else 0
    for k in range(data_at, len(lines)):
        line = lines[k]
        if not line.strip():
            raise _Fail(k + 1, "blank line inside the data")
        cells = _split_data(line, delim, decimal, k)
        if names is not None and len(cells) > ncols:
            extra = cells[ncols:]
            if any(extra):
                raise _Fail(k + 1, f"{len(cells)} cells but the header names {ncols} columns")
            cells = cells[:ncols]
        values = []
        for j, cell in enumerate(cells):
            v = _number(cell, decimal)
            if v is None:
                what = names[j] if names is not None else f"column {j + 1}"
                raise _Fail(k + 1, f"non-numeric cell {cell!r} in column {j + 1} ({what})")
            if np.isinf(v):
                raise _Fail(k + 1, f"non-finite value {cell!r} in column {j + 1}")
            values.append(v)
        rows.append(values)
    if names is None:
        ncols = max(len(r) for r in rows)
        names = ["t"] + [f"c{j}" for j in range(1, ncols)]
    if delim == " " and names_at is None and len({len(r) for r in rows} - {1}) > 1:
        # headerless and single spaces: ragged rows mean the columns are aligned, not empty
        raise _Fail(data_at + 1, "rows have different numbers of space-delimited cells")
    if delim is _WS:
        # runs of spaces cannot show which cell is empty: only full or time-only rows are sure
        for k, r in enumerate(rows):
            if len(r) not in (1, ncols):
                raise _Fail(
                    data_at + k + 1,
                    f"{len(r)} cells in space-aligned columns, expected {ncols} or only the time",
                )
    hdr_line = (names_at if names_at is not None else data_at) + 1
    try:
        return _assemble(rows, names, track_cells, delim, stem, start, data_at, hdr_line)
    except _Fail as fail:
        fail.progress = len(lines) + 1  # every row was read: this candidate got furthest
        fail.ncols = ncols
        raise


def _assemble(rows, names, track_cells, delim, stem, start, data_at, hdr_line):
    """Columns, tracks and times from parsed rows (any problem raises _Fail)."""
    ncols = len(names)
    if ncols < 2:
        raise _Fail(hdr_line, "no data columns besides 't'")
    data = np.full((len(rows), ncols), np.nan)
    for i, r in enumerate(rows):
        data[i, : len(r)] = r

    # -- groups: each 't' column starts a track
    t_cols = [j for j, n in enumerate(names) if n == "t"]
    bounds = t_cols + [ncols]
    groups = [(bounds[g], bounds[g + 1]) for g in range(len(t_cols))]
    for a, b in groups:
        if b - a < 2:
            raise _Fail(hdr_line, f"time column {a + 1} has no data columns")
    track_names = _track_names(track_cells, groups, names, delim, stem, start + 1)

    frames = []
    shared = len(groups) == 1
    for (a, b), tnames in zip(groups, track_names, strict=True):
        t = data[:, a]
        vals = data[:, a + 1 : b]
        keep = np.ones(len(t), dtype=bool)
        missing = np.isnan(t)
        if missing.any():
            orphan = missing & ~np.isnan(vals).all(axis=1)
            if shared or orphan.any():
                i = int(np.flatnonzero(orphan if orphan.any() else missing)[0])
                raise _Fail(data_at + i + 1, f"row has no time (column {a + 1})")
            keep = ~missing
        rowno = np.flatnonzero(keep) + data_at + 1
        t = t[keep]
        dt = np.diff(t)
        if (dt <= 0).any():
            i = int(np.flatnonzero(dt <= 0)[0])
            kind = "duplicate time" if dt[i] == 0 else "time goes backwards"
            hint = _rounding_hint(t, t[i]) if dt[i] == 0 else ""
            raise _Fail(
                int(rowno[i + 1]),
                f"{kind}: {_fmt(t[i + 1])} after {_fmt(t[i])} (times must be strictly "
                f"increasing){hint}",
            )
        columns = []
        for track, j in tnames:
            columns.append((track, names[j]))
        frames.append((t, vals[keep], columns))

    all_columns = [c for _, _, cols in frames for c in cols]
    if len(set(all_columns)) != len(all_columns):
        dup = next(c for c in all_columns if all_columns.count(c) > 1)
        raise _Fail(hdr_line, f"duplicate column {dup[1]!r} in track {dup[0]!r}")
    if shared:
        t, vals, cols = frames[0]
        index = pd.Index(t, dtype="float64", name="t")
        mi = pd.MultiIndex.from_tuples(cols, names=["track", "variable"])
        return pd.DataFrame(vals, index=index, columns=mi)
    union = np.unique(np.concatenate([f[0] for f in frames]))
    out = np.full((len(union), len(all_columns)), np.nan)
    col = 0
    for t, vals, cols in frames:
        pos = np.searchsorted(union, t)
        out[pos, col : col + len(cols)] = vals
        col += len(cols)
    index = pd.Index(union, dtype="float64", name="t")
    mi = pd.MultiIndex.from_tuples(all_columns, names=["track", "variable"])
    return pd.DataFrame(out, index=index, columns=mi)


def _rounding_hint(t: np.ndarray, value: float) -> str:
    """Why times repeat (at ``value``), when they do because they were rounded: written with so
    few digits (fixed decimals or significant figures) that neighbouring frames, about
    ``(t_max - t_min) / (n - 1)`` apart, get the same time."""
    vals = [float(v) for v in t if np.isfinite(v) and v != 0]
    if len(vals) < 2 or value == 0:
        return ""
    step = (max(vals) - min(vals)) / (len(t) - 1)

    def fewest(fmt) -> int | None:
        for digits in range(1, 8):
            if all(float(fmt(v, digits)) == v for v in vals):
                return digits
        return None

    decimals = fewest(lambda v, d: f"{v:.{d - 1}f}")
    decimals = None if decimals is None else decimals - 1
    figures = fewest(lambda v, d: f"{v:.{d - 1}e}")
    largest = max(abs(v) for v in vals)
    whole = max(int(np.floor(np.log10(largest))) + 1, 1)
    if figures is not None and figures <= 4 and (decimals is None or figures < whole + decimals):
        how = f"{figures} significant figure{'s' if figures != 1 else ''}"
        resolution = 10.0 ** (np.floor(np.log10(abs(value))) - figures + 1)
    elif decimals is not None and decimals <= 3:
        how = f"{decimals} decimal place{'s' if decimals != 1 else ''}"
        resolution = 10.0**-decimals
    else:
        return ""
    if resolution < 0.5 * step:
        return ""
    return (
        f"; the times were rounded to {how}, too few to tell neighbouring frames apart: "
        "export the time column with more digits (Tracker: full precision)"
    )


def _track_names(track_cells, groups, names, delim, stem, line):
    """For each group, a list of (track name, column index) for its data columns."""
    ncols = len(names)

    def label(tracks: Sequence[tuple[int, str]], a: int, b: int):
        # tracks: (start column, name) within [a+1, b) sorted; each spans to the next
        out = []
        for n, (pos, name) in enumerate(tracks):
            end = tracks[n + 1][0] if n + 1 < len(tracks) else b
            out.extend((name, j) for j in range(pos, end))
        return out

    if track_cells is None:
        if len(groups) == 1:
            return [label([(1, stem)], 0, ncols)]
        return [label([(a + 1, f"{stem} {g + 1}")], a, b) for g, (a, b) in enumerate(groups)]
    placed = [(j, c) for j, c in enumerate(track_cells) if c]
    if not placed:
        raise _Fail(line, "track-name row names no track")
    if len(placed) == 1:
        if len(groups) != 1:
            raise _Fail(line, f"one track name but {len(groups)} time columns")
        return [label([(1, placed[0][1])], 0, ncols)]
    if delim is _WS:
        # positions are lost when columns are aligned with spaces: one name per time column
        if len(groups) == 1:
            return [label([(1, " ".join(track_cells))], 0, ncols)]
        if len(placed) != len(groups):
            raise _Fail(line, f"{len(placed)} track names but {len(groups)} time columns")
        return [label([(a + 1, placed[g][1])], a, b) for g, (a, b) in enumerate(groups)]
    if placed[-1][0] >= ncols:
        raise _Fail(line, f"track name {placed[-1][1]!r} is beyond the last column")
    seen = set()
    for _, name in placed:
        if name in seen:
            raise _Fail(line, f"duplicate track name {name!r}")
        seen.add(name)
    if len(groups) == 1:
        if placed[0][0] != 1:
            raise _Fail(line, f"track name {placed[0][1]!r} is not above the first data column")
        return [label([(p, n) for p, n in placed], 0, ncols)]
    out = []
    for a, b in groups:
        inside = [(p, n) for p, n in placed if a <= p < b]
        if len(inside) != 1:
            raise _Fail(
                line, f"{len(inside)} track names above the track starting in column {a + 1}"
            )
        out.append(label([(a + 1, inside[0][1])], a, b))
    return out


# --------------------------------------------------------------------------------------- writing


def write_tracker(
    path: str | os.PathLike,
    frame: pd.DataFrame,
    *,
    layout: str = "new",
    delimiter: str = "\t",
    decimal: str = ".",
    number_format: str = "full",
    minus: str = "-",
    bom: bool = False,
    newline: str = "\n",
) -> None:
    """Write ``frame`` (as :func:`read_tracker` returns it) as a Tracker text export.

    ``layout``: ``"new"`` (6.0.8+: ``#multi:`` for several tracks, track row, trailing
    delimiters), ``"old"`` (``mass_A`` line; one track), ``"table"`` (``<delim>mass_A`` line; one
    track), ``"names-only"`` (column names only; one track) or ``"headerless"`` (data only; one
    track). Spaces in track names become underscores in "old" and "table". ``number_format``:
    ``"full"`` (``-1.526316E-1``), ``"formatted"`` (about 4 significant figures, ``4.818E-3``,
    ``0.385``, ``1.352E3``; times with as many decimals as keep them increasing, at least 3) or
    ``"repr"`` (exact round trip). NaN is written as an empty cell. ``decimal=","`` needs a tab
    or ``;`` delimiter; ``minus`` is ``"-"`` or ``"\u2212"``. Invalid arguments raise ValueError.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, not {layout!r}")
    if number_format not in NUMBER_FORMATS:
        raise ValueError(f"number_format must be one of {NUMBER_FORMATS}, not {number_format!r}")
    if delimiter not in ("\t", ";", ",", " "):
        raise ValueError(f"delimiter must be tab, ';', ',' or ' ', not {delimiter!r}")
    if decimal not in (".", ","):
        raise ValueError(f"decimal must be '.' or ',', not {decimal!r}")
    if decimal == "," and delimiter not in ("\t", ";"):
        raise ValueError("a decimal comma needs a tab or ';' delimiter")
    if minus not in ("-", _MINUS):
        raise ValueError(f"minus must be '-' or U+2212, not {minus!r}")
    if newline not in ("\n", "\r\n", "\r"):
        raise ValueError(f"newline must be LF, CRLF or CR, not {newline!r}")

    tracks, variables, values = _check_frame(frame)
    t = np.asarray(frame.index, dtype=np.float64)
    if number_format == "full" and len(t) > 1:
        rounded = np.array([float(f"{v:.6E}") for v in t.tolist()])
        if (np.diff(rounded) <= 0).any():
            raise ValueError("times too close for number_format 'full' (7 digits); use 'repr'")
    if len(tracks) != 1 and layout != "new":
        raise ValueError(f"layout {layout!r} holds one track, the frame has {len(tracks)}")
    if layout in ("old", "table"):
        tracks = [name.replace(" ", "_") for name in tracks]
    if layout == "old" and (tracks[0] == "t" or tracks[0].lower().startswith("#multi")):
        raise ValueError(f"track name {tracks[0]!r} cannot be written in the old layout")
    written = []
    if layout in ("new", "old", "table"):
        written += tracks
    if layout != "headerless":
        written += [v for vs in variables for v in vs]
    for name in written:
        if delimiter in name:
            raise ValueError(f"name {name!r} contains the delimiter {delimiter!r}")

    d = delimiter
    header: list[str] = []
    ncols = [len(vs) for vs in variables]
    if layout == "new":
        if len(tracks) > 1:
            header.append("#multi:")
        header.append(d + "".join(name + d * n for name, n in zip(tracks, ncols, strict=True)))
        header.append("t" + d + "".join(v + d for vs in variables for v in vs))
    elif layout in ("old", "table"):
        header.append(("" if layout == "old" else d) + tracks[0])
    if layout in ("old", "table", "names-only"):
        header.append(d.join(["t", *variables[0]]))

    if number_format == "formatted":
        cells = np.concatenate([_format_time(t)[:, None], _format_cells(values)], axis=1)
        body = newline.join(d.join(row) for row in cells.tolist())
    else:
        body = _format_rows(np.concatenate([t[:, None], values], axis=1), number_format, d, newline)
    if decimal == ",":
        body = body.replace(".", ",")
    if minus != "-":
        body = body.replace("-", minus)
    text = newline.join([*header, body]) + newline
    data = text.encode("utf-8")
    if bom:
        data = b"\xef\xbb\xbf" + data
    Path(os.fspath(path)).write_bytes(data)


def _check_frame(frame: pd.DataFrame):
    """Tracks (in order), their variables and the float64 values grouped by track."""
    if not isinstance(frame, pd.DataFrame):
        raise ValueError("frame must be a pandas DataFrame")
    cols = frame.columns
    if cols.nlevels != 2:
        raise ValueError("frame columns must be a (track, variable) MultiIndex")
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise ValueError("frame has no rows or no columns")
    t = np.asarray(frame.index, dtype=np.float64)
    if not np.isfinite(t).all() or (np.diff(t) <= 0).any():
        raise ValueError("times must be finite and strictly increasing")
    tracks: list[str] = list(dict.fromkeys(str(n) for n in cols.get_level_values(0)))
    values = frame.to_numpy(dtype=np.float64, na_value=np.nan)
    if np.isinf(values).any():
        raise ValueError("values must be finite or NaN")
    level0 = [str(n) for n in cols.get_level_values(0)]
    level1 = [str(n) for n in cols.get_level_values(1)]
    variables = []
    order = []
    for track in tracks:
        idx = [j for j, n in enumerate(level0) if n == track]
        vs = [level1[j] for j in idx]
        if len(set(vs)) != len(vs):
            raise ValueError(f"duplicate variable in track {track!r}")
        variables.append(vs)
        order += idx
    for name in tracks + level1:
        if not name or name != name.strip() or not name.isprintable():
            raise ValueError(f"name {name!r} is empty, padded or has unprintable characters")
    if "t" in level1:
        raise ValueError("a variable cannot be named 't' (it would start a new track)")
    return tracks, variables, values[:, order]


def _format_rows(a: np.ndarray, number_format: str, delimiter: str, newline: str) -> str:
    """Data rows for "full" or "repr", one %-template per row (fast); NaN -> empty cell."""
    spec = "%.6E" if number_format == "full" else "%r"
    template = delimiter.join([spec] * a.shape[1])
    body = newline.join([template % tuple(row) for row in a.tolist()])
    if number_format == "full":
        body = body.replace("NAN", "")  # '%E' of NaN (sign dropped)
        body = re.sub(r"E\+0*(?=\d)", "E", body)  # E+00 -> E0, E+03 -> E3
        body = re.sub(r"E-0*(?=\d)", "E-", body)  # E-01 -> E-1
    else:
        body = body.replace("nan", "")
    return body


def _format_cells(a: np.ndarray) -> np.ndarray:
    """ "As formatted" strings for a 2-D float array (NaN -> empty)."""
    out = np.array([_formatted(v) for v in a.ravel().tolist()], dtype=object)
    out[np.isnan(a.ravel())] = ""
    return out.reshape(a.shape)


def _fix_exponent(s: str) -> str:
    """``1.234560E-01`` -> ``1.234560E-1``; ``0.000000E+00`` -> ``0.000000E0``."""
    mantissa, _, exp = s.partition("E")
    return f"{mantissa}E{int(exp)}" if exp else s


def _formatted(v: float) -> str:
    """About 4 significant figures, as Tracker's "as formatted" export."""
    a = abs(v)
    if a == 0.0:
        return "0.000"
    if 0.09995 <= a < 9.9995:
        return f"{v:.3f}"
    if 9.9995 <= a < 99.995:
        return f"{v:.2f}"
    if 99.995 <= a < 999.95:
        return f"{v:.1f}"
    return _fix_exponent(f"{v:.3E}")


def _format_time(t: np.ndarray) -> np.ndarray:
    """Fixed decimals (>= 3) enough to keep the times strictly increasing after rounding."""
    for digits in range(3, 13):
        if (np.diff(np.round(t, digits)) > 0).all():
            break
    else:
        return np.array([repr(v) for v in t.tolist()], dtype=object)
    return np.array([f"{v:.{digits}f}" for v in t.tolist()], dtype=object)
