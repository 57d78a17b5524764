"""Trajectories sampled at any rate from the exact phase solutions of :func:`simulate`.

Samples sit on the uniform grid ``t_j = j / rate_hz`` (e.g. 240 Hz, the paper's camera); each is
evaluated from the closed-form solution of the phase that contains it, so a sampled trajectory
is exact at every sample, whatever the rate.
"""

from __future__ import annotations

import math

import numpy as np

from hasta_ctrl.sim.simulate import SimOptions, simulate

__all__ = ["trajectory"]


def trajectory(
    params, *, n_hops: int = 10, rate_hz: float = 240.0, options: SimOptions | None = None
):
    """Sample runs of ``params`` (a ``HopParams``, a sequence of them or a ``ParamBatch``) for
    the release hop plus ``n_hops`` counted hops (or until a run fails).

    Returns a pandas DataFrame with columns ``run, t, x_b, v_b, x_t, v_t, mode, hop``
    (``mode`` 0 flight, 1 stance; ``t`` [s] from release; positions [m], velocities [m/s]).
    """
    import pandas as pd

    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if isinstance(n_hops, bool) or not isinstance(n_hops, int) or n_hops < 0:
        raise ValueError(f"n_hops must be a non-negative integer, got {n_hops!r}")
    base = options or SimOptions()
    opts = SimOptions(**{**base.__dict__, "fixed_hops": max(n_hops, 1)})
    chunks = []
    phases_seen: dict[tuple[int, int], int] = {}  # (run, mode) -> phases of that mode so far

    def on_phase(idx, mode, t0, phase, duration):
        for j, run in enumerate(idx):
            k = phases_seen.get((run, mode), 0)
            phases_seen[(run, mode)] = k + 1
            if k > n_hops:
                continue
            start, stop = t0[j], t0[j] + duration[j]
            first = math.ceil(start * rate_hz - 1e-9)
            last = math.ceil(stop * rate_hz - 1e-9)  # samples at t < stop
            if last <= first:
                continue
            t = np.arange(first, last) / rate_hz
            states = phase.subset(np.array([j])).states((t - start)[None, :])[0]
            chunks.append(
                pd.DataFrame(
                    {
                        "run": run,
                        "t": t,
                        "x_b": states[:, 0],
                        "v_b": states[:, 1],
                        "x_t": states[:, 2],
                        "v_t": states[:, 3],
                        "mode": mode,
                        "hop": k,
                    }
                )
            )

    simulate(params, opts, on_phase=on_phase)
    if not chunks:
        return pd.DataFrame(columns=["run", "t", "x_b", "v_b", "x_t", "v_t", "mode", "hop"])
    return pd.concat(chunks, ignore_index=True).sort_values(["run", "t"], ignore_index=True)
