"""Property tests for identification.tracker: exact round trips and garbage handling.

Derandomized (the same examples on every run, so CI is deterministic); a wider random search
is run by hand when the reader changes."""

from __future__ import annotations

import math
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from identification.tracker import TrackerFormatError, read_tracker, write_tracker

SETTINGS = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
# Unicode-ish names; no delimiters (tab , ;) since Tracker's own names never hold them
ALPHABET = "abcxyzXYZθωαβéøÅ中_-.0123456789\u2212"
LAYOUTS = ("new", "old", "table", "names-only", "headerless")
HEADER_LINES = {"new": 2, "old": 2, "table": 2, "names-only": 1, "headerless": 0}
STEM = "trial"


def names(spaces: bool):
    text = st.text(ALPHABET + (" " if spaces else ""), min_size=1, max_size=8)
    return text.filter(lambda s: s == s.strip() and s != "t")


@st.composite
def options(draw):
    layout = draw(st.sampled_from(LAYOUTS))
    delimiter = draw(st.sampled_from(["\t", ",", ";", " "]))
    decimal = draw(st.sampled_from([".", ","])) if delimiter in "\t;" else "."
    return {
        "layout": layout,
        "delimiter": delimiter,
        "decimal": decimal,
        "minus": draw(st.sampled_from(["-", "\u2212"])),
        "bom": draw(st.booleans()),
        "newline": draw(st.sampled_from(["\n", "\r\n", "\r"])),
    }


values = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(-10, 10, allow_nan=False),
    st.just(math.nan),
)
# "full"/"formatted" round to 7/4 digits: keep away from the overflow edge
rounded_values = st.one_of(st.floats(-1e300, 1e300), st.floats(-10, 10), st.just(math.nan))


@st.composite
def frames(draw, layout: str, delimiter: str, exact_times: bool = True):
    space_ok = delimiter != " "
    n_tracks = draw(st.integers(1, 3)) if layout == "new" else 1
    tracks = draw(
        st.lists(
            names(space_ok or layout in ("old", "table")),
            min_size=n_tracks,
            max_size=n_tracks,
            unique_by=lambda s: s.replace(" ", "_"),
        )
    )
    cols = []
    for track in tracks:
        nv = draw(st.integers(1, 5))
        for v in draw(st.lists(names(space_ok), min_size=nv, max_size=nv, unique=True)):
            cols.append((track, v))
    n = draw(st.integers(1, 50))
    if exact_times:
        t = sorted(
            draw(
                st.lists(
                    st.floats(allow_nan=False, allow_infinity=False),
                    min_size=n,
                    max_size=n,
                    unique=True,
                )
            )
        )
    else:
        steps = draw(st.lists(st.floats(1e-3, 1.0), min_size=n, max_size=n))
        t = list(np.cumsum(steps) + draw(st.floats(-10, 10)))
    data = np.array(
        draw(
            st.lists(
                st.lists(
                    values if exact_times else rounded_values,
                    min_size=len(cols),
                    max_size=len(cols),
                ),
                min_size=n,
                max_size=n,
            )
        ),
        dtype=float,
    ).reshape(n, len(cols))
    time_only = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    data[np.array(time_only)] = np.nan
    return pd.DataFrame(
        data,
        index=pd.Index(t, dtype="float64", name="t"),
        columns=pd.MultiIndex.from_tuples(cols, names=["track", "variable"]),
    )


def expected(frame: pd.DataFrame, layout: str) -> pd.DataFrame:
    """What read_tracker must give back for a frame written in ``layout``."""
    out = frame.copy()
    cols = list(out.columns)
    if layout in ("old", "table"):
        cols = [(tr.replace(" ", "_"), v) for tr, v in cols]
    elif layout == "names-only":
        cols = [(STEM, v) for _, v in cols]
    elif layout == "headerless":
        cols = [(STEM, f"c{j + 1}") for j in range(len(cols))]
    out.columns = pd.MultiIndex.from_tuples(cols, names=["track", "variable"])
    return out


@st.composite
def cases(draw, exact_times: bool = True):
    opts = draw(options())
    frame = draw(frames(opts["layout"], opts["delimiter"], exact_times))
    return opts, frame


def _path() -> Path:
    return Path(tempfile.mkdtemp()) / f"{STEM}.txt"


@SETTINGS
@given(cases())
def test_repr_round_trip_is_exact(case):
    opts, frame = case
    path = _path()
    write_tracker(path, frame, number_format="repr", **opts)
    back = read_tracker(path)
    pd.testing.assert_frame_equal(back, expected(frame, opts["layout"]), check_exact=True)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(cases(exact_times=False), st.sampled_from(["full", "formatted"]))
def test_full_and_formatted_round_trip_closely(case, number_format):
    opts, frame = case
    path = _path()
    write_tracker(path, frame, number_format=number_format, **opts)
    back = read_tracker(path)
    want = expected(frame, opts["layout"])
    assert list(back.columns) == list(want.columns)
    assert np.array_equal(np.isnan(back.to_numpy()), np.isnan(want.to_numpy()))
    if number_format == "full":  # 7 significant digits everywhere
        np.testing.assert_allclose(back.index, want.index, rtol=5.1e-7, atol=1e-300)
        rtol = 5.1e-7
    else:  # times with >= 3 decimals; values with ~4 significant digits (3 decimals < 1)
        np.testing.assert_allclose(back.index, want.index, rtol=0, atol=5.1e-4)
        rtol = 5.1e-3
    v, w = back.to_numpy(), want.to_numpy()
    ok = ~np.isnan(w)
    np.testing.assert_allclose(v[ok], w[ok], rtol=rtol, atol=1e-300)


def _lines(path: Path, newline: str) -> tuple[bytes, list[str]]:
    raw = path.read_bytes()
    bom = b"\xef\xbb\xbf" if raw.startswith(b"\xef\xbb\xbf") else b""
    return bom, raw[len(bom) :].decode("utf-8").split(newline)


def _save(path: Path, bom: bytes, lines: list[str], newline: str) -> None:
    path.write_bytes(bom + newline.join(lines).encode("utf-8"))


garbage_tokens = st.one_of(
    st.sampled_from(
        ["abc", "x1", "1.2.3", "--1", "1e", "e5", "0x10", "1_000", "inf", "#", "1,2,3"]
    ),
    st.text("abcdfghijklmopqrsuvwxyzθω#%$_", min_size=1, max_size=6).filter(
        lambda s: s.lower() != "nan"
    ),
)


@SETTINGS
@given(cases(), st.data())
def test_non_numeric_cell_is_reported_at_its_line(case, data):
    opts, frame = case
    token = data.draw(garbage_tokens)
    assume(opts["delimiter"] not in token and not (opts["decimal"] == "," and "," in token))
    path = _path()
    write_tracker(path, frame, number_format="repr", **opts)
    bom, lines = _lines(path, opts["newline"])
    first = HEADER_LINES[opts["layout"]] + (
        opts["layout"] == "new" and frame.columns.levshape[0] > 1
    )
    i = data.draw(st.integers(0, len(frame) - 1))
    j = data.draw(st.integers(0, frame.shape[1]))
    cells = lines[first + i].split(opts["delimiter"])
    cells[j] = token
    lines[first + i] = opts["delimiter"].join(cells)
    _save(path, bom, lines, opts["newline"])
    with pytest.raises(TrackerFormatError, match=rf"{STEM}\.txt: line {first + i + 1}:"):
        read_tracker(path)


@SETTINGS
@given(cases(), st.data())
def test_extra_cell_and_duplicate_time_are_reported_at_their_line(case, data):
    opts, frame = case
    layout = opts["layout"]
    path = _path()
    write_tracker(path, frame, number_format="repr", **opts)
    bom, lines = _lines(path, opts["newline"])
    first = HEADER_LINES[layout] + (layout == "new" and frame.columns.levshape[0] > 1)
    i = data.draw(st.integers(0, len(frame) - 1))
    d = opts["delimiter"]
    if layout != "headerless":
        bad = lines.copy()
        bad[first + i] += d + "7"
        _save(path, bom, bad, opts["newline"])
        with pytest.raises(TrackerFormatError, match=rf"line {first + i + 1}:.*cells"):
            read_tracker(path)
    if len(frame) > 1:
        k = data.draw(st.integers(1, len(frame) - 1))
        bad = lines.copy()
        row = bad[first + k].split(d)
        row[0] = bad[first + k - 1].split(d)[0]
        bad[first + k] = d.join(row)
        _save(path, bom, bad, opts["newline"])
        with pytest.raises(TrackerFormatError, match=rf"line {first + k + 1}: duplicate time"):
            read_tracker(path)


def _read_or_format_error(payload: bytes):
    path = _path()
    path.write_bytes(payload)
    try:
        return read_tracker(path)
    except TrackerFormatError as err:
        assert re.search(rf"{STEM}\.txt: line \d+: ", str(err)), str(err)
        return None


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.binary(max_size=400))
def test_random_bytes_raise_only_format_errors(payload):
    df = _read_or_format_error(payload)
    if df is not None:  # rare: the bytes happen to be a valid export
        assert df.index.is_monotonic_increasing and df.index.is_unique


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.text(max_size=300) | st.text("0123456789.,;\t -eE\u2212\nt xy", max_size=200))
def test_random_text_raises_only_format_errors(text):
    df = _read_or_format_error(text.encode("utf-8", "surrogatepass"))
    if df is not None:
        assert df.index.is_monotonic_increasing and df.index.is_unique
        assert all(dt == np.float64 for dt in df.dtypes)


@SETTINGS
@given(cases(), st.data())
def test_truncated_file_reads_a_prefix_or_raises(case, data):
    opts, frame = case
    path = _path()
    write_tracker(path, frame, number_format="repr", **opts)
    raw = path.read_bytes()
    cut = data.draw(st.integers(0, len(raw)))
    df = _read_or_format_error(raw[:cut])
    if df is not None:  # all rows but the (possibly cut) last one are intact
        want = expected(frame, opts["layout"])
        assert len(df) <= len(want)
        if opts["layout"] != "headerless":
            assert list(df.columns) == list(want.columns)
        else:
            assert df.shape[1] <= want.shape[1]
        pd.testing.assert_frame_equal(
            df.iloc[:-1], want.iloc[: len(df) - 1, : df.shape[1]], check_exact=True
        )
