"""The closed loop two ways on the same scenario, seed and physics: ``hasta adapt``'s
``ClosedLoop`` and the CAN bridge's lockstep run over the simulated bus (``lockstep_hops``).
Prints, per hop, both runs' commanded stiffness, apex and estimate, and their differences.

    python benchmarks/lockstep_vs_adapt.py [--seeds 0,1,2] [--grid 9]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

SCENARIOS = {
    # a ground switch, no stiffness change expected
    "switch": dict(ground=(4420.0, 35.2), switch_to=(3410.8, 17.1), at_hop=4, hops=8, k_l0=4279.0),
    # the selector moves the bellows (5341 N/m best on the second ground)
    "change": dict(ground=(4420.0, 53.3), switch_to=(4420.0, 17.1), at_hop=3, hops=8, k_l0=3351.0),
}
#: the paper physics with the robot's tendon timer (the bridge's paper physics)
PAPER_SCENARIOS = {
    "paper": dict(ground=(2401.7, 53.3), switch_to=(4420.0, 71.4), at_hop=3, hops=6, k_l0=5341.0),
}


def run_adapt_loop(sc, seed, table, physics):
    """``hasta adapt``'s adaptive loop (robot physics: ``run_adapt`` itself; paper physics: the
    same ``ClosedLoop`` with the robot's tendon timer, ``robot_guards=True``, the bridge's
    paper physics, which ``hasta adapt --physics paper`` does not offer)."""
    from hasta_ctrl.adapt import AdaptScenario, run_adapt

    if physics == "paper":
        from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain
        from hasta_ctrl.estimator import EstimatorConfig
        from hasta_ctrl.selector import HARDWARE_SETTINGS, SelectorConfig, StiffnessSelector

        cfg = LoopConfig(physics="paper", robot_guards=True, k_l0=sc["k_l0"], seed=seed)
        est = EstimatorConfig(
            k_l=cfg.k_l0, d_l=cfg.d_l, E_in=cfg.E_in, physics="paper", robot_guards=True
        )
        sel = StiffnessSelector(SelectorConfig(settings=HARDWARE_SETTINGS), table)
        terrain = Terrain.switch(sc["ground"], sc["switch_to"], sc["at_hop"])
        return ClosedLoop(cfg, terrain, estimator=est, selector=sel).run(sc["hops"]).hops_frame()
    s = AdaptScenario(
        ground=sc["ground"],
        hops=sc["hops"],
        switch_to=sc["switch_to"],
        at_hop=sc["at_hop"],
        physics=physics,
        d_l=35.0,
        E_in=0.97,
        k_l0=sc["k_l0"],
        seed=seed,
    )
    return run_adapt(s, table=table, fixed=False).adaptive.hops_frame()


def run_bus(sc, seed, table, physics):
    from firmware_bridge.sim.scenario import lockstep_hops

    return lockstep_hops(
        ground=sc["ground"],
        switch_to=sc["switch_to"],
        at_hop=sc["at_hop"],
        hops=sc["hops"],
        k_l0=sc["k_l0"],
        seed=seed,
        physics=physics,
        apex_table=table,
    ).hops


def main(argv=None) -> int:
    from hasta_ctrl.selector import HARDWARE_SETTINGS, ApexTable

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--grid", type=int, default=9, help="the selector's apex table grid")
    ap.add_argument("--physics", default="robot", choices=("robot", "paper"))
    ap.add_argument("--scenarios", help="default: all of the physics' scenarios")
    args = ap.parse_args(argv)
    paper = args.physics == "paper"
    table = ApexTable.build(
        HARDWARE_SETTINGS,
        d_l=35.0,
        E_in=0.97,
        physics=args.physics,
        robot_guards=paper,
        n=args.grid,
    )
    scenarios = PAPER_SCENARIOS if paper else SCENARIOS
    args.scenarios = args.scenarios or ",".join(scenarios)
    worst = worst_est = 0.0
    mismatches = decisions = statuses = 0
    for name in args.scenarios.split(","):
        sc = scenarios[name]
        for seed in (int(s) for s in args.seeds.split(",")):
            t0 = time.perf_counter()
            a = run_adapt_loop(sc, seed, table, args.physics)
            t1 = time.perf_counter()
            b = run_bus(sc, seed, table, args.physics)
            t2 = time.perf_counter()
            print(
                f"\n== {name} seed {seed} ({args.physics} physics): adapt {t1 - t0:.1f} s, "
                f"bus {t2 - t1:.1f} s wall (shared machine)"
            )
            print(
                " hop  t_adapt  t_bus   k_cmd_adapt k_cmd_bus  apex_adapt_mm apex_bus_mm"
                "  d_apex_m   k_g_adapt k_g_bus   k_l_act_adapt k_l_act_bus"
            )
            n = min(len(a), len(b))
            for i in range(n):
                ra, rb = a.iloc[i], b.iloc[i]
                d = rb["apex_m"] - ra["apex_m"]
                if np.isfinite(d):
                    worst = max(worst, abs(d))
                same = ra["k_l_cmd"] == rb["k_l_cmd"]
                mismatches += not same
                da, db = ra["decision_k_l"], rb["decision_k_l"]
                decisions += not (da == db or (np.isnan(da) and np.isnan(db)))
                statuses += ra["est_status"] != rb["est_status"]
                if ra["est_status"] == rb["est_status"] == "ok":
                    worst_est = max(worst_est, abs(rb["k_g_est"] / ra["k_g_est"] - 1))
                print(
                    f"{int(ra['hop']):4d} {ra['t_s']:8.3f} {rb['t_s']:7.3f} "
                    f"{ra['k_l_cmd']:10.1f} {rb['k_l_cmd']:9.1f}{'' if same else ' *'} "
                    f"{ra['apex_m'] * 1e3:12.6f} {rb['apex_m'] * 1e3:12.6f} {d:10.2e} "
                    f"{ra['k_g_est']:9.2f} {rb['k_g_est']:8.2f} "
                    f"{ra['k_l_actual']:12.3f} {rb['k_l_actual']:11.3f}"
                )
                if ra["est_status"] != rb["est_status"]:
                    print(f"     estimator: adapt {ra['est_status']!r}, bus {rb['est_status']!r}")
            if len(a) != len(b):
                print(f"  hop counts differ: adapt {len(a)}, bus {len(b)}")
                mismatches += 1
    print(
        f"\nworst |apex difference| {worst:.3e} m; hops with another k_l_cmd: {mismatches}; "
        f"with another decision: {decisions}; another estimator status: {statuses}; worst "
        f"k_g estimate difference (both ok) {worst_est:.2e} relative"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
