import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import ParameterError
from hasta_ctrl.study.sweep import (
    SWEEP_COLUMNS,
    best_leg_table,
    default_grid,
    grid_batch,
    load_grid,
    parse_values,
    run_sweep,
    write_table,
)

SMALL = [
    "--k-l",
    "3000,5000",
    "--d-l",
    "35",
    "--E-in",
    "1.0",
    "--k-g",
    "2400:1500:5400",
    "--d-g",
    "15,75",
]


def test_default_grid_is_the_papers():
    grid = default_grid()
    np.testing.assert_allclose(grid["k_g"], np.arange(2400, 5401, 200))
    np.testing.assert_allclose(grid["d_g"], np.arange(15, 76, 5))
    assert len(grid["k_g"]) == 16 and len(grid["d_g"]) == 13
    assert len(grid_batch(grid)) == 5616


@pytest.mark.parametrize(
    "spec, want",
    [
        ("2400:200:3000", [2400, 2600, 2800, 3000]),
        ("1,1.56, 2.25", [1, 1.56, 2.25]),
        (35, [35]),
        ([3000, 4000], [3000, 4000]),
        ({"start": 15, "stop": 25, "step": 5}, [15, 20, 25]),
    ],
)
def test_parse_values(spec, want):
    np.testing.assert_allclose(parse_values("k_g", spec), want)


@pytest.mark.parametrize(
    "name, spec, match",
    [
        ("kg", "1,2", r"unknown grid key 'kg'"),
        ("k_g", "5:-1:1", r"positive step and stop >= start"),
        ("k_g", "a,b", r"cannot read 'a,b'"),
        ("k_g", "1:2", r"cannot read"),
        ("k_g", {"start": 1, "stop": 2}, r"needs exactly start, stop and step"),
        ("k_g", [], r"non-empty"),
        ("k_g", True, r"expected numbers"),
    ],
)
def test_parse_values_errors(name, spec, match):
    with pytest.raises(ParameterError, match=match):
        parse_values(name, spec)


def test_load_grid_from_toml(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text("[grid]\nk_l = [3000, 5000]\nk_g = {start = 2400, stop = 2800, step = 200}\n")
    grid = load_grid(path)
    assert len(grid_batch(grid)) == 2 * 3
    bad = tmp_path / "bad.toml"
    bad.write_text("k_l = [3000,\n")
    with pytest.raises(ValueError, match=r"cannot parse TOML file .*bad\.toml"):
        load_grid(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("k_x = [1]\n")
    with pytest.raises(ValueError, match=r"unknown grid key 'k_x'"):
        load_grid(unknown)
    with pytest.raises(ValueError, match=r"TOML file not found"):
        load_grid(tmp_path / "missing.toml")


def _row(k_l, k_g, d_g, apex, status):
    return dict(
        k_l=k_l,
        d_l=35.0,
        E_in=1.0,
        k_g=k_g,
        d_g=d_g,
        apex_m=apex,
        apex_std_m=0.0 if status == "ok" else np.nan,
        hops=20 if status == "ok" else 0,
        status=status,
    )


def test_best_leg_tie_rule():
    rows = [
        _row(kl, 4000.0, 20.0, apex, "ok")
        for kl, apex in [(3000, 0.0100), (4000, 0.0105), (5000, 0.0094)]
    ]
    rows += [
        _row(kl, 5000.0, 20.0, apex, status)
        for kl, apex, status in [
            (3000, 0.004, "ok"),
            (4000, np.nan, "no_liftoff"),
            (5000, 0.008, "ok"),
        ]
    ]
    rows += [_row(kl, 2400.0, 75.0, np.nan, "no_liftoff") for kl in (3000, 4000, 5000)]
    table = best_leg_table(pd.DataFrame(rows)).set_index(["k_g", "d_g"])
    a = table.loc[(4000.0, 20.0)]
    assert a.best_k_l == 4000 and a.tied_k_l == "4000;3000"  # 3000 within 1 mm, 5000 not
    assert a.margin_m == pytest.approx(0.0005)
    b = table.loc[(5000.0, 20.0)]
    assert b.best_k_l == 5000 and b.tied_k_l == "5000" and b.failed_k_l == "4000"
    assert b.n_ok == 2
    c = table.loc[(2400.0, 75.0)]
    assert np.isnan(c.best_k_l) and c.n_ok == 0 and c.failed_k_l == "3000;4000;5000"


def test_run_sweep_columns_and_order():
    grid = {"k_l": [3000, 5000], "d_l": [35], "E_in": [1.0], "k_g": [2400, 5400], "d_g": [15, 75]}
    frame = run_sweep(grid)
    assert tuple(frame.columns[: len(SWEEP_COLUMNS)]) == SWEEP_COLUMNS
    assert len(frame) == 8
    assert list(frame["k_l"]) == [3000] * 4 + [5000] * 4
    assert frame.loc[frame.status == "ok", "apex_m"].notna().all()
    assert frame.loc[frame.status != "ok", "apex_m"].isna().all()


def test_write_table_is_atomic_and_checks_paths(tmp_path):
    frame = pd.DataFrame({"a": [1.0, 2.0]})
    out = write_table(frame, tmp_path / "t.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(out), frame)
    with pytest.raises(ValueError, match=r"unknown table format '\.txt'"):
        write_table(frame, tmp_path / "t.txt")
    with pytest.raises(ValueError, match=r"folder .* does not exist"):
        write_table(frame, tmp_path / "nope" / "t.csv")
    with pytest.raises(ValueError, match=r"is a directory"):
        write_table(frame, _dir(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.csv", "t.parquet"]


def _dir(tmp_path):
    d = tmp_path / "d.csv"
    d.mkdir()
    return d


def test_cli_sweep_writes_csv(tmp_path, capsys):
    out = tmp_path / "s.csv"
    best = tmp_path / "b.csv"
    assert main(["sweep", *SMALL, "--out", str(out), "--best-out", str(best), "--no-progress"]) == 0
    frame = pd.read_csv(out)
    assert tuple(frame.columns[:9]) == SWEEP_COLUMNS
    assert len(frame) == 2 * 3 * 2
    assert len(pd.read_csv(best)) == 3 * 2
    assert "12 runs in" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--k-l", "-3"], "k_l must be positive, got -3.0"),
        (["--k-g", "1:x:3"], "cannot read '1:x:3'"),
        (["--out", "/nonexistent-dir/s.csv"], "folder /nonexistent-dir does not exist"),
        (["--out", "s.xlsx"], "unknown table format '.xlsx'"),
        (["--grid", "/nonexistent.toml"], "TOML file not found"),
        (["--E-in", "nan"], "E_in must be finite"),
    ],
)
def test_cli_sweep_bad_input_is_one_line(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", *SMALL, *args, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []
