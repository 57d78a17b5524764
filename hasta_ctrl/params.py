"""Frozen, validated parameter objects (SI units) and Table I defaults.

The defaults come from ``data/table1.toml`` (Table I of the paper). Every object validates
itself on construction and raises :class:`ParameterError` (a ``ValueError``) naming the field
and the offending value.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from functools import cache
from pathlib import Path

import numpy as np

__all__ = [
    "ParameterError",
    "RobotParams",
    "LegParams",
    "GroundParams",
    "HopParams",
    "data_dir",
    "table1",
    "load_toml",
    "ParamBatch",
    "RUN_FIELDS",
]


class ParameterError(ValueError):
    """An impossible or malformed parameter value."""


def data_dir() -> Path:
    """The project's ``data/`` folder (next to the installed source tree)."""
    here = Path(__file__).resolve().parent.parent / "data"
    if not (here / "table1.toml").is_file():
        raise FileNotFoundError(
            f"hasta-ctrl data folder not found at {here}; install the project from its source "
            "tree with `pip install -e .`"
        )
    return here


def load_toml(path: str | Path) -> dict:
    """Read a TOML file, turning every failure into one clear ``ValueError``."""
    path = Path(path)
    if path.exists() and not path.is_file():  # a folder, a device, a FIFO: never read forever
        raise ValueError(f"cannot read TOML file {path}: not a regular file")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"TOML file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"cannot parse TOML file {path}: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read TOML file {path}: {exc}") from None


@cache
def table1() -> dict:
    """Table I of the paper, as stored in ``data/table1.toml``."""
    return load_toml(data_dir() / "table1.toml")


def require_number(owner: str, name: str, value, *, allow_zero: bool = False) -> None:
    """Refuse (``ParameterError``, naming ``owner.name``) a setting that is not a finite real
    number ``> 0`` (``>= 0`` with ``allow_zero``); booleans are not numbers."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value < 0
        or (value == 0 and not allow_zero)
    ):
        kind = "a non-negative number" if allow_zero else "a positive number"
        raise ParameterError(f"{owner}.{name} must be {kind}, got {value!r}")


def require_integer(owner: str, name: str, value, lo: int, hi: int) -> None:
    """Refuse (``ParameterError``, naming ``owner.name``) a setting that is not an integer in
    ``lo..hi``; booleans and floats (``3.0``) are not integers."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ParameterError(f"{owner}.{name} must be an integer in {lo}..{hi}, got {value!r}")


def _check_finite(obj, name: str) -> float:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParameterError(f"{type(obj).__name__}.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ParameterError(f"{type(obj).__name__}.{name} must be finite, got {value!r}")
    object.__setattr__(obj, name, float(value))
    return float(value)


def _check_positive(obj, *names: str) -> None:
    for name in names:
        if _check_finite(obj, name) <= 0.0:
            raise ParameterError(
                f"{type(obj).__name__}.{name} must be positive, got {getattr(obj, name)!r}"
            )


def _check_nonnegative(obj, *names: str) -> None:
    for name in names:
        if _check_finite(obj, name) < 0.0:
            raise ParameterError(
                f"{type(obj).__name__}.{name} must be non-negative, got {getattr(obj, name)!r}"
            )


def _robot_default(key: str) -> float:
    return float(table1()["robot"][key])


def _run_default(key: str) -> float:
    return float(table1()["defaults"][key])


@dataclass(frozen=True)
class RobotParams:
    """The hopper's fixed mechanics: body mass ``m_b`` [kg], toe mass ``m_t`` [kg], leg rest
    length ``l`` [m] and gravity ``g`` [m/s^2]."""

    m_b: float = field(default_factory=lambda: _robot_default("m_b"))
    m_t: float = field(default_factory=lambda: _robot_default("m_t"))
    l: float = field(default_factory=lambda: _robot_default("l"))  # noqa: E741
    g: float = field(default_factory=lambda: _robot_default("g"))

    def __post_init__(self):
        _check_positive(self, "m_b", "m_t", "l", "g")


@dataclass(frozen=True)
class LegParams:
    """Leg spring stiffness ``k_l`` [N/m] and leg damping ``d_l`` [N s/m]."""

    k_l: float = field(default_factory=lambda: _run_default("k_l"))
    d_l: float = field(default_factory=lambda: _run_default("d_l"))

    def __post_init__(self):
        _check_positive(self, "k_l")
        _check_nonnegative(self, "d_l")


@dataclass(frozen=True)
class GroundParams:
    """A ground profile: stiffness ``k_g`` [N/m] and damping ``d_g`` [N s/m]."""

    k_g: float = field(default_factory=lambda: _run_default("k_g"))
    d_g: float = field(default_factory=lambda: _run_default("d_g"))

    def __post_init__(self):
        _check_positive(self, "k_g")
        _check_nonnegative(self, "d_g")


@dataclass(frozen=True)
class HopParams:
    """One complete run: robot, leg, ground, energy input ``E_in`` [J] and release height ``h0``
    [m] (toe height above the undeformed ground at release).

    The flight pre-compression is ``p = sqrt(2 E_in / k_l)``; it must be smaller than ``l``.
    """

    robot: RobotParams = field(default_factory=RobotParams)
    leg: LegParams = field(default_factory=LegParams)
    ground: GroundParams = field(default_factory=GroundParams)
    E_in: float = field(default_factory=lambda: _run_default("E_in"))
    h0: float = field(default_factory=lambda: _run_default("h0"))

    def __post_init__(self):
        for name, cls in (("robot", RobotParams), ("leg", LegParams), ("ground", GroundParams)):
            if not isinstance(getattr(self, name), cls):
                raise ParameterError(
                    f"HopParams.{name} must be a {cls.__name__}, got {getattr(self, name)!r}"
                )
        _check_positive(self, "E_in", "h0")
        p = self.precompression_m
        if p >= self.robot.l:
            raise ParameterError(
                f"pre-compression p = sqrt(2 E_in / k_l) = {p:.6g} m must be smaller than the "
                f"leg rest length l = {self.robot.l:.6g} m (E_in = {self.E_in!r}, "
                f"k_l = {self.leg.k_l!r})"
            )

    @property
    def precompression_m(self) -> float:
        """Flight pre-compression ``p = sqrt(2 E_in / k_l)`` [m]."""
        return math.sqrt(2.0 * self.E_in / self.leg.k_l)

    @classmethod
    def from_values(cls, **values: float) -> HopParams:
        """Build from flat keyword values (``k_l, d_l, k_g, d_g, E_in, h0, m_b, m_t, l, g``);
        missing ones take the Table I defaults. Unknown keys raise :class:`ParameterError`."""
        groups = {
            "robot": (RobotParams, {f.name for f in fields(RobotParams)}),
            "leg": (LegParams, {f.name for f in fields(LegParams)}),
            "ground": (GroundParams, {f.name for f in fields(GroundParams)}),
        }
        known = set().union(*(names for _, names in groups.values())) | {"E_in", "h0"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        parts = {
            name: cls_(**{k: v for k, v in values.items() if k in names})
            for name, (cls_, names) in groups.items()
        }
        top = {k: values[k] for k in ("E_in", "h0") if k in values}
        return cls(**parts, **top)

    def flat(self) -> dict[str, float]:
        """All values as one flat dict (the inverse of :meth:`from_values`)."""
        out: dict[str, float] = {}
        for part in (self.robot, self.leg, self.ground):
            out.update({f.name: getattr(part, f.name) for f in fields(part)})
        out.update(E_in=self.E_in, h0=self.h0)
        return out


#: Flat field names of a run, in the order of :data:`hasta_ctrl.model.PARAM_NAMES` plus ``h0``.
RUN_FIELDS = ("m_b", "m_t", "l", "g", "k_l", "d_l", "k_g", "d_g", "E_in", "h0")
_POSITIVE = ("m_b", "m_t", "l", "g", "k_l", "k_g", "E_in", "h0")
_NONNEGATIVE = ("d_l", "d_g")


@dataclass(frozen=True)
class ParamBatch:
    """Many runs at once: one float64 array of length ``N`` per field of :data:`RUN_FIELDS`.

    Built with :meth:`from_arrays` (vectorised validation, the same rules and messages as
    :class:`HopParams`, plus the index of the first offending run) or :meth:`from_params`.
    """

    values: dict

    def __len__(self) -> int:
        return len(self.values["k_l"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]

    @property
    def theta(self) -> np.ndarray:
        """``(N, 9)`` parameter matrix in :data:`hasta_ctrl.model.PARAM_NAMES` order."""
        return np.column_stack([self.values[k] for k in RUN_FIELDS[:-1]])

    @property
    def precompression_m(self) -> np.ndarray:
        return np.sqrt(2.0 * self.values["E_in"] / self.values["k_l"])

    @classmethod
    def from_params(cls, params) -> ParamBatch:
        """From one :class:`HopParams` or a sequence of them."""
        if isinstance(params, HopParams):
            params = [params]
        params = list(params)
        for i, hp in enumerate(params):
            if not isinstance(hp, HopParams):
                raise ParameterError(f"run {i}: expected HopParams, got {type(hp).__name__}")
        flat = [hp.flat() for hp in params]
        if not flat:
            return cls.from_arrays(**{k: [] for k in RUN_FIELDS})
        # a HopParams is valid by construction (the rules of from_arrays): not checked again
        return cls(values={k: np.array([f[k] for f in flat], dtype=float) for k in RUN_FIELDS})

    @classmethod
    def from_arrays(cls, **arrays) -> ParamBatch:
        """Validated batch from arrays (or scalars, broadcast); missing fields take Table I
        defaults. Unknown names raise :class:`ParameterError`."""
        unknown = sorted(set(arrays) - set(RUN_FIELDS))
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(RUN_FIELDS)}"
            )
        defaults = {**table1()["robot"], **table1()["defaults"]}
        raw = {}
        for k in RUN_FIELDS:
            v = arrays.get(k, defaults[k])
            try:
                raw[k] = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError(f"{k} must be numeric, got {v!r}") from None
            if raw[k].ndim > 1:
                raise ParameterError(f"{k} must be a scalar or a 1-D array")
        try:
            shape = np.broadcast_shapes(*(a.shape for a in raw.values()))
        except ValueError:
            sizes = {k: a.size for k, a in raw.items() if a.ndim}
            raise ParameterError(f"parameter arrays have different lengths: {sizes}") from None
        n = int(np.prod(shape)) if shape else 1
        vals = {k: np.broadcast_to(a, (n,)).astype(float) for k, a in raw.items()}

        def fail(name, mask, rule):
            i = int(np.flatnonzero(mask)[0])
            raise ParameterError(f"{name} must be {rule}, got {float(vals[name][i])!r} (run {i})")

        for k in RUN_FIELDS:
            bad = ~np.isfinite(vals[k])
            if bad.any():
                fail(k, bad, "finite")
        for k in _POSITIVE:
            if (vals[k] <= 0).any():
                fail(k, vals[k] <= 0, "positive")
        for k in _NONNEGATIVE:
            if (vals[k] < 0).any():
                fail(k, vals[k] < 0, "non-negative")
        p = np.sqrt(2.0 * vals["E_in"] / vals["k_l"])
        bad = p >= vals["l"]
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ParameterError(
                f"pre-compression p = sqrt(2 E_in / k_l) = {p[i]:.6g} m must be smaller than the "
                f"leg rest length l = {vals['l'][i]:.6g} m (E_in = {float(vals['E_in'][i])!r}, "
                f"k_l = {float(vals['k_l'][i])!r}, run {i})"
            )
        return cls(values=vals)

    def row(self, i: int) -> ParamBatch:
        """Run ``i`` as a batch of one (views of the same numbers, no validation again)."""
        return ParamBatch(values={k: v[i : i + 1] for k, v in self.values.items()})

    def run(self, i: int) -> HopParams:
        """Run ``i`` as a :class:`HopParams`."""
        return HopParams.from_values(**{k: float(self.values[k][i]) for k in RUN_FIELDS})
