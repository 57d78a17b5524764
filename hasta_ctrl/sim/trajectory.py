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

    With ``options.physics == "robot"`` the columns are ``run, t, x_b, v_b, x_t, v_t, r, mode,
    contact, hop``: ``r`` the plate height, ``mode`` ``2 * contact + tendon``
    (:data:`hasta_ctrl.model.ROBOT_MODES`), ``hop`` 0 for the release interval and ``k`` from
    touchdown ``k`` to touchdown ``k + 1``; a run is sampled up to the end of its last
    completed hop (sampled with :class:`hasta_ctrl.sim.plant.Plant`, the same numbers).
    """
    import pandas as pd

    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if isinstance(n_hops, bool) or not isinstance(n_hops, int) or n_hops < 0:
        raise ValueError(f"n_hops must be a non-negative integer, got {n_hops!r}")
    base = options or SimOptions()
    if base.physics == "robot":
        return _robot_trajectory(params, n_hops, rate_hz, base)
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


def _robot_trajectory(params, n_hops: int, rate_hz: float, base: SimOptions):
    import pandas as pd

    from hasta_ctrl.params import ParamBatch
    from hasta_ctrl.sim.plant import Plant

    batch = params if isinstance(params, ParamBatch) else ParamBatch.from_params(params)
    opts = SimOptions(**{**base.__dict__, "fixed_hops": max(n_hops, 1)})
    result = simulate(batch, opts)
    columns = ["run", "t", "x_b", "v_b", "x_t", "v_t", "r", "mode", "contact", "hop"]
    chunks = []
    for run in range(len(batch)):
        touchdowns = result.hop["t_touchdown_s"][run, : n_hops + 1]
        touchdowns = touchdowns[np.isfinite(touchdowns)]
        if touchdowns.size == 0:
            continue
        t_end = float(touchdowns[-1])
        t = np.arange(1, math.ceil(t_end * rate_hz - 1e-9)) / rate_hz  # samples at t < t_end
        t = t[t < t_end]
        if t.size == 0:
            continue
        step = Plant(batch.run(run), opts).advance_to(t_end, sample_times=t)
        s = step.samples
        hop = np.searchsorted(touchdowns, t, side="right")
        chunks.append(
            pd.DataFrame(
                {
                    "run": run,
                    "t": t,
                    "x_b": s.z[:, 0],
                    "v_b": s.z[:, 1],
                    "x_t": s.z[:, 2],
                    "v_t": s.z[:, 3],
                    "r": s.z[:, 4],
                    "mode": 2 * s.contact.astype(int) + s.released.astype(int),
                    "contact": s.contact.astype(int),
                    "hop": hop,
                }
            )
        )
    if not chunks:
        return pd.DataFrame(columns=columns)
    return pd.concat(chunks, ignore_index=True)
