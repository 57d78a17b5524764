"""A hypothesis fuzz test of the ``hasta`` command line: random argument lists, TOML grids,
manifests and mapping files for every command. Whatever the input, the command ends with exit
status 0, 2 or 130, never a traceback; a status 2 is exactly one line on stderr.

Kept fast by capping sizes, not by skipping commands: grids have at most two values per axis
(Table I's default grid is replaced by a 2-run one while the fuzz runs), hop limits are small,
calibration manifests list a handful of trials and run without figures, and ``reproduce``
is exercised up to the end of its argument and output-folder validation (the full study is
tested in test_reproduce.py and test_interrupts.py). Derandomized, so CI sees the same cases."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import hasta_ctrl.study.reproduce as reproduce_mod
import hasta_ctrl.study.sweep as sweep_mod
from hasta_ctrl.cli import main

ROOT = Path(__file__).resolve().parent.parent
EMULATOR = ROOT / "data" / "emulator"
FUZZ = settings(
    max_examples=int(os.environ.get("HASTA_FUZZ_EXAMPLES", "40")),
    deadline=None,
    derandomize=not os.environ.get("HASTA_FUZZ_EXAMPLES"),  # a wider random search by hand
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


class _StudyWouldRun(BaseException):
    """Raised instead of running the whole study once reproduce's validation passed."""


@pytest.fixture(autouse=True)
def small_defaults(monkeypatch):
    tiny = {"k_l": [3000.0, 4300.0], "d_l": [35.0], "E_in": [1.0], "k_g": [4400.0], "d_g": [35.0]}
    monkeypatch.setattr(
        sweep_mod, "default_grid", lambda: {k: np.array(v) for k, v in tiny.items()}
    )

    def validate_only(out_dir="out", **kwargs):
        reproduce_mod.check_out_dir(out_dir)
        raise _StudyWouldRun

    monkeypatch.setattr(reproduce_mod, "reproduce", validate_only)


@contextlib.contextmanager
def sandbox():
    """A fresh working folder with things to trip over: a folder, a file, a symlink."""
    old = os.getcwd()
    d = Path(tempfile.mkdtemp(prefix="hasta-fuzz-"))
    (d / "dir.csv").mkdir()
    (d / "file.csv").write_text("a user's file\n")
    (d / "link.csv").symlink_to(d / "file.csv")
    os.chdir(d)
    try:
        yield d
    finally:
        os.chdir(old)
        shutil.rmtree(d, ignore_errors=True)


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except _StudyWouldRun:
            code = 0
    return code, out.getvalue(), err.getvalue()


def check(argv) -> tuple[int, str, str]:
    code, out, err = run(argv)
    event(f"exit {code}")  # shown by pytest --hypothesis-show-statistics
    assert code in (0, 2, 130), (argv, code, err)
    assert "Traceback" not in err + out, (argv, err)
    if code == 2:
        assert err.endswith("\n") and err.count("\n") == 1, (argv, err)
    return code, out, err


# --------------------------------------------------------------------------- value strategies
HOSTILE = st.sampled_from(
    [
        "1" * 401,
        "-" + "9" * 400,
        "1e400",
        "-1e400",
        "nan",
        "inf",
        "-inf",
        "",
        " ",
        "0",
        "-0",
        "-3000",
        "-3000,4000",
        "abc",
        "3,",
        ",",
        ":",
        "1:2",
        "1:0:5",
        "5:1:1",
        "5:-1:1",
        "0x10",
        "1_000",
        "\u22125",
        "1e-320",
        "4000,4000",
        "3000,3e3",
        "--k-l",
        "-h",
    ]
)
MODERATE = st.floats(1e-3, 1e6, allow_nan=False).map(lambda v: f"{v:.6g}")
AXIS_VALUE = st.one_of(
    st.lists(MODERATE, min_size=1, max_size=2).map(",".join),
    st.tuples(MODERATE, st.floats(1, 1e4).map(lambda v: f"{v:.4g}"), st.integers(0, 1)).map(
        lambda a: f"{a[0]}:{a[1]}:{float(a[0]) + float(a[1]) * a[2]:.10g}"
    ),
    HOSTILE,
    st.lists(st.one_of(MODERATE, HOSTILE), min_size=1, max_size=3).map(",".join),
)
#: Physical values per axis (the clean command lines scale them by 0.5 ... 2).
BASE = {"--k-l": 4000, "--d-l": 35, "--E-in": 1.5, "--k-g": 4000, "--d-g": 40}
FACTORS = st.lists(
    st.sampled_from([0.5, 0.75, 1.0, 1.25, 2.0]), min_size=1, max_size=2, unique=True
)
AXES = ["--k-l", "--d-l", "--E-in", "--k-g", "--d-g", "--h0", "--m-b", "--m-t", "--l"]
PATHS = st.sampled_from(
    [
        "a.csv",
        "b.parquet",
        "a.txt",
        "noext",
        "dir.csv",
        "file.csv",
        "link.csv",
        "./a.csv",
        "missing/a.csv",
        "file.csv/a.csv",
        "/proc/self/a.csv",
        "a.CSV",
        "",
    ]
)
TOML_VALUE = st.one_of(
    MODERATE.map(float),
    st.lists(MODERATE.map(float), min_size=0, max_size=2),
    st.sampled_from(
        [
            int("1" * 401),
            -int("9" * 400),
            True,
            "x",
            "1:1:2",
            "2400:500:2900",
            {"start": 1, "stop": 2, "step": 1},
            {"start": 1, "stop": int("1" * 401), "step": 1},
            {"start": True, "stop": 2, "step": 1},
            {"start": 1, "stop": 2},
            {"start": 1, "stop": 0, "step": 1},
            {"start": 1, "stop": 2, "step": 0},
            [[1.0, 2.0]],
            [4000, 4000],
            float("inf"),
            float("nan"),
        ]
    ),
)
TOML_KEYS = st.sampled_from(["k_l", "d_l", "E_in", "k_g", "d_g", "h0", "m_b", "k_x", "grid"])


def toml_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return {float("inf"): "inf", float("-inf"): "-inf"}.get(
            value, "nan" if value != value else repr(value)
        )
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    return "{" + ", ".join(f"{k} = {toml_text(v)}" for k, v in value.items()) + "}"


@st.composite
def toml_grids(draw) -> str:
    top = draw(st.dictionaries(TOML_KEYS, TOML_VALUE, max_size=3))
    table = draw(st.one_of(st.none(), st.dictionaries(TOML_KEYS, TOML_VALUE, max_size=3)))
    lines = [f"{k} = {toml_text(v)}" for k, v in top.items()]
    if table is not None:
        lines += ["[grid]"] + [f"{k} = {toml_text(v)}" for k, v in table.items()]
    text = "\n".join(lines) + "\n"
    return draw(st.one_of(st.just(text), st.just(text[: len(text) // 2]), st.just("[grid\n")))


# ------------------------------------------------------------------------------------ sweep
@st.composite
def sweep_argv(draw):
    """Half the time a valid command line (small grid), else one with hostile parts."""
    clean = draw(st.booleans())
    hops = "25" if clean else draw(st.sampled_from(["10", "25", "0", "x", "1e3"]))
    argv = ["sweep", "--no-progress", "--max-hops", hops]
    for flag in draw(
        st.lists(st.sampled_from(AXES[:5] if clean else AXES), max_size=5, unique=True)
    ):
        if clean:
            argv += [flag, ",".join(f"{BASE[flag] * f:.4g}" for f in draw(FACTORS))]
        else:
            argv += [flag, draw(AXIS_VALUE)]
    if not clean and draw(st.booleans()):
        argv += ["--grid", "grid.toml"]
    for flag, name in (("--out", "s.csv"), ("--best-out", "b.parquet")):
        if draw(st.booleans()):
            argv += [flag, name if clean else draw(PATHS)]
    if draw(st.booleans()):
        argv += ["--apex-tol", "1e-8" if clean else draw(st.one_of(HOSTILE, MODERATE))]
    extras = ["--robot-guards", "--toe-clearance"] + ([] if clean else ["--bogus", "extra"])
    argv += draw(st.lists(st.sampled_from(extras), max_size=2, unique=True))
    return argv


@FUZZ
@given(sweep_argv(), toml_grids())
def test_fuzz_sweep(argv, grid):
    with sandbox() as d:
        (d / "grid.toml").write_text(grid)
        before = (d / "file.csv").read_text()
        code, _, _ = check(argv)
        assert (d / "file.csv").read_text() == before or code == 0
        assert (d / "link.csv").is_symlink()  # never replaced by a regular file


# -------------------------------------------------------------------------------- reproduce
@FUZZ
@given(
    st.lists(
        st.one_of(
            st.tuples(st.just("--out"), PATHS.filter(bool)),
            st.tuples(st.sampled_from(["--no-progress", "--bogus", "-x", "--out"])),
            st.tuples(HOSTILE),
        ),
        max_size=3,
    )
)
def test_fuzz_reproduce_arguments(parts):
    argv = ["reproduce"] + [p for part in parts for p in part]
    with sandbox():
        check(argv)


# ----------------------------------------------------------------------- calibrate-emulator
def _trial_rows():
    lines = (EMULATOR / "manifest.csv").read_text().splitlines()
    header, rows = lines[0], lines[1:]
    wanted = (
        "Kp1500_Kd8_r1",
        "Kp2125_Kd20_r1",
        "Kp2750_Kd32_r1",
        "Kp3375_Kd44_r1",
        "Kp1500_Kd56_r1",
    )
    picked = [r for r in rows if r.startswith("trials/m1.5_") and any(w in r for w in wanted)]
    return header, picked


HEADER, ROWS = _trial_rows()


@st.composite
def manifests(draw) -> str:
    """Half the time a valid manifest (3 to 5 distinct trials), else one with hostile parts."""
    clean = draw(st.booleans())
    rows = draw(
        st.lists(st.sampled_from(ROWS), min_size=3 if clean else 0, max_size=5, unique=clean)
    )
    rows = [r.split(",") for r in rows]
    if clean:
        return "\n".join([HEADER] + [",".join(r) for r in rows]) + "\n"
    header = draw(
        st.sampled_from(
            [HEADER, "\ufeff" + HEADER, "file,m_w,K_p,repeat", "a;b;c", HEADER + ",note"]
        )
    )
    mutate = draw(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 8), HOSTILE), max_size=3))
    for i, j, token in mutate:
        if rows:
            row = rows[i % len(rows)]
            row[j % len(row)] = token.replace(",", ";")
    extra = draw(
        st.lists(st.sampled_from(["../outside.txt", "/etc/hostname", "nope.txt"]), max_size=1)
    )
    rows += [[e, "1.5", "1500", "8", "1", "", "y", "full"] for e in extra]
    return "\n".join([header] + [",".join(r) for r in rows]) + "\n"


@settings(FUZZ, max_examples=max(FUZZ.max_examples * 5 // 8, 1))
@given(
    manifests(),
    PATHS.map(lambda p: p.replace(".csv", "")),
    st.lists(
        st.tuples(
            st.sampled_from(["--r2-min", "--outlier-threshold"]), st.one_of(HOSTILE, MODERATE)
        ),
        max_size=2,
    ),
)
def test_fuzz_calibrate_emulator(manifest, out, options):
    with sandbox() as d:
        (d / "set" / "trials").mkdir(parents=True)
        for row in ROWS:
            name = row.split(",")[0]
            shutil.copyfile(EMULATOR / name, d / "set" / name)
        (d / "outside.txt").write_text("not a Tracker file\n")
        (d / "set" / "m.csv").write_text(manifest)
        argv = ["calibrate-emulator", "set/m.csv", "--out", out or "cal", "--no-progress"]
        argv += ["--no-figures"] + [v for pair in options for v in pair]
        check(argv)
        assert not list(d.rglob(".*.tmp-*")), "staging folder left behind"


# ------------------------------------------------------------------------------ ground-gains
JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(10**400), 10**400),
        st.floats(allow_nan=False, allow_infinity=False),
        st.sampled_from([0.0, 1e-320, -1.0, 1e308]),
        st.text(max_size=5),
    ),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=8,
)


@pytest.fixture(scope="module")
def good_mapping():
    from identification.calibration import GroundMapping, fit_line

    x = np.array([1500.0, 2750.0, 4000.0, 2000.0])
    xd = np.array([8.0, 32.0, 56.0, 20.0])
    k = fit_line(x, 1.2 * x + 600 + np.array([1.0, -1.0, 0.5, -0.3]), "K_p")
    d = fit_line(xd, 1.25 * xd + 5 + np.array([0.1, -0.1, 0.05, 0.02]), "K_d")
    return GroundMapping(k_g=k, d_g=d).to_dict()


@FUZZ
@given(
    st.data(),
    st.one_of(st.just("4400"), st.just("4400"), MODERATE, HOSTILE),
    st.one_of(st.just("35"), st.just("35"), MODERATE, HOSTILE),
)
def test_fuzz_ground_gains(good_mapping, data, k_g, d_g):
    kind = data.draw(st.sampled_from(["clean", "edit", "edit", "bytes", "json"]))
    if kind in ("clean", "edit"):
        m = json.loads(json.dumps(good_mapping))
        for _ in range(data.draw(st.integers(0, 2)) if kind == "edit" else 0):
            q = data.draw(st.sampled_from(["k_g", "d_g"]))
            key = data.draw(st.sampled_from(sorted(m[q]) + ["extra"]))
            m[q][key] = data.draw(JSON_VALUES)
        raw = json.dumps(m).encode()
    elif kind == "bytes":
        raw = data.draw(st.binary(max_size=200))
    else:
        raw = json.dumps(data.draw(JSON_VALUES)).encode()
    with sandbox() as d:
        (d / "mapping.json").write_bytes(raw)
        code, out, _ = check(
            ["ground-gains", "--mapping", "mapping.json", "--k-g", k_g, "--d-g", d_g]
        )
        if code == 0:  # printed gains are usable ones
            gains = [float(line.split("=")[1]) for line in out.splitlines()]
            assert len(gains) == 2 and all(np.isfinite(g) and g >= 0 for g in gains), out


# ------------------------------------------------------------------------- anything at all
VOCAB = st.sampled_from(
    ["sweep", "reproduce", "calibrate-emulator", "ground-gains", "--out", "--grid", "--mapping"]
    + AXES
    + ["--help", "-h", "--max-hops", "--apex-tol", "--r2-min", "--no-progress", "x.csv", "m.json"]
)


@FUZZ
@given(st.lists(st.one_of(VOCAB, HOSTILE, st.text(max_size=6)), max_size=6))
def test_fuzz_any_argument_list(argv):
    with sandbox():
        check(argv)
