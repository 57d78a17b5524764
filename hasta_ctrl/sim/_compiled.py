"""Loader of the optional compiled kernels (``hasta_ctrl/sim/_march.c``, built at install).

``kernels()`` returns the ctypes functions, or None when the extension was not built (no C
compiler at install) or is disabled with the environment variable ``HASTA_NUMPY_KERNELS=1``;
callers then use their NumPy implementation of the same computation.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
from dataclasses import dataclass
from functools import cache

__all__ = [
    "Kernels",
    "kernels",
    "select",
    "pointer",
    "MAX_MODES",
    "FlightArrays",
    "StanceArrays",
    "HopArrays",
    "EpisodeArrays",
]

#: Most modes per functional the kernels take (``MAXM`` in _march.c; the hopper has 1 or 2).
MAX_MODES = 16

_DBL, _PTR, _LONG = ctypes.c_double, ctypes.c_void_p, ctypes.c_long


@dataclass(frozen=True)
class Kernels:
    first_crossing: ctypes._CFuncPtr
    square_integral: ctypes._CFuncPtr
    maximum: ctypes._CFuncPtr
    robot_plan: ctypes._CFuncPtr | None = None  # the robot physics' fused phase kernels
    robot_finish: ctypes._CFuncPtr | None = None
    robot_phase: ctypes._CFuncPtr | None = None
    hop: ctypes._CFuncPtr | None = None  # the paper's hop in one pass (return_map.HopMap)
    hop_jacobian: ctypes._CFuncPtr | None = None  # its Jacobian alone, of evaluated hops
    phase_crossing: ctypes._CFuncPtr | None = None  # a phase's guard crossing and start check
    episode: ctypes._CFuncPtr | None = None  # the ground estimator's episode map


class FlightArrays(ctypes.Structure):
    """Pointers to one flight basis's arrays (``FlightArrays`` in _march.c)."""

    _fields_ = [(name, _PTR) for name in ("T", "Tinv", "q_eq", "a_cm", "W", "Vinv", "lam")]


class StanceArrays(ctypes.Structure):
    """Pointers to one stance basis's arrays (``StanceArrays`` in _march.c)."""

    _fields_ = [(name, _PTR) for name in ("V", "Vinv", "lam", "z_eq")]


class HopArrays(ctypes.Structure):
    """Pointers and constants of one return map (``HopArrays`` in _march.c)."""

    _fields_ = (
        [("fu", _PTR), ("su", _PTR), ("mf", _LONG), ("ms", _LONG)]
        + [(name, _PTR) for name in ("fT", "fTinv", "fq_eq", "fa_cm", "fops", "fW", "fVinv")]
        + [(name, _PTR) for name in ("flam", "sV", "sVinv", "slam", "sz_eq", "sops")]
        + [(name, _PTR) for name in ("td_w", "td_w0", "lo_w", "lo_w0", "A_f", "b_f", "A_s")]
        + [(name, _PTR) for name in ("b_s", "code0")]
        + [(name, _DBL) for name in ("flight_limit", "stance_limit", "start_tol", "time_tol")]
        + [("max_iter", _LONG)]
    )


class EpisodeArrays(ctypes.Structure):
    """One episode program's arrays and constants (``EpisodeArrays`` in _march.c)."""

    _fields_ = (
        [
            (name, _LONG)
            for name in (
                "n_steps",
                "n_ts",
                "n_edges",
                "mf",
                "n_grounds",
                "robot",
                "leg0",
                "rank_only",
                "iterations",
            )
        ]
        + [(name, _PTR) for name in ("kind", "edge", "leg", "slot", "t_known", "mid", "ts")]
        + [(name, _DBL) for name in ("t_a", "t_close", "l", "delay", "max_offset", "newton_tol")]
        + [(name, _PTR) for name in ("fT", "fTinv", "fq_eq", "fa", "fW", "fVinv", "flam")]
        + [(name, _PTR) for name in ("cbasis", "czeq", "cb")]
    )


def load_extension(module: str, disable_env: str):
    """The optional C extension ``module`` (built at install) as a ctypes library, or None when
    it was not built, cannot be loaded, or the environment variable ``disable_env`` is set."""
    if os.environ.get(disable_env):
        return None
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.origin:
        return None
    try:
        return ctypes.CDLL(spec.origin)
    except OSError:
        return None


@cache
def kernels() -> Kernels | None:
    lib = load_extension("hasta_ctrl.sim._march", "HASTA_NUMPY_KERNELS")
    if lib is None:
        return None
    try:
        fc, si, mx = lib.hasta_first_crossing, lib.hasta_square_integral, lib.hasta_maximum
    except AttributeError:
        return None
    fc.argtypes = [
        _LONG,
        _LONG,
        _PTR,
        _PTR,
        _PTR,
        _PTR,
        _PTR,
        ctypes.c_int,
        _DBL,
        _LONG,
        _PTR,
        _PTR,
        _PTR,
    ]
    fc.restype = None
    si.argtypes = [_LONG, _LONG, _PTR, _PTR, _PTR, _PTR]
    si.restype = None
    mx.argtypes = [_LONG, _LONG, _PTR, _PTR, _PTR, _PTR, _PTR, _PTR, _DBL, _LONG, _PTR, _PTR]
    mx.restype = None
    rp = getattr(lib, "hasta_robot_plan", None)
    rf = getattr(lib, "hasta_robot_finish", None)
    rph = getattr(lib, "hasta_robot_phase", None)
    if rp is not None and rf is not None and rph is not None:
        rph.argtypes = [_LONG] + [_PTR] * 5 + [_LONG, _PTR, _LONG] + [_PTR] * 5 + [_LONG, _LONG]
        rph.argtypes += [_PTR] * 3
        rph.restype = None
        rp.argtypes = [_LONG, _LONG] + [_PTR] * 9 + [_DBL, _LONG] + [_PTR] * 6
        rp.restype = None
        rf.argtypes = [_LONG, _LONG] + [_PTR] * 9 + [_DBL, _LONG] + [_PTR] * 6
        rf.restype = None
    else:  # an extension built before these kernels: the NumPy path is used for them
        rp = rf = rph = None
    hop, hop_jac = getattr(lib, "hasta_hop", None), getattr(lib, "hasta_hop_jacobian", None)
    crossing = getattr(lib, "hasta_phase_crossing", None)
    if hop is not None and hop_jac is not None and crossing is not None:
        hop.argtypes = [ctypes.POINTER(HopArrays), _LONG, _PTR, _PTR, ctypes.c_int] + [_PTR] * 13
        hop.restype = None
        hop_jac.argtypes = [ctypes.POINTER(HopArrays), _LONG] + [_PTR] * 8
        hop_jac.restype = None
        crossing.argtypes = [_LONG, _LONG] + [_PTR] * 6 + [_DBL, ctypes.c_int, _DBL, _DBL, _LONG]
        crossing.argtypes += [_PTR] * 4
        crossing.restype = None
    else:
        hop = hop_jac = crossing = None
    episode = getattr(lib, "hasta_episode", None)
    if episode is not None:
        episode.argtypes = [ctypes.POINTER(EpisodeArrays), _LONG] + [_PTR] * 4 + [_LONG]
        episode.restype = None
    return Kernels(
        first_crossing=fc,
        square_integral=si,
        maximum=mx,
        robot_plan=rp,
        robot_finish=rf,
        robot_phase=rph,
        hop=hop,
        hop_jacobian=hop_jac,
        phase_crossing=crossing,
        episode=episode,
    )


def select(backend: str, modes: int) -> Kernels | None:
    """The kernels to use for ``backend`` (``"auto"``, ``"numpy"`` or ``"compiled"``) and a
    functional with ``modes`` modes, or None for the NumPy implementation."""
    if backend not in ("auto", "numpy", "compiled"):
        raise ValueError(f"unknown backend {backend!r}")
    if backend == "numpy":
        return None
    found = kernels()
    if backend == "compiled":
        if found is None:
            raise RuntimeError("the compiled kernels are not built (hasta_ctrl/sim/_march.c)")
        if modes > MAX_MODES:
            raise ValueError(f"the compiled kernels take at most {MAX_MODES} modes, not {modes}")
    return found if modes <= MAX_MODES else None


def pointer(array) -> int:
    """Address of a C-contiguous NumPy array's data."""
    if not array.flags.c_contiguous:
        raise ValueError("array must be C-contiguous")
    return array.ctypes.data
