"""Accuracy of the robot physics against its independent solve_ivp reference, its energy
account, and the plant's speed.

Prints: over random runs (the paper's ranges, with and without a plate mass; chosen to include
retractions during contact and hops with several contacts), the largest difference per hop of
every contact start and end, retraction time and apex between the exact simulator and
``reference_robot_run`` (DOP853, rtol = atol = 1e-12, max_step 5e-4 s); the largest residual of
the per-hop energy account; and how long the plant takes for ``--hops`` hops sampled at 1 kHz
(in one call, and in 1 ms calls). Last lines: ``max_event_time_diff_s``, ``max_apex_diff_m``,
``max_energy_residual_J``.

    python benchmarks/robot_accuracy.py [--runs 160] [--per-kind 3] [--hops 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hasta_ctrl.params import HopParams, ParamBatch
from hasta_ctrl.sim.plant import Plant
from hasta_ctrl.sim.reference_robot import reference_robot_run
from hasta_ctrl.sim.simulate import SimOptions, simulate


def _batch(seed: int, n: int) -> ParamBatch:
    rng = np.random.default_rng(seed)
    return ParamBatch.from_arrays(
        k_l=rng.uniform(2500, 6000, n),
        d_l=rng.uniform(2, 45, n),
        k_g=rng.uniform(2000, 6000, n),
        d_g=rng.uniform(2, 80, n),
        E_in=rng.uniform(0.6, 2.4, n),
        h0=rng.uniform(0.01, 0.1, n),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=160, help="random runs to pick from")
    ap.add_argument("--per-kind", type=int, default=3, help="runs of each kind compared")
    ap.add_argument("--hops", type=int, default=8, help="hops per compared run")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    batch = _batch(args.seed, args.runs)
    H = args.hops
    worst_t = worst_apex = worst_e = 0.0
    compared = 0
    for m_p in (0.0, 0.5):
        r = simulate(batch, SimOptions(physics="robot", plate_mass_kg=m_p, fixed_hops=H))
        h = r.hop
        e = np.diff(h["E_mech_start_J"], axis=1)
        work = (h["E_tendon_release_J"] + h["E_tendon_retract_J"])[:, :-1]
        loss = (h["E_impact_J"] + h["E_leg_damper_J"] + h["E_ground_damper_J"])[:, :-1]
        worst_e = max(worst_e, float(np.nanmax(np.abs(e - (work - loss)))))
        nc = np.nanmax(h["n_contacts"][:, 1:], axis=1)
        ric = np.nanmax(h["retracted_in_contact"][:, 1:], axis=1)
        kinds = {
            "several contacts in a hop": np.flatnonzero(nc > 1),
            "retraction during contact": np.flatnonzero((ric == 1) & (nc == 1)),
            "lift-off before the retraction": np.flatnonzero((ric == 0) & (nc == 1)),
        }
        print(
            f"plate mass {m_p:g} kg, {args.runs} runs x {H} hops: "
            + ", ".join(f"{k} {len(v)}" for k, v in kinds.items())
        )
        for kind, runs in kinds.items():
            for i in runs[: args.per_kind]:
                t0 = time.perf_counter()
                ref = reference_robot_run(batch.run(int(i)), plate_mass_kg=m_p, fixed_hops=H)
                td = h["t_touchdown_s"][i, : H + 1]
                dt = np.abs(td - ref.touchdown_times_s).max()
                lo = h["t_liftoff_s"][i, 1 : H + 1]
                firsts = [ref.contact_ends_s[ref.contact_ends_s > t][0] for t in td[:-1]]
                dt = max(dt, np.abs(lo - firsts).max())
                rt = h["t_retract_s"][i, 1 : H + 1]
                dt = max(dt, np.abs(rt - ref.retract_times_s[:H]).max())
                da = np.abs(h["apex_m"][i, 1 : H + 1] - ref.apexes_m).max()
                same = np.array_equal(h["n_contacts"][i, 1 : H + 1], ref.n_contacts)
                worst_t, worst_apex = max(worst_t, dt), max(worst_apex, da)
                compared += 1
                print(
                    f"  run {i:3d} ({kind}): event times {dt:.2e} s, apexes {da:.2e} m, "
                    f"contacts per hop {'agree' if same else 'DIFFER'} "
                    f"({time.perf_counter() - t0:.1f} s)"
                )

    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)
    t_end = 80.0
    plant = Plant(hp)
    t0 = time.perf_counter()
    step = plant.advance_to(t_end, sample_times=np.arange(1, int(t_end * 1000) + 1) / 1000)
    bulk = time.perf_counter() - t0
    print(
        f"plant: {len(plant.hops) - 1} hops, {len(step.samples)} samples at 1 kHz in one call: "
        f"{bulk:.2f} s"
    )
    plant = Plant(hp)
    t0 = time.perf_counter()
    for k in range(1, 20001):
        plant.advance_to(k / 1000, sample_times=[k / 1000])
    per_ms = time.perf_counter() - t0
    print(
        f"plant: 20 s ({len(plant.hops) - 1} hops) in 1 ms calls, one sample each: {per_ms:.2f} s"
    )
    print(f"runs compared with the reference: {compared}")
    print(f"max_event_time_diff_s: {worst_t:.3e}")
    print(f"max_apex_diff_m: {worst_apex:.3e}")
    print(f"max_energy_residual_J: {worst_e:.3e}")


if __name__ == "__main__":
    main()
