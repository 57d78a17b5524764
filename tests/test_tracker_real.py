"""The Tracker reader on more real exports (tests/data/tracker-real, see SOURCES.md) and on the
layouts real files showed that it used to refuse or misreport.

Every real file is checked against an independent, layout-specific reading written out here
(split on the one delimiter that file uses, replace its decimal comma and its minus sign):
every number, every empty cell (NaN, never 0) and every name."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from identification.tracker import TrackerFormatError, read_tracker

REAL = Path(__file__).parent / "data" / "tracker-real"


def reference(path: Path, skip: int, delim: str | None, decimal: str = ".") -> np.ndarray:
    """Rows below ``skip`` header lines as floats (NaN for empty cells), the plain way."""
    text = path.read_text(encoding="utf-8")
    rows = []
    for line in text.splitlines()[skip:]:
        if not line.strip():
            continue
        cells = line.split(delim)
        row = []
        for c in cells:
            c = c.strip().replace("\u2212", "-")
            if decimal == ",":
                c = c.replace(",", ".")
            row.append(float(c) if c else math.nan)
        rows.append(row)
    width = max(len(r) for r in rows)
    return np.array([r + [math.nan] * (width - len(r)) for r in rows])


def values(df: pd.DataFrame) -> np.ndarray:
    return np.column_stack([df.index.to_numpy(), df.to_numpy()])


def same(a: np.ndarray, b: np.ndarray) -> None:
    """Equal numbers, NaN exactly where NaN (an empty cell is never read as 0)."""
    assert a.shape == b.shape, (a.shape, b.shape)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])


def columns(df):
    return list(df.columns)


# ---------------------------------------------------------------------------- real exports
def test_old_exporter_tab_decimal_comma_unicode_minus():
    path = REAL / "paul673-fysikklab-ball-1.txt"
    df = read_tracker(path)
    assert columns(df) == [("mass_A", "x"), ("mass_A", "y")]
    same(values(df), reference(path, 2, "\t", ","))
    assert df.shape == (44, 2)
    assert df.iloc[0].tolist() == [5.426e-3, 0.407]  # "5,426E−3" (U+2212) and "0,407"
    assert df.index[-1] == 1.433 and df.iloc[-1].tolist() == [1.397, 0.323]


def test_names_only_trailing_tab_and_a_missing_frame():
    path = REAL / "qiudylan-me200-workshop6-trackerdata.txt"
    df = read_tracker(path)
    stem = "qiudylan-me200-workshop6-trackerdata"
    assert columns(df) == [(stem, "x"), (stem, "y")]
    same(values(df), reference(path, 1, "\t"))
    assert df.shape == (28, 2)
    assert df.iloc[0].tolist() == [0.0, 1.678]
    # frame 0.634 is missing in the file: the reader keeps the gap, it invents no row
    t = df.index.to_numpy()
    assert 0.634 not in t and (0.601 in t and 0.667 in t)
    assert df.index[-1] == 0.934 and df.iloc[-1].tolist() == [1.107, 0.640]


def test_old_exporter_semicolon_decimal_comma_crlf_with_gaps():
    path = REAL / "andreashaaversen-fysikklab-ringtabell1.txt"
    assert b"\r\n" in path.read_bytes()  # a Windows file
    df = read_tracker(path)
    assert columns(df) == [("ring", "x"), ("ring", "y"), ("ring", "v")]
    same(values(df), reference(path, 2, ";", ","))
    assert df.index.tolist() == [1.532936768, 1.566259065, 1.599581362]
    assert df["ring"]["x"].tolist() == [136.3274705, 140.7416727, 144.9757033]
    v = df["ring"]["v"].to_numpy()
    assert np.isnan(v[0]) and v[1] == 131.3409674 and np.isnan(v[2])


def test_old_exporter_named_track_formatted_numbers():
    path = REAL / "fredrbus-fysikklab-txy-1.txt"
    df = read_tracker(path)
    assert columns(df) == [("kule", "x"), ("kule", "y")]
    same(values(df), reference(path, 2, "\t"))
    assert df.shape == (34, 2) and df.iloc[0].tolist() == [-1.791e-2, 0.413]


def test_old_exporter_single_space_delimiter_no_final_newline():
    path = REAL / "borgeilseth-fysikk-lab-tracker-data-fil.txt"
    assert not path.read_bytes().endswith(b"\n")
    df = read_tracker(path)
    assert columns(df) == [("mass_A", "x"), ("mass_A", "y"), ("mass_A", "v")]
    same(values(df), reference(path, 2, " "))
    assert df.shape == (42, 3)
    assert df.iloc[0].tolist() == [0.001, 0.427, 0.0]  # the file's own "0"
    assert df.index[-1] == 1.370 and df.iloc[-1].tolist() == [1.406, 0.237, 1.666]


def test_new_exporter_comma_track_row_trailing_cells_blank_end():
    path = REAL / "eirik-ms-tfy4115-vid4.txt"
    assert path.read_text().endswith("\n\n")
    df = read_tracker(path)
    assert columns(df) == [("mass A", "x"), ("mass A", "y"), ("mass A", "v")]
    same(values(df), reference(path, 2, ","))
    assert df.shape == (46, 3)
    first = df.iloc[0]
    assert first.iloc[:2].tolist() == [-7.727953e-3, 2.940949e-1] and np.isnan(first.iloc[2])
    assert df.iloc[1:].notna().all().all()
    assert df.index[-1] == 1.5 and df.iloc[-1].tolist() == [1.376911, 1.262496e-1, 1.358282]


def test_multi_track_with_comma_as_delimiter_and_decimal_comma():
    """Tracker in a comma-decimal locale with the comma delimiter writes '0,000000E0,−1,5...':
    read pairwise (full precision is unambiguous), checked against the author's own
    decimal-point conversion of the same data in the same repository."""
    df = read_tracker(REAL / "nikolai-kollisjon-2d-resultatkollisjon1.txt")
    assert columns(df) == [("mass A", "x"), ("mass A", "y"), ("mass B", "x"), ("mass B", "y")]
    converted = REAL / "nikolai-kollisjon-2d-resultatkollisjon1.csv"
    same(values(df), reference(converted, 0, ";"))
    assert df.shape == (86, 4)
    assert df.iloc[0].tolist() == [-15.55276, 5.589096, 1.951482, 3.222215]
    assert df.index[-1] == 0.85 and df.iloc[-1].tolist() == [
        1.973088,
        19.28557,
        32.48138,
        -7.804752,
    ]
    # the same numbers, headerless with ';' (the author's converted file) read on its own
    alone = read_tracker(converted)
    stem = converted.stem
    assert columns(alone) == [(stem, f"c{j}") for j in range(1, 5)]
    same(values(alone), values(df))


def test_real_export_without_a_time_column_is_refused_at_its_names():
    path = REAL / "fredrbus-fysikklab-y-fast.txt"  # "bane" / "x  y": the t column was off
    with pytest.raises(TrackerFormatError, match=r"y-fast\.txt: line 2: column names x, y but no "):
        read_tracker(path)


# ---------------------------------------------------------------- layouts once refused
def _write(tmp_path, text, name="trial.txt"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_names_aligned_with_spaces_over_tab_delimited_rows(tmp_path):
    for header in ("t       x       y", "t x y", "  t   x   y  "):
        path = _write(tmp_path, f"mass_A\n{header}\n0.0\t1.5\t2.5\n0.1\t\t3.5\n")
        df = read_tracker(path)
        assert columns(df) == [("mass_A", "x"), ("mass_A", "y")], header
        assert df.index.tolist() == [0.0, 0.1]
        assert df["mass_A"]["y"].tolist() == [2.5, 3.5] and np.isnan(df["mass_A"]["x"].iloc[1])
    names_only = read_tracker(_write(tmp_path, "t     x\n0\t1\n1\t2\n", "n.txt"))
    assert columns(names_only) == [("n", "x")]


def test_blank_lines_before_the_column_names(tmp_path):
    cases = {
        "\nt\tx\n0\t1\n1\t2\n": [("trial", "x")],
        "\n\n\tmass A\t\t\nt\tx\ty\t\n0\t1\t2\n": [("mass A", "x"), ("mass A", "y")],
        "mass_A\n\nt\tx\n0\t1\n": [("mass_A", "x")],
        "#multi:\n\n\tA\t\tB\t\nt\tx\ty\tx\ty\t\n0\t1\t2\t3\t4\n": [
            ("A", "x"),
            ("A", "y"),
            ("B", "x"),
            ("B", "y"),
        ],
    }
    for text, want in cases.items():
        assert columns(read_tracker(_write(tmp_path, text))) == want, repr(text)
    # line numbers in messages still count the blank lines
    with pytest.raises(TrackerFormatError, match=r"line 4: non-numeric cell 'abc'"):
        read_tracker(_write(tmp_path, "\n\nt\tx\n0\tabc\n"))


def test_messages_show_plain_numbers_not_numpy_reprs(tmp_path):
    with pytest.raises(TrackerFormatError) as err:
        read_tracker(_write(tmp_path, "t\tx\n10.0\t1\n10.0\t2\n"))
    assert "duplicate time: 10.0 after 10.0" in str(err.value)
    assert "np." not in str(err.value) and "float64" not in str(err.value)
    with pytest.raises(TrackerFormatError, match=r"time goes backwards: 0\.5 after 1\.0"):
        read_tracker(_write(tmp_path, "t\tx\n1.0\t1\n0.5\t2\n"))


def test_times_repeating_because_they_were_rounded_are_explained(tmp_path):
    # 240 Hz frames around t = 10 s written with 3 significant figures: 9.94, 9.94, ... 10, 10
    t = np.arange(2385, 2410) / 240.0
    rows = "".join(f"{v:.3g}\t{i}\n" for i, v in enumerate(t))
    with pytest.raises(TrackerFormatError) as err:
        read_tracker(_write(tmp_path, "t\tx\n" + rows))
    msg = str(err.value)
    assert "line 3: duplicate time: 9.94 after 9.94" in msg
    assert "rounded to 3 significant figures" in msg
    assert "too few to tell neighbouring frames apart" in msg and "more digits" in msg
    # ... or to 2 decimal places
    rows = "".join(f"{v:.2f}\t{i}\n" for i, v in enumerate(t))
    with pytest.raises(TrackerFormatError, match="rounded to 2 decimal places"):
        read_tracker(_write(tmp_path, "t\tx\n" + rows))
    # a genuine duplicate in full-precision times is not blamed on rounding
    with pytest.raises(TrackerFormatError) as err:
        read_tracker(_write(tmp_path, "t\tx\n0.1234567\t1\n0.1234567\t2\n0.2345678\t3\n"))
    assert "duplicate time" in str(err.value) and "rounded" not in str(err.value)
    # nor is one in coarse times whose frames are far apart (a copy-paste slip)
    with pytest.raises(TrackerFormatError) as err:
        read_tracker(_write(tmp_path, "t\tx\n0.5\t1\n1.5\t2\n1.5\t3\n2.5\t4\n"))
    assert "duplicate time: 1.5 after 1.5" in str(err.value) and "rounded" not in str(err.value)


def test_headerless_duplicate_time_is_reported_not_a_missing_column(tmp_path):
    """The case hypothesis found: space-delimited, headerless, every value empty ('0.0 '). The
    tab candidate saw one column and 'no data columns'; the space candidate saw the real two
    and the duplicate time. The reader now prefers the candidate that saw more columns."""
    err = pytest.raises(TrackerFormatError, read_tracker, _write(tmp_path, "0.0 \n0.0 \n"))
    assert "line 2: duplicate time: 0.0 after 0.0" in str(err.value)


def test_comma_comma_is_read_only_when_unambiguous(tmp_path):
    ok = read_tracker(_write(tmp_path, "t,x,\n0,000000E0,1,500000E0\n1,000000E\u22122,,\n"))
    assert ok.index.tolist() == [0.0, 0.01]
    assert ok.iloc[0, 0] == 1.5 and np.isnan(ok.iloc[1, 0])
    # "as formatted" numbers with both commas cannot be split: refused, not guessed
    with pytest.raises(TrackerFormatError):
        read_tracker(_write(tmp_path, "t,x,y\n0,033,0,5,1\n"))
