"""Ground-emulator calibration: from a manifest of Tracker files to the gain mappings.

A calibration run (paper Sec. III-B; docs/model.md) fits every trial's free oscillation
(:mod:`identification.oscillation`), then fits the two linear maps

    k_g = a_k K_p + b_k,    d_g = a_d K_d + b_d

by weighted least squares (each trial weighted by ``1 / (se_i^2 + tau^2)``: its own fit's
standard error and the scatter ``tau`` between trials, see :func:`fit_line`) with 95 % intervals
from the t distribution and R^2, checks cross-coupling (``k_g ~ 1 + K_p + K_d`` and
``d_g ~ 1 + K_d + K_p``, weighted alike: is the other gain's coefficient significant? tested
with heteroscedasticity-robust HC3 standard errors) and inverts the maps
(the gains to program for a wanted ground ``(k_g, d_g)``).

Trials are never dropped silently. Each row of the result has a ``status``:

- ``ok``: fitted and used in both maps;
- ``outlier``: fitted but left out of one or both maps, because its R^2 is below ``r2_min``
  (default 0.9; left out of both) or its externally studentized residual in a map exceeds
  ``outlier_threshold`` (default 3; one pass, left out of that map only); ``reason`` says which;
- ``failed``: no fit (unreadable file, missing track or column, no oscillation, overdamped,
  too few samples); ``reason`` says why.

The manifest is a CSV with columns ``file, m_w, K_p, K_d, repeat`` and optionally ``track``
(default: the file's first track), ``column`` (default ``y``), ``y0`` (unloaded plate position in
track units) and ``length_scale`` (metres per track unit, default 1); file paths are relative to
the manifest. Other columns are carried through to ``fits.csv``. ``m_w`` is in kg; the gains are
in whatever units the controller is programmed in.

``mapping.json`` (schema ``hasta-ground-mapping/1``)::

    {"schema": ..., "k_g": {"vs": "K_p", "slope", "intercept", "slope_ci95", "intercept_ci95",
     "r2", "n", "slope_se", "intercept_se", "cov", "residual_std", "x_range", "method",
     "between_trial_sd"},
     "d_g": {"vs": "K_d", ...}, "units": {...}, "coupling": {...}, "data": {...},
     "excluded": [{"file", "status", "reason"}, ...]}
"""

from __future__ import annotations

import json
import math
import re
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hasta_ctrl.atomic import Staging, atomic_path

__all__ = [
    "LinearMap",
    "GroundMapping",
    "CalibrationResult",
    "TrialRecord",
    "fit_line",
    "read_manifest",
    "run_calibration",
    "compare_to_truth",
    "format_comparison",
    "load_mapping",
    "ground_from_gains",
    "gains_for",
    "SCHEMA",
]

SCHEMA = "hasta-ground-mapping/1"
RELEVANT_COUPLING = 0.02
"""Cross-coupling that changes the mean k_g (d_g) by more than this fraction over the other
gain's calibrated range is reported as relevant (with many trials a tiny effect is significant)."""
REQUIRED = ("file", "m_w", "K_p", "K_d", "repeat")
UNITS = {
    "k_g": "N/m",
    "d_g": "N s/m",
    "K_p": "as programmed",
    "K_d": "as programmed",
    "m_w": "kg",
}


def _t975(dof: int) -> float:
    from scipy.special import stdtrit

    return float(stdtrit(max(int(dof), 1), 0.975))


@dataclass(frozen=True)
class LinearMap:
    """``y = slope x + intercept`` with its least-squares statistics (``vs`` names x)."""

    vs: str
    slope: float
    intercept: float
    slope_ci95: tuple[float, float]
    intercept_ci95: tuple[float, float]
    r2: float
    n: int
    slope_se: float = float("nan")
    intercept_se: float = float("nan")
    cov: tuple[tuple[float, float], tuple[float, float]] | None = None
    residual_std: float = float("nan")
    x_range: tuple[float, float] | None = None
    method: str = "ols"
    between_trial_sd: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slope) and math.isfinite(self.intercept)):
            raise ValueError(f"map vs {self.vs}: slope and intercept must be finite")

    def __call__(self, x):
        """The mapped value at ``x``."""
        return (
            self.slope * np.asarray(x, float) + self.intercept
            if np.ndim(x)
            else (self.slope * float(x) + self.intercept)
        )

    def inverse(self, y: float) -> float:
        """The ``x`` that maps to ``y``."""
        if self.slope == 0:
            raise ValueError(f"map vs {self.vs} has zero slope and cannot be inverted")
        return (float(y) - self.intercept) / self.slope

    def band(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The 95 % confidence band of the fitted line at ``x`` (needs ``cov``)."""
        x = np.asarray(x, float)
        if self.cov is None:
            raise ValueError(f"map vs {self.vs} has no covariance to draw a band from")
        c = np.asarray(self.cov, float)
        var = c[0, 0] * x**2 + 2 * c[0, 1] * x + c[1, 1]
        half = _t975(self.n - 2) * np.sqrt(np.clip(var, 0, None))
        mid = self.slope * x + self.intercept
        return mid - half, mid + half

    def to_dict(self) -> dict:
        return {
            "vs": self.vs,
            "slope": self.slope,
            "intercept": self.intercept,
            "slope_ci95": list(self.slope_ci95),
            "intercept_ci95": list(self.intercept_ci95),
            "r2": self.r2,
            "n": self.n,
            "slope_se": self.slope_se,
            "intercept_se": self.intercept_se,
            "cov": None if self.cov is None else [list(r) for r in self.cov],
            "residual_std": self.residual_std,
            "x_range": None if self.x_range is None else list(self.x_range),
            "method": self.method,
            "between_trial_sd": self.between_trial_sd,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "mapping") -> LinearMap:
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object, got {type(d).__name__}")
        for key in ("vs", "slope", "intercept", "slope_ci95", "intercept_ci95", "r2"):
            if key not in d:
                raise ValueError(f"{where}: missing key {key!r}")

        def num(key, value=None):
            v = d.get(key, float("nan")) if value is None else value
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{where}: {key} must be a number, got {_shown(v)}")
            try:
                return float(v)
            except OverflowError:
                raise ValueError(f"{where}: {key} is too large ({_shown(v)})") from None

        def pair(key):
            v = d.get(key)
            if not isinstance(v, list) or len(v) != 2:
                raise ValueError(f"{where}: {key} must be a list of two numbers, got {_shown(v)}")
            return (num(key, v[0]), num(key, v[1]))

        cov = d.get("cov")
        if cov is not None:
            if not isinstance(cov, list) or len(cov) != 2:
                raise ValueError(f"{where}: cov must be a 2 x 2 list, got {_shown(cov)}")
            rows = [r if isinstance(r, list) and len(r) == 2 else None for r in cov]
            if None in rows:
                raise ValueError(f"{where}: cov must be a 2 x 2 list, got {_shown(cov)}")
            cov = tuple(tuple(num("cov", v) for v in r) for r in rows)
        n = d.get("n", 0)
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"{where}: n must be a non-negative integer, got {_shown(n)}")
        sd = d.get("between_trial_sd")
        try:
            return cls(
                vs=str(d["vs"]),
                slope=num("slope"),
                intercept=num("intercept"),
                slope_ci95=pair("slope_ci95"),
                intercept_ci95=pair("intercept_ci95"),
                r2=num("r2"),
                n=n,
                slope_se=num("slope_se"),
                intercept_se=num("intercept_se"),
                cov=cov,
                residual_std=num("residual_std"),
                x_range=None if d.get("x_range") is None else pair("x_range"),
                method=str(d.get("method", "ols")),
                between_trial_sd=None if sd is None else num("between_trial_sd", sd),
            )
        except ValueError as exc:
            if str(exc).startswith(where):
                raise
            raise ValueError(f"{where}: malformed entry ({exc})") from None


def _shown(value) -> str:
    """A JSON value for a message, shortened."""
    text = repr(value)
    return text if len(text) <= 40 else text[:36] + "...]"


def _ols(X: np.ndarray, y: np.ndarray):
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ coef
    dof = X.shape[0] - X.shape[1]
    s2 = float(r @ r) / dof
    XtX_inv = np.linalg.inv(X.T @ X)
    return coef, s2 * XtX_inv, r, dof, XtX_inv


def fit_line(x, y, vs: str, se=None) -> LinearMap:
    """``y = slope x + intercept`` with t-distribution 95 % intervals.

    Without ``se``: ordinary least squares. With ``se`` (each trial's own standard error of
    ``y``, from its fit): weighted least squares with weights ``1 / (se_i^2 + tau^2)``, where
    ``tau`` is the scatter between trials beyond their fit uncertainty, chosen (Paule-Mandel) so
    that the weighted residuals match their degrees of freedom,
    ``sum r_i^2 / (se_i^2 + tau^2) = n - 2`` (``tau = 0`` if the fit errors alone explain the
    scatter). Trials whose fits are poorly determined (e.g. heavily damped, under one period)
    then count less, and the intervals account for both kinds of scatter.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.size < 3:
        raise ValueError(f"fit vs {vs}: need at least 3 trials, have {x.size}")
    if np.ptp(x) == 0:
        raise ValueError(f"fit vs {vs}: all trials have the same {vs} = {x[0]:g}")
    X = np.column_stack([x, np.ones_like(x)])
    method, tau = "ols", None
    if se is None:
        coef, cov, r, dof, _ = _ols(X, y)
    else:
        se = np.asarray(se, float)
        if se.shape != y.shape or not np.all(np.isfinite(se) & (se > 0)):
            raise ValueError(f"fit vs {vs}: standard errors must be finite and positive")
        tau = _between_trial_sd(X, y, se)
        w = 1.0 / (se**2 + tau**2)
        coef, cov, r, dof, _ = _ols(X * np.sqrt(w)[:, None], y * np.sqrt(w))
        cov = np.linalg.inv((X * w[:, None]).T @ X)
        r = y - X @ coef
        method = "random-effects WLS"
    q = _t975(dof)
    se_coef = np.sqrt(np.diag(cov))
    sst = float(np.sum((y - y.mean()) ** 2))
    r2 = 1 - float(r @ r) / sst if sst > 0 else float("nan")
    return LinearMap(
        vs=vs,
        slope=float(coef[0]),
        intercept=float(coef[1]),
        slope_ci95=(float(coef[0] - q * se_coef[0]), float(coef[0] + q * se_coef[0])),
        intercept_ci95=(float(coef[1] - q * se_coef[1]), float(coef[1] + q * se_coef[1])),
        r2=float(r2),
        n=int(x.size),
        slope_se=float(se_coef[0]),
        intercept_se=float(se_coef[1]),
        cov=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        residual_std=float(math.sqrt(float(r @ r) / dof)),
        x_range=(float(x.min()), float(x.max())),
        method=method,
        between_trial_sd=None if tau is None else float(tau),
    )


def _between_trial_sd(X: np.ndarray, y: np.ndarray, se: np.ndarray) -> float:
    """Paule-Mandel ``tau``: the root of ``Q(tau^2) = sum w r^2 - (n - 2)``, ``w = 1/(se^2 +
    tau^2)``, with ``r`` the weighted fit's residuals (``Q`` decreases in ``tau^2``)."""
    dof = X.shape[0] - X.shape[1]

    def excess(tau2: float) -> float:
        w = 1.0 / (se**2 + tau2)
        sw = np.sqrt(w)
        coef, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
        r = y - X @ coef
        return float(np.sum(w * r**2)) - dof

    if excess(0.0) <= 0:
        return 0.0
    hi = float(np.var(y)) + float(np.max(se)) ** 2
    while excess(hi) > 0:
        hi *= 4.0
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if excess(mid) > 0:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return math.sqrt(0.5 * (lo + hi))


def _studentized(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Externally studentized residuals of the straight-line fit."""
    X = np.column_stack([x, np.ones_like(x)])
    coef, _, r, dof, XtX_inv = _ols(X, y)
    h = np.einsum("ij,jk,ik->i", X, XtX_inv, X)
    ssr = float(r @ r)
    s2_i = (ssr - r**2 / (1 - h)) / (dof - 1)
    return r / np.sqrt(np.clip(s2_i, 1e-300, None) * (1 - h))


def _coupling(
    y: np.ndarray,
    own: np.ndarray,
    other: np.ndarray,
    own_name: str,
    other_name: str,
    what: str,
    se: np.ndarray | None = None,
) -> dict:
    """Regress ``y ~ 1 + own + other``; is ``other``'s coefficient significant?

    With ``se`` the regression is weighted as the maps are (:func:`fit_line`)."""
    from scipy.special import stdtr

    if y.size < 4 or np.ptp(other) == 0:
        return {
            "quantity": what,
            "vs": [own_name, other_name],
            "coefficient": None,
            "ci95": None,
            "p_value": None,
            "significant": None,
            "note": f"{other_name} does not vary; coupling not testable",
        }
    X = np.column_stack([own, other, np.ones_like(own)])
    if np.linalg.matrix_rank(X) < 3:
        return {
            "quantity": what,
            "vs": [own_name, other_name],
            "coefficient": None,
            "ci95": None,
            "p_value": None,
            "significant": None,
            "note": f"{own_name} and {other_name} vary together; coupling not testable",
        }
    if se is not None:
        sw = 1.0 / np.sqrt(se**2 + _between_trial_sd(X, y, se) ** 2)
        X, y_fit = X * sw[:, None], y * sw
    else:
        y_fit = y
    coef, _, r, dof, XtX_inv = _ols(X, y_fit)
    # heteroscedasticity-robust (HC3) covariance: the fits' errors grow with the damping,
    # i.e. with K_d, which would make the plain OLS test report coupling that is not there
    h = np.einsum("ij,jk,ik->i", X, XtX_inv, X)
    meat = (X * (r / (1 - h))[:, None] ** 2).T @ X
    cov = XtX_inv @ meat @ XtX_inv
    se = math.sqrt(cov[1, 1])
    q = _t975(dof)
    tstat = coef[1] / se if se > 0 else float("inf")
    p = float(2 * stdtr(dof, -abs(tstat)))
    lo, hi = coef[1] - q * se, coef[1] + q * se
    effect = float(coef[1] * np.ptp(other) / abs(np.mean(y)))
    return {
        "quantity": what,
        "vs": [own_name, other_name],
        "coefficient": float(coef[1]),
        "coefficient_of": other_name,
        "se": float(se),
        "ci95": [float(lo), float(hi)],
        "p_value": p,
        "significant": bool(lo > 0 or hi < 0),
        "relative_effect_over_range": effect,
        "relevant": bool(abs(effect) > RELEVANT_COUPLING),
    }


@dataclass(frozen=True)
class GroundMapping:
    """The two calibrated maps and the inverse: gains <-> ground profile ``(k_g, d_g)``."""

    k_g: LinearMap
    d_g: LinearMap
    units: dict = field(default_factory=lambda: dict(UNITS))
    coupling: dict | None = None
    data: dict | None = None
    excluded: list | None = None

    def ground_from_gains(self, K_p: float, K_d: float) -> tuple[float, float]:
        """The ground profile ``(k_g, d_g)`` [N/m, N s/m] the emulator gives for these gains."""
        return float(self.k_g(K_p)), float(self.d_g(K_d))

    def gains_for(self, k_g: float, d_g: float) -> tuple[float, float]:
        """The gains ``(K_p, K_d)`` to program for a wanted ``(k_g, d_g)``.

        Raises ``ValueError`` when the answer is a gain no controller can use: negative (the
        wanted value is below what a zero gain gives, the map's intercept) or not finite (a map
        whose slope is too small to invert)."""
        gains = []
        for name, v, m, unit in (("k_g", k_g, self.k_g, "N/m"), ("d_g", d_g, self.d_g, "N s/m")):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
            gain = m.inverse(v)
            if not math.isfinite(gain):
                raise ValueError(
                    f"{m.vs} for {name} = {v:g} {unit} is not finite: the map's slope "
                    f"{m.slope:.3g} is too small to invert"
                )
            if gain < 0:
                raise ValueError(
                    f"{m.vs} = {gain:.6g} for {name} = {v:g} {unit}: a controller cannot use a "
                    f"negative gain ({name} = {m.intercept:.6g} {unit} is what {m.vs} = 0 gives)"
                )
            gains.append(gain)
        return gains[0], gains[1]

    def extrapolation(self, K_p: float, K_d: float) -> list[str]:
        """Warnings for gains outside the calibrated ranges (empty when inside)."""
        out = []
        for name, v, m in (("K_p", K_p, self.k_g), ("K_d", K_d, self.d_g)):
            if m.x_range is not None and not (m.x_range[0] <= v <= m.x_range[1]):
                out.append(
                    f"{name} = {v:.6g} is outside the calibrated range "
                    f"[{m.x_range[0]:.6g}, {m.x_range[1]:.6g}]"
                )
        return out

    def to_dict(self) -> dict:
        return {
            "schema": SCHEMA,
            "k_g": self.k_g.to_dict(),
            "d_g": self.d_g.to_dict(),
            "units": dict(self.units),
            "coupling": self.coupling,
            "data": self.data,
            "excluded": self.excluded,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "mapping") -> GroundMapping:
        if not isinstance(d, dict):
            raise ValueError(f"{where}: not a JSON object")
        for key in ("k_g", "d_g"):
            if key not in d:
                raise ValueError(f"{where}: missing key {key!r}")
        k_g = LinearMap.from_dict(d["k_g"], f"{where} k_g")
        d_g = LinearMap.from_dict(d["d_g"], f"{where} d_g")
        return cls(
            k_g=k_g,
            d_g=d_g,
            units=d.get("units") or dict(UNITS),
            coupling=d.get("coupling"),
            data=d.get("data"),
            excluded=d.get("excluded"),
        )

    def save(self, path) -> None:
        """Write ``mapping.json`` (atomically: a temporary file moved into place)."""
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False, default=_json_default)
        with atomic_path(path) as tmp:
            tmp.write_text(text + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path) -> GroundMapping:
        """Read a ``mapping.json``; any malformed file raises a one-line ``ValueError`` naming
        the file and the problem."""
        path = Path(path)
        if path.exists() and not path.is_file():  # a folder, a device, a FIFO
            raise ValueError(f"mapping {path}: cannot read (not a regular file)")
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"mapping {path} not found") from None
        except OSError as exc:
            raise ValueError(f"mapping {path}: cannot read ({exc.strerror or exc})") from None
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ValueError(
                f"mapping {path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset "
                f"{exc.start}); expected a mapping.json written by calibrate-emulator"
            ) from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"mapping {path}: not valid JSON ({exc.msg}, line {exc.lineno})"
            ) from None
        except RecursionError:
            raise ValueError(f"mapping {path}: not a mapping (JSON nested too deeply)") from None
        except ValueError as exc:  # e.g. an integer beyond Python's digit limit
            raise ValueError(f"mapping {path}: not valid JSON ({exc})") from None
        return cls.from_dict(d, f"mapping {path}")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def load_mapping(path) -> GroundMapping:
    """Read ``mapping.json`` (see :meth:`GroundMapping.load`)."""
    return GroundMapping.load(path)


def ground_from_gains(K_p: float, K_d: float, mapping) -> tuple[float, float]:
    """``(k_g, d_g)`` for the gains; ``mapping`` is a :class:`GroundMapping` or a path."""
    m = mapping if isinstance(mapping, GroundMapping) else load_mapping(mapping)
    return m.ground_from_gains(K_p, K_d)


def gains_for(k_g: float, d_g: float, mapping) -> tuple[float, float]:
    """``(K_p, K_d)`` to program for ``(k_g, d_g)``; ``mapping`` as in :func:`ground_from_gains`."""
    m = mapping if isinstance(mapping, GroundMapping) else load_mapping(mapping)
    return m.gains_for(k_g, d_g)


# --------------------------------------------------------------------------- the manifest
def read_manifest(path):
    """Read and validate a calibration manifest; returns a DataFrame with resolved ``path``s.

    Raises ``ValueError`` (bad columns or values) or ``FileNotFoundError`` (a listed file is
    missing) with one line naming the manifest, row and column.
    """
    import pandas as pd

    path = Path(path)
    if path.exists() and not path.is_file():  # a folder, a device, a FIFO
        raise ValueError(f"manifest {path}: not a regular file")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"manifest {path} not found") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"manifest {path}: not a readable CSV ({str(exc).strip()})") from None
    df.columns = [str(c).strip().lstrip("\ufeff") for c in df.columns]
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise ValueError(
            f"manifest {path}: missing column(s) {', '.join(missing)} "
            f"(need {', '.join(REQUIRED)}; have {', '.join(df.columns)})"
        )
    if len(df) == 0:
        raise ValueError(f"manifest {path}: no trials listed")
    df = df.map(lambda v: v.strip() if isinstance(v, str) else v)
    for col in ("m_w", "K_p", "K_d", "length_scale", "y0"):
        if col not in df.columns:
            continue
        raw = df[col]
        num = pd.to_numeric(raw.replace("", np.nan), errors="coerce")
        optional = col in ("length_scale", "y0")
        for i, (r, v) in enumerate(zip(raw, num, strict=True)):
            if optional and r == "":
                continue
            if not np.isfinite(v):
                what = "missing" if r == "" else f"not a finite number ({r!r})"
                raise ValueError(
                    f"manifest {path}, row {i + 2} ({df['file'].iat[i]}): {col} is {what}"
                )
            if col in ("m_w", "length_scale") and v <= 0:
                raise ValueError(
                    f"manifest {path}, row {i + 2} ({df['file'].iat[i]}): "
                    f"{col} must be positive, got {r}"
                )
        df[col] = num
    try:  # repeats are usually 1, 2, 3; keep them as labels otherwise
        rep = pd.to_numeric(df["repeat"])
        df["repeat"] = rep.astype(int) if np.all(rep == np.round(rep)) else rep
    except (ValueError, TypeError):
        pass
    for i, f in enumerate(df["file"]):
        if f == "":
            raise ValueError(f"manifest {path}, row {i + 2}: file is empty")
    base = path.resolve().parent
    df["path"] = [str(base / f) for f in df["file"]]
    absent = [f for f, p in zip(df["file"], df["path"], strict=True) if not Path(p).is_file()]
    if absent:
        more = f" and {len(absent) - 1} more" if len(absent) > 1 else ""
        raise FileNotFoundError(f"manifest {path}: trial file not found: {absent[0]}{more}")
    for col, default in (("track", ""), ("column", "y")):
        if col not in df.columns:
            df[col] = default
        df[col] = [v if v != "" else default for v in df[col]]
    # one trial, one row: a repeated row would count twice (narrower intervals, hidden outliers)
    first_row: dict = {}
    for i, (p, track, column) in enumerate(zip(df["path"], df["track"], df["column"], strict=True)):
        key = (str(Path(p).resolve()), track, column)
        if key in first_row:
            j = first_row[key]
            what = df["file"].iat[i] + (f", track {track!r}" if track else "")
            raise ValueError(
                f"manifest {path}: rows {j + 2} and {i + 2} list the same trial ({what}, "
                f"column {column!r}); list each trial once"
            )
        first_row[key] = i
    outside = [not Path(p).resolve().is_relative_to(base) for p in df["path"]]
    df["outside"] = outside
    df.attrs["warnings"] = [
        f"manifest {path}, row {i + 2}: {f} is outside the manifest's folder {base}; "
        "messages and outputs do not quote it"
        for i, (f, out) in enumerate(zip(df["file"], outside, strict=True))
        if out
    ]
    return df


# --------------------------------------------------------------------------- the run
@dataclass
class TrialRecord:
    """One trial: its manifest row, its data (t [s], y [m]) and its fit (None if failed)."""

    row: dict
    t: np.ndarray | None
    y: np.ndarray | None
    fit: object | None
    status: str
    reason: str = ""


@dataclass
class CalibrationResult:
    """Everything a calibration run found; ``fits`` is the table written as ``fits.csv``."""

    manifest: Path
    fits: object  # pandas.DataFrame
    mapping: GroundMapping
    trials: list
    seconds: float
    warnings: list = field(default_factory=list)  # one line each, e.g. rows outside the folder

    @property
    def failed(self):
        return self.fits[self.fits["status"] == "failed"]

    @property
    def outliers(self):
        return self.fits[self.fits["status"] == "outlier"]

    def summary(self) -> str:
        """A few lines for the terminal."""
        m = self.mapping
        n = len(self.fits)
        lines = [
            f"{n} trials: {int((self.fits['status'] == 'ok').sum())} ok, "
            f"{len(self.outliers)} outliers, {len(self.failed)} failed ({self.seconds:.2f} s)",
        ]
        for name, lm, unit in (("k_g", m.k_g, "N/m"), ("d_g", m.d_g, "N s/m")):
            lines.append(
                f"{name} = {lm.slope:.6g} {lm.vs} + {lm.intercept:.6g} {unit}  "
                f"(slope 95% [{lm.slope_ci95[0]:.6g}, {lm.slope_ci95[1]:.6g}], "
                f"intercept 95% [{lm.intercept_ci95[0]:.6g}, {lm.intercept_ci95[1]:.6g}], "
                f"R^2 {lm.r2:.4f}, n {lm.n})"
            )
        for c in (m.coupling or {}).values():
            if c.get("coefficient") is None:
                continue
            verdict = "not significant"
            if c["significant"]:
                verdict = (
                    "significant and relevant"
                    if c["relevant"]
                    else (f"significant but below {RELEVANT_COUPLING:.0%} over the range")
                )
            lines.append(
                f"cross-coupling: {c['quantity']} vs {c['coefficient_of']}: "
                f"{c['coefficient']:.4g} (95% [{c['ci95'][0]:.4g}, {c['ci95'][1]:.4g}], "
                f"p {c['p_value']:.3g}, {c['relative_effect_over_range']:+.2%} over the range) "
                f"{verdict}"
            )
        for _, r in self.fits[self.fits["status"] != "ok"].iterrows():
            lines.append(f"  {r['status']}: {r['file']}: {r['reason']}")
        return "\n".join(lines)

    def write(self, out_dir, figures: bool = True) -> None:
        """Write ``fits.csv``, ``mapping.json`` (and the figures) into ``out_dir``, all or
        nothing (:class:`hasta_ctrl.atomic.Staging`)."""
        with Staging(out_dir, label="--out") as stage:
            self._write_into(stage.path, figures)
            stage.publish(last=("mapping.json",))

    def _write_into(self, d: Path, figures: bool) -> None:
        if figures:
            from identification import calibration_figures

            calibration_figures.plot_all(self, d)
        self.fits.to_csv(d / "fits.csv", index=False, float_format="%.10g")
        self.mapping.save(d / "mapping.json")


_WITHHELD = "details withheld: the file is outside the manifest's folder"


def _fit_one(row: dict):
    from identification.oscillation import OscillationFitError, fit_tracker_trial
    from identification.tracker import TrackerFormatError, read_tracker

    name = row["file"]
    try:
        frame = read_tracker(row["path"])
    except (TrackerFormatError, ValueError, OSError) as exc:
        if row.get("outside"):
            line = re.search(r": line (\d+): ", str(exc))
            where = f" (line {line.group(1)})" if line else ""
            return TrialRecord(
                row, None, None, None, "failed", f"unreadable Tracker file{where}; {_WITHHELD}"
            )
        return TrialRecord(row, None, None, None, "failed", f"unreadable Tracker file: {exc}")
    scale = row.get("length_scale")
    scale = 1.0 if scale is None or not np.isfinite(scale) else float(scale)
    y0 = row.get("y0")
    y0 = None if y0 is None or not np.isfinite(y0) else float(y0)
    track = row["track"] or None
    try:
        fit = fit_tracker_trial(
            frame,
            float(row["m_w"]),
            track=track,
            column=row["column"],
            trial=name,
            y0=y0,
            length_scale=scale,
        )
    except OscillationFitError as exc:
        if row.get("outside"):
            return TrialRecord(row, None, None, None, "failed", f"no fit; {_WITHHELD}")
        reason = str(exc)
        prefix = f"trial {name}: "
        reason = reason[len(prefix) :] if reason.startswith(prefix) else reason
        return TrialRecord(row, None, None, None, "failed", reason)
    cols = frame.columns
    sub = (
        frame[track or list(dict.fromkeys(cols.get_level_values(0)))[0]]
        if getattr(cols, "nlevels", 1) == 2
        else frame
    )
    t = np.asarray(frame.index, float)
    y = np.asarray(sub[row["column"]], float) * scale
    return TrialRecord(row, t, y, fit, "ok")


_FIT_COLUMNS = (
    "k_g",
    "d_g",
    "r2",
    "k_g_se",
    "k_g_ci95_lo",
    "k_g_ci95_hi",
    "d_g_se",
    "d_g_ci95_lo",
    "d_g_ci95_hi",
    "A",
    "alpha",
    "beta",
    "phi",
    "offset",
    "zeta",
    "noise",
    "n_samples",
    "t_release",
    "t_start",
    "t_end",
    "offset_fitted",
)


def run_calibration(
    manifest_path,
    out_dir=None,
    progress: bool = True,
    *,
    figures: bool = False,
    r2_min: float = 0.9,
    outlier_threshold: float = 3.0,
) -> CalibrationResult:
    """Fit every trial of a manifest and the two gain maps; write outputs if ``out_dir``.

    Outputs (``fits.csv``, ``mapping.json`` and with ``figures`` the PNGs) are written only
    after every fit is done, into a staging folder published all or nothing
    (:class:`hasta_ctrl.atomic.Staging`): an interrupted (Ctrl-C, SIGTERM) or failed run never
    leaves a partial result, a folder it created or a temporary folder, and never removes a
    file it did not write. ``progress`` shows a bar on a terminal. Raises
    ``ValueError``/``OSError`` for a bad manifest, missing files, an unwritable ``out_dir`` or
    an ``r2_min`` outside [0, 1] or an ``outlier_threshold`` that is not a finite positive
    number, and ``ValueError`` if fewer than 3 trials survive for a map or a map's gain does
    not vary. Manifest rows whose files lie outside the manifest's folder are listed in
    ``result.warnings`` and their failure reasons never quote the file.
    """
    import pandas as pd

    from hasta_ctrl.progress import Progress

    start = time.perf_counter()
    for name, value, ok in (
        ("r2_min", r2_min, lambda v: 0 <= v <= 1),
        ("outlier_threshold", outlier_threshold, lambda v: v > 0),
    ):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name} must be a number, got {value!r}")
        if not (math.isfinite(value) and ok(value)):
            rule = "between 0 and 1" if name == "r2_min" else "a finite positive number"
            raise ValueError(f"{name} must be {rule}, got {value!r}")
    manifest_path = Path(manifest_path)
    df = read_manifest(manifest_path)
    stage = Staging(out_dir, label="--out") if out_dir is not None else None
    with stage if stage is not None else nullcontext():
        records = []
        with Progress(len(df), "calibrate-emulator", enabled=None if progress else False) as bar:
            for row in df.to_dict("records"):
                records.append(_fit_one(row))
                bar.update()
        result = _assemble(manifest_path, df, records, r2_min, outlier_threshold, pd)
        result.warnings = list(df.attrs.get("warnings", []))
        result.seconds = time.perf_counter() - start
        if stage is not None:
            result._write_into(stage.path, figures)
            stage.publish(last=("mapping.json",))
    return result


def _assemble(manifest_path, df, records, r2_min, threshold, pd) -> CalibrationResult:
    rows = []
    for rec in records:
        r = {k: v for k, v in rec.row.items() if k not in ("path", "outside")}
        fitd = rec.fit.to_dict() if rec.fit is not None else {}
        for c in _FIT_COLUMNS:
            r[c] = fitd.get(c, np.nan)
        r["status"], r["reason"] = rec.status, rec.reason
        rows.append(r)
    fits = pd.DataFrame(rows)
    ok = (fits["status"] == "ok").to_numpy()
    low = ok & ~(fits["r2"].to_numpy(float) >= r2_min)
    reasons = {i: [] for i in range(len(fits))}
    for i in np.flatnonzero(low):
        reasons[i].append(f"R^2 {fits['r2'].iat[i]:.3g} below {r2_min:g} (left out of both maps)")
    usable = ok & ~low
    used = {}
    for q, x in (("k_g", "K_p"), ("d_g", "K_d")):
        idx = np.flatnonzero(usable)
        gains = fits[x].to_numpy(float)[idx]
        if idx.size >= 2 and np.ptp(gains) == 0:
            raise ValueError(
                f"manifest {manifest_path}: all trials have the same {x} = {gains[0]:g} (the "
                f"{idx.size} usable for the {q} map); the {q} map needs at least two {x} values"
            )
        use = usable.copy()
        if idx.size >= 4:
            ts = _studentized(fits[x].to_numpy(float)[idx], fits[q].to_numpy(float)[idx])
            for i, tv in zip(idx, ts, strict=True):
                if abs(tv) > threshold:
                    use[i] = False
                    reasons[i].append(
                        f"{q} studentized residual {tv:+.2f} vs {x} exceeds "
                        f"{threshold:g} (left out of the {q} map)"
                    )
        used[q] = use
    status = fits["status"].to_numpy(object).copy()
    reason = fits["reason"].to_numpy(object).copy()
    for i, rs in reasons.items():
        if rs:
            status[i] = "outlier"
            reason[i] = "; ".join(rs)
    fits["status"], fits["reason"] = status, reason
    fits["used_k_g"], fits["used_d_g"] = used["k_g"], used["d_g"]
    for q in ("k_g", "d_g"):
        if used[q].sum() < 3:
            n_failed = int((fits["status"] == "failed").sum())
            first = fits.loc[fits["status"] != "ok", "reason"]
            hint = f"; first problem: {first.iat[0]}" if len(first) else ""
            raise ValueError(
                f"manifest {manifest_path}: only {int(used[q].sum())} usable trials for the "
                f"{q} map ({n_failed} of {len(fits)} failed){hint}"
            )
    K_p, K_d = fits["K_p"].to_numpy(float), fits["K_d"].to_numpy(float)
    kg, dg = fits["k_g"].to_numpy(float), fits["d_g"].to_numpy(float)
    uk, ud = used["k_g"], used["d_g"]
    kg_se, dg_se = fits["k_g_se"].to_numpy(float), fits["d_g_se"].to_numpy(float)
    map_k = fit_line(K_p[uk], kg[uk], "K_p", se=kg_se[uk])
    map_d = fit_line(K_d[ud], dg[ud], "K_d", se=dg_se[ud])
    coupling = {
        "k_g_vs_K_d": _coupling(kg[uk], K_p[uk], K_d[uk], "K_p", "K_d", "k_g", kg_se[uk]),
        "d_g_vs_K_p": _coupling(dg[ud], K_d[ud], K_p[ud], "K_d", "K_p", "d_g", dg_se[ud]),
    }
    data = {
        "file": fits["file"].tolist(),
        "m_w": fits["m_w"].astype(float).tolist(),
        "K_p": K_p.tolist(),
        "K_d": K_d.tolist(),
        "k_g": [None if not np.isfinite(v) else float(v) for v in kg],
        "d_g": [None if not np.isfinite(v) else float(v) for v in dg],
        "used_k_g": uk.tolist(),
        "used_d_g": ud.tolist(),
    }
    excluded = [
        {"file": r["file"], "status": r["status"], "reason": r["reason"]}
        for _, r in fits[fits["status"] != "ok"].iterrows()
    ]
    mapping = GroundMapping(
        k_g=map_k, d_g=map_d, units=dict(UNITS), coupling=coupling, data=data, excluded=excluded
    )
    return CalibrationResult(
        manifest=manifest_path, fits=fits, mapping=mapping, trials=records, seconds=0.0
    )


def compare_to_truth(result: CalibrationResult, truth_json_path) -> dict:
    """Recovered vs true mapping and per-trial errors, for a synthetic set with ``truth.json``.

    ``truth.json`` holds ``{"k_g": {"slope", "intercept"}, "d_g": {...}, "trials": [{"file",
    "k_g", "d_g", "format"}, ...]}``. Returns true and recovered slopes and intercepts with
    their relative errors, and the median relative per-trial errors of k_g and d_g over the
    fitted trials with ``format == "full"`` and over all fitted trials.
    """
    truth = json.loads(Path(truth_json_path).read_text(encoding="utf-8"))
    out: dict = {}
    for q in ("k_g", "d_g"):
        lm = getattr(result.mapping, q)
        t = truth[q]
        out[q] = {
            "vs": lm.vs,
            "true_slope": float(t["slope"]),
            "slope": lm.slope,
            "slope_rel_error": lm.slope / float(t["slope"]) - 1,
            "true_intercept": float(t["intercept"]),
            "intercept": lm.intercept,
            "intercept_rel_error": (lm.intercept / float(t["intercept"]) - 1)
            if float(t["intercept"]) != 0
            else float("nan"),
            "slope_ci95": list(lm.slope_ci95),
            "true_slope_in_ci95": bool(lm.slope_ci95[0] <= float(t["slope"]) <= lm.slope_ci95[1]),
        }
    per = {tr["file"]: tr for tr in truth.get("trials", [])}
    fits = result.fits
    rel = {"k_g": {"full": [], "all": []}, "d_g": {"full": [], "all": []}}
    for _, r in fits.iterrows():
        tr = per.get(r["file"])
        if tr is None or not np.isfinite(r["k_g"]):
            continue
        for q in ("k_g", "d_g"):
            e = abs(float(r[q]) / float(tr[q]) - 1)
            rel[q]["all"].append(e)
            if tr.get("format", "full") == "full":
                rel[q]["full"].append(e)
    for q in ("k_g", "d_g"):
        for kind in ("full", "all"):
            v = rel[q][kind]
            out[q][f"median_rel_error_{kind}"] = float(np.median(v)) if v else float("nan")
            out[q][f"n_{kind}"] = len(v)
    return out


def format_comparison(cmp: dict) -> str:
    """Lines of recovered vs true maps from :func:`compare_to_truth` (for ``hasta reproduce``)."""
    lines = []
    for q in ("k_g", "d_g"):
        c = cmp[q]
        lines.append(
            f"{q} vs {c['vs']}: slope {c['slope']:.5g} (true {c['true_slope']:.5g}, "
            f"{c['slope_rel_error']:+.2%}), intercept {c['intercept']:.5g} "
            f"(true {c['true_intercept']:.5g}); median per-trial |error| "
            f"{c['median_rel_error_full']:.2%} on {c['n_full']} full-precision trials "
            f"({c['median_rel_error_all']:.2%} on all {c['n_all']})"
        )
    return "\n".join(lines)
