"""A hopping trial's marker tracks on the frame grid, and their first segmentation into phases.

:func:`load_trial` reads a Tracker export (:func:`identification.tracker.read_tracker`), picks the
three tracks (``body``, ``toe``, ``ground``; default names ``body``, ``leg``, ``ground``,
remapped with ``tracks={"toe": "mass A", ...}``), takes their ``y`` [m] and places them on the
frame grid (a missing mark is NaN, never interpolated into the fit). Frames with no mark at all
at the start or end are trimmed.

:func:`segment` finds the phases without a model, to start the optimizer (which then refines the
switch times): the toe sits on the plate in stance, so ``d = y_toe - y_ground`` is constant there
(the markers' offset) and larger in flight. Contact is ``d`` within ``max(4 sigma_d, 1 mm)`` of
that level (``sigma`` from second differences, robust), cleaned of runs shorter than 3 frames.
Touchdown is where contact starts. Lift-off (model guards) is where the leg length
``q = y_body - y_toe`` peaks at the end of the contact run: the stance ends at ``q = l`` still
extending and the flight spring (rest length ``l - p``) turns it round within a millisecond, while
the plate, relaxing fast, can stay level with the toe a few frames longer. So lift-off is
where the plate marker's velocity jumps (it follows the toe, then relaxes exponentially: a
small local fit), or, without a usable plate track, the leg length's peak. With the robot's
guards lift-off is the timer after touchdown. Touchdown is where a line through the last
flight frames of the toe's gap to the plate reaches zero.

Errors: :class:`TrialError` (a ``ValueError``) names the trial and what is wrong (a missing
track, no contact found, fewer than three hops).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "TrialError",
    "TrialData",
    "Segmentation",
    "load_trial",
    "trial_from_frame",
    "segment",
    "parse_tracks",
    "TRACK_KEYS",
    "DEFAULT_TRACKS",
    "MIN_HOPS",
]

TRACK_KEYS = ("body", "toe", "ground")
DEFAULT_TRACKS = {"body": "body", "toe": "leg", "ground": "ground"}
#: A trial must show at least this many complete stances (touchdown and lift-off).
MIN_HOPS = 3


class TrialError(ValueError):
    """A trial that cannot be identified (the message names the trial)."""


@dataclass(frozen=True)
class TrialData:
    """One trial on its frame grid: times ``t`` [s] (the file's clock, uniform when
    ``uniform``, frame step ``dt``), the three tracks' ``y`` [m] (NaN where not marked)."""

    name: str
    t: np.ndarray
    y: dict
    dt: float
    uniform: bool

    @property
    def n(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Segmentation:
    """Phases ``modes[p]`` (mode names) over the frames ``first[p]..last[p]`` (inclusive);
    between two phases one *straddle* frame ``last[p] + 1 == first[p + 1] - 1`` that lies on
    either side of the switch; ``tau[p]`` the initial time of the switch after phase ``p``
    (within ``t[last[p]] .. t[first[p + 1]]``); ``noise`` the per-track noise estimate [m];
    ``level`` the toe-minus-plate marker level in stance [m]."""

    modes: tuple
    first: np.ndarray
    last: np.ndarray
    tau: np.ndarray
    noise: dict
    level: float

    @property
    def n_phases(self) -> int:
        return len(self.modes)

    def complete_stances(self) -> int:
        """Stances with both their touchdown and their lift-off inside the record."""
        return sum(1 for p in range(1, self.n_phases - 1) if self.modes[p] == "stance")

    def phase_of(self, n: int) -> np.ndarray:
        """Phase index of each of ``n`` frames; ``-1`` for the straddle frame of a switch."""
        out = np.full(n, -1)
        for p in range(self.n_phases):
            out[self.first[p] : self.last[p] + 1] = p
        return out

    def with_bounds(self, first, last, tau) -> Segmentation:
        return Segmentation(
            self.modes, np.asarray(first), np.asarray(last), np.asarray(tau), self.noise, self.level
        )


def parse_tracks(text: str | None) -> dict:
    """``"body=NAME,toe=NAME,ground=NAME"`` (any subset) into a full track map."""
    out = dict(DEFAULT_TRACKS)
    if not text:
        return out
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or key not in TRACK_KEYS or not value:
            raise ValueError(
                f"--tracks: expected body=NAME,toe=NAME,ground=NAME, got {item.strip()!r}"
            )
        out[key] = value
    return out


def load_trial(path: str | os.PathLike, tracks: dict | None = None) -> TrialData:
    """Read a Tracker export and pick its three tracks (see the module docstring)."""
    from identification.tracker import read_tracker

    path = Path(path)
    frame = read_tracker(path)
    return trial_from_frame(frame, tracks, name=str(path))


def trial_from_frame(frame, tracks: dict | None = None, name: str = "trial") -> TrialData:
    """:func:`load_trial` for a frame already read (MultiIndex ``(track, variable)``)."""
    names = {**DEFAULT_TRACKS, **(tracks or {})}
    available = list(dict.fromkeys(str(c) for c in frame.columns.get_level_values(0)))
    ys = {}
    for key in TRACK_KEYS:
        track = names[key]
        if track not in available:
            raise TrialError(
                f"{name}: no track {track!r} for the {key} marker (tracks in the file: "
                f"{', '.join(available)}; map them with --tracks {key}=NAME)"
            )
        if (track, "y") not in frame.columns:
            raise TrialError(f"{name}: track {track!r} has no 'y' column")
        ys[key] = frame[(track, "y")].to_numpy(dtype=float)
    t = np.asarray(frame.index, dtype=float)
    any_mark = np.zeros(len(t), dtype=bool)
    for y in ys.values():
        any_mark |= np.isfinite(y)
    if not any_mark.any():
        raise TrialError(f"{name}: no marked frames")
    keep = slice(int(np.argmax(any_mark)), len(t) - int(np.argmax(any_mark[::-1])))
    t = t[keep]
    ys = {k: v[keep] for k, v in ys.items()}
    if len(t) < 30:
        raise TrialError(f"{name}: only {len(t)} frames; a trial needs at least three hops")
    dt_all = np.diff(t)
    dt = float(np.median(dt_all))
    if not dt > 0:
        raise TrialError(f"{name}: frame times are not increasing")
    # Frames are on a grid k * dt; a skipped row (a frame with no row at all) becomes NaN.
    k = np.rint((t - t[0]) / dt).astype(int)
    grid_err = np.abs(t - t[0] - k * dt).max()
    uniform = grid_err <= 1e-3 * dt and len(np.unique(k)) == len(k)
    if uniform:
        # Refit the step over the whole record (rounded times in the file give a noisy median).
        slope, icpt = np.polyfit(k, t, 1)
        dt = float(slope)
        n = int(k[-1]) + 1
        grid_t = icpt + dt * np.arange(n)
        grid_y = {}
        for key, y in ys.items():
            full = np.full(n, np.nan)
            full[k] = y
            grid_y[key] = full
        t, ys = grid_t, grid_y
    return TrialData(name=name, t=t, y=ys, dt=dt, uniform=bool(uniform))


def _noise(y: np.ndarray) -> float:
    """Robust white-noise level from second differences: ``1.4826 MAD / sqrt(6)``."""
    d2 = y[2:] - 2 * y[1:-1] + y[:-2]
    d2 = d2[np.isfinite(d2)]
    if d2.size < 10:
        return float("nan")
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _mad_sd(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size < 10:
        return float("nan")
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _noise_levels(trial: TrialData, runs, d: np.ndarray) -> dict:
    """Per-track white-noise levels [m] that the fast toe does not inflate: the plate from its
    scatter at rest (second halves of the flights, each about its median); the toe from the
    scatter of toe-minus-plate in the middle of each stance (``sigma_t^2 = sigma_d^2 -
    sigma_g^2``); the body from its second differences. Fallback: second differences."""
    y_g = trial.y["ground"]
    rest, stance = [], []
    for value, a, b in runs:
        if value:
            m = (b - a) // 5
            seg = d[a + m : b - m]
            stance.append(seg - np.nanmedian(seg) if np.isfinite(seg).any() else seg)
        else:
            seg = y_g[(a + b) // 2 : b]
            rest.append(seg - np.nanmedian(seg) if np.isfinite(seg).any() else seg)
    s_g = _mad_sd(np.concatenate(rest)) if rest else float("nan")
    s_d = _mad_sd(np.concatenate(stance)) if stance else float("nan")
    if not math.isfinite(s_g):
        s_g = _noise(y_g)
    s_t = math.sqrt(max(s_d**2 - s_g**2, (0.3 * s_d) ** 2)) if math.isfinite(s_d) else float("nan")
    if not math.isfinite(s_t):
        s_t = _noise(trial.y["toe"])
    return {"body": _noise(trial.y["body"]), "toe": s_t, "ground": s_g}


def _runs(mask: np.ndarray):
    """``(value, start, stop)`` runs of a boolean array (stop exclusive)."""
    edges = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    stops = np.concatenate([edges, [len(mask)]])
    return [(bool(mask[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def _touchdown_time(t, gap, b, dt) -> float:
    """Where the toe's gap to the plate, extrapolated by a line through the last (up to) four
    flight frames before contact frame ``b``, reaches zero (clipped to one frame either side)."""
    k = np.arange(max(0, b - 4), b)
    k = k[np.isfinite(gap[k])]
    if k.size >= 2:
        slope, icpt = np.polyfit(t[k] - t[b], gap[k], 1)
        if slope < 0:
            return float(np.clip(t[b] - icpt / slope, t[b] - dt, t[b] + dt))
    return float(t[b] - 0.5 * dt)


def _liftoff_time(t, q, gap, a, b, dt) -> float:
    """Lift-off after the contact run ``[a, b)``: the flight spring yanks the toe off the plate,
    so the toe's gap to the plate is 0 before ``t_lo`` and ``A s^2 / 2 + B s`` after
    (``s = t - t_lo``). Least squares over the frames ``b - 3 .. b + 2`` (``t_lo`` on a grid of
    a twentieth of a frame, ``A, B`` linear). Without enough gap samples: the leg length's
    peak."""
    k = np.arange(max(a, b - 3), min(len(t), b + 3))
    k = k[np.isfinite(gap[k])]
    if k.size >= 4:
        tk, gk = t[k], gap[k]
        grid = np.linspace(t[max(a, b - 3)], t[min(len(t) - 1, b + 1)], 81)
        s_ = np.clip(tk[None, :] - grid[:, None], 0.0, None)  # (grid, samples)
        u, v = 0.5 * s_**2, s_
        # normal equations of gap ~ A u + B v, solved for every grid point at once
        uu, uv, vv = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1)
        ug, vg = (u * gk).sum(1), (v * gk).sum(1)
        det = uu * vv - uv**2
        with np.errstate(divide="ignore", invalid="ignore"):
            A = (vv * ug - uv * vg) / det
            B = (uu * vg - uv * ug) / det
            sse = ((A[:, None] * u + B[:, None] * v - gk) ** 2).sum(1)
        sse[~(np.isfinite(sse) & (A > 0) & (np.abs(det) > 0))] = np.inf
        if np.isfinite(sse).any():
            return float(grid[int(np.argmin(sse))])
    return _leg_peak_time(t, q, a, b, dt)


def _leg_peak_time(t, q, a, b, dt) -> float:
    """The vertex of a parabola through the leg length's largest samples after the middle of
    the contact run ``[a, b)`` (and up to 4 frames past it)."""
    lo = a + max(1, (b - a) // 3)
    hi = min(len(q), b + 4)
    window = q[lo:hi]
    if np.isfinite(window).sum() < 3:
        return float(t[b - 1] + 0.5 * dt)
    k = lo + int(np.nanargmax(window))
    ks = np.arange(max(lo, k - 2), min(hi, k + 3))
    ks = ks[np.isfinite(q[ks])]
    if ks.size >= 3:
        c = np.polyfit(t[ks] - t[k], q[ks], 2)
        if c[0] < 0:
            peak = -c[1] / (2 * c[0])
            if abs(peak) <= 1.5 * dt:
                return float(t[k] + peak)
    return float(t[k] - 0.5 * dt)


def segment(
    trial: TrialData,
    *,
    l: float,  # noqa: E741
    robot_guards: bool = False,
    liftoff_delay_s: float = 0.150,
) -> Segmentation:
    """The first segmentation of ``trial`` into flight and stance (module docstring)."""
    y_b, y_t, y_g = (trial.y[k] for k in TRACK_KEYS)
    d = y_t - y_g
    finite = np.isfinite(d)
    if finite.sum() < 30:
        raise TrialError(f"{trial.name}: the toe and ground tracks share fewer than 30 frames")
    sigma_d = _noise(d)
    if not math.isfinite(sigma_d):
        sigma_d = 1e-3
    thr = max(4.0 * sigma_d, 1e-3)
    # The stance level: the lower cluster of d (stance is well over 20 % of a hop).
    level = float(np.nanpercentile(d, 20))
    near = finite & (np.abs(d - level) < thr)
    if near.sum() >= 10:
        level = float(np.median(d[near]))
    contact = np.zeros(trial.n, dtype=bool)
    contact[finite] = d[finite] < level + thr
    # Frames without both marks take the state of the nearest frame that has them.
    if not finite.all():
        idx = np.flatnonzero(finite)
        nearest = idx[np.clip(np.searchsorted(idx, np.arange(trial.n)), 0, len(idx) - 1)]
        prev = idx[np.clip(np.searchsorted(idx, np.arange(trial.n)) - 1, 0, len(idx) - 1)]
        pick = np.where(
            np.abs(prev - np.arange(trial.n)) <= np.abs(nearest - np.arange(trial.n)),
            prev,
            nearest,
        )
        contact = contact[pick]
    # Remove runs shorter than 3 frames (noise), shortest first.
    for _ in range(trial.n):
        runs = _runs(contact)
        short = [r for r in runs if r[2] - r[1] < 3 and len(runs) > 1]
        if not short:
            break
        value, a, b = min(short, key=lambda r: r[2] - r[1])
        contact[a:b] = not value
    runs = _runs(contact)
    noise = _noise_levels(trial, runs, d)
    # In contact the toe sits on the plate: toe-minus-plate stays level to within the noise.
    spread = [
        float(np.nanstd(d[a + (b - a) // 5 : b - (b - a) // 5]))
        for v, a, b in runs
        if v and b - a >= 5
    ]
    level_ok = bool(spread) and np.median(spread) <= max(4.0 * noise["ground"], 3e-4)
    if not any(v for v, _, _ in runs) or not level_ok:
        raise TrialError(
            f"{trial.name}: no contact found (the toe marker never sits level with the plate "
            "marker; check the --tracks mapping)"
        )
    if all(v for v, _, _ in runs):
        raise TrialError(f"{trial.name}: no flight found (the toe never leaves the plate)")

    q = y_b - y_t
    t = trial.t
    dt = trial.dt
    modes, first, last, tau = [], [], [], []
    for i, (value, a, b) in enumerate(runs):
        modes.append("stance" if value else "flight")
        first.append(a)
        last.append(b - 1)
        if i == len(runs) - 1:
            break
        if not value:  # touchdown: the toe's gap to the plate, extrapolated to zero
            tau.append(_touchdown_time(t, d - level, b, dt))
        elif robot_guards and i > 0:
            tau.append(tau[-1] + liftoff_delay_s)
        else:  # lift-off: just before the leg length's peak at the end of contact
            tau.append(_liftoff_time(t, q, d - level, a, b, dt))
    # Each switch: the straddle frame nearest to its time; phases keep at least one frame.
    tau = np.array(tau, dtype=float)
    first_a, last_a = np.array(first), np.array(last)
    order_ok = True
    for p, tp in enumerate(tau):
        s_mid = int(np.argmin(np.abs(t - tp))) if np.isfinite(tp) else int(last_a[p]) + 1
        lo = first_a[p] + 1
        hi = last_a[p + 1] - 1 if p + 1 < len(last_a) - 1 else trial.n - 2
        if hi < lo:
            order_ok = False
            break
        s_mid = int(np.clip(s_mid, lo, hi))
        last_a[p] = s_mid - 1
        first_a[p + 1] = s_mid + 1
        if not np.isfinite(tp) or not (t[s_mid - 1] <= tp <= t[s_mid + 1]):
            tau[p] = t[s_mid]
    last_a[-1] = trial.n - 1
    if not order_ok or (last_a < first_a).any():
        raise TrialError(f"{trial.name}: the contacts found are too close together to separate")
    keep_m = modes
    seg = Segmentation(
        modes=tuple(keep_m), first=first_a, last=last_a, tau=tau, noise=noise, level=level
    )
    n_st = seg.complete_stances()
    if n_st < MIN_HOPS:
        raise TrialError(
            f"{trial.name}: fewer than {MIN_HOPS} hops (found {n_st} complete stance"
            f"{'' if n_st == 1 else 's'}); a trial needs at least {MIN_HOPS}"
        )
    return seg
