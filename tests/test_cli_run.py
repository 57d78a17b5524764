"""``hasta run`` and ``hasta replay`` from the command line: outputs, one-line errors for bad
arguments and a missing bus, and Ctrl-C / SIGTERM (a safe stop, the log complete, nothing in
the output folder) on real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pandas as pd
import pytest

from hasta_ctrl.cli import main

HASTA = "import sys; from hasta_ctrl.cli import main; sys.exit(main(sys.argv[1:]))"
PATIENCE_S = 300  # the machine is shared: the tests check outcomes, never speed


def test_run_sim_writes_the_tables_the_figure_and_the_log(tmp_path, capsys):
    out, log = tmp_path / "out", tmp_path / "run.blf"
    args = ["run", "--backend", "sim", "--hops", "3", "--physics", "paper"]
    args += ["--ground", "2401.7,53.3", "--switch-to", "4420,71.4", "--at-hop", "2"]
    args += ["--k-l", "5341", "--apex-grid", "7", "--seed", "3"]
    args += ["--apex-table", str(tmp_path / "apex.npz"), "--log", str(log), "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "hasta run: simulated robot (paper physics, lockstep clock, seed 3): 3 hops" in text
    assert "from hop 2: 4420 N/m, 71.4 N s/m" in text
    hops = pd.read_csv(out / "hops.csv")
    for col in ("hop", "t_s", "apex_m", "k_l_cmd", "k_g_est", "d_g_est"):
        assert col in hops.columns
    assert list(hops.columns[:6]) == ["hop", "t_s", "apex_m", "k_l_cmd", "k_g_est", "d_g_est"]
    assert list(hops["k_g_true"][:3]) == [2401.7, 4420.0, 4420.0]
    assert hops["apex_m"][:3].notna().all()
    for name in ("estimates.csv", "samples.csv", "timing.csv", "events.csv", "run.json"):
        assert (out / name).is_file()
    assert (out / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["hops_complete"] == 3 and summary["stop"] == "done"
    assert summary["trip_timing"] is None  # lockstep: nothing to say about timing
    # lockstep: the estimator and the log in this process, nothing ever waits for them
    assert summary["estimator_backlog_peak_bytes"] == summary["log_backlog_peak_bytes"] == 0
    assert len(list(can.LogReader(str(log)))) == summary["frames"]
    man = json.loads(Path(f"{log}.json").read_text())
    assert man["schema"] == "hasta-run/1" and man["scenario"]["seed"] == 3
    assert (tmp_path / "apex.npz").is_file()  # built once, loaded next time
    # replay: the same estimates and choices, bit for bit (CSV text included)
    rep = tmp_path / "replay"
    assert main(["replay", str(log), "--out", str(rep)]) == 0
    text = capsys.readouterr().out
    assert "3 stance summaries, 3 estimated" in text
    online = pd.read_csv(out / "estimates.csv").drop(columns=["hop", "t_applied_s"])
    assert pd.read_csv(rep / "estimates.csv").equals(online)
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind


BAD = [
    (["--ground", "4420"], "--ground must be KG,DG"),
    (["--ground", "4420,-3"], "d_g must be a positive number"),
    (["--switch-to", "3000,30"], "--switch-to and --at-hop go together"),
    (["--switch-to", "3000,30", "--at-hop", "9"], "--at-hop 9 is after the last hop"),
    (["--interface", "socketcan"], "--interface is for --backend can only"),
    (["--k-l", "4000"], "--k-l 4000 must be one of the settings"),
    (["--settings", "3351,abc"], "--settings: expected 'a,b,c'"),
    (["--hops", "0"], "--hops: must be between"),
    (["--E-in", "-1"], "--E-in: must be greater than 0"),
    (["--E-in", "80"], "outside what the table reaches"),
    (["--clock", "sometimes"], "invalid choice"),
    (["--rt-priority", "100"], "--rt-priority: must be between 0 and 99"),
    (["--rt-priority", "nan"], "--rt-priority: expected an integer"),
    (["--plant", "inline"], "--plant is for --clock realtime only"),
    (["--robot-rt-priority", "40"], "--robot-rt-priority is for --clock realtime only"),
    (["--robot-rt-priority", "99", "--clock", "realtime"], "must be between 0 and 98"),
    (["--plant", "elsewhere", "--clock", "realtime"], "invalid choice"),
    (["--cpus", "zero", "--clock", "realtime"], "a CPU list is like 0 or 0,1 or 0-3"),
    (["--cpus", "4096", "--clock", "realtime"], "CPU 4096 is not available to this process"),
    (["--log", "{tmp}/run.csv"], "the log must be .blf, .asc, .log"),
    (["--log", "{tmp}/missing/run.blf"], "does not exist"),
    (["--apex-table", "{tmp}/missing/a.npz"], "does not exist"),
]


@pytest.mark.parametrize("extra, message", BAD, ids=[m for _, m in BAD])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, capsys, extra, message):
    extra = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    base = {"--hops": "3", "--log": str(tmp_path / "run.blf"), "--out": str(tmp_path / "out")}
    args = ["run", "--backend", "sim"]
    for k, v in base.items():
        if k not in extra:
            args += [k, v]
    assert main(args + extra) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--ground", "4420,35"], "--ground is for the simulated robot only"),
        (["--seed", "1"], "--seed is for the simulated robot only"),
        (["--ideal-robot"], "--ideal-robot is for the simulated robot only"),
        (["--plant", "inline"], "--plant is for the simulated robot only"),
        (["--robot-rt-priority", "40"], "--robot-rt-priority is for the simulated robot only"),
        (["--clock", "lockstep"], "--clock lockstep needs the simulated robot"),
        ([], "no CAN interface configured"),
        (["--interface", "nosuchadapter"], "unknown CAN interface"),
        (["--interface", "socketcan", "--channel", "nocan7"], "cannot open CAN bus socketcan"),
    ],
)
def test_backend_can_without_a_bus_is_one_line_and_exit_2(
    tmp_path, capsys, monkeypatch, extra, message
):
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.chdir(tmp_path)
    log, out = tmp_path / "run.blf", tmp_path / "out"
    args = ["run", "--backend", "can", "--hops", "2", "--no-select"]
    assert main([*args, *extra, "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not log.exists() and not out.exists()


def test_replay_errors_are_one_line(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "none.blf"), "--out", str(tmp_path / "o")]) == 2
    assert "no such log file" in capsys.readouterr().err
    log = tmp_path / "x.blf"
    with can.Logger(str(log)) as w:
        w.on_message_received(can.Message(arbitration_id=0x30, data=b"\0" * 8))
    assert main(["replay", str(log), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no run manifest x.blf.json" in err


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_makes_a_safe_stop_with_a_complete_log_and_nothing_in_out(tmp_path, sig, status):
    from firmware_bridge.canlog import decode_log

    out, log = tmp_path / "out", tmp_path / "run.blf"
    args = ["run", "--backend", "sim", "--hops", "100000", "--no-select"]
    proc = subprocess.Popen(
        [sys.executable, "-c", HASTA, *args, "--log", str(log), "--out", str(out)],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + PATIENCE_S
    while not list(tmp_path.glob(".run.tmp-*.blf")):  # the run has started logging
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(1.0)
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=PATIENCE_S)
    assert proc.returncode == status, err
    assert f"hasta run: {sig.name} after" in err and "safe stop" in err
    assert not out.exists() and not list(tmp_path.glob(".out*"))  # nothing in --out
    assert not list(tmp_path.glob(".run.tmp-*"))
    assert Path(f"{log}.json").is_file()
    dec = decode_log(log)  # the log is whole and ends with the safe stop
    assert len(dec.samples) > 100
    assert (dec.frames["error"] == "").all()
    assert dec.heartbeat["mode"].iloc[-1] == 3 and int(dec.heartbeat["safe_reason"].iloc[-1]) == 15
    motor = dec.motor
    assert motor[motor["kind"] == "moteus_command"]["mode"].iloc[-1] == 0  # stop
    assert motor[motor["kind"] == "moteus_reply"]["mode"].iloc[-1] == 0  # stopped
