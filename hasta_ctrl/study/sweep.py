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

from hasta_ctrl.atomic import atomic_path, resolve_output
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


def _shown(value) -> str:
    """A value as the user wrote it, shortened (a 401-digit integer is not echoed whole)."""
    text = repr(value)
    return text if len(text) <= 24 else f"{text[:12]}...{text[-4:]} ({len(text)} characters)"


def _float(name: str, value, what: str = "value") -> float:
    """One number of axis ``name`` as a float, refusing bools, non-numbers and huge integers."""
    if isinstance(value, bool) or not isinstance(value, int | float | str | np.number):
        raise ParameterError(f"grid key {name!r}: expected numbers, got {_shown(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise ParameterError(
            f"grid key {name!r}: {what} {_shown(value)} is too large for a floating-point number"
        ) from None
    except ValueError:
        raise ParameterError(f"grid key {name!r}: expected numbers, got {_shown(value)}") from None
    if np.isinf(number) and "inf" not in str(value).lower():  # "1e999", a 401-digit integer
        raise ParameterError(
            f"grid key {name!r}: {what} {_shown(value)} is too large for a floating-point number"
        )
    if not np.isfinite(number):
        raise ParameterError(f"grid key {name!r}: {name} must be finite, got {_shown(value)}")
    return number


def parse_values(name: str, spec) -> np.ndarray:
    """Values of one grid axis from a number, a list, ``"a:step:b"``, ``"a,b,c"`` or a table
    ``{start, stop, step}``; raises ``ValueError`` naming the axis. Every value must be a finite
    number and appear once (a repeated leg would be "tied with itself")."""
    if name not in RUN_FIELDS:
        raise ParameterError(f"unknown grid key {name!r}; known: {', '.join(RUN_FIELDS)}")
    if isinstance(spec, dict):
        missing = {"start", "stop", "step"} - set(spec)
        extra = set(spec) - {"start", "stop", "step"}
        if missing or extra:
            raise ParameterError(
                f"grid key {name!r}: a range needs exactly start, stop and step"
                f" (got {', '.join(sorted(map(str, spec)))})"
            )
        bounds = [_float(name, spec[k], f"range {k}") for k in ("start", "step", "stop")]
        return _unique(name, _range(name, *bounds))
    if isinstance(spec, str):
        text = spec.strip()
        ranged = ":" in text
        tokens = [p.strip() for p in text.split(":" if ranged else ",") if p.strip()]
        try:
            [float(p) for p in tokens]
        except ValueError:
            tokens = []
        if not tokens or (ranged and len(tokens) != 3):
            raise ParameterError(
                f"grid key {name!r}: cannot read {_shown(spec)} (use 'a,b,c' or 'start:step:stop')"
            )
        numbers = [_float(name, p) for p in tokens]
        if ranged:
            return _unique(name, _range(name, *numbers))
        spec = numbers
    if isinstance(spec, bool):
        raise ParameterError(f"grid key {name!r}: expected numbers, got {spec!r}")
    items = spec if isinstance(spec, list | tuple | np.ndarray) else [spec]
    if isinstance(spec, np.ndarray) and spec.ndim != 1:
        raise ParameterError(f"grid key {name!r}: expected a non-empty list of numbers")
    if len(items) == 0:
        raise ParameterError(f"grid key {name!r}: expected a non-empty list of numbers")
    if any(isinstance(v, list | tuple | dict | np.ndarray) for v in items):
        raise ParameterError(f"grid key {name!r}: expected a non-empty list of numbers")
    return _unique(name, np.array([_float(name, v) for v in items], dtype=float))


def _unique(name: str, values: np.ndarray) -> np.ndarray:
    """``values`` if each appears once; else a ``ParameterError`` naming the first repeat."""
    uniq, counts = np.unique(values, return_counts=True)
    if (counts > 1).any():
        v = float(uniq[np.flatnonzero(counts > 1)[0]])
        raise ParameterError(
            f"grid key {name!r}: value {v:g} appears {int(counts.max())} times; "
            "give each value once"
        )
    return values


def _range(name, start, step, stop) -> np.ndarray:
    if step <= 0 or stop < start:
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
    """A grid from a TOML file: keys at the top level or under ``[grid]``, not both (a file
    with both is refused, so no key is silently ignored)."""
    data = load_toml(path)
    grid = data.get("grid", data)
    if "grid" in data:
        others = [k for k in data if k != "grid"]
        if others:
            raise ParameterError(
                f"{path}: keys at the top level ({', '.join(others)}) and a [grid] table; "
                "put every grid key in one place"
            )
        if not isinstance(grid, dict):
            raise ParameterError(f"{path}: 'grid' must be a table of grid keys")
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
    repeated = frame.duplicated(keys + ["k_l"])
    if repeated.any():
        row = frame[repeated].iloc[0]
        where = ", ".join(f"{k} = {row[k]:g}" for k in keys)
        raise ValueError(
            f"k_l = {row['k_l']:g} appears more than once for {where}; each leg must be run once "
            "per ground profile (a leg cannot be tied with itself)"
        )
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
    """Fail early, with one clear line, if ``path`` cannot be written as a table (a symbolic
    link is checked, and later written, through: the file it points to is replaced)."""
    path = Path(path)
    if path.suffix.lower() not in _FORMATS:
        raise ValueError(
            f"cannot write {path}: unknown table format {path.suffix or '(none)'!r}; "
            "use .csv or .parquet"
        )
    real = resolve_output(path)
    if real.is_dir():
        raise ValueError(f"cannot write {path}: it is a directory")
    if os.path.lexists(real) and not real.is_file():
        raise ValueError(f"cannot write {path}: {real} is not a regular file")
    parent = real.parent if str(real.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"cannot write {path}: folder {parent} is not writable")
    if real.exists() and not os.access(real, os.W_OK):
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
