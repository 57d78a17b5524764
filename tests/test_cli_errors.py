"""User errors on the command line: one line on stderr naming the input, exit 2, nothing written;
and the sweep options that used to give a silently wrong answer."""

import os

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import build_parser, main
from hasta_ctrl.params import ParameterError
from hasta_ctrl.study.sweep import best_leg_table, load_grid, parse_values

BIG = "1" * 401  # a 401-digit integer: no float can hold it
ONE_RUN = ["--d-l", "35", "--E-in", "1.0", "--k-g", "4400", "--d-g", "35", "--no-progress"]


def _one_line_error(capsys, *must_contain):
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    for text in must_contain:
        assert text in err, err
    return err


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ------------------------------------------------------------------------- argparse usage errors
def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if hasattr(a, "choices") and a.choices)
    return sorted(action.choices)


@pytest.mark.parametrize("command", _subcommands())
def test_every_subcommand_usage_error_is_one_line_with_help_hint(command, capsys):
    """Every subcommand, including ones registered later: the parser class is inherited."""
    assert main([command, "--no-such-option"]) == 2  # unrecognized, or required ones missing
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "usage:" not in err, err
    assert err.startswith(f"hasta {command}: error: ") and "Traceback" not in err
    assert err.rstrip().endswith(f"(see 'hasta {command} --help')")


@pytest.mark.parametrize(
    "argv, text",
    [
        ([], "the following arguments are required: COMMAND"),
        (["no-such-command"], "invalid choice: 'no-such-command'"),
        (["sweep", "--max-hops", "x"], "argument --max-hops: expected an integer, got 'x'"),
        (["sweep", "--k-l"], "argument --k-l: expected one argument"),
        (["calibrate-emulator"], "the following arguments are required: MANIFEST, --out"),
    ],
)
def test_usage_errors_are_one_line(argv, text, capsys):
    assert main(argv) == 2
    _one_line_error(capsys, text, "--help')")


def test_help_still_prints_usage_and_exits_0(capsys):
    assert main(["sweep", "--help"]) == 0
    assert "usage: hasta sweep" in capsys.readouterr().out


# ----------------------------------------------------------------------------- negative values
@pytest.mark.parametrize("value", ["-3000,4000", "-3000", "-1e3", "-3000:500:4000", "-inf"])
def test_negative_axis_values_need_no_equals_sign(value, capsys, in_tmp):
    """``--k-l -3000,4000`` reaches the parameter checks (it used to be 'expected one
    argument'), which reject it with one line naming k_l."""
    assert main(["sweep", "--k-l", value, *ONE_RUN]) == 2
    err = _one_line_error(capsys, "k_l must be")
    assert "expected one argument" not in err
    assert list(in_tmp.iterdir()) == []


def test_negative_ground_gains_value_is_checked_not_misparsed(capsys, tmp_path):
    args = ["ground-gains", "--mapping", str(tmp_path / "m.json"), "--k-g", "-4400"]
    assert main([*args, "--d-g", "35"]) == 2
    _one_line_error(capsys, "argument --k-g: must be greater than 0, got '-4400'")


# --------------------------------------------------------------------------- numeric options
@pytest.mark.parametrize(
    "argv, text",
    [
        (["sweep", "--apex-tol", "nan"], "argument --apex-tol: must be a finite number"),
        (["sweep", "--apex-tol", "inf"], "argument --apex-tol: must be a finite number"),
        (["sweep", "--apex-tol", "-1e-9"], "argument --apex-tol: must be greater than 0"),
        (["sweep", "--apex-tol", "0"], "argument --apex-tol: must be greater than 0"),
        (["sweep", "--max-hops", "0"], "argument --max-hops: must be between 10 and 100000"),
        (["sweep", "--max-hops", "10" + "0" * 30], "argument --max-hops: must be between"),
        (["calibrate-emulator", "m.csv", "--out", "o", "--r2-min", "nan"], "--r2-min: must be a"),
        (["calibrate-emulator", "m.csv", "--out", "o", "--r2-min", "1.5"], "at most 1"),
        (["calibrate-emulator", "m.csv", "--out", "o", "--r2-min", "-0.1"], "at least 0"),
        (
            ["calibrate-emulator", "m.csv", "--out", "o", "--outlier-threshold", "nan"],
            "argument --outlier-threshold: must be a finite number",
        ),
        (
            ["calibrate-emulator", "m.csv", "--out", "o", "--outlier-threshold", "inf"],
            "argument --outlier-threshold: must be a finite number",
        ),
        (
            ["calibrate-emulator", "m.csv", "--out", "o", "--outlier-threshold", "-3"],
            "argument --outlier-threshold: must be greater than 0",
        ),
        (["ground-gains", "--mapping", "m", "--k-g", "inf", "--d-g", "1"], "--k-g: must be a fin"),
        (["ground-gains", "--mapping", "m", "--k-g", "1", "--d-g", "nan"], "--d-g: must be a fin"),
        (["ground-gains", "--mapping", "m", "--k-g", "1", "--d-g", "-1"], "--d-g: must be at le"),
    ],
)
def test_every_numeric_option_is_validated(argv, text, capsys, in_tmp):
    assert main(argv) == 2
    _one_line_error(capsys, text)
    assert list(in_tmp.iterdir()) == []


def test_library_validates_calibration_thresholds(tmp_path):
    from identification.calibration import run_calibration

    for kwargs in ({"r2_min": float("nan")}, {"outlier_threshold": float("nan")}, {"r2_min": 2}):
        with pytest.raises(ValueError, match="must be"):
            run_calibration(tmp_path / "none.csv", progress=False, **kwargs)


# ---------------------------------------------------------------------------- grids and TOML
@pytest.mark.parametrize(
    "toml, text",
    [
        (f"k_l = {BIG}\n", "is too large for a floating-point number"),
        (f"k_l = [3000, {BIG}]\n", "is too large for a floating-point number"),
        (f"k_l = {{start = 3000, stop = {BIG}, step = 500}}\n", "range stop"),
        (f"k_l = {{start = 3000, stop = 4000, step = {BIG}}}\n", "range step"),
        (f"[grid]\nk_l = {{start = -{BIG}, stop = 4000, step = 1}}\n", "range start"),
        ("k_l = {start = true, stop = 4000, step = 500}\n", "expected numbers, got True"),
        ("k_l = [4000, 4000, 3000]\n", "value 4000 appears 2 times"),
        ("k_l = 3000\n[grid]\nk_g = [4400]\n", "keys at the top level (k_l) and a [grid] table"),
        ("grid = 5\n", "'grid' must be a table"),
        ("k_l = inf\n", "k_l must be finite"),
    ],
)
def test_bad_toml_grids_are_one_line(toml, text, tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text(toml)
    with pytest.raises(ParameterError) as err:
        load_grid(path)
    assert text in str(err.value)
    assert len(str(err.value)) < 300  # the 401 digits are not echoed
    assert main(["sweep", "--grid", str(path), "--no-progress"]) == 2
    _one_line_error(capsys, text)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.toml"]


@pytest.mark.parametrize(
    "value, text",
    [
        (BIG, "is too large for a floating-point number"),
        (f"3000,{BIG}", "is too large for a floating-point number"),
        (f"3000:500:{BIG}", "is too large for a floating-point number"),
        ("4000,4000,3000", "grid key 'k_l': value 4000 appears 2 times"),
        ("3000,3e3", "value 3000 appears 2 times"),
    ],
)
def test_bad_cli_axis_values_are_one_line(value, text, capsys, in_tmp):
    assert main(["sweep", "--k-l", value, *ONE_RUN]) == 2
    _one_line_error(capsys, text)
    assert list(in_tmp.iterdir()) == []


def test_duplicate_values_in_python_grids_and_frames_are_refused():
    with pytest.raises(ParameterError, match="value 4000 appears 2 times"):
        parse_values("k_l", [4000, 4000.0, 3000])
    rows = [
        dict(k_l=k, d_l=35.0, E_in=1.0, k_g=4400.0, d_g=35.0, apex_m=a, status="ok")
        for k, a in ((4000.0, 0.01), (4000.0, 0.01), (3000.0, 0.009))
    ]
    with pytest.raises(ValueError, match="k_l = 4000 appears more than once.*tied with itself"):
        best_leg_table(pd.DataFrame(rows))


# ------------------------------------------------------------------------- --out / --best-out
def _same_file_spellings(tmp_path):
    (tmp_path / "sub").mkdir()
    os.symlink(tmp_path / "t.csv", tmp_path / "link.csv")
    return [
        ("t.csv", "t.csv"),
        ("t.csv", "./t.csv"),
        ("t.csv", "sub/../t.csv"),
        ("t.csv", str(tmp_path / "t.csv")),
        ("t.csv", "link.csv"),
    ]


def test_out_and_best_out_naming_one_file_are_refused(in_tmp, capsys):
    for out, best in _same_file_spellings(in_tmp):
        assert (
            main(["sweep", "--k-l", "3000,4000", *ONE_RUN, "--out", out, "--best-out", best]) == 2
        )
        _one_line_error(capsys, "are the same file")
        assert not (in_tmp / "t.csv").exists()


def test_out_and_best_out_hard_links_are_refused(in_tmp, capsys):
    (in_tmp / "t.csv").write_text("mine\n")
    os.link(in_tmp / "t.csv", in_tmp / "hard.csv")
    assert (
        main(["sweep", "--k-l", "3000", *ONE_RUN, "--out", "t.csv", "--best-out", "hard.csv"]) == 2
    )
    _one_line_error(capsys, "are the same file")
    assert (in_tmp / "t.csv").read_text() == "mine\n"


# ---------------------------------------------------------------------------- --toe-clearance
def test_toe_clearance_option_adds_the_last_hops_toe_clearance(in_tmp, capsys):
    """It used to change nothing: the command always computed (and wrote) the clearance
    because it built SimOptions() with toe_clearance left at its default."""
    from hasta_ctrl.params import HopParams
    from hasta_ctrl.sim.simulate import SimOptions, simulate

    base = ["sweep", "--k-l", "3000,4300", *ONE_RUN]
    assert main([*base, "--out", "plain.csv"]) == 0
    assert main([*base, "--out", "toe.csv", "--toe-clearance"]) == 0
    plain, toe = pd.read_csv("plain.csv"), pd.read_csv("toe.csv")
    assert "last_toe_clearance_m" not in plain.columns
    assert "last_toe_clearance_m" in toe.columns
    pd.testing.assert_frame_equal(plain, toe.drop(columns="last_toe_clearance_m"))
    for _, row in toe.iterrows():  # the value is the last counted hop's clearance of that run
        hp = HopParams.from_values(k_l=row.k_l, d_l=35, E_in=1.0, k_g=4400, d_g=35)
        hops = simulate(hp, SimOptions(toe_clearance=True)).hop_frame()
        last = hops[hops["hop"] == row.hops].iloc[0]
        assert row.status == "ok" and row.last_toe_clearance_m > 0
        assert row.last_toe_clearance_m == pytest.approx(last.toe_clearance_m, rel=1e-12)
        assert np.isclose(row.last_toe_clearance_m, hops["toe_clearance_m"].iloc[-1])


# ------------------------------------------------------------------ inputs that never end
def test_inputs_that_are_not_regular_files_are_refused_unread(tmp_path, capsys):
    """A FIFO or a device (``--grid /dev/zero``) used to be read until memory ran out."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for argv, text in (
        (["sweep", "--grid", str(fifo), "--no-progress"], "not a regular file"),
        (["ground-gains", "--mapping", str(fifo), "--k-g", "1", "--d-g", "1"], "not a regular"),
        (["calibrate-emulator", str(fifo), "--out", str(tmp_path / "c")], "not a regular file"),
    ):
        assert main(argv) == 2
        _one_line_error(capsys, text, str(fifo))
    from identification.tracker import TrackerFormatError, read_tracker

    with pytest.raises(TrackerFormatError, match="not a regular file"):
        read_tracker(fifo)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]
