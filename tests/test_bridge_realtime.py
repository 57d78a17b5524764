"""The hardware backend's configuration, the bus check, the log decoder's command, and a real
time run stopped by real signals (these check behaviour, never how long anything took)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pandas as pd
import pytest

from firmware_bridge.backend import BusConfig, BusUnavailable, CanBackend
from firmware_bridge.sim.backend import unique_channel
from firmware_bridge.sim.faults import FaultInjector, FaultSpec
from firmware_bridge.sim.physics import TrajectoryPhysics
from firmware_bridge.sim.robot import SimRobot
from hasta_ctrl.cli import main
from hasta_ctrl.params import HopParams

ROOT = Path(__file__).resolve().parents[1]
HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)


@pytest.fixture
def clean_can_env(monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc but the test's own
    monkeypatch.setattr(can, "rc", {"interface": "socketcan", "channel": "can0"})  # as moteus
    return tmp_path


def test_config_comes_from_options_then_environment_then_canrc(clean_can_env, monkeypatch):
    home = clean_can_env
    (home / ".canrc").write_text(
        "[default]\ninterface = virtual\nchannel = from-canrc\nbitrate = 500000\n"
    )
    cfg = BusConfig().resolve()
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "from-canrc", 500000)
    assert cfg["fd"] is True  # CAN-FD unless the configuration says otherwise
    monkeypatch.setenv("CAN_INTERFACE", "hasta_virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    cfg = BusConfig().resolve()
    assert (cfg["interface"], cfg["channel"]) == ("hasta_virtual", "from-env")
    cfg = BusConfig(interface="virtual", channel="explicit", fd=False).resolve()
    assert (cfg["interface"], cfg["channel"], cfg["fd"]) == ("virtual", "explicit", False)


def test_no_interface_configured_is_one_clear_error(clean_can_env):
    with pytest.raises(BusUnavailable, match="no CAN interface configured"):
        BusConfig().resolve()
    with pytest.raises(BusUnavailable, match="unknown CAN interface"):
        BusConfig(interface="no-such-adapter", channel="x").resolve()


def test_no_bus_present_is_one_line_exit_2(clean_can_env, capsys):
    with pytest.raises(BusUnavailable, match="cannot open CAN bus socketcan:hasta-nocan9"):
        CanBackend(BusConfig(interface="socketcan", channel="hasta-nocan9")).open()
    code = main(["can-check", "--interface", "socketcan", "--channel", "hasta-nocan9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot open CAN bus socketcan:hasta-nocan9" in err[0]
    assert main(["can-check"]) == 2
    assert "no CAN interface configured" in capsys.readouterr().err


def _robot_in_real_time(channel, faults=()):
    phys = TrajectoryPhysics.from_params(HP, n_hops=12)
    robot = SimRobot(phys, channel, faults=FaultInjector(tuple(faults)))
    robot.start()
    return robot


def test_can_check_finds_every_node_of_the_simulated_robot(clean_can_env, capsys):
    # The Pi side on python-can's own "virtual" interface, the robot on "hasta_virtual": two
    # interfaces on one bus, configured only through the options.
    channel = unique_channel("check")
    robot = _robot_in_real_time(channel)
    try:
        code = main(
            ["can-check", "--interface", "virtual", "--channel", channel, "--seconds", "0.5"]
        )
    finally:
        robot.close()
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "moteus: stopped" in out.out
    for node in ("Pico", "Arduino", "ESP32"):
        line = next(ln for ln in out.out.splitlines() if ln.strip().startswith(node))
        assert "frames" in line and "nothing" not in line


def test_can_check_names_a_missing_node(clean_can_env, capsys):
    channel = unique_channel("check")
    robot = _robot_in_real_time(channel, [FaultSpec("silence", "esp32", 0.0)])
    try:
        code = main(
            ["can-check", "--interface", "virtual", "--channel", channel, "--seconds", "0.2"]
        )
    finally:
        robot.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no answer from ESP32" in err[0]


def test_decode_log_command(tmp_path, capsys):
    from firmware_bridge.compression import CompressionMap
    from firmware_bridge.sim.harness import run_controller

    lut = CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")
    log = tmp_path / "run.asc"  # ASC keeps CAN-FD too
    run_controller(TrajectoryPhysics.from_params(HP, n_hops=1), lut, duration_s=0.05, log_path=log)
    out = tmp_path / "dec"
    assert main(["decode-log", str(log), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Pico samples" in text
    samples = pd.read_csv(out / "samples.csv")
    assert list(samples.columns[:3]) == ["t", "touch", "leg_compression_m"]
    assert len(samples) >= 49
    motor = pd.read_csv(out / "motor.csv")
    assert set(motor["kind"]) == {"moteus_command", "moteus_reply"}
    frames = pd.read_csv(out / "frames.csv", keep_default_na=False)
    assert (frames["error"] == "").all()
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"not a log at all")
    assert main(["decode-log", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot read as a CAN log" in err[0]
    assert main(["decode-log", str(tmp_path / "none.blf"), "--out", str(tmp_path / "y")]) == 2


CHILD = textwrap.dedent("""
    import asyncio, sys
    from pathlib import Path
    from firmware_bridge.canlog import FrameLog
    from firmware_bridge.clock import RealtimeClock
    from firmware_bridge.compression import CompressionMap
    from firmware_bridge.controller import HoppingController
    from firmware_bridge.sim.backend import SimBackend
    from firmware_bridge.sim.physics import TrajectoryPhysics
    from firmware_bridge.sim.robot import SimRobot
    from hasta_ctrl.params import HopParams

    out = Path(sys.argv[1])
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)
    phys = TrajectoryPhysics.from_params(hp, n_hops=20)
    lut = CompressionMap.from_table(sys.argv[2])
    clock = RealtimeClock()
    backend = SimBackend(lambda ch: SimRobot(phys, ch), clock=clock).open()
    log = FrameLog(out / "run.blf")
    ctl = HoppingController(backend, lut, log=log)

    async def ready():
        while ctl.phase == "startup":
            await asyncio.sleep(0.005)
        print("READY", flush=True)

    async def run():
        task = asyncio.ensure_future(ready())
        await ctl.run(duration_s=20.0, handle_signals=True)
        task.cancel()

    try:
        asyncio.run(run())
    finally:
        log.close()
        ctl.write_tables(out)
        print("ROBOT_MOTEUS_MODE", backend.robot.moteus.mode, flush=True)
        backend.close()
        clock.close()
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_makes_a_safe_stop_and_a_complete_log(tmp_path, sig):
    from firmware_bridge.canlog import decode_log

    lut = ROOT / "data" / "compression" / "table.csv"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(lut)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "READY", proc.stderr.read()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "ROBOT_MOTEUS_MODE 0" in out  # the robot's motor was stopped
    import json

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] > 0
    events = pd.read_csv(tmp_path / "events.csv")
    assert signal.Signals(sig).name in set(events["detail"])
    dec = decode_log(tmp_path / "run.blf")  # a complete, readable log
    assert dec.heartbeat["mode"].iloc[-1] == 3  # shutdown
    motor = dec.motor
    assert motor[motor["kind"] == "moteus_command"]["mode"].iloc[-1] == 0  # a stop
    assert dec.setpoints["hold"].iloc[-1] == 1
    frames = list(can.LogReader(str(tmp_path / "run.blf")))
    assert len(frames) == len(dec.frames) == summary["frames"]


def test_ipc_bus_between_processes_keeps_fd_frames(tmp_path):
    """The ``hasta_ipc`` bus (the simulated robot in its own process) carries frames intact."""
    from firmware_bridge.sim.ipcbus import IpcHub

    path = str(tmp_path / "bus.sock")
    hub = IpcHub(path)
    a = can.Bus(interface="hasta_ipc", channel=path, receive_own_messages=True)
    b = can.Bus(interface="hasta_ipc", channel=path)
    try:
        assert a.fileno() >= 0
        sent = can.Message(
            arbitration_id=0x8001,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(range(24)),
        )
        a.send(sent)
        got = b.recv(2.0)
        echo = a.recv(2.0)
        for m in (got, echo):
            assert (
                m.arbitration_id,
                m.is_extended_id,
                m.is_fd,
                m.bitrate_switch,
                bytes(m.data),
            ) == (0x8001, True, True, True, bytes(range(24)))
        assert got.is_rx and not echo.is_rx
        b.send(can.Message(arbitration_id=0x40, is_extended_id=False, is_error_frame=True))
        assert a.recv(2.0).is_error_frame
        assert b.recv(0.05) is None  # b does not get its own frames back
    finally:
        a.shutdown()
        b.shutdown()
        hub.close()


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (its parent, if gone, may not reap it)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_robot_process_ends_when_its_controller_is_killed(tmp_path):
    """hasta run starts the robot with --exit-with-parent: a controller killed outright (no
    chance to stop it) must not leave the simulated robot running for ever."""
    sock = str(tmp_path / "bus.sock")
    code = (
        "import subprocess, sys, time\n"
        "p = subprocess.Popen([sys.executable, '-m', 'firmware_bridge.sim.serve', '--socket', "
        f"{sock!r}, '--seconds', '1e9', '--exit-with-parent', '--physics', 'playback', "
        "'--n-hops', '3'], stdout=subprocess.PIPE, text=True)\n"
        "print(p.stdout.readline().strip(), p.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        ready, pid = parent.stdout.readline().split()
        assert ready == "READY" and _running(int(pid))
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10.0
    while _running(int(pid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(int(pid))


def test_a_robot_whose_starter_was_gone_before_it_looked_ends(tmp_path):
    """``--exit-with-parent PID``: a starter that is gone before the robot could read its
    parent (killed at once after starting it) still ends the robot, which then sees itself
    re-parented away from PID. (Read after READY, as it was, a parent killed as soon as it
    saw READY could leave the robot running for ever.)"""
    sock, counts = str(tmp_path / "bus.sock"), tmp_path / "counts.json"
    code = (
        "import os, subprocess, sys\n"
        "p = subprocess.Popen([sys.executable, '-m', 'firmware_bridge.sim.serve', '--socket', "
        f"{sock!r}, '--seconds', '1e9', '--exit-with-parent', str(os.getpid()), "
        f"'--counts', {str(counts)!r}, "
        "'--physics', 'playback', '--n-hops', '3'], stdout=subprocess.DEVNULL, "
        "stderr=subprocess.DEVNULL)\n"
        "print(p.pid, flush=True)\n"
        "os._exit(0)\n"  # gone before the robot has even started its interpreter
    )
    parent = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    pid = int(parent.stdout.split()[0])
    deadline = time.monotonic() + 30.0
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = _running(pid)
    if alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive
    assert "ticks" in json.loads(counts.read_text())  # it ran and ended as on SIGTERM
