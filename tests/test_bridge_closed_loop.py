"""The closed loop over the simulated bus in lockstep with the real physics (the exact plant):
a ground switch, the estimator following it, the selector changing the stiffness, the bellows
following; replay equality; determinism; the lockstep timing semantics against a direct
implementation of them (no bus), the reference for ``hasta adapt --physics robot``.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pandas as pd
import pytest

from firmware_bridge.adapters import apex_table
from firmware_bridge.replay import replay_log
from firmware_bridge.session import RunSpec, estimates_frame, hop_table, run_session
from firmware_bridge.sim.plant_physics import GroundSwitch
from firmware_bridge.sim.scenario import lockstep_hops
from hasta_ctrl.params import HopParams

SETTINGS = (3351.0, 4279.0, 5341.0)
# Paper physics (robot schedule): on the soft ground 5341 N/m is best; on the hard, damped one
# 5341 is 2 mm below the best (3351; 4279 within the 1 mm tie): a change, to the best.
PAPER = {"k_l0": 5341.0, "ground": (2401.7, 53.3), "switch": GroundSwitch(3, 4420.0, 71.4)}


@pytest.fixture(scope="module")
def paper_table():
    return apex_table(SETTINGS, physics="paper", d_l=35.0, E_in=0.97, n=15)


@pytest.fixture(scope="module")
def robot_table():
    return apex_table(SETTINGS, physics="robot", d_l=35.0, E_in=0.97, n=9)


@pytest.fixture(scope="module")
def paper_run(paper_table, tmp_path_factory):
    log = tmp_path_factory.mktemp("paper") / "run.blf"
    spec = RunSpec(physics="paper", hops=6, seed=2, apex_grid=15, **PAPER)
    return run_session(spec, log, table=paper_table, handle_signals=False)


def test_switch_estimate_selector_and_bellows(paper_run):
    s = paper_run
    h = hop_table(s)
    done = h[h["complete"]]
    assert len(done) == 6 and (done["est_status"] == "ok").all()
    # the ground switch: hops 1-2 on the soft ground, 3 on on the new one
    assert list(done["k_g_true"]) == [2401.7] * 2 + [4420.0] * 4
    # estimates converge: the second stance on each ground within 1 % (k_g), 2 % (d_g)
    for hop, (k_g, d_g) in ((2, (2401.7, 53.3)), (4, (4420.0, 71.4))):
        row = done[done["hop"] == hop].iloc[0]
        assert abs(row["k_g_est"] / k_g - 1) < 0.01 and abs(row["d_g_est"] / d_g - 1) < 0.02
        assert abs(row["k_g_est"] - k_g) < 4 * row["k_g_sd"]
    # the first stance on the new ground is detected as a change, the second confirms
    est = estimates_frame(s)
    assert list(est["change"][:4]) == [0, 0, 1, 0]
    assert list(done["k_l_chosen"]) == [5341.0] * 3 + [3351.0] * 3
    change = [e for e in s.controller.events if e["kind"] == "stiffness"]
    assert [e["detail"] for e in change] == ["5341 -> 3351 N/m"]
    # the setpoint went to the Arduino in the period of the deciding sample
    assert change[0]["t_s"] == pytest.approx(est["t_s"].iloc[3], abs=1e-12)
    # the bellows follow (first-order lag, tau 1.5 s): reported at each touchdown and true
    t_set = change[0]["t_s"]
    assert (done[done["t_touchdown_true_s"] < t_set]["k_l_true"] == 5341.0).all()
    after = done[done["t_touchdown_true_s"] > t_set]
    k = after["k_l_true"].to_numpy()
    assert len(k) >= 2 and np.all(np.diff(k) < 0) and k[0] < 5341.0 and k[-1] > 3351.0
    t = after["t_touchdown_true_s"].to_numpy()
    expect = 3351.0 + (5341.0 - 3351.0) * np.exp(-(t - t_set) / 1.5)
    assert np.allclose(k, expect, rtol=0, atol=15.0)  # the physics follows every 10 ms
    assert np.all(np.abs(after["k_l_actual"].to_numpy() - k) < 15.0)
    # the hold angle keeps E_in with the reported stiffness; apexes are the plant's
    assert np.allclose(done["E_in_cmd_j"], 0.97, rtol=1e-9)
    assert np.isfinite(done["apex_m"]).all()


def test_replay_reproduces_the_estimates_and_choices_exactly(paper_run, paper_table):
    online = estimates_frame(paper_run).drop(columns=["hop", "t_applied_s"])
    rep = replay_log(paper_run.log_path, table=paper_table)
    assert rep.estimates.equals(online)  # equality, not closeness
    assert rep.samples == len(paper_run.controller.sensor_log.rows)
    assert rep.changes_chosen == [3351.0] and rep.setpoints_sent == [3351.0]
    assert rep.setpoints_agree
    # the manifest beside the log describes the run
    assert rep.manifest["k_l0"] == 5341.0 and rep.manifest["scenario"]["physics"] == "paper"


def test_the_log_holds_every_frame_and_ends_with_the_safe_stop(paper_run):
    logged = list(can.LogReader(str(paper_run.log_path)))
    assert len(logged) == paper_run.controller.frames_seen
    from firmware_bridge.canlog import decode_log

    dec = decode_log(paper_run.log_path)
    assert dec.heartbeat["boot"].iloc[0] == 1 and (dec.heartbeat["boot"].iloc[1:] == 0).all()
    assert dec.heartbeat["mode"].iloc[-1] == 3  # shutdown
    assert dec.setpoints["hold"].iloc[-1] == 1
    motor = dec.motor
    assert motor[motor["kind"] == "moteus_reply"]["mode"].iloc[-1] == 0  # stopped


def test_robot_physics_follows_the_tendon_commands(robot_table, tmp_path):
    spec = RunSpec(physics="robot", hops=4, k_l0=4279.0, ground=(4420.0, 35.2), apex_grid=9)
    s = run_session(spec, tmp_path / "r.blf", table=robot_table, handle_signals=False)
    ctl, phys = s.controller, s.physics
    hops = hop_table(s)
    done = hops[hops["complete"]]
    rel = [t for t, k in phys.events if k == "release"]
    ret = [t for t, k in phys.events if k == "retract"]
    tds = [td[0] for td in phys.touchdowns]
    # the robot's tendon moved when the controller's commands reached the emulated moteus:
    # released at the touch sample, retracted 150 ms after it (zero latency in lockstep)
    assert np.allclose(rel[:4], done["t_pico_s"][:4], atol=1e-12)
    assert np.allclose(np.array(ret[:4]) - np.array(rel[:4]), 0.150, atol=1e-12)
    assert all(0 < r - td <= 0.001 + 1e-12 for r, td in zip(rel, tds, strict=False))
    assert [t for t, k in phys.events if k == "drop"] == [phys.t_drop]  # the first hold
    assert done["apex_m"].between(0.0, 0.03).all()  # the plant's apexes
    assert list(done["k_g_true"]) == [4420.0] * 4
    assert ctl.stop_reason == "done" and [x.reason.label for x in ctl.latch.history] == ["shutdown"]


def test_robot_physics_closed_loop_adapts(robot_table, tmp_path):
    # on (4420, 53.3) 3351 N/m is best; on (4420, 17.1) 5341 is 3.8 mm higher: a change
    spec = RunSpec(
        physics="robot",
        hops=5,
        k_l0=3351.0,
        ground=(4420.0, 53.3),
        switch=GroundSwitch(2, 4420.0, 17.1),
        apex_grid=9,
    )
    s = run_session(spec, tmp_path / "r.blf", table=robot_table, handle_signals=False)
    done = hop_table(s)
    done = done[done["complete"]]
    assert (done["est_status"] == "ok").all()
    last = done.iloc[-1]
    assert abs(last["k_g_est"] / 4420.0 - 1) < 0.01 and abs(last["d_g_est"] / 17.1 - 1) < 0.03
    assert [e["kind"] for e in s.controller.events].count("stiffness") == 1


def test_two_lockstep_runs_are_bit_identical(robot_table, tmp_path):
    spec = RunSpec(
        physics="robot",
        hops=2,
        ground=(4420.0, 35.2),
        switch=GroundSwitch(2, 3410.8, 17.1),
        apex_grid=9,
        seed=7,
    )
    runs = [
        run_session(spec, tmp_path / f"{i}.blf", table=robot_table, handle_signals=False)
        for i in range(2)
    ]
    a, b = (list(can.LogReader(str(r.log_path))) for r in runs)
    assert len(a) == len(b) > 800
    assert [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_fd) for m in a] == [
        (m.timestamp, m.arbitration_id, bytes(m.data), m.is_fd) for m in b
    ]
    assert hop_table(runs[0]).equals(hop_table(runs[1]))
    assert estimates_frame(runs[0]).equals(estimates_frame(runs[1]))
    assert runs[0].physics.events == runs[1].physics.events
    # another seed: other noise, the same physics (the noise is the sensor's only)
    other = run_session(
        RunSpec(**{**spec.__dict__, "seed": 8}), None, table=robot_table, handle_signals=False
    )
    assert other.physics.events == runs[0].physics.events
    assert not other.controller.sensor_log.frame()["leg_compression_m"].equals(
        runs[0].controller.sensor_log.frame()["leg_compression_m"]
    )


# ------------------------------------------------------------------- lockstep semantics
def reference_loop(
    params, *, physics, switch, hops, seed, table, noise_m, k_l0, tau_s=1.5, band=0.002
):
    """The lockstep semantics written directly (docs/firmware-bridge.md, "Lockstep semantics",
    which are docs/closed-loop.md's "One tick"), with no bus, node, spool or quantization: tick
    ``n`` at ``t_n = n / 1000`` since the drop (``n = 0, 1, ...``): the plant to ``t_n``; for
    ``n >= 1`` one step of the bellows' lag while they are off by more than 0.2 % of the
    setpoint, the new stiffness to the plant and to the estimator (from ``t_n``); the sample:
    touch = contact at ``t_n``, the compression plus ``noise_m`` times draw ``n`` of
    ``default_rng(seed)``; robot physics: a rising edge in flight releases at ``t_n`` and
    starts a hop, 150 ticks later the retraction; paper physics: a hop starts at a rising edge,
    its "retraction" is the first tick without contact; the ground for hop ``N`` at the first
    tick of hop ``N - 1`` at or after its retraction with touch 0; the sample to the estimator;
    a usable summary to the selector at ``t_n``, its choice the setpoint (the bellows' first
    step towards it at ``t_{n+1}``). The independent reference of what the bus run claims."""
    from hasta_ctrl.estimator import EstimatorConfig, GroundEstimator
    from hasta_ctrl.selector import SelectorConfig, StiffnessSelector
    from hasta_ctrl.sim.plant import Plant
    from hasta_ctrl.sim.simulate import SimOptions

    robot = physics == "robot"
    opts = SimOptions(physics="robot") if robot else SimOptions(physics="paper", robot_guards=True)
    plant = Plant(params, opts, controller="external" if robot else "builtin")
    rng = np.random.default_rng(seed)
    est = GroundEstimator(
        EstimatorConfig(
            k_l=k_l0,
            d_l=params.leg.d_l,
            E_in=params.E_in,
            physics=physics,
            robot_guards=not robot,
            noise_m=noise_m,
        )
    )
    sel = StiffnessSelector(SelectorConfig(settings=SETTINGS), table, current=float(k_l0))
    k_l = sp = float(k_l0)
    gain = 1.0 - math.exp(-0.001 / tau_s)
    hop, retracted, switched = 0, False, switch is None
    stance, n_rel, touch_prev, touchdowns = False, 0, False, 0
    rows = []
    n = 0
    while not (hop > hops and len(plant.hops) > hops):
        t = n / 1000
        touchdowns += sum(ev.kind == "touchdown" for ev in plant.advance_to(t).events)
        if n >= 1 and abs(sp - k_l) > band * sp:
            k_l += (sp - k_l) * gain
            plant.set_leg(k_l=k_l)
            est.set_leg(k_l=k_l, t_s=t)
        touch = bool(plant.contact)
        c = plant.leg_compression_m + noise_m * rng.standard_normal()
        rising = touch and not touch_prev
        if rising and not (robot and stance):
            if robot:
                plant.release()
                stance, n_rel = True, n
            hop += 1
            retracted = False
            rows.append({"hop": hop, "t_s": t, "k_l_cmd": sp, "k_l_actual": k_l, "td": touchdowns})
        elif robot and stance and n >= n_rel + 150:
            plant.retract()
            stance, retracted = False, True
        if not robot and touch_prev and not touch:
            retracted = True
        touch_prev = touch
        if not switched and hop == switch.hop - 1 and retracted and not touch:
            plant.set_ground(k_g=switch.k_g, d_g=switch.d_g)
            switched = True
        r = est.update((t, int(touch), c))
        if r is not None and r.status == "ok" and rows:
            rows[-1].update(k_g_est=r.k_g, d_g_est=r.d_g)
            sp = rows[-1]["k_l_chosen"] = sel.step(r.log_mean, r.log_cov, t).k_l
        n += 1
    apex = {h.index: h.apex_m for h in plant.hops}  # record n: robot hop n; paper: its flight
    for row in rows:
        row["apex_m"] = apex.get(row.pop("td"), math.nan)
    return pd.DataFrame(rows[:hops])


@pytest.mark.parametrize("physics", ["paper", "robot"])
def test_lockstep_semantics_match_the_direct_loop(physics, paper_table, robot_table):
    """Over the bus with the ideal robot, the closed loop is the direct loop: the same
    touchdown ticks, the same physics (apexes to rounding), the same choices; the estimates
    differ only by the bus's quantization (1e-5 m compression, 0.5 N/m stiffness)."""
    if physics == "paper":
        table, k0, g, sw = paper_table, PAPER["k_l0"], PAPER["ground"], PAPER["switch"]
        hops = 5
    else:
        table, k0, g, sw = robot_table, 4279.0, (4420.0, 35.2), GroundSwitch(2, 3410.8, 17.1)
        hops = 3
    run = lockstep_hops(
        ground=g,
        switch_to=(sw.k_g, sw.d_g),
        at_hop=sw.hop,
        hops=hops,
        physics=physics,
        k_l0=k0,
        apex_table=table,
        seed=4,
    )
    hp = HopParams.from_values(k_l=k0, d_l=35.0, k_g=g[0], d_g=g[1], E_in=0.97, h0=0.05)
    ref = reference_loop(
        hp, physics=physics, switch=sw, hops=hops, seed=4, table=table, noise_m=3e-4, k_l0=k0
    )
    a = run.hops
    assert len(a) == len(ref) == hops
    assert list(a["t_s"]) == list(ref["t_s"])  # touch samples on the same ticks
    assert list(a["k_l_cmd"]) == list(ref["k_l_cmd"])  # the setpoint at each release
    chosen = a["decision_k_l"].to_numpy()
    ref_chosen = ref.get("k_l_chosen", pd.Series([np.nan] * hops)).to_numpy()
    assert np.array_equal(chosen, ref_chosen, equal_nan=True)
    assert np.max(np.abs(a["apex_m"].to_numpy() - ref["apex_m"].to_numpy())) < 1e-12
    # the Arduino reports the bellows to 0.5 N/m
    assert np.allclose(a["k_l_actual"], ref["k_l_actual"], rtol=0, atol=0.25 + 1e-9)
    rel = np.abs(a["k_g_est"].to_numpy() / ref["k_g_est"].to_numpy() - 1)
    assert rel.max() < 2e-3  # the bus's quantization only
    if physics == "paper":
        # the setting changes after hop 4's stance (5341 is 2 mm below the best, 3351)
        assert list(a["k_l_cmd"]) == [5341.0] * 4 + [3351.0]
        assert a["k_l_actual"].iloc[-1] < 5341.0  # the bellows moved
        assert list(a["k_l_best"]) == [5341.0] * 2 + [3351.0] * 3


def test_real_time_run_with_the_robot_in_its_own_process(robot_table, tmp_path):
    """Real time: the simulated robot runs in its own process (hasta_ipc bus); whatever the
    shared machine's scheduling does to the loop (a late moteus reply trips the safe state, a
    correct reaction), the log is whole, the robot's process ends, its truth comes back, and
    the replay reproduces the online estimates (from the worker thread) exactly."""
    spec = RunSpec(physics="robot", clock="realtime", hops=3, apex_grid=9)
    s = run_session(spec, tmp_path / "rt.blf", table=robot_table, handle_signals=False)
    ctl = s.controller
    assert ctl.stop_reason == "done" or ctl.stop_reason.startswith("safe state")
    assert len(list(can.LogReader(str(s.log_path)))) == ctl.frames_seen
    assert ctl.start_marker_seen
    truth = s.physics  # the plant's record, from the robot's process
    assert truth.tick_s == 0.001
    if ctl.stop_reason == "done":
        assert len(truth.touchdowns) >= 4
        assert hop_table(s)["apex_m"][:3].notna().all()
    online = estimates_frame(s).drop(columns=["hop", "t_applied_s"])
    rep = replay_log(s.log_path, table=robot_table)
    assert rep.estimates.equals(online)
    assert not list(tmp_path.glob(".*tmp*"))
