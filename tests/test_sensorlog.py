"""Sensor logs: the generator against the simulator, reading, and the one-line errors of bad
logs (library and ``hasta estimate``)."""

import re

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import HopParams
from hasta_ctrl.sensorlog import SensorLogError, read_sensor_log
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.sim.trajectory import trajectory
from hasta_ctrl.synthlog import GroundSpell, PaperPhysics, synthetic_log

LEG = {"k_l": 4279.0, "d_l": 35.0, "E_in": 1.5}
EXAMPLE = "data/sensors/example_log.csv"


@pytest.mark.parametrize("robot_guards", [False, True])
def test_generator_runs_the_simulator_exactly(robot_guards):
    """One ground: the hop-by-hop driver gives the batched simulator's touchdowns, lift-offs
    and apexes, and its samples are trajectory()'s (another path through the simulator)."""
    log = synthetic_log(
        [GroundSpell(4400.0, 35.0, 9)],
        **LEG,
        noise_m=0.0,
        physics=PaperPhysics(robot_guards=robot_guards),
    )
    hp = HopParams.from_values(**LEG, k_g=4400.0, d_g=35.0)
    r = simulate(hp, SimOptions(fixed_hops=8, robot_guards=robot_guards))
    truth = log.truth_frame()
    np.testing.assert_allclose(truth["t_touchdown_s"], r.hop["t_touchdown_s"][0], atol=1e-12)
    np.testing.assert_allclose(truth["t_liftoff_s"], r.hop["t_liftoff_s"][0], atol=1e-12)
    np.testing.assert_allclose(truth["apex_m"], r.hop["apex_m"][0], atol=1e-12)
    tr = trajectory(hp, n_hops=8, rate_hz=1000.0, options=SimOptions(robot_guards=robot_guards))
    tr = tr[tr["t"] < log.t_s[-1] + 1e-9]
    assert len(tr) == len(log.t_s)
    np.testing.assert_allclose(tr["t"], log.t_s, atol=1e-12)
    np.testing.assert_array_equal(tr["mode"].to_numpy() == 1, log.touch)
    comp = hp.robot.l - (tr["x_b"] - tr["x_t"]).to_numpy()
    np.testing.assert_allclose(log.leg_compression_m, comp, atol=1e-12)


def test_terrain_change_continues_from_the_state_at_the_switch():
    one = synthetic_log([GroundSpell(4400.0, 35.0, 5)], **LEG, noise_m=0.0)
    two = synthetic_log([GroundSpell(4400.0, 35.0, 5), GroundSpell(3000.0, 45.0, 4)], **LEG)
    assert two.switch_times_s == [one.hops[-1].t_liftoff_s]
    n = len(one.t_s)
    np.testing.assert_allclose(two.compression_true_m[:n], one.compression_true_m, atol=0)
    # the new ground's first flight is the old ground's free flight: it does not depend on k_g,
    # d_g, so it matches a single-ground run continued one more hop up to that touchdown
    longer = synthetic_log([GroundSpell(4400.0, 35.0, 6)], **LEG, noise_m=0.0)
    assert two.hops[5].t_touchdown_s == pytest.approx(longer.hops[5].t_touchdown_s, abs=1e-12)
    assert two.hops[5].apex_m == pytest.approx(longer.hops[5].apex_m, abs=1e-12)
    assert (two.hops[5].k_g, two.hops[5].d_g) == (3000.0, 45.0)
    assert two.hops[5].t_liftoff_s != pytest.approx(longer.hops[5].t_liftoff_s, abs=1e-6)
    # noise: 0.3 mm, reproducible by seed
    noise = two.leg_compression_m - two.compression_true_m
    assert abs(noise.std() - 3e-4) < 3e-5
    again = synthetic_log([GroundSpell(4400.0, 35.0, 5), GroundSpell(3000.0, 45.0, 4)], **LEG)
    np.testing.assert_array_equal(again.leg_compression_m, two.leg_compression_m)


def test_example_log_reads_as_csv_and_parquet(tmp_path):
    log = read_sensor_log(EXAMPLE)
    assert len(log) > 3800 and set(np.unique(log.touch)) == {0.0, 1.0}
    pq = tmp_path / "log.parquet"
    log.to_frame().to_parquet(pq)
    again = read_sensor_log(pq)
    np.testing.assert_array_equal(again.t_s, log.t_s)
    np.testing.assert_array_equal(again.leg_compression_m, log.leg_compression_m)


def _frame(n=400):
    t = np.arange(n) * 1e-3
    touch = ((t > 0.1) & (t < 0.2)).astype(int)
    return pd.DataFrame({"t": t, "touch": touch, "leg_compression_m": np.full(n, 0.02)})


def _bad_logs(tmp_path):
    cases = {}
    f = _frame().drop(columns=["touch"])
    cases["missing column(s) touch"] = f
    f = _frame()
    f.loc[50, "t"] = f.loc[49, "t"]
    cases["strictly increasing"] = f
    f = _frame()
    f["touch"] = 0
    cases["no stance"] = f
    f = _frame()
    f.loc[150:190, "leg_compression_m"] = np.nan
    cases["empty for 41 rows"] = f
    f = _frame()
    f["leg_compression_m"] = f["leg_compression_m"].astype(object)
    f.loc[7, "leg_compression_m"] = "abc"
    cases["must be numeric"] = f
    f = _frame()
    f.loc[3, "touch"] = 2
    cases["must be 0 or 1"] = f
    return cases


def test_bad_logs_raise_one_line_errors(tmp_path):
    for expected, frame in _bad_logs(tmp_path).items():
        path = tmp_path / "bad.csv"
        frame.to_csv(path, index=False)
        with pytest.raises(SensorLogError, match=re.escape(expected)) as info:
            read_sensor_log(path)
        assert "\n" not in str(info.value)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(SensorLogError, match="empty"):
        read_sensor_log(empty)
    header = tmp_path / "header.csv"
    header.write_text("t,touch,leg_compression_m\n")
    with pytest.raises(SensorLogError, match="no samples"):
        read_sensor_log(header)
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(SensorLogError, match="cannot read"):
        read_sensor_log(junk)


def test_cli_estimate_bad_logs_exit_2_and_write_nothing(tmp_path, capsys):
    logs = {k: f for k, f in _bad_logs(tmp_path).items()}
    for i, (expected, frame) in enumerate(logs.items()):
        path = tmp_path / f"bad{i}.csv"
        frame.to_csv(path, index=False)
        out, png = tmp_path / f"est{i}.csv", tmp_path / f"est{i}.png"
        args = ["estimate", str(path), "--k-l", "4279", "--d-l", "35", "--E-in", "1.5"]
        assert main(args + ["--out", str(out), "--plot", str(png)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and expected in err and "Traceback" not in err
        assert not out.exists() and not png.exists()
    args = ["estimate", str(tmp_path / "nope.csv"), "--k-l", "4279", "--d-l", "35"]
    assert main(args + ["--E-in", "1.5", "--out", str(tmp_path / "x.csv")]) == 2
    assert "file not found" in capsys.readouterr().err
    args = ["estimate", EXAMPLE, "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
    assert main(args + ["--out", str(tmp_path / "x.txt")]) == 2
    assert main(args + ["--out", str(tmp_path / "x.csv"), "--plot", str(tmp_path / "x.jpg")]) == 2
    assert main(args[:-1] + ["-1", "--out", str(tmp_path / "x.csv")]) == 2
    assert not list(tmp_path.glob("x.*"))


def test_cli_estimate_on_the_example_log(tmp_path, capsys):
    """The example log stands for the robot: the robot physics (the default) follows it, the
    paper physics does not and the command says so."""
    out, png = tmp_path / "est.csv", tmp_path / "est.png"
    args = ["estimate", EXAMPLE, "--k-l", "4279", "--d-l", "35", "--E-in", "0.97"]
    assert main(args + ["--out", str(out), "--plot", str(png)]) == 0
    captured = capsys.readouterr()
    text = captured.out
    assert "16 stances (16 estimated, 1 terrain changes detected)" in text
    assert "warning" not in captured.err
    est = pd.read_csv(out)
    assert list(est.columns[:6]) == ["hop", "t_s", "k_g", "d_g", "k_g_sd", "d_g_sd"]
    truth = pd.read_csv("data/sensors/example_truth.csv")
    assert list(est["change"]) == [0] * 8 + [1] + [0] * 7  # the switch after 8 stances
    last = est.iloc[-1]
    assert abs(last["k_g"] / truth["k_g"].iloc[-1] - 1) < 0.01
    assert abs(last["d_g"] / truth["d_g"].iloc[-1] - 1) < 0.03
    assert abs(est["t_touchdown_s"] - truth["t_touchdown_s"]).max() < 5e-4
    assert (est["residual_rms_m"] < 4e-4).all()
    assert png.stat().st_size > 10000 and png.read_bytes()[:4] == b"\x89PNG"
    assert (est["t_s"].diff().dropna() > 0).all()
    paper = tmp_path / "paper.csv"
    assert main(args + ["--physics", "paper", "--out", str(paper)]) == 0
    assert "the model does not follow the log" in capsys.readouterr().err
    assert main(args + ["--robot-guards", "--out", str(tmp_path / "rg.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--physics paper only" in err
    assert main(args + ["--k-l-column", "k_l_actual", "--out", str(tmp_path / "k.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no column 'k_l_actual'" in err


def test_cli_estimate_warns_when_the_schedule_does_not_fit(tmp_path, capsys):
    """A robot-guards log read with the paper's schedule: the fit is poor and the command says
    so (the residuals are several times the noise); with --robot-guards it is not."""
    log = synthetic_log(
        [GroundSpell(3410.8, 35.2, 6)], **LEG, physics=PaperPhysics(robot_guards=True), seed=2
    )
    path = tmp_path / "robot.parquet"
    log.to_frame().to_parquet(path)
    args = ["estimate", str(path), "--k-l", "4279", "--d-l", "35", "--E-in", "1.5"]
    args += ["--physics", "paper"]
    assert main(args + ["--out", str(tmp_path / "a.csv")]) == 0
    assert "residuals" in capsys.readouterr().err
    assert main(args + ["--robot-guards", "--out", str(tmp_path / "b.csv")]) == 0
    assert "warning" not in capsys.readouterr().err
    est = pd.read_csv(tmp_path / "b.csv")
    assert (est["residual_rms_m"] < 4e-4).all()
    assert abs(est["k_g"].iloc[-1] / 3410.8 - 1) < 0.01


def test_sampling_hop_by_hop_equals_sampling_the_whole_run():
    """A closed loop samples each hop's segments as they come: the same samples as the log."""
    from hasta_ctrl.synthlog import sample_segments

    hp = HopParams.from_values(**LEG, k_g=4400.0, d_g=35.0)
    physics = PaperPhysics()
    z, t = physics.release_state(hp), 0.0
    pieces = []
    for _ in range(4):
        run = physics.run(hp, z, t, 1)
        pieces.append(
            sample_segments(run.segments, l=hp.robot.l, rate_hz=1000.0, noise_m=0.0, rng=None)
        )
        z, t = run.z_end, run.t_end_s
    t_all = np.concatenate([p[0] for p in pieces])
    c_all = np.concatenate([p[3] for p in pieces])
    log = synthetic_log([GroundSpell(4400.0, 35.0, 4)], **LEG, noise_m=0.0)
    np.testing.assert_allclose(t_all, log.t_s, atol=1e-12)
    np.testing.assert_allclose(c_all, log.compression_true_m, atol=1e-12)


def test_robot_physics_generator_is_the_closed_loop_without_estimator():
    """RobotPhysics samples the plant with the robot's controller: the same samples as a
    closed-loop run with the same seed, one record per stance with the plant's touchdowns, the
    ground changed after the spell's last stance, a spell's leg set at the change."""
    from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain
    from hasta_ctrl.synthlog import RobotPhysics

    leg = {"k_l": 4279.0, "d_l": 35.0, "E_in": 0.97}
    log = synthetic_log(
        [GroundSpell(4420.0, 35.2, 3), GroundSpell(3410.8, 53.3, 2, k_l=5341.0)],
        **leg,
        physics=RobotPhysics(),
        seed=4,
    )
    assert log.status == "ok" and len(log.hops) == 5
    loop = ClosedLoop(LoopConfig(seed=4), Terrain(((1, 4420.0, 35.2), (4, 3410.8, 53.3))))
    n = len(log.t_s)
    for _ in range(n):
        loop.tick()
        if len(loop.switch_times) == 1 and loop.plant.params.leg.k_l != 5341.0:
            loop.set_leg_now(5341.0)
    res = loop.result()
    np.testing.assert_array_equal(res.samples["t_s"], log.t_s)
    np.testing.assert_array_equal(res.samples["leg_compression_m"], log.leg_compression_m)
    td = [h.t_touchdown_s for h in res.plant_hops if 1 <= h.index <= 5]
    np.testing.assert_array_equal([h.t_touchdown_s for h in log.hops][: len(td)], td)
    assert [h.k_g for h in log.hops] == [4420.0] * 3 + [3410.8] * 2
    sw = log.switch_times_s[0]
    assert log.hops[2].t_touchdown_s < sw < log.hops[3].t_touchdown_s
    touch = log.touch.astype(bool)
    rising = np.flatnonzero(touch[1:] & ~touch[:-1]) + 1
    retract = rising[2] + 150  # the third stance's retraction tick
    assert int(round(sw * 1000)) == retract + int(np.flatnonzero(~touch[retract:])[0])
    # the log ends at the sample that closes the last stance (the toe in the air)
    assert not log.touch[-1] and log.touch[-20:].any()
