"""``hasta reproduce`` on a tiny grid: files, tables, figures, report, bad output folders."""

import csv
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from hasta_ctrl.atomic import LEDGER
from hasta_ctrl.study.reproduce import ReproduceReport, reproduce
from hasta_ctrl.study.sweep import SWEEP_COLUMNS

TINY = {
    "k_l": np.array([3000.0, 5000.0]),
    "d_l": np.array([30.0, 40.0]),
    "E_in": np.array([1.0, 2.25]),
    "k_g": np.array([2400.0, 3900.0, 5400.0]),
    "d_g": np.array([15.0, 45.0, 75.0]),
}
FIGURES = {
    "apex_dl30.png",
    "apex_dl40.png",
    "best_leg_dl30.png",
    "best_leg_dl40.png",
    "hopping_region_by_energy.png",
    "hopping_region_legs.png",
    "phase_portrait.png",
}


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])
    return width, height, len(data)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "out"
    report = reproduce(out, progress=False, grid=TINY, calibration=False)
    return out, report


def test_tiny_run_writes_every_file(tiny):
    out, report = tiny
    assert isinstance(report, ReproduceReport)
    assert report.ok, report.errors
    assert report.n_runs == 72
    assert sum(report.status_counts.values()) == 72
    for name in ("sweep.csv", "best_leg.csv", "phase_portrait.csv", "report.md"):
        assert (out / name).is_file(), name
    assert {p.name for p in (out / "figures").iterdir()} == FIGURES
    assert not (out / "calibration").exists()
    hidden = [p for p in out.rglob(".*") if p.name != LEDGER]
    assert not hidden, "temporary files left behind"


def test_sweep_csv_columns_and_rows(tiny):
    out, _ = tiny
    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0][:9]) == SWEEP_COLUMNS
    assert len(rows) == 73
    statuses = {r[8] for r in rows[1:]}
    assert statuses <= {"ok", "no_liftoff", "not_converged", "numerical"} | {
        s for s in statuses if s.startswith("period_")
    }
    assert "ok" in statuses
    with open(out / "best_leg.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:4] == ["d_l", "E_in", "k_g", "d_g"] and "tied_k_l" in header


def test_figures_are_real_images(tiny):
    out, report = tiny
    assert len(report.figures) == len(FIGURES)
    for p in (out / "figures").iterdir():
        w, h, n = png_size(p)
        assert w > 600 and h > 300 and n > 20_000, (p.name, w, h, n)


def test_report_mentions_every_claim_and_links_figures(tiny):
    out, report = tiny
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "72 runs" in text
    for n in range(1, 7):
        assert f"### Claim {n}: " in text
    assert [c.number for c in report.claims] == [1, 2, 3, 4, 5, 6]
    for c in report.claims:
        assert (out / c.figure).is_file(), c.figure
        assert f"({c.figure})" in text
    assert "Skipped (`calibration=False`)" in text
    summary = report.summary()
    assert "claim 6:" in summary and str(out) in summary and "all steps ran" in summary


def test_bad_out_dir_is_a_file(tmp_path):
    target = tmp_path / "out"
    target.write_text("not a folder")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        reproduce(target, progress=False, grid=TINY, calibration=False)
    assert target.read_text() == "not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_bad_out_dir_below_a_file(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="cannot create the output folder"):
        reproduce(tmp_path / "file" / "out", progress=False, grid=TINY, calibration=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def _unwritable_folder(tmp_path):
    """A folder this process cannot write into: a read-only one, or /proc when running as root
    (root ignores permission bits, but nothing can create files in procfs)."""
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        return locked
    return Path("/proc/self")


def test_bad_out_dir_not_writable(tmp_path):
    locked = _unwritable_folder(tmp_path)
    before = sorted(p.name for p in locked.iterdir())
    try:
        with pytest.raises(ValueError, match="cannot create the output folder"):
            reproduce(locked / "out", progress=False, grid=TINY, calibration=False)
        with pytest.raises(ValueError, match="cannot write into the output folder"):
            reproduce(locked, progress=False, grid=TINY, calibration=False)
    finally:
        if locked.is_relative_to(tmp_path):
            locked.chmod(0o700)
    assert sorted(p.name for p in locked.iterdir()) == before


def test_calibration_step_on_the_shipped_synthetic_set(tmp_path):
    grid = {k: v[:1] if k != "k_g" else v for k, v in TINY.items()}
    report = reproduce(tmp_path / "out", progress=False, grid=grid, calibration=True)
    assert report.ok, report.errors
    cal_dir = tmp_path / "out" / "calibration"
    assert (cal_dir / "mapping.json").is_file()
    w, h, n = png_size(cal_dir / "mapping.png")  # the mapping figure is always drawn ...
    assert w > 600 and h > 300 and n > 20_000
    assert not list(cal_dir.glob("trials_*.png"))  # ... the per-trial pages only when asked
    assert {"calibration fits", "calibration figures"} <= set(report.stages)
    cal = report.calibration
    assert abs(cal["k_g"]["slope_rel_error"]) < 0.05
    assert abs(cal["d_g"]["slope_rel_error"]) < 0.05
    text = (tmp_path / "out" / "report.md").read_text(encoding="utf-8")
    assert "synthetic" in text.lower() and "recovered slope" in text
    assert "SYNTHETIC" in report.summary()


def test_rerun_removes_stale_figures_only(tiny, tmp_path):
    """A rerun removes the figures its earlier run wrote and this one does not (another grid's
    d_l), while they are unchanged; files it did not write (or that were changed since) stay."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(tiny[0], out)  # an earlier run with d_l = 30, 40
    stale = out / "figures" / "apex_dl40.png"
    assert stale.is_file()
    edited = out / "figures" / "best_leg_dl40.png"
    edited.write_bytes(b"my own annotated copy")
    mine = out / "figures" / "my_notes.png"
    mine.write_bytes(b"user file")
    my_own_kind = out / "figures" / "apex_dl99.png"  # named like ours, but never written by us
    my_own_kind.write_bytes(b"user file of the same kind")
    grid = {**TINY, "d_l": np.array([30.0, 35.0])}
    report = reproduce(out, progress=False, grid=grid, calibration=False)
    assert not stale.exists()
    assert edited.read_bytes() == b"my own annotated copy"
    assert mine.read_bytes() == b"user file"
    assert my_own_kind.read_bytes() == b"user file of the same kind"
    assert (out / "figures" / "apex_dl35.png").is_file()
    assert all(p.exists() for p in report.figures)


def _pixels(path):
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).reshape(-1, 3)


def _count(pixels, hex_colour):
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    return int((pixels == rgb).all(axis=1).sum())


def test_figure_colours_mean_what_the_tables_say(tiny):
    """The stiffest leg is red, the softest blue, exactly where best_leg.csv says they win;
    failed runs are grey where sweep.csv has failures."""
    import pandas as pd

    from hasta_ctrl.study.figures import _FAIL, LEG_COLOURS

    out, _ = tiny
    best = pd.read_csv(out / "best_leg.csv")
    sweep = pd.read_csv(out / "sweep.csv")
    soft, stiff = LEG_COLOURS[0], LEG_COLOURS[2]  # two legs: blue and red
    for d_l in (30, 40):
        px = _pixels(out / "figures" / f"best_leg_dl{d_l}.png")
        tied = best.loc[best["d_l"] == d_l, "tied_k_l"].fillna("").astype(str)
        for colour, leg in ((soft, "3000"), (stiff, "5000")):
            wins = tied.map(lambda s, leg=leg: leg in s.split(";")).any()
            assert (_count(px, colour) > 2000) == wins, (d_l, leg, wins)
        all_fail = bool((best.loc[best["d_l"] == d_l, "n_ok"] == 0).any())
        assert (_count(px, _FAIL) > 500) == all_fail
        failed = bool((sweep.loc[sweep["d_l"] == d_l, "status"] != "ok").any())
        assert (_count(_pixels(out / "figures" / f"apex_dl{d_l}.png"), _FAIL) > 500) == failed
    for name in FIGURES:  # every figure has real content, not a blank canvas
        px = _pixels(out / "figures" / name)
        assert len(np.unique(px[:: max(1, len(px) // 50_000)], axis=0)) > 20, name


def test_ties_split_the_cell_softest_leg_left():
    from hasta_ctrl.study.figures import _split_cells

    legs = np.array([3000.0, 4000.0, 5000.0])
    ke = np.array([0.0, 1.0, 3.0])  # two cells, the second twice as wide
    tied = np.empty((1, 2), dtype=object)
    tied[0, 0], tied[0, 1] = [3000.0, 5000.0], [3000.0, 4000.0, 5000.0]
    xe, idx = _split_cells(tied, legs, ke)
    assert idx.shape == (1, 12) and xe.shape == (13,)  # 6 sub-columns: halves and thirds
    assert idx[0, :6].tolist() == [0, 0, 0, 2, 2, 2]
    assert idx[0, 6:].tolist() == [0, 0, 1, 1, 2, 2]
    assert np.allclose(xe[[0, 3, 6, 8, 10, 12]], [0.0, 0.5, 1.0, 5 / 3, 7 / 3, 3.0])
    tied[0, 1] = []
    assert (_split_cells(tied, legs, ke)[1][0, 6:] == -1).all()  # all fail: no colour


def test_workers_and_in_process_draw_the_same_figures(tiny, tmp_path):
    out, _ = tiny
    report = reproduce(
        tmp_path / "serial", progress=False, grid=TINY, calibration=False, figure_workers=0
    )
    assert report.ok, report.errors
    for name in FIGURES:
        assert (tmp_path / "serial" / "figures" / name).read_bytes() == (
            out / "figures" / name
        ).read_bytes(), name


def test_stage_times_are_reported(tiny):
    out, report = tiny
    assert list(report.stages)[:4] == ["sweep", "phase portrait", "claims", "figures"]
    assert list(report.stages)[-1] == "report"
    for name, st in report.stages.items():
        assert st.cpu_s >= 0 and (st.wall_s != st.wall_s or st.wall_s >= 0), name
    assert report.stages["figures"].cpu_s > 0
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "| figures |" in text and "| sweep |" in text
    assert "stages [s]: sweep" in report.summary()


def test_calibration_pages_only_when_asked():
    from types import SimpleNamespace

    import pandas as pd

    from hasta_ctrl.cli import build_parser
    from identification.calibration_figures import figure_jobs

    parser = build_parser()
    assert parser.parse_args(["reproduce", "--calibration-pages"]).calibration_pages
    assert not parser.parse_args(["reproduce"]).calibration_pages
    result = SimpleNamespace(fits=pd.DataFrame(index=range(31)))
    assert [j.name for j in figure_jobs(result, "x", pages=False)] == ["mapping"]
    jobs = figure_jobs(result, "x", pages=True)
    assert [j.name for j in jobs] == ["mapping", "trials_01", "trials_02", "trials_03"]
    assert {j.stage for j in jobs} == {"calibration figures"}
