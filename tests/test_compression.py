"""The leg-compression LUT p = f_p(theta_m, k_l): interpolation, inverse, files, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import PchipInterpolator

from firmware_bridge.compression import (
    CompressionMap,
    CompressionRangeError,
    CompressionTableError,
)
from firmware_bridge.spool import SpoolModel
from hasta_ctrl.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "data" / "compression" / "table.csv"
SPOOL = SpoolModel()
K_L = (3351.0, 4279.0, 5341.0)
THETA = np.linspace(0.04, 1.0, 49)


def _write(path: Path, rows, header="k_l,theta_m_rev,p_m") -> Path:
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return path


@pytest.fixture(scope="module")
def exact(tmp_path_factory) -> CompressionMap:
    """A LUT of the noise-free spool model (49 angles x 3 legs)."""
    rows = [
        (k, f"{t:.6f}", repr(SPOOL.compression_m(float(f"{t:.6f}"), k))) for k in K_L for t in THETA
    ]
    return CompressionMap.from_table(_write(tmp_path_factory.mktemp("lut") / "t.csv", rows))


def test_knot_form_is_scipys_pchip(exact):
    c = exact.curves[1]
    ref = PchipInterpolator(np.array(c.theta_m_rev), np.array(c.p_m))
    t = np.linspace(c.theta_m_rev[0], c.theta_m_rev[-1], 1001)
    assert np.max(np.abs(c.spline()(t) - ref(t))) < 1e-15


def test_interpolates_the_spool_model_between_knots_and_legs(exact):
    # Against the model the table was made from, off the knots and between the legs. The
    # linear blend across k_l is the larger error: the model goes as 1 / (k_t + k_l), so
    # halfway between 3351 and 4279 N/m it is off by about (464 / 63700)^2 of 40 mm = 2.1 um.
    for k in (3351.0, 3700.0, 4279.0, 4900.0, 5341.0):
        for t in np.linspace(0.05, 0.99, 37):
            assert exact.p(float(t), k) == pytest.approx(SPOOL.compression_m(float(t), k), abs=3e-6)


@settings(max_examples=200, derandomize=True, deadline=None)
@given(k=st.floats(3351.0, 5341.0), a=st.floats(0.04, 1.0), b=st.floats(0.04, 1.0))
def test_monotone_in_theta_at_every_k(exact, k, a, b):
    if a == b:
        return
    lo, hi = min(a, b), max(a, b)
    assert exact.p(lo, k) < exact.p(hi, k)


@settings(max_examples=200, derandomize=True, deadline=None)
@given(k=st.floats(3351.0, 5341.0), t=st.floats(0.04, 1.0))
def test_inverse_round_trip(exact, k, t):
    assert exact.theta(exact.p(t, k), k) == pytest.approx(t, abs=1e-9)


def test_precompression_keeps_E_in(exact):
    for k in (3351.0, 4000.0, 5341.0):
        th = exact.precompression_theta(0.97, k)
        assert 0.5 * k * exact.p(th, k) ** 2 == pytest.approx(0.97, rel=1e-9)


def test_out_of_table_queries_are_errors(exact):
    with pytest.raises(CompressionRangeError, match="k_l = 3000"):
        exact.p(0.5, 3000.0)
    with pytest.raises(CompressionRangeError, match="theta_m = 1.2"):
        exact.p(1.2, 4000.0)
    with pytest.raises(CompressionRangeError, match="outside what the table reaches"):
        exact.theta(0.06, 4000.0)
    with pytest.raises(CompressionRangeError, match="outside what the table reaches"):
        exact.precompression_theta(5.0, 3351.0)  # p = 55 mm > 46 mm
    with pytest.raises(CompressionRangeError):
        exact.p(float("nan"), 4000.0)
    with pytest.raises(CompressionRangeError, match="E_in"):
        exact.precompression_theta(-1.0, 4000.0)


def test_domain_is_the_overlap_of_the_neighbouring_curves(tmp_path):
    rows = [(3000, t, SPOOL.compression_m(t, 3000)) for t in (0.1, 0.3, 0.5, 0.7)]
    rows += [(5000, t, SPOOL.compression_m(t, 5000)) for t in (0.2, 0.4, 0.6, 0.8, 0.9)]
    lut = CompressionMap.from_table(_write(tmp_path / "t.csv", rows))
    assert lut.theta_range(3000) == (0.1, 0.7)
    assert lut.theta_range(4000) == (0.2, 0.7)
    assert lut.theta_range(5000) == (0.2, 0.9)
    with pytest.raises(CompressionRangeError, match="0.8 rev"):
        lut.p(0.8, 4000)


def test_json_round_trip_is_exact(exact, tmp_path):
    exact.save(tmp_path / "lut.json")
    again = CompressionMap.load(tmp_path / "lut.json")
    for k in (3351.0, 3999.5, 5341.0):
        for t in (0.05, 0.333, 0.97):
            assert again.p(t, k) == exact.p(t, k)
    doc = json.loads((tmp_path / "lut.json").read_text())
    assert doc["format"] == "hasta-compression-lut" and doc["units"]["p_m"] == "m"


@pytest.mark.parametrize(
    "rows, header, match",
    [
        ([(4000, 0.1, 0.01), (4000, 0.2, 0.009)], None, "not increasing"),
        ([(4000, 0.1, 0.01), (4000, 0.1, 0.011)], None, "appears twice"),
        ([(4000, 0.1, 0.01)], None, "at least 2"),
        ([(4000, 0.1, "abc"), (4000, 0.2, 0.02)], None, "line 2: p_m = 'abc'"),
        ([(4000, 0.1, 0.01), (4000, "inf", 0.02)], None, "line 3: theta_m_rev"),
        ([(-4000, 0.1, 0.01), (-4000, 0.2, 0.02)], None, "k_l must be positive"),
        ([(4000, 0.1)], "k_l,theta_m_rev", "missing column"),
        ([], None, "no data rows"),
    ],
)
def test_bad_tables_are_refused_with_the_reason(tmp_path, rows, header, match):
    path = _write(tmp_path / "t.csv", rows, header or "k_l,theta_m_rev,p_m")
    with pytest.raises(CompressionTableError, match=match):
        CompressionMap.from_table(path)


def test_bad_lut_files(tmp_path):
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00garbage")
    (tmp_path / "other.json").write_text('{"format": "something"}')
    doc = {
        "format": "hasta-compression-lut",
        "version": 1,
        "curves": [
            {
                "k_l": 4000,
                "theta_m_rev": [0.1, 0.2],
                "p_m": [0.01, float("nan")],
                "dp_dtheta": [0.1, 0.1],
            }
        ],
    }
    (tmp_path / "nan.json").write_text(json.dumps(doc))
    for name, match in (
        ("bin.json", "not a compression LUT"),
        ("other.json", "not a hasta"),
        ("nan.json", "malformed"),
        ("none.json", "no such file"),
    ):
        with pytest.raises(CompressionTableError, match=match):
            CompressionMap.load(tmp_path / name)


def test_cli_fits_the_shipped_table(tmp_path, capsys):
    out = tmp_path / "lut.json"
    assert main(["fit-compression", str(SHIPPED), "--out", str(out), "--check-E-in", "0.97"]) == 0
    text = capsys.readouterr().out
    assert "5 leg setting(s), k_l 3351 .. 5341 N/m" in text and "theta_m =" in text
    lut = CompressionMap.load(out)
    # The synthetic table has 0.05 mm of noise on the spool model: the LUT stays that close.
    for k in (3351.0, 4500.0, 5341.0):
        for t in (0.1, 0.5, 0.9):
            assert lut.p(t, k) == pytest.approx(SPOOL.compression_m(t, k), abs=2.5e-4)


def test_cli_bad_table_one_line_exit_2_nothing_written(tmp_path, capsys):
    bad = _write(tmp_path / "t.csv", [(4000, 0.1, 0.01), (4000, 0.2, 0.005)])
    out = tmp_path / "lut.json"
    assert main(["fit-compression", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not increasing" in err[0]
    assert not out.exists()
    assert main(["fit-compression", str(tmp_path / "missing.csv"), "--out", str(out)]) == 2
    assert "no such file" in capsys.readouterr().err
