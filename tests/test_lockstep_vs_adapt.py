"""Issue 10's first target: over the simulated bus in lockstep, the closed loop makes the same
stiffness choices as issue 6's ``hasta adapt`` (``ClosedLoop``) on the same scenario, seed and
physics, apexes within 1e-6 m.

The bus run is ``firmware_bridge.sim.scenario.lockstep_hops`` (what ``hasta run --backend sim
--clock lockstep --ideal-robot`` runs: the controller, the emulated moteus controller, Pico,
Arduino and ESP32 on a virtual CAN bus, the plant behind them); ``hasta adapt``'s loop is
``hasta_ctrl.adapt.run_adapt`` (robot physics) or the same ``ClosedLoop`` with the robot's
tendon timer (paper physics, the bridge's paper physics). Both follow one definition of a tick
(docs/closed-loop.md, "One tick"); only the bus's quantization (1e-5 m compression, 0.5 N/m
stiffness) separates their estimates.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge.sim.scenario import lockstep_hops
from hasta_ctrl.selector import HARDWARE_SETTINGS, ApexTable

# On (4420, 53.3) 3351 N/m is best; on (4420, 17.1) 5341 N/m is ~4 mm higher: the selector
# changes the setting after the switch and the bellows move for the rest of the run.
ROBOT = {"ground": (4420.0, 53.3), "switch_to": (4420.0, 17.1), "at_hop": 3, "k_l0": 3351.0}
# Paper physics with the robot's timer: 5341 best on the soft ground, 3351 on the hard one.
PAPER = {"ground": (2401.7, 53.3), "switch_to": (4420.0, 71.4), "at_hop": 3, "k_l0": 5341.0}


@pytest.fixture(scope="module")
def robot_table():
    return ApexTable.build(HARDWARE_SETTINGS, d_l=35.0, E_in=0.97, physics="robot", n=9)


@pytest.fixture(scope="module")
def paper_table():
    return ApexTable.build(
        HARDWARE_SETTINGS, d_l=35.0, E_in=0.97, physics="paper", robot_guards=True, n=15
    )


def adapt_robot(seed, hops, table, scenario):
    from hasta_ctrl.adapt import AdaptScenario, run_adapt

    sc = AdaptScenario(physics="robot", d_l=35.0, E_in=0.97, seed=seed, hops=hops, **scenario)
    return run_adapt(sc, table=table, fixed=False).adaptive


def adapt_paper(seed, hops, table):
    from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain
    from hasta_ctrl.estimator import EstimatorConfig
    from hasta_ctrl.selector import SelectorConfig, StiffnessSelector

    cfg = LoopConfig(physics="paper", robot_guards=True, k_l0=PAPER["k_l0"], seed=seed)
    est = EstimatorConfig(
        k_l=cfg.k_l0, d_l=cfg.d_l, E_in=cfg.E_in, physics="paper", robot_guards=True
    )
    sel = StiffnessSelector(SelectorConfig(settings=HARDWARE_SETTINGS), table)
    terrain = Terrain.switch(PAPER["ground"], PAPER["switch_to"], PAPER["at_hop"])
    return ClosedLoop(cfg, terrain, estimator=est, selector=sel).run(hops)


def check_same_loop(loop, run, hops):
    """The two runs hop by hop: choices identical, apexes equal, the same ticks."""
    a = loop.hops_frame()
    b = run.hops
    assert loop.status == "ok" and run.session.controller.stop_reason == "done"
    assert len(a) == len(b) == hops
    assert list(b["hop"]) == list(a["hop"])
    assert list(b["t_s"]) == [round(t, 3) for t in a["t_s"]]  # the release ticks
    # the choices: the setpoint in force at each release, and the decision on each stance
    assert list(b["k_l_cmd"]) == list(a["k_l_cmd"])
    assert np.array_equal(b["decision_k_l"], a["decision_k_l"], equal_nan=True)
    # the target is 1e-6 m; the two are the same computation, so far closer
    d_apex = np.abs(b["apex_m"].to_numpy() - a["apex_m"].to_numpy())
    assert np.isfinite(d_apex).all() and d_apex.max() <= 1e-12
    assert list(b["k_g_true"]) == list(a["k_g_true"])
    assert list(b["d_g_true"]) == list(a["d_g_true"])
    # the ground changed at the same tick (the first one in the air after the retraction)
    phys = run.session.physics
    bus_ticks = [round((t - phys.t_drop) * 1000) for t, _, _ in phys.ground_changes]
    assert bus_ticks == [round(t * 1000) for t in loop.switch_times_s] and len(bus_ticks) == 1
    # the bellows: the Arduino reports them to 0.5 N/m
    assert np.allclose(b["k_l_actual"], a["k_l_actual"], rtol=0, atol=0.25 + 1e-9)
    # every stance estimated by both; the estimates differ by the bus's quantization only
    assert np.isfinite(a["k_g_est"]).all() and np.isfinite(b["k_g_est"]).all()
    for name in ("k_g_est", "d_g_est"):
        rel = np.abs(b[name].to_numpy() / a[name].to_numpy() - 1)
        assert rel.max() < 2e-3, (name, rel)
    return a, b


def test_robot_physics_bus_run_makes_hasta_adapts_choices(robot_table):
    hops, seed = 5, 0
    loop = adapt_robot(seed, hops, robot_table, ROBOT)
    run = lockstep_hops(
        hops=hops, seed=seed, physics="robot", apex_table=robot_table, apex_grid=9, **ROBOT
    )
    a, b = check_same_loop(loop, run, hops)
    # the scenario holds a real ground switch and a real stiffness change
    assert list(a["d_g_true"]) == [53.3] * 2 + [17.1] * 3
    assert list(a["k_l_cmd"]) == [3351.0] * 4 + [5341.0]
    assert 3351.0 < a["k_l_actual"].iloc[-1] < 5341.0  # the bellows are moving
    # the estimator learnt the moving leg at the ticks it moved (leg_update="tick")
    t_drop = run.session.physics.t_drop
    bus = np.round([t - t_drop for t, _ in run.session.estimator.leg_changes], 3)
    t, k_l = loop.samples["t_s"], loop.samples["k_l_actual"]
    moving = np.round(t[np.diff(k_l, prepend=k_l[0]) != 0], 3)
    bus = bus[bus <= t[-1] + 1e-9]
    assert len(bus) > 100 and np.isin(bus, moving).all()


def test_robot_physics_switch_after_a_contact_that_outlasts_the_retraction(robot_table):
    """On the soft, damped ground the toe is still on the plate when the tendon retracts: the
    ground changes at the first tick after the contact ends (not at the contact's end), the
    plate relaxing on the old ground up to that tick in both runs."""
    hops, seed = 5, 1
    sc = {"ground": (2401.7, 71.4), "switch_to": (3410.8, 17.1), "at_hop": 3, "k_l0": 4279.0}
    loop = adapt_robot(seed, hops, robot_table, sc)
    run = lockstep_hops(
        hops=hops, seed=seed, physics="robot", apex_table=robot_table, apex_grid=9, **sc
    )
    a, _ = check_same_loop(loop, run, hops)
    assert list(a["k_g_true"]) == [2401.7] * 2 + [3410.8] * 3
    phys = run.session.physics
    (t_sw, *_), *_ = phys.ground_changes
    ends = [t for t, k in phys.events if k == "contact_end" and t <= t_sw]
    retracts = [t for t, k in phys.events if k == "retract" and t <= t_sw]
    assert retracts[-1] < ends[-1] < t_sw < ends[-1] + 0.001


def test_paper_physics_bus_run_makes_the_loops_choices(paper_table):
    # hop 6's stance ends at a timer bound t_a + 0.150 that rounds one ulp past its tick while
    # the bellows move: the estimator must take it as that tick (process_model._SAME_INSTANT_S)
    hops = 6
    loop = adapt_paper(2, hops, paper_table)
    run = lockstep_hops(
        hops=hops, seed=2, physics="paper", apex_table=paper_table, apex_grid=15, **PAPER
    )
    a, _ = check_same_loop(loop, run, hops)
    assert list(a["k_l_cmd"]) == [5341.0] * 4 + [3351.0] * 2
    assert a["k_l_actual"].iloc[-1] < 5341.0
