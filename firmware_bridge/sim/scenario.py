"""A closed-loop scenario over the simulated bus in lockstep, tabled as ``hasta adapt`` tables
its hops: the helper for comparing the two (docs/firmware-bridge.md, "Lockstep").

:func:`lockstep_hops` runs ``hasta run --backend sim --clock lockstep --ideal-robot`` for a
scenario (ground, optional switch, seed, physics, leg, settings) and returns one row per
complete hop with the columns of ``hasta adapt``'s ``hops.csv`` (:data:`ADAPT_COLUMNS`):

- ``hop``: 1, 2, ... (hop ``n`` starts at touchdown ``n``, as the robot physics counts);
- ``t_s``: the hop's touch sample on the plant's clock (seconds since the drop, the plant's
  time 0; the sample comes at the first 1 ms tick at or after the exact touchdown);
- ``apex_m``, ``k_g_true``, ``d_g_true``: the plant's apex of the hop and the ground under its
  touchdown; ``k_l_actual``: the bellows' stiffness at the hop's touch sample, as the Arduino
  reported it (quantized to 0.5 N/m);
- ``k_g_est``, ``d_g_est``, ``k_g_sd``, ``d_g_sd``, ``est_status``: the estimate from this hop's
  stance and its status (``ok``, or why the estimator could not use the stance);
- ``k_l_cmd``: the setpoint in force at the hop's touch sample (its release), as ``hasta adapt``
  defines it: a decision on hop ``n``'s stance shows from hop ``n + 1``; ``decision_k_l``: the
  selector's answer to this hop's stance (NaN if none);
- ``k_l_best``: the setting with the highest steady apex on the true ground
  (:func:`hasta_ctrl.closed_loop.steady_best`, the exact batched simulator in the same physics;
  NaN where no setting hops steadily).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ADAPT_COLUMNS", "ScenarioRun", "lockstep_hops"]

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
    "est_status",
    "k_l_cmd",
    "k_l_actual",
    "decision_k_l",
    "k_l_best",
)


@dataclass
class ScenarioRun:
    """The per-hop table (:data:`ADAPT_COLUMNS`) and the run's :class:`Session`."""

    hops: object
    session: object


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
    leg_update: str = "tick",
    log_path=None,
) -> ScenarioRun:
    """Run the scenario (module docstring) and table its hops. ``apex_table``: the selector's
    table if already built (it must be the one ``hasta adapt`` uses for the comparison)."""
    import numpy as np
    import pandas as pd

    from firmware_bridge.session import RunSpec, hop_table, run_session
    from firmware_bridge.sim.plant_physics import GroundSwitch
    from hasta_ctrl.closed_loop import steady_best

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
    best = (
        steady_best(
            zip(h["k_g_true"], h["d_g_true"], strict=True),
            settings,
            physics=physics,
            d_l=d_l,
            E_in=E_in,
            robot_guards=physics == "paper",
        )
        if len(h)
        else {}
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
            "est_status": h["est_status"].to_numpy(dtype=object),
            "k_l_cmd": h["k_l_cmd"].to_numpy(dtype=float),
            "k_l_actual": h["k_l_actual"].to_numpy(dtype=float),
            "decision_k_l": h["k_l_chosen"].to_numpy(dtype=float),
            "k_l_best": [
                best[(a, b)][0] for a, b in zip(h["k_g_true"], h["d_g_true"], strict=True)
            ],
        },
        columns=list(ADAPT_COLUMNS),
    )
    return ScenarioRun(out, session)
