"""Synthetic hopping trials from the project's own exact simulator, as Tracker would export them.

A trial is what the lab's camera gives (docs/identification.md, "What a trial looks like"): three
markers (body, toe, ground plate), their vertical positions ``y`` [m] in Tracker's frame, at
``rate_hz`` (240 Hz), with

* the robot's exact states from :func:`hasta_ctrl.sim.simulate.simulate` (every phase in closed
  form, sampled at the true exposure instants: the nominal frame times plus a small jitter);
* the plate: ``r = x_t`` in stance; after lift-off the massless plate relaxes from its lift-off
  value, ``k_g r + d_g r' = 0``, i.e. ``r(t) = r_lo exp(-(k_g / d_g) (t - t_lo))``;
* each marker at a fixed offset from the point it tracks (``y_body = x_b + o_body`` ...), all
  shifted by Tracker's arbitrary origin (folded into the offsets reported in the truth);
* white noise (``noise_m``, 0.35 mm), dropped marks (empty cells, some in bursts), a recording
  that starts mid-run (after ``skip_hops`` hops, at a random point of the hop) and lasts
  ``n_hops`` hops more; the file's time column is the nominal frame clock ``k / rate_hz`` from 0.

:func:`synthetic_trial` returns the frame (as :func:`identification.tracker.read_tracker` returns
it) and the truth; :func:`write_synthetic` writes both (Tracker text and JSON).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["SyntheticTrial", "synthetic_trial", "write_synthetic", "TRACK_NAMES"]

#: Default track names of a trial (Tracker's names as the lab uses them).
TRACK_NAMES = {"body": "body", "toe": "leg", "ground": "ground"}


@dataclass(frozen=True)
class SyntheticTrial:
    """A synthetic trial: ``frame`` (MultiIndex ``(track, variable)`` columns, index ``t`` [s],
    the file's clock) and ``truth`` (JSON-able: parameters, offsets, switch times in the file's
    clock, noise settings); ``states`` ``(n, 4)`` and ``plate`` ``(n,)`` at the true exposure
    instants, ``switch_states`` ``(k, 4)`` at the switches of ``truth["switches"]``."""

    frame: object
    truth: dict = field(repr=False)
    states: np.ndarray = field(repr=False, default=None)
    plate: np.ndarray = field(repr=False, default=None)
    switch_states: np.ndarray = field(repr=False, default=None)


def _phases(params, options):
    """Every phase of one run: ``(mode, t0, duration, Phase)`` in order."""
    from hasta_ctrl.sim.simulate import simulate

    out = []

    def on_phase(idx, mode, t0, phase, duration):
        if len(idx):
            out.append((int(mode), float(t0[0]), float(duration[0]), phase))

    result = simulate(params, options, on_phase=on_phase)
    status = str(result.status[0])
    out.sort(key=lambda p: p[1])
    return out, status


def synthetic_trial(
    params,
    *,
    n_hops: int = 20,
    skip_hops: int = 3,
    rate_hz: float = 240.0,
    noise_m: float = 0.35e-3,
    offsets_m: dict | None = None,
    drop_rate: float = 0.02,
    jitter_s: float = 2e-5,
    robot_guards: bool = False,
    track_names: dict | None = None,
    seed: int | None = 0,
) -> SyntheticTrial:
    """Simulate ``params`` (a ``HopParams``) and sample a trial as described in the module
    docstring.

    ``offsets_m``: marker offsets ``{"body", "toe", "ground"}`` [m] in Tracker's frame (default:
    drawn at random: the body marker 0.02-0.08 m above the centre of mass, the toe marker
    +-10 mm, the plate marker 0-30 mm, plus a common origin shift of +-0.5 m). ``drop_rate``:
    the fraction of empty cells per track (a third of them in bursts of 2-4 frames).
    ``jitter_s``: standard deviation of the true exposure instants about the nominal frame
    times. Raises ``ValueError`` if the run does not hop ``skip_hops + n_hops + 1`` times.
    """
    import pandas as pd

    from hasta_ctrl.sim.simulate import SimOptions

    if n_hops < 1 or skip_hops < 0:
        raise ValueError(f"n_hops must be >= 1 and skip_hops >= 0, got {n_hops}, {skip_hops}")
    rng = np.random.default_rng(seed)
    names = {**TRACK_NAMES, **(track_names or {})}
    total = skip_hops + n_hops + 2
    phases, status = _phases(params, SimOptions(fixed_hops=total, robot_guards=robot_guards))
    if status != "ok":
        raise ValueError(f"the run does not keep hopping ({status}); choose other parameters")
    stances = [p for p in phases if p[0] == 1]
    if len(stances) < skip_hops + n_hops + 2:
        raise ValueError("the run has too few hops for the requested trial")
    # Mid-run start: a random point of the hop after `skip_hops` hops (hop = flight + stance).
    t_td = [p[1] for p in stances]
    start = t_td[skip_hops] + rng.uniform(0.0, t_td[skip_hops + 1] - t_td[skip_hops])
    stop = t_td[skip_hops + n_hops] + rng.uniform(
        0.0, t_td[skip_hops + n_hops + 1] - t_td[skip_hops + n_hops]
    )
    n = int(math.floor((stop - start) * rate_hz)) + 1
    t_file = np.arange(n) / rate_hz
    t_true = start + t_file + rng.normal(0.0, jitter_s, n)

    k_g, d_g = params.ground.k_g, params.ground.d_g
    rate = k_g / d_g if d_g > 0 else math.inf
    z = np.full((n, 4), np.nan)
    r = np.full(n, np.nan)
    mode = np.full(n, -1)
    switches = []
    for i, (m, t0, dur, phase) in enumerate(phases):
        if i:
            z_sw = phase.state(np.zeros(1))[0]
            switches.append((t0, "touchdown" if m == 1 else "liftoff", z_sw))
        inside = (t_true >= t0) & (t_true < t0 + dur)
        if not inside.any():
            continue
        s = t_true[inside] - t0
        states = phase.states(s[None, :])[0]
        z[inside] = states
        mode[inside] = m
        if m == 1:
            r[inside] = states[:, 2]
        elif i == 0:
            r[inside] = 0.0  # the release flight: the plate has never been touched
        else:
            x_lo = phase.state(np.zeros(1))[0, 2]
            r[inside] = x_lo * np.exp(-rate * s)
    if np.isnan(z).any():
        raise ValueError("internal: a sample fell outside every phase")

    if offsets_m is None:
        origin = rng.uniform(-0.5, 0.5)
        offsets_m = {
            "body": origin + rng.uniform(0.02, 0.08),
            "toe": origin + rng.uniform(-0.01, 0.01),
            "ground": origin + rng.uniform(0.0, 0.03),
        }
    offsets = {k: float(offsets_m[k]) for k in ("body", "toe", "ground")}
    truth_y = {
        "body": z[:, 0] + offsets["body"],
        "toe": z[:, 2] + offsets["toe"],
        "ground": r + offsets["ground"],
    }
    columns, data = [], []
    for key in ("body", "toe", "ground"):
        y = truth_y[key] + rng.normal(0.0, noise_m, n)
        x = rng.uniform(-0.2, 0.2) + rng.normal(0.0, noise_m, n)
        missing = _dropped(n, drop_rate, rng)
        x[missing] = np.nan
        y[missing] = np.nan
        columns += [(names[key], "x"), (names[key], "y")]
        data += [x, y]
    frame = pd.DataFrame(
        np.column_stack(data),
        index=pd.Index(t_file, name="t"),
        columns=pd.MultiIndex.from_tuples(columns, names=["track", "variable"]),
    )
    recorded = [sw for sw in switches if start <= sw[0] <= start + t_file[-1]]
    switch_file = [{"t_s": t - start, "kind": kind} for t, kind, _ in recorded]
    first_mode = int(mode[0])
    truth = {
        "description": "synthetic hopping trial from hasta_ctrl.sim (exact phases), "
        "identification.synthetic",
        "params": {k: float(v) for k, v in params.flat().items()},
        "robot_guards": bool(robot_guards),
        "offsets_m": offsets,
        "track_names": names,
        "rate_hz": float(rate_hz),
        "noise_m": float(noise_m),
        "jitter_s": float(jitter_s),
        "drop_rate": float(drop_rate),
        "seed": seed,
        "start_in_simulation_s": float(start),
        "first_mode": "stance" if first_mode == 1 else "flight",
        "switches": switch_file,
        "n_frames": int(n),
        "stances_complete": int(
            sum(1 for p in stances if p[1] >= start and p[1] + p[2] <= start + t_file[-1])
        ),
    }
    return SyntheticTrial(
        frame=frame,
        truth=truth,
        states=z,
        plate=r,
        switch_states=np.array([zs for _, _, zs in recorded]).reshape(-1, 4),
    )


def _dropped(n: int, rate: float, rng) -> np.ndarray:
    """A mask of ``n`` frames with about ``rate`` of them dropped (a third in bursts of 2-4)."""
    mask = np.zeros(n, dtype=bool)
    if rate <= 0:
        return mask
    singles = rng.random(n) < rate * 2 / 3
    mask |= singles
    n_bursts = rng.binomial(n, rate / 3 / 3)
    for start in rng.integers(0, n, n_bursts):
        mask[start : start + rng.integers(2, 5)] = True
    return mask


def write_synthetic(trial: SyntheticTrial, path, *, truth_path=None, **tracker_kw) -> None:
    """Write the trial as a Tracker export (``identification.tracker.write_tracker``; keywords
    pass through, e.g. ``layout``, ``delimiter``) and, if given, its truth as JSON."""
    from identification.tracker import write_tracker

    write_tracker(path, trial.frame, **tracker_kw)
    if truth_path is not None:
        Path(truth_path).write_text(json.dumps(trial.truth, indent=2) + "\n", encoding="utf-8")
