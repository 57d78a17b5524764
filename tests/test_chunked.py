"""Grids of any size: size accounting before anything is allocated (no huge grid is ever
built here), chunked runs equal to the in-memory run byte for byte, streaming outputs that
leave nothing partial, and the same table from a 2-process Dask LocalCluster on 127.0.0.1."""

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import ParameterError
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study.chunked import (
    MAX_AXIS_VALUES,
    Grid,
    GridSizeError,
    SweepJob,
    TableSink,
    output_kind,
    plan,
    run_chunk,
    run_serial,
)
from hasta_ctrl.study.fixed_point import find_orbits
from hasta_ctrl.study.sweep import best_leg_table, grid_batch, parse_values, write_table

SMALL = {
    "k_l": np.array([5000.0, 3000.0, 4000.0]),  # unsorted on purpose
    "d_l": np.array([35.0]),
    "E_in": np.array([1.0, 2.25]),
    "k_g": np.array([2400.0, 3900.0, 5400.0]),
    "d_g": np.array([15.0, 75.0]),
    "h0": np.array([0.05, 0.03]),
}
OPTIONS = SimOptions(toe_clearance=False)


def _fp_frame(grid):
    return find_orbits(grid_batch(grid), OPTIONS).to_frame()


def _sim_frame(grid):
    return simulate(grid_batch(grid), OPTIONS).to_frame()


# -- accounting ------------------------------------------------------------------------------


def test_an_axis_too_long_is_refused_before_it_is_allocated():
    with pytest.raises(GridSizeError, match=r"'k_l'.*1e\+15 values \(8 PB.*at most 1e\+08"):
        parse_values("k_l", "1:1e-9:1e6")
    with pytest.raises(GridSizeError, match=r"more values than a float counts"):
        parse_values("k_g", "1:1e-300:1e300")
    assert parse_values("k_g", f"1:1:{MAX_AXIS_VALUES // 1000}").size == MAX_AXIS_VALUES // 1000


def test_a_grid_too_large_to_enumerate_is_refused():
    axes = {k: np.arange(1.0, 1001.0) for k in ("k_l", "d_l", "E_in", "k_g", "d_g", "h0", "m_b")}
    axes["E_in"] = axes["E_in"] * 1e-3
    grid = Grid.from_mapping(axes)
    assert grid.n_runs == 10**21
    with pytest.raises(
        GridSizeError, match=r"1e\+21 runs .* cannot be enumerated: at most 4.61e\+18"
    ):
        plan(grid, SweepJob(grid))


def test_a_batch_too_large_to_hold_is_refused_before_the_mesh_exists():
    grid = {"k_l": np.linspace(3000, 5000, 2000), "k_g": np.linspace(2000, 6000, 10_000)}
    with pytest.raises(GridSizeError, match=r"2e\+07 runs; one batch holds at most 1e\+06"):
        grid_batch(grid)


def test_a_table_that_does_not_fit_on_disk_is_refused(tmp_path):
    grid = Grid.from_mapping({"k_l": np.linspace(3000, 5000, 10_000), "k_g": np.arange(1e3, 2e3)})
    job = SweepJob(grid, fmt="csv")
    with pytest.raises(
        GridSizeError, match=r"1e\+07 runs\) would take about 3.68 GB in .*; only 1 MB free"
    ):
        plan(grid, job, tmp_path / "t.csv", free_bytes=lambda folder: 10**6)
    # With room enough it is planned (not run): 2000 chunks of 5000 runs.
    ok = plan(grid, job, tmp_path / "t.csv", free_bytes=lambda folder: 10**13)
    assert len(ok.chunks) == 2000 and ok.chunks[-1] == (9_995_000, 10_000_000)
    assert "10000000 runs in 2000 chunks of up to 5000" in ok.describe()
    # A best-leg table has its own (memory) limit.
    with pytest.raises(GridSizeError, match=r"best-leg table of 1e\+07 runs needs about 4 GB"):
        plan(grid, SweepJob(grid, best=True), best_memory_bytes=2**30)
    with pytest.raises(ValueError, match="chunk size must be a positive number of runs"):
        plan(grid, job, chunk_runs=0)


def test_values_are_checked_without_building_the_grid():
    grid = Grid.from_mapping({"k_l": [3000.0, -1.0], "k_g": np.arange(1e3, 1e6)})
    with pytest.raises(ParameterError, match=r"grid key 'k_l': k_l must be positive, got -1.0$"):
        plan(grid, SweepJob(grid))
    # The coupled rule p = sqrt(2 E_in / k_l) < l at its worst corner.
    grid = Grid.from_mapping({"k_l": [300.0, 3000.0], "E_in": [1.0, 2.25]})
    with pytest.raises(
        ParameterError, match=r"smallest k_l with its largest E_in: pre-comp.*k_l = 300"
    ):
        plan(grid, SweepJob(grid))


# -- chunks ------------------------------------------------------------------------------------


def test_chunks_are_slices_of_the_full_batch():
    grid = Grid.from_mapping(SMALL)
    full = grid_batch(SMALL)
    assert grid.n_runs == len(full) == 72
    for start, stop in grid.chunks(7):
        part = grid.batch(start, stop)
        for k, v in part.values.items():
            np.testing.assert_array_equal(v, full[k][start:stop])


@pytest.mark.parametrize("method", ["simulate", "fixed-point"])
def test_chunked_tables_are_the_in_memory_table_byte_for_byte(tmp_path, method):
    grid = Grid.from_mapping(SMALL)
    frame = (_sim_frame if method == "simulate" else _fp_frame)(SMALL)
    write_table(frame, tmp_path / "ref.csv")
    job = SweepJob(grid, method=method, options=OPTIONS, fmt="csv", best=True)
    summary = run_serial(
        plan(grid, job, tmp_path / "t.csv", chunk_runs=7), tmp_path / "t.csv", "csv"
    )
    assert (tmp_path / "t.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    assert summary.counts == frame["status"].value_counts().to_dict()
    pd.testing.assert_frame_equal(summary.best_leg_table(), best_leg_table(frame))
    for kind in ("parquet", "dataset"):
        job = SweepJob(grid, method=method, options=OPTIONS, fmt="parquet")
        out = tmp_path / f"t-{kind}.parquet"
        run_serial(plan(grid, job, out, chunk_runs=7), out, kind)
        pd.testing.assert_frame_equal(pd.read_parquet(out), frame)
    assert len(list((tmp_path / "t-dataset.parquet").glob("part-*.parquet"))) == 11


def test_outputs_are_all_or_nothing(tmp_path, monkeypatch):
    grid = Grid.from_mapping(SMALL)
    job = SweepJob(grid, options=OPTIONS, fmt="csv")
    checked = plan(grid, job, tmp_path / "t.csv", chunk_runs=10)
    import hasta_ctrl.study.chunked as chunked

    calls = []

    def failing(job, start, stop):
        calls.append(start)
        if start >= 30:
            raise KeyboardInterrupt
        return run_chunk(job, start, stop)

    monkeypatch.setattr(chunked, "run_chunk", failing)
    with pytest.raises(KeyboardInterrupt):
        chunked.run_serial(checked, tmp_path / "t.csv", "csv")
    assert calls == [0, 10, 20, 30]
    assert list(tmp_path.iterdir()) == []  # no partial table, no temporary file


def test_a_dataset_replaces_an_earlier_one_but_never_a_foreign_folder(tmp_path):
    grid = Grid.from_mapping({"k_l": [3000.0, 5000.0]})
    job = SweepJob(grid, options=OPTIONS, fmt="parquet")
    out = tmp_path / "d"
    for _ in range(2):
        run_serial(plan(grid, job, out, chunk_runs=1), out, "dataset")
    assert sorted(p.name for p in out.iterdir()) == [
        "_hasta_sweep.json",
        "part-000000.parquet",
        "part-000001.parquet",
    ]
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="exists and is not a sweep dataset"):
        TableSink(foreign, "dataset")
    assert (foreign / "notes.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match=r"unknown table format '.txt'"):
        output_kind(tmp_path / "t.txt", partitioned=False)


# -- Dask ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def client():
    from hasta_ctrl.study.dask_sweep import dask_client

    with dask_client(n_workers=2) as c:
        workers = c.scheduler_info()["workers"]
        assert len(workers) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)
        yield c


def test_dask_gives_the_serial_table(tmp_path, client):
    from hasta_ctrl.study.dask_sweep import run_dask

    grid = Grid.from_mapping(SMALL)
    for method in ("simulate", "fixed-point"):
        job = SweepJob(grid, method=method, options=OPTIONS, fmt="csv", best=True)
        checked = plan(grid, job, tmp_path / "s.csv", chunk_runs=5)
        serial = run_serial(checked, tmp_path / "s.csv", "csv")
        seen = []
        dask = run_dask(checked, tmp_path / "d.csv", "csv", seen.append, client=client, window=3)
        assert (tmp_path / "d.csv").read_bytes() == (tmp_path / "s.csv").read_bytes()
        assert dask.counts == serial.counts and sum(seen) == 72 and len(seen) == 15
        pd.testing.assert_frame_equal(dask.best_leg_table(), serial.best_leg_table())
        assert dask.peak_rss_bytes > 0
    job = SweepJob(grid, method="fixed-point", options=OPTIONS, fmt="parquet")
    out = tmp_path / "d.parquet"
    run_dask(plan(grid, job, out, chunk_runs=5), out, "dataset", client=client)
    pd.testing.assert_frame_equal(pd.read_parquet(out), _fp_frame(SMALL))


# -- command line ----------------------------------------------------------------------------

AXES = ["--k-l", "3000,5000", "--d-l", "35", "--E-in", "1,2.25", "--k-g", "2400,5400",
        "--d-g", "15,75", "--no-progress"]  # fmt: skip


def test_sweep_by_fixed_points_on_the_command_line(tmp_path, capsys):
    out = tmp_path / "fp.csv"
    assert main(["sweep", *AXES, "--method", "fixed-point", "--sensitivities",
                 "--out", str(out), "--best-out", str(tmp_path / "b.csv")]) == 0  # fmt: skip
    fp = pd.read_csv(out)
    assert main(["sweep", *AXES, "--out", str(tmp_path / "sim.csv")]) == 0
    sim = pd.read_csv(tmp_path / "sim.csv")
    assert list(fp["status"]) == list(sim["status"])
    ok = fp["status"] == "ok"
    assert np.abs(fp["apex_m"][ok] - sim["apex_m"][ok]).max() <= 1e-9
    assert {"orbit", "mu1_re", "dapex_dk_l", "dapex_dE_in"} <= set(fp.columns)
    assert "16 runs in" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--k-l", "1:1e-9:1e6"], "the range has 1e+15 values (8 PB as float64); an axis may"),
        (["--chunk-size", "0"], "--chunk-size: must be between 1 and 50000, got '0'"),
        (["--sensitivities"], "sensitivities need the fixed-point method"),
        (["--method", "fixed-point", "--robot-guards"], "needs the paper physics with its own"),
        (["--method", "fixed-point", "--physics", "robot"], "needs the paper physics with its"),
        (["--partitioned"], "--partitioned needs --out"),
        (["--dask", "--workers", "0"], "--workers: must be between 1 and 64, got '0'"),
        (["--out", "t.txt", "--chunk-size", "4"], "unknown table format '.txt'"),
    ],
)
def test_sweep_scale_out_errors_are_one_line(extra, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", *AXES, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_chunked_sweep_honours_the_physics(tmp_path):
    """The chunked path simulates with the physics asked for (it used to drop --physics)."""
    import pandas as pd

    from hasta_ctrl.cli import main

    grid = ["--k-l", "3351,5341", "--k-g", "2401.7", "--d-g", "71.4", "--d-l", "35"]
    grid += ["--E-in", "0.97", "--no-progress"]
    tables = {}
    for physics in ("paper", "robot"):
        for chunk in ([], ["--chunk-size", "1"]):
            out = tmp_path / f"{physics}{len(chunk)}.csv"
            assert main(["sweep", *grid, "--physics", physics, *chunk, "--out", str(out)]) == 0
            tables[physics, bool(chunk)] = pd.read_csv(out)
    for physics in ("paper", "robot"):
        a, b = tables[physics, False], tables[physics, True]
        assert list(a["status"]) == list(b["status"])
        pd.testing.assert_series_equal(a["apex_m"], b["apex_m"])
    assert list(tables["paper", True]["status"]) != list(tables["robot", True]["status"])
