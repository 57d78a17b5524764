"""Sweeps of any size: grids enumerated without their mesh, run chunk by chunk, streamed to disk.

A grid is the Cartesian product of its axes (:class:`Grid`); run ``i`` is the multi-index
``np.unravel_index(i, shape)`` in the order of :func:`hasta_ctrl.study.sweep.grid_batch`
(``k_l, d_l, E_in, k_g, d_g``, then the other fields), so a chunk ``[start, stop)`` is built from
the axes alone and the full mesh never exists. Each chunk is simulated (or solved for its
fixed points, :mod:`hasta_ctrl.study.fixed_point`) and encoded by :func:`run_chunk`; a
:class:`TableSink` writes the encoded chunks in order: one CSV file, one Parquet file (a row
group per chunk) or a partitioned Parquet dataset (a folder with one ``part-NNNNNN.parquet``
per chunk). Every run's results depend on its own parameters only (a batch never mixes runs),
so the table is the same, byte for byte, whatever the chunk size and wherever the chunks run:
in this process (:func:`run_serial`) or on a Dask cluster (:mod:`hasta_ctrl.study.dask_sweep`).

Sizes are checked before anything is allocated (:func:`plan`): an axis of more than
:data:`MAX_AXIS_VALUES` values or a grid of more than :data:`MAX_RUNS` runs cannot be
enumerated; a table that would not fit in the output folder's free space, or a best-leg table
larger than :data:`BEST_MEMORY_BYTES`, is refused; each with a :class:`GridSizeError` naming
the size and the limit. Nothing partial is ever left: outputs are written to a temporary
file or folder beside the target and renamed into place when complete.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hasta_ctrl.params import RUN_FIELDS, ParamBatch, ParameterError
from hasta_ctrl.sim.simulate import SimOptions

__all__ = [
    "GridSizeError",
    "Grid",
    "SweepJob",
    "ChunkResult",
    "Plan",
    "TableSink",
    "plan",
    "run_chunk",
    "run_serial",
    "SweepSummary",
    "MAX_AXIS_VALUES",
    "MAX_RUNS",
    "MAX_BATCH_RUNS",
    "check_axis_count",
    "DEFAULT_CHUNK_RUNS",
    "IN_MEMORY_MAX_RUNS",
    "BEST_MEMORY_BYTES",
    "METHODS",
]

#: Most values one axis may have (its values are held as one float64 array: 0.8 GB).
MAX_AXIS_VALUES = 100_000_000
#: Most runs a grid may have: run indices are int64 (and no disk would hold more anyway).
MAX_RUNS = 2**62
#: Most runs one in-memory batch may have (:func:`hasta_ctrl.study.sweep.grid_batch`).
MAX_BATCH_RUNS = 1_000_000
#: Runs per chunk by default. A simulated chunk keeps per-hop records for all its runs up to the
#: longest run's hop (13 x 8 bytes per hop and run, to 301 hops): about 0.6 GB peak per process
#: at 5000 runs (measured), 1.7 GB at 20000.
DEFAULT_CHUNK_RUNS = 5_000
#: Grids up to this many runs may run as one in-memory batch (``hasta sweep``'s plain path);
#: larger ones always run in chunks.
IN_MEMORY_MAX_RUNS = 50_000
#: Memory the best-leg table of a chunked sweep may use (its input: 12 numbers per run).
BEST_MEMORY_BYTES = 4 * 2**30
#: Bytes per run the best-leg computation needs (its columns and pandas' group-by working set).
_BEST_BYTES_PER_RUN = 400
#: Estimated bytes per table cell on disk, with a margin of about 1.5 (the paper grid's tables
#: take 10 (CSV text) and 3.5 (Parquet) bytes per cell).
_CELL_BYTES = {"csv": 16, "parquet": 8}
#: The sweep methods.
METHODS = ("simulate", "fixed-point")
_ORDER = ("k_l", "d_l", "E_in", "k_g", "d_g")
_BEST_KEYS = ("k_l", "d_l", "E_in", "k_g", "d_g", "m_b", "m_t", "l", "g", "h0")
_MARKER = "_hasta_sweep.json"


class GridSizeError(ParameterError):
    """A grid that cannot be enumerated, or whose table would not fit where it must go."""


def _size(nbytes: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if abs(nbytes) < 1000 or unit == "EB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1000
    raise AssertionError  # pragma: no cover


def check_axis_count(name: str, count: float) -> int:
    """The number of values of a range axis, refused (before anything is allocated) when it is
    not finite or above :data:`MAX_AXIS_VALUES`."""
    if not math.isfinite(count) or count > MAX_AXIS_VALUES:
        shown = (
            f"{count:.3g} values ({_size(8 * count)} as float64)"
            if math.isfinite(count)
            else "more values than a float counts"
        )
        raise GridSizeError(
            f"grid key {name!r}: the range has {shown}; an axis may have at most "
            f"{MAX_AXIS_VALUES:.0e} values"
        )
    return int(count)


@dataclass(frozen=True)
class Grid:
    """A Cartesian grid of run fields (``names``, ``axes``) enumerated in run order."""

    names: tuple
    axes: tuple

    @classmethod
    def from_mapping(cls, grid: dict) -> Grid:
        """From ``{field: values}`` (as :func:`hasta_ctrl.study.sweep.parse_values` gives)."""
        unknown = [k for k in grid if k not in RUN_FIELDS]
        if unknown:
            raise ParameterError(f"unknown grid key {unknown[0]!r}; known: {', '.join(RUN_FIELDS)}")
        names = [k for k in _ORDER if k in grid] + [k for k in grid if k not in _ORDER]
        axes = []
        for k in names:
            axis = np.atleast_1d(np.asarray(grid[k], dtype=float))
            if axis.ndim != 1 or axis.size == 0:
                raise ParameterError(f"grid key {k!r}: expected a non-empty list of numbers")
            check_axis_count(k, axis.size)
            axes.append(axis)
        return cls(names=tuple(names), axes=tuple(axes))

    @property
    def shape(self) -> tuple:
        return tuple(a.size for a in self.axes)

    @property
    def n_runs(self) -> int:
        """Number of runs (a Python int: exact however large)."""
        return math.prod(self.shape)

    def batch(self, start: int, stop: int) -> ParamBatch:
        """Runs ``start .. stop - 1`` as a validated :class:`ParamBatch` (only those are built)."""
        flat = np.arange(start, stop, dtype=np.int64)
        index = np.unravel_index(flat, self.shape)
        return ParamBatch.from_arrays(
            **{k: a[i] for k, a, i in zip(self.names, self.axes, index, strict=True)}
        )

    def chunks(self, chunk_runs: int) -> list[tuple[int, int]]:
        """``[start, stop)`` of every chunk of at most ``chunk_runs`` runs."""
        n = self.n_runs
        return [(s, min(s + chunk_runs, n)) for s in range(0, n, chunk_runs)]

    def validate(self) -> None:
        """Check every value without building the grid. The per-field rules (finite, positive,
        non-negative) hold for an axis when they hold for its extremes and its first value that
        is not finite; the coupled rule ``p = sqrt(2 E_in / k_l) < l`` at its worst corner."""
        for name, axis in zip(self.names, self.axes, strict=True):
            bad = np.flatnonzero(~np.isfinite(axis))
            pick = bad[:1] if bad.size else np.unique([np.argmin(axis), np.argmax(axis)])
            try:
                ParamBatch.from_arrays(**{name: axis[pick]})
            except ParameterError as exc:
                if name in ("k_l", "E_in", "l") and "pre-compression" in str(exc):
                    continue  # the corner check below decides, with the grid's own values
                text = re.sub(r" \(run \d+\)", "", str(exc))
                raise ParameterError(f"grid key {name!r}: {text}") from None
        corner = {}
        for name, choose in (("k_l", np.min), ("E_in", np.max), ("l", np.min)):
            if name in self.names:
                corner[name] = float(choose(self.axes[self.names.index(name)]))
        try:
            ParamBatch.from_arrays(**corner)
        except ParameterError as exc:
            text = re.sub(r", run \d+\)", ")", str(exc))
            raise ParameterError(f"the grid's smallest k_l with its largest E_in: {text}") from None


@dataclass(frozen=True)
class SweepJob:
    """Everything a chunk needs (picklable, sent once to every Dask worker).

    ``fmt``: ``"csv"``, ``"parquet"`` (encoded chunks) or ``None`` (no table kept: only the
    counts, the preview and, with ``best``, the best-leg columns)."""

    grid: Grid
    method: str = "simulate"
    options: SimOptions = field(default_factory=lambda: SimOptions(toe_clearance=False))
    sensitivities: bool = False
    fmt: str | None = None
    best: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; use one of {', '.join(METHODS)}")
        if self.sensitivities and self.method != "fixed-point":
            raise ValueError("sensitivities need the fixed-point method (--method fixed-point)")
        if self.fmt not in (None, "csv", "parquet"):
            raise ValueError(f"unknown table format {self.fmt!r}")

    def frame(self, start: int, stop: int):
        """The sweep table of runs ``start .. stop - 1``."""
        batch = self.grid.batch(start, stop)
        if self.method == "simulate":
            from hasta_ctrl.sim.simulate import simulate

            return simulate(batch, self.options).to_frame()
        from hasta_ctrl.study.fixed_point import find_orbits

        return find_orbits(batch, self.options, sensitivities=self.sensitivities).to_frame()


@dataclass
class ChunkResult:
    """One chunk's outcome: its encoded table (``payload``), status counts, up to 20 ``ok``
    rows (``preview``), the best-leg columns (``best``), its compute time, and the process that
    ran it (``pid``) with that process's peak memory so far (``peak_rss_bytes``, 0 if unknown)
    and the CPU seconds the chunk took there (``cpu_seconds``)."""

    start: int
    stop: int
    payload: bytes | None
    counts: dict
    preview: object
    best: object
    seconds: float
    peak_rss_bytes: int = 0
    pid: int = 0
    cpu_seconds: float = 0.0


def _peak_rss() -> int:
    try:
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    except (ImportError, OSError):  # pragma: no cover - not POSIX
        return 0


def encode(frame, fmt: str, header: bool) -> bytes:
    """A chunk's table as CSV text (``header`` on the first chunk only) or Parquet bytes."""
    if fmt == "csv":
        return frame.to_csv(index=False, header=header).encode()
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    return buf.getvalue()


def run_chunk(job: SweepJob, start: int, stop: int) -> ChunkResult:
    """Run and encode one chunk (what a Dask task does; also the serial loop's body)."""
    t0, c0 = time.perf_counter(), time.process_time()
    frame = job.frame(start, stop)
    payload = None if job.fmt is None else encode(frame, job.fmt, header=start == 0)
    ok = frame[frame["status"] == "ok"]
    preview = ok.loc[:, ["k_l", "d_l", "E_in", "k_g", "d_g", "apex_m", "hops"]].head(20)
    best = None
    if job.best:
        best = frame.loc[:, list(_BEST_KEYS) + ["apex_m", "status"]]
        best = best.astype({"status": "category"})
    counts = dict(Counter(frame["status"]))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return ChunkResult(
        start, stop, payload, counts, preview, best, seconds, _peak_rss(), os.getpid(), cpu
    )


@dataclass(frozen=True)
class Plan:
    """A checked sweep: its job, chunks and the estimated sizes."""

    job: SweepJob
    chunks: list
    n_runs: int
    table_bytes: int
    chunk_runs: int

    def describe(self) -> str:
        k = len(self.chunks)
        what = f"{self.n_runs} runs in {k} chunk{'s' if k != 1 else ''} of up to {self.chunk_runs}"
        if self.job.fmt is not None:
            what += f", table about {_size(self.table_bytes)}"
        return what


def _columns(job: SweepJob) -> int:
    """Columns of the sweep table of ``job`` (for the size estimate)."""
    n = 23 if job.method == "simulate" else 34
    if job.options.toe_clearance and job.method == "simulate":
        n += 1
    return n + (9 if job.sensitivities else 0)


def plan(
    grid: Grid,
    job: SweepJob,
    out: str | os.PathLike | None = None,
    *,
    chunk_runs: int = DEFAULT_CHUNK_RUNS,
    best_memory_bytes: int = BEST_MEMORY_BYTES,
    free_bytes=None,
) -> Plan:
    """Check a sweep's sizes before anything is allocated and cut it into chunks.

    Raises :class:`GridSizeError` when the grid has more than :data:`MAX_RUNS` runs, when its
    table (estimated from its columns) would not fit in ``out``'s folder (``free_bytes(folder)``,
    default :func:`shutil.disk_usage`), or when the best-leg table would need more than
    ``best_memory_bytes``; :class:`ValueError` for a bad ``chunk_runs``.
    """
    if isinstance(chunk_runs, bool) or not isinstance(chunk_runs, int) or chunk_runs < 1:
        raise ValueError(f"chunk size must be a positive number of runs, got {chunk_runs!r}")
    n = grid.n_runs
    if n > MAX_RUNS:
        raise GridSizeError(
            f"the grid has {n:.3g} runs ({' x '.join(map(str, grid.shape))}); it cannot be "
            f"enumerated: at most {MAX_RUNS:.3g} runs"
        )
    cells = _CELL_BYTES.get(job.fmt or "csv")
    table = n * _columns(job) * cells
    if out is not None and job.fmt is not None:
        folder = Path(out).parent if str(Path(out).parent) else Path(".")
        free = (free_bytes or (lambda p: shutil.disk_usage(p).free))(folder)
        if table > free:
            raise GridSizeError(
                f"the grid's table ({n:.3g} runs) would take about {_size(table)} in {folder}; "
                f"only {_size(free)} free there"
            )
    if job.best and n * _BEST_BYTES_PER_RUN > best_memory_bytes:
        raise GridSizeError(
            f"the best-leg table of {n:.3g} runs needs about {_size(n * _BEST_BYTES_PER_RUN)} of "
            f"memory; the limit is {_size(best_memory_bytes)} (leave out --best-out, or split "
            "the grid)"
        )
    grid.validate()
    return Plan(job, grid.chunks(chunk_runs), n, table, chunk_runs)


class TableSink:
    """Writes encoded chunks in order to ``path``: ``"csv"`` (one file), ``"parquet"`` (one file,
    a row group per chunk) or ``"dataset"`` (a folder of ``part-NNNNNN.parquet``). Output goes to
    a temporary file or folder beside the target; :meth:`commit` renames it into place,
    :meth:`abort` (or leaving the ``with`` block by an exception) removes it."""

    def __init__(self, path: str | os.PathLike, kind: str):
        if kind not in ("csv", "parquet", "dataset"):
            raise ValueError(f"unknown table kind {kind!r}")
        self.path = Path(path)
        self.kind = kind
        self.parts = 0
        self._writer = None
        parent = self.path.parent if str(self.path.parent) else Path(".")
        check_target(self.path, kind)
        from hasta_ctrl.atomic import default_mode

        if kind == "dataset":
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
            os.chmod(self.tmp, default_mode(0o777))
            self._fh = None
        else:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=parent)
            os.chmod(tmp, default_mode())
            self.tmp = Path(tmp)
            self._fh = os.fdopen(fd, "wb")

    def write(self, payload: bytes) -> None:
        if self.kind == "csv":
            self._fh.write(payload)
        elif self.kind == "dataset":
            (self.tmp / f"part-{self.parts:06d}.parquet").write_bytes(payload)
        else:
            import pyarrow.parquet as pq

            table = pq.read_table(io.BytesIO(payload))
            if self._writer is None:
                self._writer = pq.ParquetWriter(self._fh, table.schema)
            self._writer.write_table(table.cast(self._writer.schema))
        self.parts += 1

    def commit(self, meta: dict | None = None) -> Path:
        if self._writer is not None:
            self._writer.close()
        if self._fh is not None:
            self._fh.close()
        if self.kind == "dataset":
            info = {"parts": self.parts, **(meta or {})}
            (self.tmp / _MARKER).write_text(json.dumps(info, indent=1) + "\n")
            old = None
            if self.path.exists():  # an earlier sweep dataset (check_target made sure)
                old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
                os.replace(self.path, old)
            os.replace(self.tmp, self.path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            if self._fh is not None and not self._fh.closed:
                self._fh.close()
        finally:
            if self.tmp.is_dir():
                shutil.rmtree(self.tmp, ignore_errors=True)
            elif self.tmp.exists():
                self.tmp.unlink()

    def __enter__(self) -> TableSink:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is not None:
            self.abort()


def check_target(path: Path, kind: str) -> None:
    """Fail early, with one line, when ``path`` cannot receive a table of ``kind``."""
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"cannot write {path}: folder {parent} is not writable")
    if kind == "dataset":
        if path.is_file() or path.is_symlink():
            raise ValueError(f"cannot write the dataset {path}: a file of that name exists")
        if path.is_dir() and any(path.iterdir()) and not (path / _MARKER).is_file():
            raise ValueError(
                f"cannot write the dataset {path}: the folder exists and is not a sweep dataset "
                f"(no {_MARKER}); remove it or choose another --out"
            )
    elif path.is_dir():
        raise ValueError(f"cannot write {path}: it is a directory")


@dataclass
class SweepSummary:
    """What a chunked sweep reports: status counts, up to 20 ``ok`` rows, the best-leg input
    (when asked), the output path, seconds, chunks, the largest peak memory of a process that
    ran chunks, and per such process (pid) its peak memory and the chunks it ran."""

    n_runs: int
    counts: Counter
    preview: object
    best: object
    path: Path | None
    seconds: float
    chunks: int
    peak_rss_bytes: int = 0
    workers: dict = field(default_factory=dict)
    cpu_seconds: float = 0.0

    def counts_text(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.counts.most_common())

    def best_leg_table(self):
        """The best-leg table (:func:`hasta_ctrl.study.sweep.best_leg_table`) of the sweep."""
        from hasta_ctrl.study.sweep import best_leg_table

        return best_leg_table(self.best)


def collect(results, plan_: Plan, out=None, kind=None, progress=None) -> SweepSummary:
    """Consume chunk results in chunk order, writing each to ``out`` (a :class:`TableSink` of
    ``kind``) and gathering the summary. ``results`` yields :class:`ChunkResult` in order."""
    import pandas as pd

    t0 = time.perf_counter()
    counts: Counter = Counter()
    previews, bests = [], []
    have_preview = 0
    peak = 0
    cpu = 0.0
    workers: dict = {}
    sink = TableSink(out, kind) if out is not None else None
    try:
        for res in results:
            counts.update(res.counts)
            if have_preview < 20 and len(res.preview):
                previews.append(res.preview)
                have_preview += len(res.preview)
            if res.best is not None:
                bests.append(res.best)
            if sink is not None:
                sink.write(res.payload)
            peak = max(peak, res.peak_rss_bytes)
            cpu += res.cpu_seconds
            seen = workers.setdefault(res.pid, [0, 0])
            seen[0] = max(seen[0], res.peak_rss_bytes)
            seen[1] += 1
            if progress is not None:
                progress(res.stop - res.start)
        path = None
        if sink is not None:
            path = sink.commit({"runs": plan_.n_runs, "chunk_runs": plan_.chunk_runs})
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    preview = pd.concat(previews, ignore_index=True).head(20) if previews else pd.DataFrame()
    best = None
    if bests:
        best = pd.concat(bests, ignore_index=True)
        best["status"] = best["status"].astype(str)
    return SweepSummary(
        plan_.n_runs,
        counts,
        preview,
        best,
        path,
        time.perf_counter() - t0,
        len(plan_.chunks),
        peak,
        {pid: tuple(v) for pid, v in workers.items()},
        cpu,
    )


def run_serial(plan_: Plan, out=None, kind=None, progress=None) -> SweepSummary:
    """Run every chunk of ``plan_`` in this process, in order, streaming to ``out``."""
    job = plan_.job
    results = (run_chunk(job, s, e) for s, e in plan_.chunks)
    return collect(results, plan_, out, kind, progress)


def output_kind(path: str | os.PathLike, partitioned: bool) -> tuple[str, str]:
    """``(fmt, kind)`` of an output path: CSV, one Parquet file, or (``partitioned``) a
    Parquet dataset folder."""
    suffix = Path(path).suffix.lower()
    if partitioned:
        return "parquet", "dataset"
    if suffix == ".csv":
        return "csv", "csv"
    if suffix in (".parquet", ".pq"):
        return "parquet", "parquet"
    raise ValueError(
        f"cannot write {path}: unknown table format {suffix or '(none)'!r}; use .csv or .parquet"
        " (or --partitioned for a Parquet dataset folder)"
    )
