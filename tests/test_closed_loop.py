"""The closed loop in simulation: its timing semantics tick by tick (docs/closed-loop.md), the
bellows against the CAN bridge's Arduino emulation, determinism, and a short adaptive run that
meets the targets; ``hasta adapt`` end to end and its one-line errors."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.bellows import BELLOWS_MOVING_TOLERANCE, BELLOWS_TAU_S, Bellows
from hasta_ctrl.cli import main
from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain, steady_best
from hasta_ctrl.estimator import EstimatorConfig
from hasta_ctrl.selector import ApexTable, SelectorConfig, StiffnessSelector


def _traced_run(cfg, terrain, hops, **kw):
    """A run with the tendon's state and the ground recorded after every tick."""
    loop = ClosedLoop(cfg, terrain, **kw)
    trace = []
    tick = loop.tick

    def traced():
        tick()
        trace.append((loop.t, loop.plant.released, loop.plant.params.ground.k_g))

    loop.tick = traced
    res = loop.run(hops)
    return res, np.array(trace)


def test_timing_semantics_tick_by_tick():
    cfg = LoopConfig(seed=5)
    res, trace = _traced_run(cfg, Terrain.switch((4420.0, 35.2), (3410.8, 53.3), 4), 6)
    assert res.status == "ok"
    s = res.samples
    t, touch = s["t_s"], s["touch"]
    n = len(t)
    # the grid: t_k = k * 1 ms, one sample per tick
    np.testing.assert_array_equal(t, np.arange(n) * 1e-3)
    # the noise: one standard normal per tick from default_rng(seed)
    noise = np.random.default_rng(5).standard_normal(n) * 3e-4
    np.testing.assert_array_equal(s["leg_compression_m"], s["compression_true_m"] + noise)
    released = trace[:, 1].astype(bool)
    rising = np.flatnonzero(touch[1:] & ~touch[:-1]) + 1
    for r in res.hops:
        k = int(round(r["t_s"] / 1e-3))
        # released at the first tick whose touch is 1 after a 0, the contact started in the
        # tick interval before it
        assert k in rising and not released[k - 1] and released[k]
        assert r["t_s"] - 1e-3 < r["t_touchdown_s"] <= r["t_s"]
        # retracted exactly 150 ticks later, whatever the contact does then
        assert released[k : k + 150].all() and not released[k + 150]
    # a contact that lasts through the retraction does not release the tendon again
    assert all(
        np.flatnonzero(~touch[int(round(r["t_s"] / 1e-3)) + 150 :])[:1].size for r in res.hops
    )
    # the ground switches at the first tick after hop 3's retraction with the toe in the air
    k3 = int(round(res.hops[2]["t_s"] / 1e-3)) + 150
    k_switch = k3 + int(np.flatnonzero(~touch[k3:])[0])
    assert res.switch_times_s == [pytest.approx(k_switch * 1e-3, abs=1e-12)]
    assert trace[k_switch - 1, 2] == 4420.0 and trace[k_switch, 2] == 3410.8
    assert [r["k_g_true"] for r in res.hops] == [4420.0] * 3 + [3410.8] * 3
    # each hop's apex is the plant's record of that hop
    rec = {h.index: h.apex_m for h in res.plant_hops}
    assert all(r["apex_m"] == rec[r["hop"]] for r in res.hops)


def test_bellows_are_the_arduino_emulation():
    """One lag for both: the closed loop's bellows and the CAN bridge's Arduino emulation
    (firmware_bridge.sim.nodes.SimArduino) give the same stiffness tick by tick."""
    from firmware_bridge.protocol import Protocol
    from firmware_bridge.sim.nodes import ArduinoConfig, SimArduino

    assert ArduinoConfig().tau_s == BELLOWS_TAU_S
    assert ArduinoConfig().moving_tolerance == BELLOWS_MOVING_TOLERANCE
    bellows = Bellows(4279.0)
    arduino = SimArduino(Protocol(), k_l0=4279.0)
    ks, ka = [], []
    for k in range(1, 17001):
        if k == 10:
            bellows.set_target(5341.0)
            arduino.target = 5341.0
        if k == 8000:
            bellows.set_target(3351.0)
            arduino.target = 3351.0
        bellows.step(1e-3)
        arduino.advance_to(k * 1e-3)
        ks.append(bellows.k_l)
        ka.append(arduino.k_l)
    np.testing.assert_allclose(ks, ka, rtol=1e-12, atol=0)
    # the lag: 63 % of the step after tau, stopped inside the band
    assert ks[9 + 1500] == pytest.approx(4279.0 + (5341.0 - 4279.0) * (1 - math.exp(-1)), rel=1e-3)
    assert not bellows.moving and abs(bellows.k_l - 3351.0) <= BELLOWS_MOVING_TOLERANCE * 3351.0
    with pytest.raises(ValueError, match="setpoint"):
        bellows.set_target(float("nan"))


def test_deterministic_given_the_seed():
    cfg = LoopConfig(seed=11)
    a = ClosedLoop(cfg, Terrain.switch((3410.8, 35.2))).run(3)
    b = ClosedLoop(cfg, Terrain.switch((3410.8, 35.2))).run(3)
    pd.testing.assert_frame_equal(a.hops_frame(), b.hops_frame())
    np.testing.assert_array_equal(a.samples["leg_compression_m"], b.samples["leg_compression_m"])
    c = ClosedLoop(LoopConfig(seed=12), Terrain.switch((3410.8, 35.2))).run(3)
    assert not np.array_equal(a.samples["leg_compression_m"], c.samples["leg_compression_m"])
    np.testing.assert_array_equal(a.samples["compression_true_m"], c.samples["compression_true_m"])


@pytest.fixture(scope="module")
def small_table():
    return ApexTable.build(
        (3351.0, 4279.0, 5341.0),
        d_l=35.0,
        E_in=0.97,
        physics="robot",
        n=21,
        k_g_range=(3000.0, 7000.0),
        d_g_range=(8.0, 120.0),
    )


def test_adaptive_run_follows_a_ground_switch(small_table):
    """(5400, 15): 5341 best alone; (4800, 65): 3351 best, 4279 tied. From 4279, with a fast
    bellows (0.3 s) to keep the test short: the leg goes to 5341, then after the switch to a
    tied setting within 8 hops, one change per ground; the estimates follow the leg as it
    moves (no false change) and the new ground at its first stance."""
    cfg = LoopConfig(seed=3, bellows_tau_s=0.3)
    est = EstimatorConfig(k_l=cfg.k_l0, d_l=cfg.d_l, E_in=cfg.E_in, physics="robot")
    sel = StiffnessSelector(SelectorConfig(), small_table)
    terrain = Terrain.switch((5400.0, 15.0), (4800.0, 65.0), 8)
    res = ClosedLoop(cfg, terrain, estimator=est, selector=sel).run(16)
    f = res.hops_frame()
    assert res.status == "ok" and len(f) == 16
    assert (f["est_status"] == "ok").all()
    assert list(f.loc[f["change_detected"] == 1, "hop"]) == [8]
    best = steady_best(
        terrain.grounds, (3351.0, 4279.0, 5341.0), physics="robot", d_l=35.0, E_in=0.97
    )
    ties1, ties2 = best[(5400.0, 15.0)][1], best[(4800.0, 65.0)][1]
    assert ties1 == (5341.0,) and set(ties2) == {3351.0, 4279.0}
    cmd = f["k_l_cmd"].to_numpy()
    assert set(cmd[3:7]) == {5341.0} and cmd[0] == 4279.0
    first_tied = 8 + int(np.flatnonzero([c in ties2 for c in cmd[7:]])[0])
    assert first_tied - 8 <= 8 and all(c in ties2 for c in cmd[first_tied - 1 :])
    assert np.sum(cmd[1:] != cmd[:-1]) == 2  # one change per ground
    # the estimator knew the leg at every tick
    moved = np.diff(res.samples["k_l_actual"]) != 0
    assert moved.sum() > 300
    assert f.loc[f["hop"] >= 3, "k_g_est"].sub(f["k_g_true"]).abs().div(f["k_g_true"]).max() < 0.02
    # replaying the run's sensor log with its stiffness column gives the online estimates
    from hasta_ctrl.estimator import estimate
    from hasta_ctrl.sensorlog import validate_arrays

    s = res.samples
    log = validate_arrays(s["t_s"], s["touch"].astype(float), s["leg_compression_m"])
    again = estimate(log, est, k_l=s["k_l_actual"])
    assert [e.row() for _, e in res.estimates] == [e.row() for e in again.stances]


def test_cli_adapt_writes_its_outputs(tmp_path, capsys):
    """The paper physics here (the robot physics, the default, runs in the test above)."""
    out = tmp_path / "run"
    args = ["adapt", "--ground", "4420,17.1", "--switch-to", "3410.8,53.3", "--at-hop", "3"]
    args += ["--hops", "5", "--settings", "4279,5341", "--bellows-tau", "0.2", "--out", str(out)]
    assert main(args + ["--physics", "paper", "--E-in", "1.5"]) == 0
    text = capsys.readouterr().out
    assert "paper physics" in text and "regret" in text and "simulator's best" in text
    hops = pd.read_csv(out / "hops.csv")
    for col in (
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
    ):
        assert col in hops.columns
    assert list(hops["hop"]) == [1, 2, 3, 4, 5]
    assert list(hops["k_g_true"]) == [4420.0, 4420.0, 3410.8, 3410.8, 3410.8]
    assert hops["apex_fixed_5341_m"].notna().all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["at_hop"] == 3 and len(summary["spells"]) == 2
    png = (out / "adapt.png").read_bytes()
    assert png[:4] == b"\x89PNG" and len(png) > 20000
    samples = pd.read_csv(out / "samples.csv")
    assert list(samples.columns[:3]) == ["t", "touch", "leg_compression_m"]


@pytest.mark.parametrize(
    "bad, expected",
    [
        (["--ground", "4420"], "K_G,D_G"),
        (["--ground", "4420,-3"], "K_G,D_G"),
        (["--ground", "4420,17", "--switch-to", "3000,40"], "both --switch-to and --at-hop"),
        (["--ground", "4420,17", "--switch-to", "3000,40", "--at-hop", "9"], "--at-hop"),
        (["--ground", "4420,17", "--settings", "0,4000"], "settings"),
        (["--ground", "4420,17", "--E-in", "-1"], "--E-in"),
    ],
)
def test_cli_adapt_errors_are_one_line(tmp_path, capsys, bad, expected):
    out = tmp_path / "run"
    assert main(["adapt", *bad, "--hops", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and "Traceback" not in err
    assert not out.exists()
