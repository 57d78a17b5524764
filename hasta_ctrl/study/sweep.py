"""Parameter sweeps (the paper's simulation study) and the best-leg table.

A grid maps run fields (:data:`hasta_ctrl.params.RUN_FIELDS`) to values; every combination is one
run, in the order ``k_l, d_l, E_in, k_g, d_g`` then any other field. Values are a number, a list,
a MATLAB-style range string ``"start:step:stop"`` (stop included, as in Table I) or a TOML table
``{start, stop, step}``. The default grid is Table I's (``data/table1.toml``): 5616 runs.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from hasta_ctrl.atomic import atomic_path
from hasta_ctrl.params import RUN_FIELDS, ParamBatch, ParameterError, load_toml, table1
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study.chunked import MAX_BATCH_RUNS, GridSizeError, check_axis_count

__all__ = [
    "SWEEP_COLUMNS",
    "SWEEP_OPTIONS",
    "TIE_M",
    "default_grid",
    "parse_values",
    "load_grid",
    "grid_batch",
    "run_sweep",
    "best_leg_table",
    "write_table",
    "check_writable",
]

#: The columns every sweep table starts with, in this order.
SWEEP_COLUMNS = ("k_l", "d_l", "E_in", "k_g", "d_g", "apex_m", "apex_std_m", "hops", "status")
#: The paper's tie rule: legs whose apex is within 1 mm of the best are ties.
TIE_M = 1e-3
#: Sweeps report steady-state apexes; the per-hop toe clearance is not part of their table.
SWEEP_OPTIONS = SimOptions(toe_clearance=False)
_ORDER = ("k_l", "d_l", "E_in", "k_g", "d_g")


def parse_values(name: str, spec) -> np.ndarray:
    """Values of one grid axis from a number, a list, ``"a:step:b"``, ``"a,b,c"`` or a table
    ``{start, stop, step}``; raises ``ValueError`` naming the axis."""
    if name not in RUN_FIELDS:
        raise ParameterError(f"unknown grid key {name!r}; known: {', '.join(RUN_FIELDS)}")
    if isinstance(spec, dict):
        missing = {"start", "stop", "step"} - set(spec)
        extra = set(spec) - {"start", "stop", "step"}
        if missing or extra:
            raise ParameterError(
                f"grid key {name!r}: a range needs exactly start, stop and step"
                f" (got {', '.join(sorted(spec))})"
            )
        return _range(name, spec["start"], spec["step"], spec["stop"])
    if isinstance(spec, str):
        text = spec.strip()
        try:
            numbers = [float(p) for p in text.split(":" if ":" in text else ",") if p.strip()]
        except ValueError:
            numbers = None
        if numbers is None or (":" in text and len(numbers) != 3):
            raise ParameterError(
                f"grid key {name!r}: cannot read {spec!r} (use 'a,b,c' or 'start:step:stop')"
            )
        if ":" in text:
            return _range(name, *numbers)
        spec = numbers
    if isinstance(spec, bool):
        raise ParameterError(f"grid key {name!r}: expected numbers, got {spec!r}")
    values = np.atleast_1d(np.asarray(spec, dtype=object))
    try:
        arr = values.astype(float)
    except (TypeError, ValueError):
        raise ParameterError(f"grid key {name!r}: expected numbers, got {spec!r}") from None
    if arr.ndim != 1 or arr.size == 0:
        raise ParameterError(f"grid key {name!r}: expected a non-empty list of numbers")
    if any(isinstance(v, bool) for v in values):
        raise ParameterError(f"grid key {name!r}: expected numbers, got {spec!r}")
    return arr


def _range(name, start, step, stop) -> np.ndarray:
    try:
        start, step, stop = float(start), float(step), float(stop)
    except (TypeError, ValueError):
        raise ParameterError(f"grid key {name!r}: range bounds must be numbers") from None
    if not all(np.isfinite([start, step, stop])) or step <= 0 or stop < start:
        raise ParameterError(
            f"grid key {name!r}: range start:step:stop = {start:g}:{step:g}:{stop:g} needs a "
            "positive step and stop >= start"
        )
    # Counted before anything is allocated: 1:1e-9:1e6 would be 1e15 values (8 PB).
    count = check_axis_count(name, np.floor((stop - start) / step + 1e-9) + 1)
    return start + step * np.arange(count)


def default_grid() -> dict[str, np.ndarray]:
    """Table I's simulation grid."""
    return {k: parse_values(k, v) for k, v in table1()["simulation"]["grid"].items()}


def load_grid(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A grid from a TOML file: keys at the top level or under ``[grid]``."""
    data = load_toml(path)
    grid = data.get("grid", data)
    if not isinstance(grid, dict) or not grid:
        raise ParameterError(f"{path}: no grid keys found")
    return {k: parse_values(k, v) for k, v in grid.items()}


def grid_batch(grid: dict[str, np.ndarray]) -> ParamBatch:
    """Every combination of the grid's axes as a validated :class:`ParamBatch`."""
    names = [k for k in _ORDER if k in grid] + [k for k in grid if k not in _ORDER]
    for k in names:
        if k not in RUN_FIELDS:
            raise ParameterError(f"unknown grid key {k!r}; known: {', '.join(RUN_FIELDS)}")
    runs = math.prod(len(np.atleast_1d(grid[k])) for k in names)
    if runs > MAX_BATCH_RUNS:  # checked before the mesh is allocated
        raise GridSizeError(
            f"the grid has {runs:.3g} runs; one batch holds at most {MAX_BATCH_RUNS:.0e} (a "
            "simulated run needs up to 33 kB); run it in chunks (hasta sweep does: "
            "hasta_ctrl.study.chunked)"
        )
    mesh = np.meshgrid(*(np.asarray(grid[k], dtype=float) for k in names), indexing="ij")
    return ParamBatch.from_arrays(**{k: m.ravel() for k, m in zip(names, mesh, strict=True)})


def run_sweep(grid: dict | None = None, options: SimOptions | None = None, progress=None):
    """Simulate every run of ``grid`` (default: Table I's) with ``options`` (default
    :data:`SWEEP_OPTIONS`) and return the per-run table (columns :data:`SWEEP_COLUMNS` first;
    see :meth:`BatchResult.to_frame`)."""
    batch = grid_batch(default_grid() if grid is None else grid)
    return simulate(batch, options or SWEEP_OPTIONS, progress=progress).to_frame()


def best_leg_table(frame, tie_m: float = TIE_M):
    """Best leg stiffness per ground profile (and per every other swept value but ``k_l``).

    Among ``ok`` runs, the best ``k_l`` has the highest steady-state apex; legs within
    ``tie_m`` (1 mm) of it are ties. Columns: the group keys, ``best_k_l``, ``best_apex_m``,
    ``tied_k_l`` (``;``-joined, best first), ``margin_m`` (best minus the next ``ok`` leg; NaN
    with one), ``n_legs``, ``n_ok``, ``failed_k_l``.
    """
    import pandas as pd  # noqa: F401  (frame is a DataFrame)

    keys = [
        k for k in ("d_l", "E_in", "k_g", "d_g", "m_b", "m_t", "l", "g", "h0") if k in frame.columns
    ]
    out = frame.groupby(keys, sort=True).size().rename("n_legs").to_frame()
    order = [True] * len(keys) + [False]
    ok = frame[frame["status"] == "ok"].sort_values(keys + ["apex_m"], ascending=order)
    by_ok = ok.groupby(keys, sort=True)
    out["n_ok"] = by_ok.size()
    out["n_ok"] = out["n_ok"].fillna(0).astype(int)
    first = by_ok.nth(0).set_index(keys)
    second = by_ok.nth(1).set_index(keys)
    out["best_k_l"] = first["k_l"]
    out["best_apex_m"] = first["apex_m"]
    out["margin_m"] = first["apex_m"] - second["apex_m"]

    def joined(sub):
        text = sub.groupby(keys)["k_l"].agg(lambda v: ";".join(f"{x:g}" for x in v))
        text = text.reindex(out.index).astype(object)
        return text.where(text.notna(), "").astype(str)

    out["tied_k_l"] = joined(ok[ok["apex_m"] >= by_ok["apex_m"].transform("max") - tie_m])
    out["failed_k_l"] = joined(frame[frame["status"] != "ok"])
    cols = ["best_k_l", "best_apex_m", "tied_k_l", "margin_m", "n_legs", "n_ok", "failed_k_l"]
    return out.reset_index()[keys + cols]


_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early, with one clear line, if ``path`` cannot be written as a table."""
    path = Path(path)
    if path.suffix.lower() not in _FORMATS:
        raise ValueError(
            f"cannot write {path}: unknown table format {path.suffix or '(none)'!r}; "
            "use .csv or .parquet"
        )
    if path.is_dir():
        raise ValueError(f"cannot write {path}: it is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"cannot write {path}: folder {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"cannot write {path}: file is not writable")
    return path


def write_table(frame, path: str | os.PathLike) -> Path:
    """Write ``frame`` as CSV or Parquet (by suffix) atomically: a temporary file in the same
    folder is renamed into place only once complete."""
    path = check_writable(path)
    fmt = _FORMATS[path.suffix.lower()]
    with atomic_path(path) as tmp:
        if fmt == "csv":
            frame.to_csv(tmp, index=False)
        else:
            try:
                frame.to_parquet(tmp, index=False)
            except ImportError as exc:
                raise ValueError(f"cannot write {path}: Parquet needs pyarrow ({exc})") from None
    return path
