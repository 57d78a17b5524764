"""Starting point of the optimizer from the data and its segmentation (no model solve).

* Plate offset ``o_ground``: the median plate marker over the second half of every flight (the
  plate has relaxed by then: its time constant ``d_g / k_g`` is ~10 ms).
* Toe offset: in stance the toe sits on the plate, so ``o_toe = o_ground + level`` (the
  segmentation's stance level of ``y_toe - y_ground``).
* Body offset: in flight the leg oscillates about its flight rest length ``l - p`` and has
  nearly settled in the second half of a flight, so ``o_body = o_toe + median(y_body - y_toe)
  - (l - p)`` there.
* Node states: positions are the markers less their offsets; velocities the slope of a
  quadratic fitted over up to 7 frames of the same phase (never across a switch); gaps (missing
  marks) are interpolated within the phase. Switch states are the neighbouring fit evaluated at
  the switch time.
"""

from __future__ import annotations

import numpy as np

from identification.segment import Segmentation, TrialData
from identification.shooting import Values

__all__ = ["initial_offsets", "initial_values"]


def initial_offsets(trial: TrialData, seg: Segmentation, *, l: float, p: float) -> np.ndarray:  # noqa: E741
    """``[o_body, o_toe, o_ground]`` [m] (module docstring)."""
    y_b, y_t, y_g = trial.y["body"], trial.y["toe"], trial.y["ground"]
    late = np.zeros(trial.n, dtype=bool)
    for m, a, b in zip(seg.modes, seg.first, seg.last, strict=True):
        if m == "flight":
            late[(a + b + 1) // 2 : b + 1] = True
    if late.sum() < 5:
        late[:] = True
    o_g = float(np.nanmedian(y_g[late]))
    o_t = o_g + seg.level
    q = y_b - y_t
    o_b = o_t + float(np.nanmedian(q[late])) - (l - p)
    return np.array([o_b, o_t, o_g])


def _fill(y: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN (ends held)."""
    y = np.asarray(y, float).copy()
    ok = np.isfinite(y)
    if ok.all() or not ok.any():
        return np.nan_to_num(y)
    idx = np.arange(len(y))
    y[~ok] = np.interp(idx[~ok], idx[ok], y[ok])
    return y


def _local_fit(t: np.ndarray, y: np.ndarray, at: np.ndarray, half: int = 3):
    """Value and slope of a quadratic fitted to the ``2 half + 1`` samples nearest to each time
    of ``at`` (samples of one phase, ``t`` increasing), all windows at once."""
    n = len(t)
    at = np.asarray(at, float)
    if n < 3:
        k = np.clip(np.searchsorted(t, at), 0, n - 1)
        return y[k].astype(float), np.zeros(len(at))
    width = min(2 * half + 1, n)
    k = np.clip(np.searchsorted(t, at), 0, n - 1)
    lo = np.clip(k - width // 2, 0, n - width)
    idx = lo[:, None] + np.arange(width)[None, :]
    s = t[idx] - at[:, None]
    V = np.stack([np.ones_like(s), s, s * s], axis=2)  # (m, width, 3)
    VtV = np.einsum("mwi,mwj->mij", V, V)
    Vty = np.einsum("mwi,mw->mi", V, y[idx])
    c = np.linalg.solve(VtV + 1e-18 * np.eye(3), Vty[:, :, None])[:, :, 0]
    return c[:, 0], c[:, 1]


def initial_values(
    trial: TrialData,
    seg: Segmentation,
    offsets: np.ndarray,
    params: np.ndarray,
    *,
    time_offsets: bool = False,
) -> Values:
    """A :class:`~identification.shooting.Values` for one trial from its data (module
    docstring); ``params`` is the start of the identified parameters."""
    t = trial.t
    pos = {
        "x_b": trial.y["body"] - offsets[0],
        "x_t": trial.y["toe"] - offsets[1],
    }
    states = np.zeros((trial.n, 4))
    switch = np.zeros((seg.n_phases - 1, 4))
    for p in range(seg.n_phases):
        a, b = int(seg.first[p]), int(seg.last[p]) + 1
        end = b + 1 if p < seg.n_phases - 1 else b  # and the straddle frame after the phase
        tt = t[a:b]
        for col, key in ((0, "x_b"), (2, "x_t")):
            yy = _fill(pos[key][a:b])
            v, s = _local_fit(tt, yy, t[a:end])
            states[a:end, col] = v
            states[a:end, col + 1] = s
            if p < seg.n_phases - 1:
                v_end, s_end = _local_fit(tt, yy, np.array([seg.tau[p]]))
                switch[p, col], switch[p, col + 1] = v_end[0], s_end[0]
    plate0 = float(np.nan_to_num(_fill(trial.y["ground"] - offsets[2])[0]))
    return Values(
        params=np.asarray(params, float),
        offsets=[np.asarray(offsets, float)],
        deltas=[np.zeros(2)],
        plate0=[plate0],
        states=[states],
        switch_states=[switch],
        tau=[np.asarray(seg.tau, float)],
    )
