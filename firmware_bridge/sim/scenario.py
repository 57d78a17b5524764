"""A closed-loop scenario over the simulated bus in lockstep, tabled as ``hasta adapt`` tables
its hops: the helper for comparing the two (docs/firmware-bridge.md, "Lockstep").

:func:`lockstep_hops` runs ``hasta run --backend sim --clock lockstep --ideal-robot`` for a
scenario (ground, optional switch, seed, physics, leg, settings) and returns one row per
complete hop with the columns of ``hasta adapt``'s ``hops.csv`` (:data:`ADAPT_COLUMNS`):

- ``hop``: 1, 2, ... (hop ``n`` starts at touchdown ``n``, as the robot physics counts);
- ``t_s``: the hop's touch sample on the plant's clock (seconds since the drop, the plant's
  time 0; the sample comes at the first 1 ms tick at or after the exact touchdown);
- ``apex_m``, ``k_g_true``, ``d_g_true``: the plant's apex of the hop and the ground under its
  touchdown; ``k_l_actual``: the leg's (bellows') stiffness at the touchdown, exact;
- ``k_g_est``, ``d_g_est``, ``k_g_sd``, ``d_g_sd``: the estimate from this hop's stance (NaN if
  the estimator skipped it);
- ``k_l_cmd``: the stiffness commanded once this hop's stance was decided on (the selector's
  answer, else the command before);
- ``k_l_best``: the setting with the highest steady apex on the true ground (the exact
  batched simulator in the same physics; NaN where no setting hops steadily).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["ADAPT_COLUMNS", "ScenarioRun", "best_settings", "lockstep_hops"]

ADAPT_COLUMNS = (
    "hop",
    "t_s",
    "apex_m",
    "k_g_true",
    "d_g_true",
    "k_g_est",
    "d_g_est",
    "k_g_sd",
    "d_g_sd",
    "k_l_cmd",
    "k_l_actual",
    "k_l_best",
)


@dataclass
class ScenarioRun:
    """The per-hop table (:data:`ADAPT_COLUMNS`) and the run's :class:`Session`."""

    hops: object
    session: object


def best_settings(grounds, settings, *, physics: str, d_l: float, E_in: float) -> dict:
    """``{(k_g, d_g): k_l}``: the setting with the highest steady apex among the ``ok`` runs of
    the exact simulator (NaN if none)."""
    import numpy as np

    from hasta_ctrl.params import ParamBatch
    from hasta_ctrl.sim.simulate import SimOptions, simulate

    grounds = list(dict.fromkeys((float(a), float(b)) for a, b in grounds))
    if not grounds:
        return {}
    k = np.asarray(settings, dtype=float)
    batch = ParamBatch.from_arrays(
        k_l=np.tile(k, len(grounds)),
        d_l=d_l,
        E_in=E_in,
        k_g=np.repeat([g[0] for g in grounds], len(k)),
        d_g=np.repeat([g[1] for g in grounds], len(k)),
    )
    opts = (
        SimOptions(toe_clearance=False, physics="robot")
        if physics == "robot"
        else SimOptions(toe_clearance=False, robot_guards=True)
    )
    r = simulate(batch, opts)
    ok = (r.status == "ok").reshape(len(grounds), len(k))
    apex = np.where(ok, r.apex_m.reshape(len(grounds), len(k)), -np.inf)
    return {
        g: float(k[int(np.argmax(apex[i]))]) if ok[i].any() else math.nan
        for i, g in enumerate(grounds)
    }


def lockstep_hops(
    *,
    ground,
    hops: int,
    switch_to=None,
    at_hop: int | None = None,
    seed: int = 0,
    physics: str = "robot",
    E_in: float = 0.97,
    d_l: float = 35.0,
    k_l0: float = 4279.0,
    settings=(3351.0, 4279.0, 5341.0),
    apex_table=None,
    apex_grid: int = 49,
    noise_m: float = 3e-4,
    leg_update: str = "touchdown",
    log_path=None,
) -> ScenarioRun:
    """Run the scenario (module docstring) and table its hops. ``apex_table``: the selector's
    table if already built (it must be the one ``hasta adapt`` uses for the comparison)."""
    import numpy as np
    import pandas as pd

    from firmware_bridge.session import RunSpec, hop_table, run_session
    from firmware_bridge.sim.plant_physics import GroundSwitch

    if (switch_to is None) != (at_hop is None):
        raise ValueError("switch_to and at_hop go together")
    spec = RunSpec(
        backend="sim",
        clock="lockstep",
        ideal=True,
        hops=hops,
        E_in=E_in,
        d_l=d_l,
        k_l0=k_l0,
        ground=tuple(ground),
        switch=None if switch_to is None else GroundSwitch(int(at_hop), *switch_to),
        physics=physics,
        seed=seed,
        settings=tuple(settings),
        noise_m=noise_m,
        leg_update=leg_update,
        apex_grid=apex_grid,
    )
    session = run_session(spec, log_path, table=apex_table, handle_signals=False)
    h = hop_table(session)
    h = h[h["complete"]].reset_index(drop=True)
    t_drop = session.physics.t_drop
    chosen = h["k_l_chosen"].to_numpy(dtype=float)
    cmd = np.empty(len(h))
    cur = float(k_l0)
    for i, c in enumerate(chosen):
        cur = c if math.isfinite(c) else cur
        cmd[i] = cur
    best = best_settings(
        zip(h["k_g_true"], h["d_g_true"], strict=True),
        settings,
        physics=physics,
        d_l=d_l,
        E_in=E_in,
    )
    out = pd.DataFrame(
        {
            "hop": h["hop"].to_numpy(),
            "t_s": np.round((h["t_pico_s"].to_numpy(dtype=float) - t_drop) * 1000) / 1000,
            "apex_m": h["apex_m"].to_numpy(dtype=float),
            "k_g_true": h["k_g_true"].to_numpy(dtype=float),
            "d_g_true": h["d_g_true"].to_numpy(dtype=float),
            "k_g_est": h["k_g_est"].to_numpy(dtype=float),
            "d_g_est": h["d_g_est"].to_numpy(dtype=float),
            "k_g_sd": h["k_g_sd"].to_numpy(dtype=float),
            "d_g_sd": h["d_g_sd"].to_numpy(dtype=float),
            "k_l_cmd": cmd,
            "k_l_actual": h["k_l_true"].to_numpy(dtype=float),
            "k_l_best": [best[(a, b)] for a, b in zip(h["k_g_true"], h["d_g_true"], strict=True)],
        },
        columns=list(ADAPT_COLUMNS),
    )
    return ScenarioRun(out, session)
