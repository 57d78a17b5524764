"""The hopping controller against the simulated robot (lockstep): the hop, determinism, the log.

The robot plays back an exact run of the project's simulator (paper physics, 1 kHz): the
motion does not answer the tendon, but every frame, node, moteus exchange, timing rule and
safety check is the real one.
"""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest

from firmware_bridge.canlog import decode_log
from firmware_bridge.compression import CompressionMap
from firmware_bridge.controller import ControllerConfig
from firmware_bridge.sim.harness import run_controller
from firmware_bridge.sim.physics import TrajectoryPhysics
from firmware_bridge.sim.robot import RobotConfig
from hasta_ctrl.params import HopParams

ROOT = Path(__file__).resolve().parents[1]
HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)


@pytest.fixture(scope="module")
def traj():
    from hasta_ctrl.sim.trajectory import trajectory

    return trajectory(HP, n_hops=4, rate_hz=1000.0)


@pytest.fixture(scope="module")
def lut():
    return CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")


def physics_of(traj):
    return TrajectoryPhysics(
        traj["t"],
        traj["x_b"],
        traj["v_b"],
        traj["x_t"],
        traj["v_t"],
        traj["mode"].to_numpy() == 1,
        l=HP.robot.l,
    )


@pytest.fixture(scope="module")
def normal(traj, lut, tmp_path_factory):
    """Three complete hops, with a tap on the bus that records every frame independently."""
    log = tmp_path_factory.mktemp("run") / "run.blf"
    tap = {}

    def attach_tap(backend):
        tap["bus"] = can.Bus(
            interface="hasta_virtual", channel=backend.channel, receive_own_messages=False
        )

    phys = physics_of(traj)
    run = run_controller(
        phys,
        lut,
        config=ControllerConfig(E_in=0.97, k_l=4279.0),
        hops=3,
        log_path=log,
        before=attach_tap,
    )
    frames = []
    while (m := tap["bus"].recv(0)) is not None:
        frames.append(m)
    tap["bus"].shutdown()
    return run, phys, frames


def test_three_hops_release_at_touch_and_retract_150_ms_later(normal, traj):
    run, phys, _ = normal
    ctl = run.controller
    hops = ctl.hops_frame()
    assert list(hops["hop"]) == [1, 2, 3, 4] and list(hops["complete"]) == [True] * 3 + [False]
    # Touchdowns of the recording: the first stance sample of each stance.
    stance = traj["mode"].to_numpy() == 1
    t = traj["t"].to_numpy()
    rises = t[1:][stance[1:] & ~stance[:-1]]
    falls = t[1:][~stance[1:] & stance[:-1]]
    assert np.allclose(hops["t_pico_s"], rises[:4] + 0.0, atol=1e-9)
    releases = [c.t for c in phys.commands if c.kind == "release"][1:]  # [0]: start, slack
    retracts = [c.t for c in phys.commands if c.kind == "retract"][1:]  # [0]: first hold
    assert np.allclose(releases, rises[:4], atol=1e-9)  # released at the touch sample
    assert np.allclose(retracts, rises[:3] + 0.150, atol=1e-9)  # retracted 150 ms later
    assert np.allclose(hops["stance_s"][:3], falls[:3] - rises[:3], atol=1e-9)
    assert np.allclose(hops["release_latency_s"], 0.0, atol=1e-12)  # lockstep: at the sample
    assert np.allclose(hops["period_max_s"][:3], 0.001, atol=1e-12)


def test_energy_is_the_commanded_one(normal, lut):
    run, phys, _ = normal
    hops = run.controller.hops_frame()
    assert np.allclose(hops["E_in_cmd_j"], 0.97, rtol=1e-9)  # the LUT's inverse is exact
    # The robot's truth (the spool model) differs from the measured table by its noise.
    legs = [c for c in phys.commands if c.kind == "set_leg"]
    assert legs and all(abs(c.E_in - 0.97) < 0.01 for c in legs)


def test_every_frame_on_the_bus_is_in_the_log(normal):
    run, _, tapped = normal
    logged = list(can.LogReader(str(run.log_path)))
    assert len(logged) == run.controller.frames_seen == len(tapped)
    for a, b in zip(logged, tapped, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.is_fd, a.is_extended_id) == (
            b.arbitration_id,
            bytes(b.data),
            b.is_fd,
            b.is_extended_id,
        )
    # The end of the log is the safe stop: a moteus stop command and its reply (mode 0),
    # the bellows held and a shutdown heartbeat.
    dec = decode_log(run.log_path)
    motor = dec.motor
    last_cmd = motor[motor["kind"] == "moteus_command"].iloc[-1]
    last_reply = motor[motor["kind"] == "moteus_reply"].iloc[-1]
    assert last_cmd["mode"] == 0 and last_reply["mode"] == 0
    assert dec.setpoints["hold"].iloc[-1] == 1
    assert dec.heartbeat["mode"].iloc[-1] == 3
    assert run.robot.moteus.mode == 0


def test_decoded_log_gives_the_samples_the_controller_saw(normal):
    run, _, _ = normal
    ctl_samples = run.controller.sensor_log.frame()
    dec = decode_log(run.log_path).samples
    cols = list(ctl_samples.columns)
    assert len(dec) == len(ctl_samples)
    assert dec[cols].equals(ctl_samples[cols])
    assert list(dec.columns[:3]) == ["t", "touch", "leg_compression_m"]


def test_lockstep_is_deterministic(normal, traj, lut, tmp_path):
    run, _, _ = normal
    again = run_controller(
        physics_of(traj),
        lut,
        config=ControllerConfig(E_in=0.97, k_l=4279.0),
        hops=3,
        log_path=tmp_path / "again.blf",
    )
    a = list(can.LogReader(str(run.log_path)))
    b = list(can.LogReader(str(again.log_path)))
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in a] == [
        (m.timestamp, m.arbitration_id, bytes(m.data)) for m in b
    ]
    assert run.controller.hops_frame().equals(again.controller.hops_frame())


def test_lockstep_log_times_are_simulated_times(normal):
    run, _, _ = normal
    dec = decode_log(run.log_path)
    s = dec.samples
    # Each Pico sample is logged at the simulated time it was taken (its counter / 1 kHz).
    assert np.allclose(s["t_rx"], s["counter"] / 1000.0, atol=1e-9)


def test_e_in_stays_constant_while_the_bellows_move(traj, lut):
    # The robot's legs start at 5341 N/m; the controller commands 3800 N/m, so the bellows lag
    # towards it (tau = 1.5 s) while the robot hops, and the hold angle follows the reported
    # stiffness hop by hop.
    phys = physics_of(traj)
    run = run_controller(
        phys,
        lut,
        config=ControllerConfig(E_in=0.97, k_l=3800.0),
        robot_config=RobotConfig(k_l0=5341.0),
        hops=3,
    )
    hops = run.controller.hops_frame()
    assert hops["k_l_actual"].is_monotonic_decreasing
    assert hops["k_l_actual"].iloc[0] < 5341.0 and hops["k_l_actual"].iloc[-1] > 3800.0
    for _, h in hops.iterrows():
        assert 0.5 * h["k_l_actual"] * lut.p(
            h["theta_hold_rev"], h["k_l_actual"]
        ) ** 2 == pytest.approx(0.97, rel=1e-9)
    legs = [c for c in phys.commands if c.kind == "set_leg"]
    assert len({round(c.k_l) for c in legs}) > 3  # the leg changed under the held tendon
    held = [c for c in legs if np.isfinite(c.E_in)]  # NaN: the tendon slack, E_in as before
    assert len(held) < len(legs)  # the bellows reach the physics in stance too
    assert all(abs(c.E_in - 0.97) < 0.02 for c in held[5:])  # the robot's truth


def test_setpoints_reach_the_arduino(traj, lut):
    run = run_controller(
        physics_of(traj),
        lut,
        config=ControllerConfig(E_in=0.97, k_l=3800.0),
        robot_config=RobotConfig(k_l0=4279.0),
        duration_s=0.2,
    )
    ard = run.robot.arduino
    assert ard.target == 3800.0 and ard.holding  # held by the final stop
    assert 3800.0 < ard.k_l < 4279.0


def test_estimator_and_selector_seams(traj, lut):
    """The contract the estimator and selector plug into: every sample in order to the
    estimator, a summary returned by the update of the sample that ends a stance (here: the
    first sample after the touch falls), the selector's answer at once sent to the Arduino and
    used for the hold angle. (Recording test instruments, not an estimator: they check the
    controller's side.)"""
    from firmware_bridge.hooks import GroundEstimate, GroundEstimator, StiffnessSelector

    class Recorder:
        def __init__(self):
            self.samples, self.summaries = [], []
            self._touch_t = None

        def update(self, sample):
            self.samples.append(sample)
            prev = self.samples[-2].touch if len(self.samples) > 1 else 0
            if sample.touch and not prev:
                self._touch_t = sample.t
            if prev and not sample.touch and self._touch_t is not None:
                n = len(self.summaries) + 1
                est = GroundEstimate(
                    hop=n,
                    t_s=sample.t,
                    k_g=4000.0 + n,
                    d_g=30.0 + n,
                    k_g_sd=10.0,
                    d_g_sd=1.0,
                    t_touch_s=self._touch_t,
                )
                self.summaries.append((est, sample))
                return est
            return None

    class AfterTwo:
        def __init__(self):
            self.calls = []

        def choose(self, estimate, *, k_l_current):
            self.calls.append((estimate.hop, k_l_current))
            return 3800.0 if estimate.hop >= 2 else k_l_current

    rec, sel = Recorder(), AfterTwo()
    assert isinstance(rec, GroundEstimator) and isinstance(sel, StiffnessSelector)
    run = run_controller(
        physics_of(traj),
        lut,
        config=ControllerConfig(k_l=4279.0),
        hops=3,
        estimator=rec,
        selector=sel,
    )
    ctl = run.controller
    assert [(s.counter, s.touch) for s in rec.samples] == [
        (s.counter, s.touch) for s in ctl.sensor_log.rows
    ]
    assert all(last.touch == 0 for _, last in rec.summaries)
    hops = ctl.hops_frame()
    assert list(hops["k_g_est"][:3]) == [4001.0, 4002.0, 4003.0]
    assert list(hops["k_l_chosen"][:3]) == [4279.0, 3800.0, 3800.0]
    assert [c[0] for c in sel.calls] == [1, 2, 3]
    assert sel.calls[2][1] == 3800.0  # the choice after stance 2 is the command now
    assert run.robot.arduino.target == 3800.0
    change = next(e for e in ctl.events if e["kind"] == "stiffness")
    assert "4279 -> 3800" in change["detail"]
    # chosen in the period of the sample that ended stance 2 (lockstep: its own time)
    assert change["t_s"] == pytest.approx(rec.summaries[1][1].t, abs=1e-12)
    assert [r["t_applied_s"] for r in ctl.estimates][1] == pytest.approx(change["t_s"])


def test_tendon_tracker_times_a_switch_from_the_frames_around_its_reply():
    """PI_TENDON, then its moteus command, then that command's reply: the switch took effect at
    the Pico sample after the last one before the reply; a reply before the command (the
    previous exchange's) and frames without a report do nothing."""
    from firmware_bridge.canlog import TendonSwitch, TendonTracker

    tr = TendonTracker()
    tr.pico(100)
    assert tr.moteus("moteus_reply") is None and tr.moteus("moteus_command") is None
    tr.tendon(0)
    tr.pico(101)
    assert tr.moteus("moteus_reply") is None  # the previous exchange's reply
    assert tr.moteus("moteus_command") is None
    tr.pico(102)
    assert tr.moteus("moteus_reply") == TendonSwitch("release", 0.103)
    tr.pico(103)
    assert tr.moteus("moteus_reply") is None  # one answer per report
    tr.tendon(1)
    assert tr.moteus("moteus_command") is None
    assert tr.moteus("moteus_reply") == TendonSwitch("retract", 0.104)


def test_lockstep_reports_no_tendon_switches(normal):
    """Lockstep keeps the robot's schedule, which is exact there: no PI_TENDON frame."""
    _, _, frames = normal
    ids = {m.arbitration_id for m in frames}
    assert 0x030 in ids and 0x021 not in ids


@pytest.mark.parametrize("bad", [0, 101, 2.0, True, "3", None])
def test_tendon_lag_and_pipeline_ticks_are_validated(bad):
    """The controller's tendon lag: an integer in 0..100 (0: a plant in the robot's bus
    thread); the simulated robot's pipeline: 1..100."""
    from hasta_ctrl.params import ParameterError

    if bad != 0:
        with pytest.raises(
            ParameterError,
            match=r"ControllerConfig.tendon_lag_samples must be an integer in 0..100",
        ):
            ControllerConfig(tendon_lag_samples=bad)
    else:
        assert ControllerConfig(tendon_lag_samples=0).tendon_lag_samples == 0
    with pytest.raises(
        ParameterError, match=r"RobotConfig.pipeline_ticks must be an integer in 1..100"
    ):
        RobotConfig(pipeline_ticks=bad)
    assert ControllerConfig(tendon_lag_samples=3).tendon_lag_samples == 3
    assert RobotConfig(pipeline_ticks=3).pipeline_ticks == 3


@pytest.mark.parametrize(
    "args, words",
    [
        (["--pipeline-ticks", "0"], "RobotConfig.pipeline_ticks must be an integer in 1..100"),
        (["--noise", "-1"], "RobotConfig.compression_noise_m must be a non-negative number"),
        (["--k-l", "-5"], "k_l must be positive"),
        (["--switch-to", "4000,30", "--at-hop", "0"], "hop must be an integer >= 1"),
    ],
)
def test_the_simulated_robot_process_refuses_bad_settings_in_one_line(tmp_path, args, words):
    """``python -m firmware_bridge.sim.serve`` checks every setting before a process starts:
    one line on stderr naming it, exit 2, no bus socket created."""
    import subprocess
    import sys

    sock = tmp_path / "bus.sock"
    cmd = [sys.executable, "-m", "firmware_bridge.sim.serve", "--socket", str(sock), *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr
    assert r.stdout == "" and not sock.exists()
