"""Hostile input for every ``hasta`` command added after the first fuzz test (test_cli_fuzz.py:
sweep, reproduce, calibrate-emulator, ground-gains): orbit, optimal-leg, sensitivity-map,
estimate, select, identify, adapt, fit-compression, decode-log, can-check, run, replay.

The promise checked: a user error ends with exit status 2 and exactly one non-empty line on
stderr (``hasta <cmd>: error: ...``), no traceback, nothing created under ``--out`` (nor any
other new file in the working folder). Every numeric option is tried with NaN, infinities, a
401-digit integer, 1e400, an empty string, text, and 0 / -1 where they mean nothing; every file
argument with a missing file, a folder, a binary file, an empty file, a CSV with the wrong
columns and malformed JSON; sizes (hops, grids, workers, chunks) with absurd values, which must
be refused with the limit named, before any work. The inputs are the shipped example data
(data/sensors, data/hopping, data/compression) copied into a temporary folder; a valid
invocation of the cheap commands checks that the base command lines do work (exit 0)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hasta_ctrl.cli import main

ROOT = Path(__file__).resolve().parent.parent
BIG = "1" * 401

#: Invalid for every numeric option whatever its range.
ALWAYS_BAD = ["nan", "inf", "-inf", "1e400", BIG, "-" + BIG, "", "abc", "0x10"]


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def listing(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def assert_user_error(argv, where: Path, *, contains: str | None = None) -> str:
    """``argv`` ends with exit 2, one line on stderr, no traceback, no new file in ``where``."""
    before = listing(where)
    code, out, err = run(argv)
    command = argv[0]
    assert "Traceback" not in out + err, (argv, err)
    assert code == 2, (argv, code, out, err)
    assert err.endswith("\n") and err.count("\n") == 1 and err.strip(), (argv, err)
    assert err.startswith(f"hasta {command}: error: "), (argv, err)
    assert listing(where) == before, (argv, sorted(listing(where) - before))
    if contains is not None:
        assert contains in err, (argv, err)
    return err


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """The shipped examples, hostile files beside them, and a short run's frame log."""
    d = tmp_path_factory.mktemp("hasta-data")
    for name in ("sensors", "hopping", "compression"):
        shutil.copytree(ROOT / "data" / name, d / name)
    (d / "folder").mkdir()
    (d / "folder.csv").mkdir()
    (d / "folder.json").mkdir()
    (d / "folder.blf").mkdir()
    (d / "empty.csv").write_bytes(b"")
    (d / "empty.json").write_bytes(b"")
    (d / "empty.txt").write_bytes(b"")
    (d / "empty.blf").write_bytes(b"")
    (d / "empty.asc").write_bytes(b"")
    (d / "empty.npz").write_bytes(b"")
    binary = bytes(range(256)) * 8
    for name in ("binary.csv", "binary.json", "binary.txt", "binary.blf", "binary.asc"):
        (d / name).write_bytes(binary)
    (d / "binary.npz").write_bytes(b"PK\x03\x04" + binary)
    (d / "wrong.csv").write_text("a,b,c\n1,2,3\n4,5,6\n")
    (d / "text.csv").write_text("t,touch,leg_compression_m\nx,y,z\n")
    (d / "garbage.asc").write_text("this is not\nan ASC log\n")
    (d / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (d / "list.json").write_text("[1, 2, 3]\n")
    (d / "str.json").write_text('"lut"\n')
    (d / "null.json").write_text("null\n")
    (d / "truncated.json").write_text('{"curves": [')
    (d / "big.json").write_text('{"k_g": {"slope": ' + BIG + "}}\n")
    lut = d / "lut.json"
    assert main(["fit-compression", str(d / "compression" / "table.csv"), "--out", str(lut)]) == 0
    good = json.loads(lut.read_text())
    for i, mutate in enumerate(_lut_mutations(good)):
        (d / f"lut_bad{i}.json").write_text(json.dumps(mutate))
    log = d / "run.blf"
    argv = ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", str(log)]
    assert main([*argv, "--out", str(d / "run-out")]) == 0
    (d / "nolog.blf").write_bytes(log.read_bytes())  # a log without its manifest
    (d / "run-nomanifest.blf").write_bytes(log.read_bytes())
    (d / "badman.blf").write_bytes(log.read_bytes())
    (d / "badman.blf.json").write_text('{"schema": 1, "scenario": [')
    man = json.loads((d / "run.blf.json").read_text())
    for name, edit in (
        ("man_kl", ("estimator", "k_l", 1e308)),  # an AssertionError deep in the model before
        ("man_prior", ("estimator", "prior_log_sd_k", 1e308)),  # an OverflowError before
        ("man_selector", (None, "selector", -1)),  # a TypeError before
    ):
        m = json.loads(json.dumps(man))
        (m[edit[0]] if edit[0] else m)[edit[1]] = edit[2]
        (d / f"{name}.blf").write_bytes(log.read_bytes())
        (d / f"{name}.blf.json").write_text(json.dumps(m))
    _sensitivity_tables(d)
    row = "hopping/trial.txt,4279,0.97,g\n"
    (d / "dup-manifest.csv").write_text("file,k_l,E_in,ground\n" + row + row)
    (d / "wrongman.blf").write_bytes(log.read_bytes())
    (d / "wrongman.blf.json").write_text(json.dumps({"schema": "hasta-run/1", "scenario": 3}))
    return d


def _sensitivity_tables(d: Path) -> None:
    """A real sensitivity table (two runs) and hostile variants of it."""
    import pandas as pd

    table = d / "sens.csv"
    argv = ["sensitivity-map", "--k-g", "4000,4400", "--d-g", "35", "--k-l", "4000", "--d-l"]
    assert (
        main([*argv, "35", "--E-in", "1", "--figures", str(d / "sens-figs"), "--out", str(table)])
        == 0
    )
    f = pd.read_csv(table)
    dcol = next(c for c in f.columns if c.startswith("dapex_d"))
    f.iloc[:0].to_csv(d / "sens_empty.csv", index=False)
    f.assign(k_g="x").to_csv(d / "sens_text_axis.csv", index=False)
    f.assign(**{dcol: "abc"}).to_csv(d / "sens_text_column.csv", index=False)
    f.assign(status="weird").to_csv(d / "sens_no_ok.csv", index=False)
    f.assign(k_g=[float("inf"), 4400.0]).to_csv(d / "sens_inf_axis.csv", index=False)
    many = pd.concat([f.assign(k_l=4000.0 + i) for i in range(70)], ignore_index=True)
    many.to_csv(d / "sens_many_panels.csv", index=False)


def _lut_mutations(good: dict) -> list:
    """Well-formed JSON that is not a LUT: wrong types, missing keys, bad numbers."""
    out = [{}, {"curves": []}, {"curves": "x"}, {"curves": [1, 2]}, {"curves": [{}]}]
    for key in ("format", "version", "curves"):  # the others are descriptive
        m = json.loads(json.dumps(good))
        del m[key]
        out.append(m)
    for key, value in (("version", 2), ("version", "1"), ("format", None), ("curves", {})):
        out.append({**good, key: value})
    for key in good["curves"][0]:
        for value in (None, "x", [], -1.0, [1.0], {"a": 1}, [[1.0, 2.0]]):
            m = json.loads(json.dumps(good))
            m["curves"][0][key] = value
            out.append(m)
    m = json.loads(json.dumps(good))
    m["curves"][0]["theta_m_rev"] = m["curves"][0]["theta_m_rev"][::-1]  # not increasing
    out.append(m)
    m = json.loads(json.dumps(good))
    m["curves"][1]["k_l"] = m["curves"][0]["k_l"]  # two curves, one k_l
    out.append(m)
    return out


@pytest.fixture
def work(data_dir, tmp_path, monkeypatch):
    """A fresh working folder holding links to the shared inputs; outputs go here."""
    for p in data_dir.iterdir():
        (tmp_path / p.name).symlink_to(p, target_is_directory=p.is_dir())
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ------------------------------------------------------------------- numeric options, a table
#: command -> (valid base argv, {option: extra invalid values beyond ALWAYS_BAD})
NEG = ["-1"]
ZERO_NEG = ["0", "-1"]
COMMANDS = {
    "orbit": (
        ["orbit"],
        {
            "--k-l": ZERO_NEG,
            "--d-l": NEG,
            "--E-in": ZERO_NEG,
            "--k-g": ZERO_NEG,
            "--d-g": NEG,
            "--h0": NEG,
            "--m-b": ZERO_NEG,
            "--m-t": ZERO_NEG,
            "--l": ZERO_NEG,
        },
    ),
    "optimal-leg": (
        ["optimal-leg", "--k-g", "4400", "--d-g", "35", "--out", "ol.csv"],
        {
            "--k-g": ZERO_NEG + ["1:1e-9:1e6", "1:1e-3:1e4"],
            "--d-g": NEG + ["1:1e-9:1e6"],
            "--d-l": NEG,
            "--E-in": ZERO_NEG,
            "--k-l-range": ["5000:4000", "0:4000", "-1:4000", "nan:4000", "4000", "1:2:3", "a:b"],
        },
    ),
    "sensitivity-map": (
        ["sensitivity-map", "--k-g", "4400", "--d-g", "35", "--figures", "figs", "--out", "s.csv"],
        {"--k-l": ZERO_NEG, "--d-g": NEG, "--k-g": ["1:1e-9:1e6", "1000:1:300000"]},
    ),
    "estimate": (
        ["estimate", "sensors/example_log.csv", "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
        + ["--out", "est.csv"],
        {
            "--k-l": ZERO_NEG,
            "--d-l": NEG,
            "--E-in": ZERO_NEG,
            "--noise": ZERO_NEG + ["0.2", "1e300"],  # 1e300 overflowed the estimator
            "--velocity-noise": NEG + ["11", "1e300"],
            "--walk": NEG + ["11", "1e300"],
        },
    ),
    "select": (
        ["select", "--k-g", "4400", "--d-g", "35"],
        {
            "--k-g": ZERO_NEG,
            "--d-g": ZERO_NEG,
            "--k-g-sd": NEG,
            "--d-g-sd": NEG,
            "--corr": ["-1", "1", "2"],
            "--settings": ZERO_NEG + ["1:1e-9:1e6", "3000:0.001:6000"],
            "--d-l": NEG,
            "--E-in": ZERO_NEG,
            "--current": ZERO_NEG,
            "--max-failure-prob": ["-1", "2"],
        },
    ),
    "identify": (
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"],
        {
            "--k-l": ZERO_NEG,
            "--E-in": ZERO_NEG,
            "--m-b": ZERO_NEG,
            "--m-t": ZERO_NEG,
            "--l": ZERO_NEG,
        },
    ),
    "adapt": (
        ["adapt", "--ground", "4400,35", "--hops", "2", "--out", "ad"],
        {
            "--hops": ZERO_NEG + ["1000000000", "10**9"],
            "--ground": ["4400", "4400,35,1", "0,35", "4400,-1", "nan,35", "4400,inf"],
            "--settings": ZERO_NEG + ["1:1e-9:1e6", "3000:0.001:6000"],
            "--d-l": NEG,
            "--E-in": ZERO_NEG,
            "--k-l0": ZERO_NEG,
            "--seed": NEG,
            "--noise": NEG + ["0.2", "1e300"],
            "--bellows-tau": ZERO_NEG,
        },
    ),
    "fit-compression": (
        ["fit-compression", "compression/table.csv", "--out", "lut-out.json"],
        {"--check-E-in": ZERO_NEG},
    ),
    "can-check": (
        ["can-check", "--interface", "virtual", "--channel", "hasta-fuzz-nobody"],
        {
            "--seconds": ZERO_NEG + ["61", "1e9"],
            "--moteus-id": ["0", "-1", "32", "1.5"],
            "--bitrate": ZERO_NEG + ["1e9", "10000000000"],
            "--data-bitrate": ZERO_NEG + ["1e9", "10000000000"],
        },
    ),
    "run": (
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", "r.blf", "--out", "ro"],
        {
            "--hops": ZERO_NEG + ["1000000000"],
            "--E-in": ZERO_NEG,
            "--d-l": NEG,
            "--k-l": ZERO_NEG,
            "--ground": ["4400", "0,35", "nan,35", "4400,inf"],
            "--seed": NEG,
            "--apex-grid": ["0", "-1", "4", "100000"],
            "--settings": ZERO_NEG,
        },
    ),
}

CASES = [
    pytest.param(cmd, opt, value, id=f"{cmd} {opt} {value[:12]!r}")
    for cmd, (_, options) in COMMANDS.items()
    for opt, extra in options.items()
    for value in ALWAYS_BAD + extra
]


def _with(base: list[str], option: str, value: str) -> list[str]:
    """``base`` with ``option`` set to ``value`` (replaced where ``base`` has it)."""
    argv = list(base)
    if option in argv:
        argv[argv.index(option) + 1] = value
    else:
        argv += [option, value]
    return argv


@pytest.mark.parametrize("command, option, value", CASES)
def test_bad_numeric_option_is_one_line_exit_2(work, command, option, value):
    argv = _with(COMMANDS[command][0], option, value)
    if command == "run" and option in ("--settings", "--apex-grid"):
        argv.remove("--no-select")
    assert_user_error(argv, work)


@pytest.mark.parametrize(
    "argv, limit",
    [
        (["adapt", "--ground", "4400,35", "--hops", str(10**9), "--out", "ad"], "--hops"),
        (["run", "--backend", "sim", "--hops", str(10**9), "--log", "r.blf", "--out", "ro"], ""),
        (["optimal-leg", "--k-g", "1000:0.01:100000", "--d-g", "35"], "at most"),
        (["optimal-leg", "--k-g", "1000:1:3000", "--d-g", "1:1:100"], "at most"),
        (["sweep", "--dask", "--workers", str(10**9), "--k-l", "4000"], "--workers"),
        (["sweep", "--workers", "0", "--dask", "--k-l", "4000"], "--workers"),
        (["sweep", "--chunk-size", "0", "--k-l", "4000"], "--chunk-size"),
        (["sweep", "--chunk-size", BIG, "--k-l", "4000"], "--chunk-size"),
        (["sweep", "--chunk-size", "-5", "--k-l", "4000"], "--chunk-size"),
    ],
)
def test_absurd_sizes_are_refused_with_the_limit(work, argv, limit):
    err = assert_user_error(argv, work)
    assert limit in err, err


# ------------------------------------------------------------------------------ file arguments
BAD_TABLE_FILES = ["missing.csv", "folder.csv", "binary.csv", "empty.csv", "wrong.csv", "text.csv"]
BAD_TEXT_FILES = ["missing.txt", "folder", "binary.txt", "empty.txt", "wrong.csv", "deep.json"]
BAD_LOG_FILES = [
    "man_kl.blf",
    "man_prior.blf",
    "man_selector.blf",
    "missing.blf",
    "folder.blf",
    "binary.blf",
    "empty.blf",
    "empty.asc",
    "binary.asc",
    "garbage.asc",
    "wrong.csv",
    "nolog.blf",
    "badman.blf",
    "wrongman.blf",
]
BAD_JSON_FILES = [
    "missing.json",
    "folder.json",
    "binary.json",
    "empty.json",
    "deep.json",
    "list.json",
    "str.json",
    "null.json",
    "truncated.json",
    "big.json",
]


def _lut_files(data_dir) -> list[str]:
    return sorted(p.name for p in data_dir.glob("lut_bad*.json"))


FILE_CASES = (
    [("estimate", 1, f) for f in BAD_TABLE_FILES]
    + [("identify", 1, f) for f in BAD_TEXT_FILES + ["wrong.csv", "binary.csv", "empty.csv"]]
    + [("fit-compression", 1, f) for f in BAD_TABLE_FILES]
    + [("sensitivity-map", "--table", f) for f in BAD_TABLE_FILES]
    + [("sensitivity-map", "--grid", f) for f in BAD_TEXT_FILES]
    + [("decode-log", 1, f) for f in BAD_LOG_FILES if "man" not in f and f != "nolog.blf"]
    + [("replay", 1, f) for f in BAD_LOG_FILES]
    + [("run", "--lut", f) for f in BAD_TABLE_FILES + BAD_JSON_FILES]
    + [("run", "--apex-table", f) for f in ["folder", "binary.npz", "empty.npz", "wrong.csv"]]
    + [("identify", "--prior", f) for f in BAD_JSON_FILES]
)
BASES = {
    "estimate": COMMANDS["estimate"][0],
    "identify": COMMANDS["identify"][0] + ["--K-p", "2000", "--K-d", "20"],
    "fit-compression": COMMANDS["fit-compression"][0],
    "sensitivity-map": ["sensitivity-map", "--figures", "figs", "--out", "s.csv"],
    "decode-log": ["decode-log", "run.blf", "--out", "dec"],
    "replay": ["replay", "run.blf", "--out", "rep"],
    "run": ["run", "--backend", "sim", "--hops", "2", "--log", "r.blf", "--out", "ro"],
}


@pytest.mark.parametrize(
    "command, where, name", [pytest.param(*c, id=f"{c[0]} {c[1]} {c[2]}") for c in FILE_CASES]
)
def test_bad_file_argument_is_one_line_exit_2(work, command, where, name):
    argv = list(BASES[command])
    if where == 1:
        argv[1] = name
    else:
        argv = _with(argv, where, name)
    if command == "run" and where == "--lut":
        argv.append("--no-select")
    if command == "sensitivity-map" and where == "--grid":
        argv += ["--k-g", "4400"]
    assert_user_error(argv, work)


def test_malformed_lut_json_is_one_line_exit_2(work, data_dir):
    names = _lut_files(data_dir)
    assert len(names) > 20
    for name in names:
        argv = ["run", "--backend", "sim", "--hops", "2", "--no-select", "--lut", name]
        assert_user_error([*argv, "--log", "r.blf", "--out", "ro"], work)


@pytest.mark.parametrize(
    "argv",
    [
        ["estimate", "sensors/example_log.csv", "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
        + ["--out", "e.csv", "--k-l-column", "nope"],
        ["estimate", "sensors/example_log.csv", "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
        + ["--out", "folder", "--plot", "e.png"],
        ["estimate", "sensors/example_log.csv", "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
        + ["--out", "e.csv", "--plot", "e.jpg"],
        ["estimate", "sensors/example_log.csv", "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
        + ["--out", "missing/e.csv"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--guess", "d_l"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--guess", "d_l=nan"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--guess", "d_l=-1"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--guess", "x_y=3"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--guess", "k_g=" + BIG],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--tracks", "body"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "id"]
        + ["--tracks", "body=nope,toe=leg,ground=ground"],
        ["identify", "hopping/trial.txt", "--out", "id"],
        ["identify", "hopping/trial.txt", "--k-l", "4279", "--E-in", "0.97", "--out", "empty.txt"],
        ["sensitivity-map", "--k-g", "4400", "--figures", "empty.txt"],
        ["sensitivity-map", "--table", "sensors/example_log.csv", "--figures", "figs"],
        # sensitivity tables with the columns but hostile content: tracebacks before
        ["sensitivity-map", "--table", "sens_empty.csv", "--figures", "figs"],
        ["sensitivity-map", "--table", "sens_text_axis.csv", "--figures", "figs"],
        ["sensitivity-map", "--table", "sens_text_column.csv", "--figures", "figs"],
        ["sensitivity-map", "--table", "sens_no_ok.csv", "--figures", "figs"],
        ["sensitivity-map", "--table", "sens_inf_axis.csv", "--figures", "figs"],
        ["sensitivity-map", "--table", "sens_many_panels.csv", "--figures", "figs"],
        ["sensitivity-map", "--k-l", "1:1:100", "--figures", "figs"],  # 300 panels
        ["sensitivity-map", "--d-l", "1:1:40", "--figures", "figs"],  # 40 figures
        ["optimal-leg", "--k-g", "4400", "--d-g", "35", "--out", "missing/x.csv"],
        ["optimal-leg", "--k-g", "4400", "--d-g", "35", "--figures", "empty.txt"],
        ["fit-compression", "compression/table.csv", "--out", "folder"],
        ["fit-compression", "compression/table.csv", "--out", "missing/lut.json"],
        ["decode-log", "run.blf", "--out", "empty.txt"],
        ["replay", "run.blf", "--out", "empty.txt"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", "r.txt", "--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", "folder.blf"]
        + ["--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", "missing/r.blf"]
        + ["--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--log", "r.blf"]
        + ["--out", "empty.txt"],
        ["run", "--backend", "sim", "--hops", "2", "--k-l", "1000", "--log", "r.blf"]
        + ["--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--switch-to", "4400,35"]
        + ["--log", "r.blf", "--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--no-select", "--at-hop", "5"]
        + ["--switch-to", "4400,35", "--log", "r.blf", "--out", "ro"],
        ["run", "--backend", "can", "--hops", "2", "--seed", "1", "--log", "r.blf", "--out", "ro"],
        ["run", "--backend", "sim", "--hops", "2", "--bitrate", "1000", "--log", "r.blf"]
        + ["--out", "ro"],
        ["adapt", "--ground", "4400,35", "--hops", "5", "--at-hop", "3", "--out", "ad"],
        ["adapt", "--ground", "4400,35", "--hops", "5", "--switch-to", "3000,30", "--out", "ad"],
        ["adapt", "--ground", "4400,35", "--hops", "5", "--switch-to", "3000,30"]
        + ["--at-hop", "9", "--out", "ad"],
        ["adapt", "--ground", "4400,35", "--hops", "2", "--out", "empty.txt"],
        ["adapt", "--ground", "4400,35", "--hops", "2", "--settings", "3351,3351", "--out", "ad"],
        # a robot or ground the plant cannot simulate: a PlantError traceback before
        ["adapt", "--ground", "1e300,35", "--hops", "2", "--settings", "4279", "--out", "ad"],
        ["adapt", "--ground", "4400,35", "--hops", "2", "--settings", "1e300", "--out", "ad"],
        # no hop at all (a plate with no damping): a TypeError in the figure before
        ["adapt", "--ground", "4400,1e-300", "--hops", "2", "--settings", "4279", "--out", "ad"],
        ["identify", "dup-manifest.csv", "--out", "id"],  # a trial twice: counted twice before
        ["select", "--k-g", "4400", "--d-g", "35", "--settings", "3351,3351"],
        ["select", "--k-g", "4400", "--d-g", "35", "--robot-guards"],
        ["can-check", "--interface", "no-such-interface", "--channel", "x"],
        ["can-check", "--interface", "socketcan", "--channel", "hasta-nonexistent0"],
    ],
    ids=lambda a: " ".join(a)[:70],
)
def test_bad_combination_or_path_is_one_line_exit_2(work, argv):
    assert_user_error(argv, work)


@pytest.mark.parametrize("command", [c for c in COMMANDS] + ["decode-log", "replay", "identify"])
def test_unknown_option_is_one_line_exit_2(work, command):
    base = COMMANDS[command][0] if command in COMMANDS else BASES[command]
    assert_user_error([*base, "--no-such-option", "3"], work, contains="unrecognized")


# ---------------------------------------------------------------------------- the CAN backend
def test_run_backend_can_without_a_bus_is_one_line_exit_2(work):
    """Issue 10: with no bus present ``hasta run --backend can`` ends with one line, exit 2,
    nothing in --out (a nonexistent socketcan channel; no network)."""
    argv = ["run", "--backend", "can", "--interface", "socketcan", "--channel", "hasta-nobus0"]
    assert_user_error([*argv, "--hops", "2", "--no-select", "--log", "c.blf", "--out", "co"], work)


def test_run_backend_can_with_nobody_on_the_bus_is_one_line_exit_2(work):
    """A bus that opens (python-can's virtual interface) but no robot on it: the start-up
    times out; one line naming the silent node, exit 2, nothing written to --out (the frame
    log of what was sent stays, for the record)."""
    argv = ["run", "--backend", "can", "--interface", "virtual", "--channel", "hasta-nobody"]
    argv += ["--hops", "2", "--no-select", "--log", "c.blf", "--out", "co"]
    code, out, err = run(argv)
    assert "Traceback" not in out + err
    assert code == 2, (code, out, err)
    assert err.count("\n") == 1 and err.startswith("hasta run: error: "), err
    assert "did not appear" in err or "did not answer" in err, err
    assert not (work / "co").exists()
    assert not list(work.glob(".co.tmp-*"))


# ------------------------------------------------------------------------------ valid command lines
@pytest.mark.parametrize(
    "command, made",
    [
        ("orbit", None),
        ("optimal-leg", "ol.csv"),
        ("fit-compression", "lut-out.json"),
        ("estimate", "est.csv"),
    ],
)
def test_the_base_command_lines_work(work, command, made):
    """The bases above are valid, so each refused case is refused for its hostile part."""
    code, _, err = run(COMMANDS[command][0])
    assert code == 0, err
    if made is not None:
        assert (work / made).is_file()


def test_decode_log_and_replay_base_command_lines_work(work):
    for command, made in (("decode-log", "dec/samples.csv"), ("replay", "rep/estimates.csv")):
        code, _, err = run(BASES[command])
        assert code == 0, err
        assert (work / made).is_file()


# ------------------------------------------------------------------------------ hypothesis
FUZZ = settings(
    max_examples=int(os.environ.get("HASTA_FUZZ_EXAMPLES", "40")),
    deadline=None,
    derandomize=not os.environ.get("HASTA_FUZZ_EXAMPLES"),
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@st.composite
def hostile_argv(draw):
    """A command's valid base with one to three of its numeric options set to values invalid
    for any option, in any order, and maybe an unknown option or a stray argument."""
    command = draw(st.sampled_from(sorted(COMMANDS)))
    base, options = COMMANDS[command]
    chosen = draw(st.lists(st.sampled_from(sorted(options)), min_size=1, max_size=3, unique=True))
    argv = list(base)
    for opt in chosen:
        argv = _with(argv, opt, draw(st.sampled_from(ALWAYS_BAD + [" ", "-", "--", "1e-400x"])))
    argv += draw(st.sampled_from([[], ["--bogus"], ["stray"], ["--help-me", "1"]]))
    return argv


@FUZZ
@given(argv=hostile_argv())
def test_fuzz_new_commands(work, argv):
    assert_user_error(argv, work)


# ------------------------------------------------------------------------------ the shared types
def test_chunk_size_limit_is_the_in_memory_batch_limit():
    from hasta_ctrl.cli.study import MAX_CHUNK_RUNS
    from hasta_ctrl.study.chunked import IN_MEMORY_MAX_RUNS

    assert MAX_CHUNK_RUNS == IN_MEMORY_MAX_RUNS


@pytest.mark.parametrize(
    "text, expected",
    [
        ("3351,4279,5341", (3351.0, 4279.0, 5341.0)),
        ("3000:500:4000", (3000.0, 3500.0, 4000.0)),
        ("4000", (4000.0,)),
    ],
)
def test_value_list_reads_lists_and_ranges(text, expected):
    from hasta_ctrl.cli.options import value_list

    assert value_list(max_count=10)(text) == expected


@pytest.mark.parametrize(
    "text, message",
    [
        ("1:1e-300:1e300", "at most 10"),  # counted, never enumerated
        ("1,2,3,4,5,6,7,8,9,10,11", "11 values; at most 10"),
        ("3000,3000", "appears twice"),
        ("3000:0:4000", "> 0"),
        ("4000:1:3000", "stop >= start"),
        ("1:2", "start:step:stop"),
        ("a,b", "expected 'a,b,c'"),
        ("nan", "finite"),
        (BIG, "(401 characters)"),
    ],
)
def test_value_list_refuses_with_the_reason(text, message):
    import argparse

    from hasta_ctrl.cli.options import value_list

    with pytest.raises(argparse.ArgumentTypeError, match=None) as info:
        value_list(max_count=10)(text)
    assert message in str(info.value), str(info.value)
