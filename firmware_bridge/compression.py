"""The leg-compression table ``p = f_p(theta_m, k_l)`` and its inverse.

The pre-compression of HASTA's leg depends on the tendon motor's angle and on the leg stiffness
(the spool radius varies and the leg is compliant), so it is measured as a table and the
controller needs the inverse: the motor angle that compresses the leg by ``p`` at stiffness
``k_l``.

Table (CSV, one measurement per row, any row order, extra columns ignored)::

    k_l,theta_m_rev,p_m
    3351,0.05,0.00223
    ...

``k_l`` [N/m] is a leg setting (rows with the same value form one curve), ``theta_m_rev`` the
moteus output position [rev], ``p_m`` the measured compression [m]. Each curve needs at least two
angles, no repeated angle, and ``p_m`` strictly increasing with ``theta_m_rev`` (start the table
where the tendon is taut).

Interpolation: in ``theta_m`` each curve is a monotone piecewise-cubic Hermite interpolant
(PCHIP, Fritsch-Carlson slopes, ``scipy.interpolate.PchipInterpolator``), so it never overshoots
the data and stays increasing; across ``k_l`` the two neighbouring curves are blended linearly,

    f_p(theta, k) = (1 - w) f_i(theta) + w f_{i+1}(theta),    w = (k - k_i) / (k_{i+1} - k_i),

a positive combination of increasing functions, hence increasing in ``theta`` at every ``k_l``
(a spline across ``k_l`` would not guarantee that). Its domain at ``k`` is the overlap of the two
curves' angle ranges. The inverse ``theta_m(p, k_l)`` is the unique root of ``f_p - p`` on that
domain (``scipy.optimize.brentq``, 1e-12 rev). Anything outside the table is an error, never an
extrapolation.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "CompressionCurve",
    "CompressionMap",
    "CompressionRangeError",
    "CompressionTableError",
    "load_table",
]

LUT_FORMAT = "hasta-compression-lut"
LUT_VERSION = 1
COLUMNS = ("k_l", "theta_m_rev", "p_m")


class CompressionTableError(ValueError):
    """A compression table or LUT file that cannot be used (named in the message)."""


class CompressionRangeError(ValueError):
    """A query outside the measured table."""


@dataclass(frozen=True)
class CompressionCurve:
    """One measured leg setting: knots ``theta_m_rev``, values ``p_m`` and the PCHIP slopes
    ``dp_dtheta`` [m/rev] at the knots (a cubic Hermite spline, reproducible without scipy)."""

    k_l: float
    theta_m_rev: tuple[float, ...]
    p_m: tuple[float, ...]
    dp_dtheta: tuple[float, ...]

    @classmethod
    def fit(cls, k_l: float, theta, p) -> CompressionCurve:
        from scipy.interpolate import PchipInterpolator

        theta = np.asarray(theta, dtype=float)
        p = np.asarray(p, dtype=float)
        slopes = PchipInterpolator(theta, p).derivative()(theta)
        return cls(float(k_l), tuple(theta.tolist()), tuple(p.tolist()), tuple(slopes.tolist()))

    @property
    def theta_range(self) -> tuple[float, float]:
        return self.theta_m_rev[0], self.theta_m_rev[-1]

    def spline(self):
        from scipy.interpolate import CubicHermiteSpline

        return CubicHermiteSpline(
            np.asarray(self.theta_m_rev), np.asarray(self.p_m), np.asarray(self.dp_dtheta)
        )


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_table(path: str | Path) -> list[CompressionCurve]:
    """Read and check a measured table (format in the module docstring)."""
    import pandas as pd

    path = Path(path)
    try:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError:
        raise CompressionTableError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise CompressionTableError(f"{path}: is a folder, not a CSV table") from None
    except (pd.errors.EmptyDataError, UnicodeDecodeError):
        raise CompressionTableError(f"{path}: empty or not a text CSV table") from None
    except (pd.errors.ParserError, OSError) as exc:
        raise CompressionTableError(f"{path}: cannot read as CSV ({exc})") from None
    frame.columns = [str(c).strip() for c in frame.columns]
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise CompressionTableError(
            f"{path}: missing column(s) {', '.join(missing)} (need {', '.join(COLUMNS)})"
        )
    if len(frame) == 0:
        raise CompressionTableError(f"{path}: no data rows")
    values = {}
    for col in COLUMNS:
        raw = frame[col].astype(str).str.strip()
        num = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(num))
        if bad.size:
            line = int(bad[0]) + 2  # header is line 1
            raise CompressionTableError(
                f"{path}: line {line}: {col} = {raw.iloc[bad[0]]!r} is not a finite number"
            )
        values[col] = num
    k_all, th_all, p_all = values["k_l"], values["theta_m_rev"], values["p_m"]
    if np.any(k_all <= 0):
        line = int(np.flatnonzero(k_all <= 0)[0]) + 2
        raise CompressionTableError(f"{path}: line {line}: k_l must be positive")
    curves = []
    for k in np.unique(k_all):
        rows = np.flatnonzero(k_all == k)
        order = rows[np.argsort(th_all[rows], kind="stable")]
        th, p = th_all[order], p_all[order]
        if th.size < 2:
            raise CompressionTableError(
                f"{path}: k_l = {k:g} N/m has {th.size} angle; each leg setting needs at least 2"
            )
        dup = np.flatnonzero(np.diff(th) == 0)
        if dup.size:
            lines = sorted((int(order[dup[0]]) + 2, int(order[dup[0] + 1]) + 2))
            raise CompressionTableError(
                f"{path}: k_l = {k:g} N/m: theta_m_rev = {th[dup[0]]:g} appears twice "
                f"(lines {lines[0]} and {lines[1]}); average repeated measurements first"
            )
        drop = np.flatnonzero(np.diff(p) <= 0)
        if drop.size:
            j = drop[0]
            raise CompressionTableError(
                f"{path}: k_l = {k:g} N/m: p_m is not increasing in theta_m_rev "
                f"({p[j]:g} m at {th[j]:g} rev, {p[j + 1]:g} m at {th[j + 1]:g} rev, line "
                f"{int(order[j + 1]) + 2}); the table must start where the tendon is taut"
            )
        curves.append(CompressionCurve.fit(float(k), th, p))
    return curves


class CompressionMap:
    """``p = f_p(theta_m, k_l)`` over measured curves (see the module docstring)."""

    def __init__(self, curves, *, source: dict | None = None):
        curves = sorted(curves, key=lambda c: c.k_l)
        if not curves:
            raise CompressionTableError("a compression map needs at least one curve")
        ks = [c.k_l for c in curves]
        if len(set(ks)) != len(ks):
            raise CompressionTableError("two curves have the same k_l")
        self.curves: tuple[CompressionCurve, ...] = tuple(curves)
        self.source = dict(source or {})
        self._k = np.array(ks)
        self._splines = [c.spline() for c in curves]

    # ----------------------------------------------------------------- construction / files
    @classmethod
    def from_table(cls, path: str | Path) -> CompressionMap:
        path = Path(path)
        curves = load_table(path)
        return cls(curves, source={"file": path.name, "sha256": _sha256(path)})

    def to_json(self) -> dict:
        return {
            "format": LUT_FORMAT,
            "version": LUT_VERSION,
            "method": "PCHIP in theta_m per leg setting (cubic Hermite knots and slopes), "
            "linear across k_l; no extrapolation",
            "units": {"k_l": "N/m", "theta_m_rev": "rev", "p_m": "m", "dp_dtheta": "m/rev"},
            "source": self.source,
            "k_l_range": list(self.k_l_range),
            "curves": [
                {
                    "k_l": c.k_l,
                    "theta_m_rev": list(c.theta_m_rev),
                    "p_m": list(c.p_m),
                    "dp_dtheta": list(c.dp_dtheta),
                }
                for c in self.curves
            ],
            "fit": self.leave_one_out(),
        }

    def save(self, path: str | Path) -> None:
        from hasta_ctrl.atomic import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> CompressionMap:
        """Read a ``lut.json`` written by :meth:`save` (``hasta fit-compression``)."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise CompressionTableError(f"{path}: no such file") from None
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, IsADirectoryError):
            raise CompressionTableError(f"{path}: not a compression LUT (JSON)") from None
        if not isinstance(doc, dict) or doc.get("format") != LUT_FORMAT:
            raise CompressionTableError(f"{path}: not a {LUT_FORMAT} file")
        if doc.get("version") != LUT_VERSION:
            raise CompressionTableError(f"{path}: unsupported version {doc.get('version')!r}")
        curves = []
        try:
            for i, c in enumerate(doc["curves"]):
                k = float(c["k_l"])
                arrays = [
                    np.asarray(c[key], dtype=float) for key in ("theta_m_rev", "p_m", "dp_dtheta")
                ]
                n = arrays[0].size
                if (
                    not math.isfinite(k)
                    or k <= 0
                    or n < 2
                    or any(a.ndim != 1 or a.size != n or not np.all(np.isfinite(a)) for a in arrays)
                    or np.any(np.diff(arrays[0]) <= 0)
                    or np.any(np.diff(arrays[1]) <= 0)
                    or np.any(arrays[2] < 0)
                ):
                    raise CompressionTableError(f"{path}: curve {i} is malformed")
                curves.append(CompressionCurve(k, *(tuple(a.tolist()) for a in arrays)))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, CompressionTableError):
                raise
            raise CompressionTableError(f"{path}: malformed curves ({exc})") from None
        return cls(curves, source=doc.get("source") or {})

    # ------------------------------------------------------------------------- queries
    @property
    def k_l_range(self) -> tuple[float, float]:
        return float(self._k[0]), float(self._k[-1])

    def _bracket(self, k_l: float) -> tuple[int, int, float]:
        if not (isinstance(k_l, int | float) and math.isfinite(k_l)):
            raise CompressionRangeError(f"k_l must be a finite number, got {k_l!r}")
        lo, hi = self.k_l_range
        if not lo <= k_l <= hi:
            raise CompressionRangeError(
                f"k_l = {k_l:g} N/m is outside the table's leg settings [{lo:g}, {hi:g}] N/m"
            )
        j = int(np.searchsorted(self._k, k_l, side="left"))
        if self._k[j] == k_l:
            return j, j, 0.0
        i = j - 1
        return i, j, (k_l - self._k[i]) / (self._k[j] - self._k[i])

    def theta_range(self, k_l: float) -> tuple[float, float]:
        """The motor angles [rev] covered at ``k_l`` (the overlap of the neighbouring curves)."""
        i, j, _ = self._bracket(k_l)
        a = max(self.curves[i].theta_range[0], self.curves[j].theta_range[0])
        b = min(self.curves[i].theta_range[1], self.curves[j].theta_range[1])
        if not a < b:
            raise CompressionRangeError(
                f"the curves at k_l = {self.curves[i].k_l:g} and {self.curves[j].k_l:g} N/m "
                "share no motor angle; k_l between them is not covered"
            )
        return float(a), float(b)

    def _p(self, theta: float, i: int, j: int, w: float) -> float:
        if i == j:
            return float(self._splines[i](theta))
        return float((1.0 - w) * self._splines[i](theta) + w * self._splines[j](theta))

    def p(self, theta_m_rev: float, k_l: float) -> float:
        """Leg compression [m] at motor angle ``theta_m_rev`` and stiffness ``k_l``."""
        i, j, w = self._bracket(k_l)
        a, b = self.theta_range(k_l)
        if not (math.isfinite(theta_m_rev) and a <= theta_m_rev <= b):
            raise CompressionRangeError(
                f"theta_m = {theta_m_rev:g} rev is outside the table [{a:g}, {b:g}] rev "
                f"at k_l = {k_l:g} N/m"
            )
        return self._p(theta_m_rev, i, j, w)

    def p_range(self, k_l: float) -> tuple[float, float]:
        """The compressions [m] the table reaches at ``k_l``."""
        i, j, w = self._bracket(k_l)
        a, b = self.theta_range(k_l)
        return self._p(a, i, j, w), self._p(b, i, j, w)

    def theta(self, p_m: float, k_l: float) -> float:
        """The motor angle [rev] that compresses the leg by ``p_m`` at stiffness ``k_l``."""
        from scipy.optimize import brentq

        i, j, w = self._bracket(k_l)
        a, b = self.theta_range(k_l)
        pa, pb = self._p(a, i, j, w), self._p(b, i, j, w)
        if not (math.isfinite(p_m) and pa <= p_m <= pb):
            raise CompressionRangeError(
                f"p = {p_m * 1e3:.3f} mm is outside what the table reaches at k_l = {k_l:g} N/m "
                f"([{pa * 1e3:.3f}, {pb * 1e3:.3f}] mm)"
            )
        if p_m == pa:
            return a
        if p_m == pb:
            return b
        return float(brentq(lambda t: self._p(t, i, j, w) - p_m, a, b, xtol=1e-12, rtol=1e-15))

    def precompression_theta(self, E_in: float, k_l: float) -> float:
        """The hold angle of flight: ``theta_m = f_p^-1(sqrt(2 E_in / k_l), k_l)``."""
        if not (math.isfinite(E_in) and E_in > 0):
            raise CompressionRangeError(f"E_in must be a positive number, got {E_in!r}")
        if not (math.isfinite(k_l) and k_l > 0):
            raise CompressionRangeError(f"k_l must be a positive number, got {k_l!r}")
        return self.theta(math.sqrt(2.0 * E_in / k_l), k_l)

    # --------------------------------------------------------------------- fit quality
    def leave_one_out(self) -> dict:
        """How well each curve's density supports interpolation: every interior knot is left
        out in turn, PCHIP is refitted on the rest and evaluated there. Returns the maximum and
        RMS errors [m] per curve and overall (empty for curves with fewer than 3 knots)."""
        from scipy.interpolate import PchipInterpolator

        per_curve = []
        worst = 0.0
        for c in self.curves:
            th, p = np.asarray(c.theta_m_rev), np.asarray(c.p_m)
            errs = []
            for m in range(1, th.size - 1):
                keep = np.ones(th.size, bool)
                keep[m] = False
                errs.append(float(PchipInterpolator(th[keep], p[keep])(th[m]) - p[m]))
            row = {"k_l": c.k_l, "knots": int(th.size)}
            if errs:
                e = np.abs(errs)
                row["loo_max_abs_error_m"] = float(e.max())
                row["loo_rms_error_m"] = float(np.sqrt(np.mean(np.square(errs))))
                worst = max(worst, float(e.max()))
            per_curve.append(row)
        return {"loo_max_abs_error_m": worst, "curves": per_curve}

    def summary(self) -> str:
        lo, hi = self.k_l_range
        fit = self.leave_one_out()
        lines = [f"{len(self.curves)} leg setting(s), k_l {lo:g} .. {hi:g} N/m"]
        for c, row in zip(self.curves, fit["curves"], strict=True):
            a, b = c.theta_range
            loo = row.get("loo_max_abs_error_m")
            loo_txt = f", leave-one-out max error {loo * 1e3:.3f} mm" if loo is not None else ""
            lines.append(
                f"  k_l = {c.k_l:g} N/m: {row['knots']} angles, theta_m {a:g} .. {b:g} rev, "
                f"p {c.p_m[0] * 1e3:.2f} .. {c.p_m[-1] * 1e3:.2f} mm{loo_txt}"
            )
        return "\n".join(lines)
