"""Tests for identification.tracker: real exports, every layout by hand, errors."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from identification.tracker import TrackerFormatError, read_tracker, write_tracker

REAL = Path(__file__).parent / "data" / "tracker-real"


def _write(tmp_path: Path, text: str | bytes, name: str = "trial.txt") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return path


def _check_shape(df: pd.DataFrame) -> None:
    assert df.index.name == "t"
    assert df.index.dtype == np.float64
    assert list(df.columns.names) == ["track", "variable"]
    assert all(dt == np.float64 for dt in df.dtypes)
    assert df.index.is_monotonic_increasing and df.index.is_unique


# ------------------------------------------------------------------------------ real fixtures


def test_real_new_exporter_tab_mass_a():
    df = read_tracker(REAL / "qiudylan-me200-finaldata1.txt")
    _check_shape(df)
    assert df.shape == (241, 6)
    assert list(df.columns) == [("mass A", v) for v in ["x", "y", "vx", "vy", "ax", "ay"]]
    first = df.iloc[0]
    assert df.index[0] == 0.0
    assert first["mass A", "x"] == 1.349e-30 and first["mass A", "y"] == 5.428e-30
    assert first["mass A", "vx"] == 0.0
    assert np.isnan(first["mass A", "ax"]) and np.isnan(first["mass A", "ay"])
    # this stored version was hand-edited by its author: zeros written as cells stay zeros
    assert (df.loc[0.033] == 0.0).all()
    assert df.loc[2.733, ("mass A", "vx")] == 0.0  # the file says "00"
    row = df.loc[2.6, "mass A"]
    assert row["x"] == 0.0 and np.isnan(row["y"]) and row["vx"] == 0.0
    assert row[["vy", "ax", "ay"]].isna().all()
    assert df.loc[0.133, ("mass A", "vx")] == pytest.approx(9.066e-2)
    assert df.index[-1] == 8.0
    last = df.iloc[-1]["mass A"]
    assert last["x"] == 1.646e-2 and last["y"] == -9.682e-3
    assert last[["vx", "vy", "ax", "ay"]].isna().all()
    assert df.loc[6.4, ("mass A", "ax")] == 1.582e-13


def test_real_data_table_copy_mass_c():
    df = read_tracker(REAL / "qiudylan-me200-workshop2data.txt")
    _check_shape(df)
    assert df.shape == (99, 2)
    assert list(df.columns) == [("mass_C", "x"), ("mass_C", "y")]
    assert df.index[0] == 0.0 and df.index[-1] == 4.9
    assert df.iloc[0].tolist() == [-1.526316e-1, 2.315789e-2]
    assert df.iloc[-1].tolist() == [-1.861719e-3, 2.526967e-2]
    assert np.allclose(np.diff(df.index), 0.05)
    assert not df.isna().any().any()


def test_real_comma_names_only_trailing_empty_cell():
    path = REAL / "eirik-ms-tfy4115-vid3.txt"
    df = read_tracker(path)
    _check_shape(df)
    # this stored version has no track row: the track is named after the file
    assert list(df.columns) == [("eirik-ms-tfy4115-vid3", v) for v in ["x", "y", "v"]]
    assert df.shape == (47, 3)
    s = df["eirik-ms-tfy4115-vid3"]
    assert s.iloc[0]["x"] == -1.162070e-2 and s.iloc[0]["y"] == 2.957976e-1
    assert np.isnan(s.iloc[0]["v"])  # "2.957976E-1," : empty last cell
    assert s.iloc[1].tolist() == [-9.961481e-3, 2.958139e-1, 4.790998e-2]
    assert df.index[-1] == 1.533333 and s.iloc[-1]["v"] == 1.363672
    assert s.iloc[1:].notna().all().all()


def test_real_old_exporter_semicolon_decimal_comma():
    df = read_tracker(REAL / "sigurdo-fysikklab-klipp0.csv")
    _check_shape(df)
    assert df.shape == (4143, 4)
    assert list(df.columns) == [("mass_A", v) for v in ["x", "y", "v", "a"]]
    s = df["mass_A"]
    assert df.index[0] == 0.0 and df.index[1] == 0.01 and df.index[-1] == 41.42
    assert s.iloc[0]["x"] == 1.864874133e-1 and s.iloc[0]["y"] == 2.815570080e-1
    assert s.iloc[0][["v", "a"]].isna().all()
    assert s.iloc[1]["v"] == 5.808601595e-1 and np.isnan(s.iloc[1]["a"])
    assert s.iloc[2]["a"] == 4.859545219
    assert s.iloc[-1]["x"] == 7.211289313e-1 and s.iloc[-1][["v", "a"]].isna().all()
    assert s.loc[41.39, "v"] == 4.271317751e-4
    assert s["x"].notna().all()


# ------------------------------------------------------------------------------ layouts by hand

NEW_EXAMPLE = (
    "\tmass A\t\t\t\n"
    "t\tx\ty\tframe\t\n"
    "0.000\t4.818E-3\t-1.606E-3\t0\n"
    "0.004\t\t\t1\n"
    "0.008\t5.002E-3\t-1.522E-3\t2\n"
)


def test_new_exporter_example(tmp_path):
    df = read_tracker(_write(tmp_path, NEW_EXAMPLE))
    _check_shape(df)
    assert list(df.columns) == [("mass A", "x"), ("mass A", "y"), ("mass A", "frame")]
    assert df.index.tolist() == [0.0, 0.004, 0.008]
    assert df.loc[0.0].tolist() == [4.818e-3, -1.606e-3, 0.0]
    assert np.isnan(df.loc[0.004, ("mass A", "x")]) and np.isnan(df.loc[0.004, ("mass A", "y")])
    assert df.loc[0.004, ("mass A", "frame")] == 1.0


@pytest.mark.parametrize("delim", ["\t", ",", ";", " "])
def test_new_exporter_each_delimiter(tmp_path, delim):
    name = "massA" if delim == " " else "mass A"
    text = NEW_EXAMPLE.replace("mass A", name).replace("\t", delim)
    df = read_tracker(_write(tmp_path, text))
    assert list(df.columns.get_level_values(0)) == [name] * 3
    assert df.loc[0.008].tolist() == [5.002e-3, -1.522e-3, 2.0]
    assert df.loc[0.004].isna().tolist() == [True, True, False]


def test_bom_crlf_blank_lines_at_end(tmp_path):
    text = "\ufeff" + NEW_EXAMPLE.replace("\n", "\r\n") + "\r\n\r\n  \r\n"
    df = read_tracker(_write(tmp_path, text))
    assert list(df.columns)[0] == ("mass A", "x")
    assert df.shape == (3, 3)


def test_lone_cr_line_endings(tmp_path):
    df = read_tracker(_write(tmp_path, NEW_EXAMPLE.replace("\n", "\r")))
    assert df.shape == (3, 3)


def test_unicode_minus_and_greek_names(tmp_path):
    text = "\tpendulum\t\t\t\nt\tθ\tω\tα\t\n0.000\t\u22121.5E\u22122\t2.5\t\u22123\n0.1\t1\t\t\n"
    df = read_tracker(_write(tmp_path, text))
    assert list(df.columns) == [("pendulum", "θ"), ("pendulum", "ω"), ("pendulum", "α")]
    assert df.loc[0.0].tolist() == [-1.5e-2, 2.5, -3.0]
    assert df.loc[0.1].isna().tolist() == [False, True, True]


def test_old_exporter_semicolon_decimal_comma(tmp_path):
    text = "mass_A\nt;x;y\n0,000000000E0;1,864874133E-1;2,815570080E-1\n1,0E-2;;−2,5\n"
    df = read_tracker(_write(tmp_path, text))
    assert list(df.columns) == [("mass_A", "x"), ("mass_A", "y")]
    assert df.index.tolist() == [0.0, 0.01]
    assert df.iloc[0].tolist() == [1.864874133e-1, 2.815570080e-1]
    assert np.isnan(df.iloc[1, 0]) and df.iloc[1, 1] == -2.5


def test_tab_decimal_comma(tmp_path):
    text = "\tmass A\t\t\nt\tx\ty\t\n0,0\t1,5\t−2,25E−1\n0,5\t3\t\n"
    df = read_tracker(_write(tmp_path, text))
    assert df.loc[0.0].tolist() == [1.5, -0.225]
    assert df.loc[0.5, ("mass A", "x")] == 3.0 and np.isnan(df.loc[0.5, ("mass A", "y")])


def test_multi_two_tracks_shared_time(tmp_path):
    text = (
        "#multi:\n"
        "\tbody\t\ttoe\t\t\n"
        "t\tx\ty\tx\ty\t\n"
        "0.000\t0.1021\t0.2017\t0.1019\t0.1050\n"
        "0.004\t\t\t0.1022\t\n"
        "0.008\t0.1030\t0.2000\t\t\t\n"
    )
    df = read_tracker(_write(tmp_path, text))
    _check_shape(df)
    assert list(df.columns) == [("body", "x"), ("body", "y"), ("toe", "x"), ("toe", "y")]
    assert df.loc[0.0].tolist() == [0.1021, 0.2017, 0.1019, 0.1050]
    assert df.loc[0.004].isna().tolist() == [True, True, False, True]
    assert df["toe"].loc[0.008].isna().all()
    assert df.loc[0.008, ("body", "x")] == 0.1030


def test_table_copy_with_and_without_tab(tmp_path):
    for first in ("\tmass_C", "mass_C"):
        text = f"{first}\nt\tx\ty\n0.000000E0\t-1.526316E-1\t2.315789E-2\n5.0E-2\t1\t2\n"
        df = read_tracker(_write(tmp_path, text))
        assert list(df.columns) == [("mass_C", "x"), ("mass_C", "y")]
        assert df.iloc[0].tolist() == [-1.526316e-1, 2.315789e-2]


def test_headerless_names_t_c1_c2(tmp_path):
    text = "0.0\t1.0\t2.0\n0.1\t\t3.0\n0.2\n"
    df = read_tracker(_write(tmp_path, text, "clip7.txt"))
    assert list(df.columns) == [("clip7", "c1"), ("clip7", "c2")]
    assert df.loc[0.1].isna().tolist() == [True, False]
    assert df.loc[0.2].isna().all()  # a time-only row: NaN, never 0


def test_names_only_and_aligned_with_spaces(tmp_path):
    df = read_tracker(_write(tmp_path, "t x y\n0 1 2\n1 3 4\n", "a.txt"))
    assert list(df.columns) == [("a", "x"), ("a", "y")]
    aligned = "    t        x        y\n0.000   0.1021   0.2017\n0.004   0.1030  -0.2000\n"
    df = read_tracker(_write(tmp_path, aligned, "b.txt"))
    assert list(df.columns) == [("b", "x"), ("b", "y")]
    assert df.loc[0.004].tolist() == [0.1030, -0.2]
    comma_spaces = "t, x, y\n0.0, 1.0, 2.0\n0.5, , 3.0\n"
    df = read_tracker(_write(tmp_path, comma_spaces, "c.txt"))
    assert df.loc[0.5].isna().tolist() == [True, False]


def test_several_tracks_each_with_own_time(tmp_path):
    text = (
        "mass A\t\t\tmass B\t\n"
        "t\tx\ty\tt\tx\n"
        "0.0\t1\t2\t0.05\t10\n"
        "0.1\t3\t\t0.15\t11\n"
        "0.2\t5\t6\t\t\n"
    )
    df = read_tracker(_write(tmp_path, text))
    _check_shape(df)
    assert list(df.columns) == [("mass A", "x"), ("mass A", "y"), ("mass B", "x")]
    assert df.index.tolist() == [0.0, 0.05, 0.1, 0.15, 0.2]
    assert df["mass A"].loc[0.05].isna().all()
    assert df.loc[0.05, ("mass B", "x")] == 10.0
    assert np.isnan(df.loc[0.1, ("mass A", "y")])
    assert np.isnan(df.loc[0.2, ("mass B", "x")])
    # without a track row the tracks are numbered after the file
    df = read_tracker(_write(tmp_path, "t,x,t,x\n0,1,0.5,2\n1,3,,\n", "run.csv"))
    assert list(df.columns) == [("run 1", "x"), ("run 2", "x")]
    assert df.index.tolist() == [0.0, 0.5, 1.0]


def test_time_only_rows_are_nan_never_zero(tmp_path):
    text = "\tm\t\t\nt\tx\ty\t\n0.0\t1\t1\n0.1\n0.2\t\t\n0.3\t\t\t\n0.4\t2\t2\n"
    df = read_tracker(_write(tmp_path, text))
    assert df.loc[[0.1, 0.2, 0.3]].isna().all().all()
    assert (df.fillna(-1) != 0).all().all()


def test_e_notation_variants_and_nan_text(tmp_path):
    text = "t\tx\n0\t1.352E3\n1\t-1.526316E-1\n2\t4.818e-3\n3\t.5\n4\t+2.\n5\tNaN\n"
    df = read_tracker(_write(tmp_path, text))
    assert df.iloc[:5, 0].tolist() == [1352.0, -0.1526316, 4.818e-3, 0.5, 2.0]
    assert np.isnan(df.iloc[5, 0])


# ------------------------------------------------------------------------------ errors


def _raises(path: Path, line: int | None, what: str) -> TrackerFormatError:
    pattern = re.escape(path.name) + ".*" + (rf"line {line}\b.*" if line else "") + what
    with pytest.raises(TrackerFormatError, match=pattern) as info:
        read_tracker(path)
    return info.value


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        ("", 1, "empty"),
        ("\n\n  \n", 1, "empty"),
        ("\tmass A\t\t\nt\tx\ty\t\n", 3, "no data rows"),
        ("#multi:\n", 2, "no header"),
        ("\tmass A\t\t\nt\tx\ty\t\n0.0\t1\t2\n0.1\tabc\t2\n", 4, "non-numeric cell 'abc'"),
        ("t;x;y\n0,0;1,0;2,0\n0,1;1,5;x2\n", 3, "non-numeric"),
        ("t\tx\ty\n0\t1\t2\n1\t1\t2\t3\n", 3, "4 cells but the header names 3"),
        ("t\tx\n0\t1\n0\t2\n", 3, "duplicate time"),
        ("t\tx\n0\t1\n2\t2\n1\t3\n", 4, "backwards"),
        ("t\tx\n0\t1\n\t2\n", 3, "no time"),
        ("t\tx\n0\t1\n\n1\t2\n", 3, "blank line"),
        ("mass_A\nx\ty\n1\t2\n", 2, "column names x, y but no time column 't' first"),
        ("hello world\n", 1, "starting with 't'"),
        ("t\n0\n1\n", 1, "no data columns"),
        ("t\tx\tx\n0\t1\t2\n", 1, "duplicate column 'x'"),
        ("t\tx\t\ty\n0\t1\t2\t3\n", 1, "empty column name"),
        ("t\tx\n0\t1e400\n", 2, "non-finite"),
        ("t\tx\n0\tinf\n", 2, "non-numeric"),
        ("t\tx\n0\t1_000\n", 2, "non-numeric"),
        ("t\tx\n0\t0x10\n", 2, "non-numeric"),
        ("t;x\n0;1.5,2\n", 2, "non-numeric"),
        ("\tA\t\t\tB\nt\tx\ty\tz\n0\t1\t2\t3\n", 1, "beyond the last column"),
        ("A\t\tB\t\nt\tx\ty\tz\n0\t1\t2\t3\n", 1, "not above the first data column"),
        ("A\nt\tx\tt\tx\n0\t1\t0\t1\n", 1, "one track name but 2 time columns"),
    ],
)
def test_format_errors(tmp_path, text, line, what):
    _raises(_write(tmp_path, text, "bad-file.txt"), line, what)


def test_binary_and_encoding_errors(tmp_path):
    _raises(_write(tmp_path, b"t\tx\n0\t1\n\x00\x01\x02", "bin.dat"), 3, "NUL")
    _raises(_write(tmp_path, b"t\tx\n0\t1\n1\t\xff\xfe\n", "latin.txt"), 3, "not UTF-8")
    _raises(_write(tmp_path, "t\tx\n0\t1\x07\n", "ctl.txt"), 2, "control character")
    _raises(_write(tmp_path, bytes(range(256)) * 3, "noise.bin"), None, "")


def test_error_message_names_file_and_line(tmp_path):
    path = _write(tmp_path, NEW_EXAMPLE.replace("5.002E-3", "5.0O2E-3"), "trial_07.txt")
    err = _raises(path, 5, "non-numeric cell '5.0O2E-3' in column 2 \\(x\\)")
    assert isinstance(err, ValueError)
    assert str(path) in str(err)


def test_missing_file_is_not_a_format_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="Tracker file not found.*nope.txt"):
        read_tracker(tmp_path / "nope.txt")


# ------------------------------------------------------------------------------ writer


def _frame(tracks: dict[str, dict[str, list[float]]], t: list[float]) -> pd.DataFrame:
    cols, data = [], []
    for track, vs in tracks.items():
        for v, values in vs.items():
            cols.append((track, v))
            data.append(values)
    return pd.DataFrame(
        np.array(data, dtype=float).T,
        index=pd.Index(t, dtype=float, name="t"),
        columns=pd.MultiIndex.from_tuples(cols, names=["track", "variable"]),
    )


NAN = math.nan
SAMPLE = _frame(
    {"mass A": {"x": [4.818e-3, NAN, 1352.0], "y": [-0.1526316, NAN, NAN]}}, [0, 0.004, 0.008]
)


def test_write_new_layout_matches_tracker(tmp_path):
    write_tracker(tmp_path / "a.txt", SAMPLE)
    assert (tmp_path / "a.txt").read_text() == (
        "\tmass A\t\t\n"
        "t\tx\ty\t\n"
        "0.000000E0\t4.818000E-3\t-1.526316E-1\n"
        "4.000000E-3\t\t\n"
        "8.000000E-3\t1.352000E3\t\n"
    )
    two = pd.concat({"body": SAMPLE["mass A"], "toe": SAMPLE["mass A"]}, axis=1)
    two.columns.names = ["track", "variable"]
    write_tracker(tmp_path / "b.txt", two, number_format="formatted")
    text = (tmp_path / "b.txt").read_text()
    assert text.splitlines()[:4] == [
        "#multi:",
        "\tbody\t\ttoe\t\t",
        "t\tx\ty\tx\ty\t",
        "0.000\t4.818E-3\t-0.153\t4.818E-3\t-0.153",
    ]
    assert text.splitlines()[3 + 2] == "0.008\t1.352E3\t\t1.352E3\t"
    pd.testing.assert_frame_equal(
        read_tracker(tmp_path / "b.txt").iloc[:, :1], two.iloc[:, :1], rtol=1e-3
    )


def test_write_old_table_names_only_headerless(tmp_path):
    write_tracker(
        tmp_path / "o.csv",
        SAMPLE,
        layout="old",
        delimiter=";",
        decimal=",",
        number_format="repr",
        minus="\u2212",
        bom=True,
        newline="\r\n",
    )
    raw = (tmp_path / "o.csv").read_bytes()
    assert raw.startswith(b"\xef\xbb\xbfmass_A\r\nt;x;y\r\n0,0;0,004818;\xe2\x88\x920,1526316\r\n")
    back = read_tracker(tmp_path / "o.csv")
    assert list(back.columns) == [("mass_A", "x"), ("mass_A", "y")]
    np.testing.assert_array_equal(back.to_numpy(), SAMPLE.to_numpy())
    write_tracker(tmp_path / "t.txt", SAMPLE, layout="table")
    assert (tmp_path / "t.txt").read_text().startswith("\tmass_A\nt\tx\ty\n")
    write_tracker(tmp_path / "n.txt", SAMPLE, layout="names-only", delimiter=",")
    assert (tmp_path / "n.txt").read_text().startswith("t,x,y\n0.000000E0,")
    assert list(read_tracker(tmp_path / "n.txt").columns) == [("n", "x"), ("n", "y")]
    write_tracker(tmp_path / "h.txt", SAMPLE, layout="headerless", delimiter=" ")
    assert (tmp_path / "h.txt").read_text().splitlines()[1] == "4.000000E-3  "
    assert list(read_tracker(tmp_path / "h.txt").columns) == [("h", "c1"), ("h", "c2")]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"layout": "fancy"},
        {"number_format": "short"},
        {"delimiter": "|"},
        {"delimiter": ",", "decimal": ","},
        {"delimiter": " ", "decimal": ","},
        {"minus": "~"},
        {"newline": "\n\n"},
        {"delimiter": " "},  # "mass A" has a space
    ],
)
def test_write_rejects_bad_arguments(tmp_path, kwargs):
    with pytest.raises(ValueError):
        write_tracker(tmp_path / "x.txt", SAMPLE, **kwargs)


def test_write_rejects_bad_frames(tmp_path):
    two = pd.concat({"a": SAMPLE["mass A"], "b": SAMPLE["mass A"]}, axis=1)
    for layout in ("old", "table", "names-only", "headerless"):
        with pytest.raises(ValueError, match="one track"):
            write_tracker(tmp_path / "x.txt", two, layout=layout)
    bad_t = SAMPLE.copy()
    bad_t.index = pd.Index([0.0, 0.0, 1.0], name="t")
    with pytest.raises(ValueError, match="increasing"):
        write_tracker(tmp_path / "x.txt", bad_t)
    inf = SAMPLE.copy()
    inf.iloc[0, 0] = np.inf
    with pytest.raises(ValueError, match="finite"):
        write_tracker(tmp_path / "x.txt", inf)
    with pytest.raises(ValueError, match="'t'"):
        write_tracker(tmp_path / "x.txt", _frame({"a": {"t": [1.0]}}, [0.0]))
    with pytest.raises(ValueError, match="no rows"):
        write_tracker(tmp_path / "x.txt", SAMPLE.iloc[:0])


def test_full_format_exponents(tmp_path):
    frame = _frame({"m": {"x": [0.0, -0.1526316, 123456.0, 1e-300, -9.9999999]}}, [0, 1, 2, 3, 4])
    write_tracker(tmp_path / "f.txt", frame, layout="headerless")
    cells = [line.split("\t")[1] for line in (tmp_path / "f.txt").read_text().splitlines()]
    assert cells == ["0.000000E0", "-1.526316E-1", "1.234560E5", "1.000000E-300", "-1.000000E1"]


def test_formatted_numbers_look_like_tracker(tmp_path):
    values = [0.0, 4.818e-3, 0.385, 1352.0, -34.91, -775.2, 6.605, 10.75, -2.082e3, 0.1234]
    frame = _frame({"m": {"x": values}}, list(range(len(values))))
    write_tracker(tmp_path / "f.txt", frame, layout="headerless", number_format="formatted")
    cells = [line.split("\t")[1] for line in (tmp_path / "f.txt").read_text().splitlines()]
    assert cells == [
        "0.000",
        "4.818E-3",
        "0.385",
        "1.352E3",
        "-34.91",
        "-775.2",
        "6.605",
        "10.75",
        "-2.082E3",
        "0.123",
    ]
    # 240 Hz times keep enough decimals to stay strictly increasing
    t = np.arange(30) / 1000.0 + 100.0
    frame = _frame({"m": {"x": list(t)}}, list(t))
    write_tracker(tmp_path / "g.txt", frame, number_format="formatted")
    assert read_tracker(tmp_path / "g.txt").index.is_unique


def test_space_delimiter_single_spaces_hold_empty_cells(tmp_path):
    # a single-spaced header: one space is one delimiter, two spaces an empty cell
    df = read_tracker(_write(tmp_path, "t x y\n0 1 2\n1  3\n2 4 \n", "s.txt"))
    assert df.loc[1.0].isna().tolist() == [True, False]
    assert df.loc[1.0, ("s", "y")] == 3.0
    assert df.loc[2.0].isna().tolist() == [False, True]


def test_headerless_aligned_with_spaces(tmp_path):
    text = "0.000   0.1021  -0.2017\n0.004   0.1030   0.2000\n0.008  -0.1040   0.2010\n"
    df = read_tracker(_write(tmp_path, text, "al.txt"))
    assert list(df.columns) == [("al", "c1"), ("al", "c2")]
    assert df.loc[0.008].tolist() == [-0.1040, 0.2010]


def test_aligned_row_with_a_gap_is_an_error(tmp_path):
    # with aligned columns a short row cannot say which cell is empty
    text = "t      x      y\n0.0    1.0    2.0\n0.1           3.0\n"
    _raises(_write(tmp_path, text, "gap.txt"), 3, "space-aligned")
