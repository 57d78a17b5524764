"""The timing at a real-time run's timing fault: the loop's own work, the loop held by the
kernel (waiting on the run queue) or from outside (the whole machine held), or a node (the
simulated robot) late with the control loop on time (firmware_bridge.trip_timing)."""

import math
import os
from types import SimpleNamespace

import pytest

from firmware_bridge.controller import TIMING_COLUMNS, ControllerConfig
from firmware_bridge.safety import SafeReason, SafetyLatch
from firmware_bridge.trip_timing import WINDOW_S, trip_timing


def _controller(
    reason,
    t_trip,
    lateness,
    *,
    lockstep=False,
    compute=lambda t: 1e-4,
    cpu=None,
    queued=lambda t: 0.0,
):
    """A controller after its run: a 1 kHz loop whose wake-ups were ``lateness(now)`` late
    (``queued(now)`` of it waiting on the run queue) and whose steps took ``compute(now)`` of
    wall time, ``cpu(now)`` of CPU (default: all of it), tripped with ``reason`` at
    ``t_trip`` (None: no trip)."""
    cpu = compute if cpu is None else cpu
    latch = SafetyLatch()
    if reason is not None:
        latch.trip(reason, t_trip, "detail")
    timing = []
    for k in range(1, 3000):
        t_sched = k * 1e-3
        late = lateness(t_sched)
        now = t_sched + late
        row = {
            "t_sched_s": t_sched,
            "t_wake_s": now,
            "lateness_s": late,
            "period_s": math.nan,
            "compute_s": compute(t_sched),
            "moteus_rtt_s": math.nan,
            "phase": "flight",
            "compute_cpu_s": cpu(t_sched),
            "queued_s": queued(t_sched),
        }
        timing.append(tuple(row[c] for c in TIMING_COLUMNS))
    return SimpleNamespace(
        latch=latch,
        timing=timing,
        config=ControllerConfig(),
        clock=SimpleNamespace(lockstep=lockstep),
    )


def test_a_loop_held_as_long_as_the_fault_is_the_machine():
    # the loop's wake-up at 2.000 s came 21 ms late; the Pico sample it found was 21.5 ms old
    ctl = _controller(
        SafeReason.PICO_LATE, 2.0215, lambda t: 0.021 if abs(t - 2.0) < 1e-9 else 5e-5
    )
    tt = trip_timing(ctl, simulated=True, robot_behind_s=0.0228)
    assert tt.cause == "machine" and tt.reason == "pico_late" and tt.loop_busy_s == 1e-4
    assert tt.bound_s == ControllerConfig().safety.pico_max_age_s
    assert tt.loop_held_s == pytest.approx(0.021)
    assert "whole machine was held" in tt.sentence() and "22.8 ms behind" in tt.sentence()
    assert "neither running nor waiting to run" in tt.sentence()
    assert tt.to_json()["cause"] == "machine" and tt.loop_queued_s == 0.0


def test_a_loop_held_on_the_run_queue_is_the_kernel():
    # the same hold, but the loop waited those 21 ms runnable: the kernel ran something else
    hold = lambda t: 0.021 if abs(t - 2.0) < 1e-9 else 5e-5  # noqa: E731
    ctl = _controller(SafeReason.PICO_LATE, 2.0215, hold, queued=hold)
    tt = trip_timing(ctl, simulated=True, robot_behind_s=0.0228)
    assert tt.cause == "kernel" and tt.loop_queued_s == pytest.approx(0.021)
    assert "waited 21.0 ms to run" in tt.sentence() and "sched_rt_runtime_us" in tt.sentence()
    # a short wait on the queue within a longer hold from outside: the machine
    ctl = _controller(SafeReason.PICO_LATE, 2.0215, hold, queued=lambda t: 0.002)
    assert trip_timing(ctl, simulated=True).cause == "machine"
    # where the system does not tell (NaN), a hold is the machine's as before
    ctl = _controller(SafeReason.PICO_LATE, 2.0215, hold, queued=lambda t: math.nan)
    tt = trip_timing(ctl, simulated=True)
    assert tt.cause == "machine" and math.isnan(tt.loop_queued_s)


def test_a_loop_on_time_is_the_node():
    ctl = _controller(SafeReason.PICO_LATE, 2.0215, lambda t: 3e-4 if t > 1.95 else 5e-5)
    tt = trip_timing(ctl, simulated=True, robot_behind_s=0.0275)
    assert tt.cause == "node" and tt.loop_held_s == pytest.approx(3e-4)
    assert "fell behind real time" in tt.sentence() and "27.5 ms" in tt.sentence()
    hw = trip_timing(ctl, simulated=False)
    assert hw.cause == "node" and "the node, or the bus" in hw.sentence()
    assert math.isnan(hw.robot_behind_s)


def test_the_bound_is_the_fault_s_and_only_the_window_before_it_counts():
    # a 6 ms hold: half the 10 ms moteus reply timeout or more (the machine), under half
    # the 20 ms Pico bound (a node)
    held = lambda t: 0.006 if abs(t - 2.0) < 1e-9 else 5e-5  # noqa: E731
    moteus = trip_timing(_controller(SafeReason.MOTEUS_NO_REPLY, 2.008, held), simulated=True)
    assert moteus.cause == "machine" and moteus.bound_s == ControllerConfig().reply_timeout_s
    pico = trip_timing(_controller(SafeReason.PICO_SILENT, 2.008, held), simulated=True)
    assert pico.cause == "node"
    # a hold longer before the fault than WINDOW_S, or after it, does not count
    long_ago = lambda t: 0.030 if abs(t - 1.5) < 1e-9 else 5e-5  # noqa: E731
    assert 2.5 - 1.5 > WINDOW_S
    old = trip_timing(_controller(SafeReason.PICO_LATE, 2.5, long_ago), simulated=True)
    assert old.cause == "node" and old.loop_held_s == pytest.approx(5e-5)
    after = trip_timing(_controller(SafeReason.PICO_LATE, 1.49, long_ago), simulated=True)
    assert after.cause == "node"


def test_a_long_step_of_the_loop_itself_is_the_loop():
    """The loop's own step of 25 ms of CPU makes its next wake-up late too: that is the loop,
    not a held machine; a step as long in wall time but not in CPU time was held."""
    ctl = _controller(
        SafeReason.PICO_SILENT,
        2.03,
        lambda t: 0.024 if abs(t - 2.001) < 1e-9 else 5e-5,
        compute=lambda t: 0.025 if abs(t - 2.0) < 1e-9 else 1e-4,
    )
    tt = trip_timing(ctl, simulated=True, robot_behind_s=0.003)
    assert tt.cause == "loop" and tt.loop_busy_s == pytest.approx(0.025)
    assert "a step of the control loop itself took 25.0 ms of CPU" in tt.sentence()
    # the same step held (its wall time 25 ms, its CPU 0.1 ms): the machine
    held = _controller(
        SafeReason.PICO_SILENT,
        2.03,
        lambda t: 0.024 if abs(t - 2.001) < 1e-9 else 5e-5,
        compute=lambda t: 0.025 if abs(t - 2.0) < 1e-9 else 1e-4,
        cpu=lambda t: 1e-4,
    )
    tt = trip_timing(held, simulated=True)
    assert tt.cause == "machine" and tt.loop_held_s == pytest.approx(0.0249)


@pytest.mark.parametrize(
    "reason, lockstep",
    [(None, False), (SafeReason.MOTEUS_FAULT, False), (SafeReason.SHUTDOWN, False),
     (SafeReason.PICO_LATE, True)],
)  # fmt: skip
def test_nothing_to_say_without_a_real_time_timing_fault(reason, lockstep):
    ctl = _controller(reason, 2.0, lambda t: 0.05, lockstep=lockstep)
    assert trip_timing(ctl, simulated=True) is None


RUN = "import sys; from hasta_ctrl.cli import main; sys.exit(main(sys.argv[1:]))"


def _robot_child(proc, timeout_s: float = 60.0, *, marks=(b"firmware_bridge.sim.serve",)):
    """The simulated robot's process (the child whose command line holds every one of
    ``marks``) among the children of ``proc`` (a ``Popen``), once it runs; None if ``proc``
    ends first."""
    import time
    from pathlib import Path

    pid = proc.pid
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except OSError:
            return None  # the run ended
        for kid in kids:
            try:
                cmdline = Path(f"/proc/{kid}/cmdline").read_bytes()
                if all(m in cmdline for m in marks):
                    return int(kid)
            except OSError:
                continue
        time.sleep(0.05)
    return None


#: ``hasta run``'s one-CPU arrangement on the first CPU this process may use.
_CPU = min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 0
ONE_CPU = ("--cpus", str(_CPU), "--plant", "inline")
ONE_CPU += ("--robot-rt-priority", "40")


def _disturbed_run(tmp_path, disturb, *, hops: int = 40, args=()):
    """``hasta run --clock realtime`` (``--hops hops``, and ``args``) in a process of its own,
    ``disturb(proc)`` called once its robot's process runs (``proc``: the ``Popen``); (exit
    code, stdout, stderr, summary). ``disturb`` returning False: the run ended before it could
    act (then None)."""
    import json
    import subprocess
    import sys

    tmp_path.mkdir(parents=True, exist_ok=True)
    out, log = tmp_path / "out", tmp_path / "run.blf"
    cmd = [sys.executable, "-c", RUN, "run", "--backend", "sim", "--clock", "realtime"]
    cmd += ["--hops", str(hops), "--apex-grid", "5", "--log", str(log), "--out", str(out)]
    cmd += list(args)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _robot_child(p) is not None, p.communicate(timeout=60)
        acted = disturb(p)
        stdout, stderr = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if acted is False:
        return None
    return p.returncode, stdout, stderr, json.loads((out / "summary.json").read_text())


def _held_run(tmp_path, *, hold_controller: bool, hold_s: float = 0.06):
    """:func:`_disturbed_run` with its robot's process (and, with ``hold_controller``, the
    controller's too: the machine held) stopped for ``hold_s`` 2.5 s after the robot started
    (SIGSTOP, SIGCONT); (exit code, stdout, summary) or None when the run ended before the
    hold."""
    import os
    import signal
    import time

    def hold(p):
        time.sleep(2.5)
        held = [_robot_child(p)] + ([p.pid] if hold_controller else [])
        try:
            for pid in held:
                os.kill(pid, signal.SIGSTOP)
            time.sleep(hold_s)
        except (ProcessLookupError, TypeError):  # gone (or never seen): the run ended
            return False
        finally:
            for pid in held:
                try:
                    os.kill(pid, signal.SIGCONT)
                except (ProcessLookupError, TypeError):
                    pass
        return True

    got = _disturbed_run(tmp_path, hold)
    return None if got is None else (got[0], got[1], got[3])


@pytest.mark.parametrize("hold_controller", [True, False])
def test_hasta_run_tells_a_held_machine_from_a_robot_behind(tmp_path, hold_controller):
    """The real arrangement, held from outside: the controller's process and the robot's
    stopped for 60 ms (the machine held) trip with the loop held 60 ms: "machine"; the
    robot's alone: the loop on time, the robot 60 ms behind: "node" (or, when the robot then
    catches up on the loop's CPU at the loop's priority, the loop waiting behind it:
    "kernel"; never "machine"). ``hasta run`` says so.
    An attempt whose trip is not the hold's (the run tripped by itself first, or the hold
    came before the hopping began and nothing tripped) is made again."""
    seen = []
    for attempt in range(4):
        got = _held_run(tmp_path / str(attempt), hold_controller=hold_controller)
        tt = None if got is None else got[2]["trip_timing"]
        ours = tt is not None and tt["robot_behind_s"] >= 0.05  # the robot was stopped 60 ms
        if hold_controller:
            ours = ours and tt["loop_held_s"] >= 0.05  # and the loop with it
        if ours:
            break
        seen.append(None if got is None else got[2]["safe_state"])
    else:
        pytest.fail(f"no attempt tripped on the hold: {seen}")
    code, stdout, summary = got
    assert code == 1, summary["safe_state"]
    assert tt["reason"] in ("pico_silent", "pico_late", "moteus_no_reply", "esp32_silent")
    assert tt["simulated"]
    if hold_controller:
        assert tt["cause"] == "machine"
        assert "the whole machine was held" in stdout
    else:
        # the loop on time ("node"), or behind the robot catching up at the loop's own
        # priority on the loop's CPU ("kernel": SCHED_FIFO does not preempt its equal); never
        # held from outside
        assert tt["cause"] in ("node", "kernel"), tt
        if tt["cause"] == "node":
            assert tt["loop_held_s"] < 0.5 * tt["bound_s"]
            assert "the simulated robot fell behind real time" in stdout
        else:
            assert tt["loop_queued_s"] >= 0.5 * tt["bound_s"] and "waited" in stdout
    assert "timing at the trip" in stdout


def test_an_estimator_starved_of_the_cpu_does_not_hold_the_loop(tmp_path):
    """The estimator's process stopped for 4 s (as starved by the real-time threads on its
    CPU; its socket's buffer lasts about 2 s of samples) while ``hasta run --clock realtime``
    hops in the one-CPU arrangement (where that starving happens; on two CPUs the estimator's
    catching up afterwards takes the second CPU from the robot): the loop goes on (the
    samples wait in the outbox, ``estimator_backlog_peak_bytes`` > 0) and the estimator, once
    it runs again, gets every sample: the run's estimates are the replay's. A run that
    tripped by itself before the stop, or with the loop held (``pico_late`` etc. on a busy
    machine), is run again; one that tripped with the loop on time (the robot behind real time
    on a busy host) still shows the loop was not held."""
    import os
    import signal
    import time

    import pandas as pd

    from firmware_bridge.replay import replay_log

    def starve(p):
        marks = (b"firmware_bridge.worker\0", b"--nice\x0010\0")
        est = _robot_child(p, marks=marks)
        assert est is not None
        time.sleep(1.0)  # the robot runs: the hopping has begun
        os.kill(est, signal.SIGSTOP)
        try:
            time.sleep(4.0)
        finally:
            os.kill(est, signal.SIGCONT)

    seen = []
    for attempt in range(4):
        out, log = tmp_path / str(attempt) / "out", tmp_path / str(attempt) / "run.blf"
        code, stdout, stderr, summary = _disturbed_run(
            tmp_path / str(attempt), starve, hops=30, args=ONE_CPU
        )
        tt = summary["trip_timing"]
        # the stop came while the loop ran (the socket's buffer filled), and the run went to
        # its end or tripped only because the robot fell behind with the loop on time (a busy
        # host): the loop was not held; a blocking send held it (a trip, the cause 'machine'
        # or, once it could go on, 'loop')
        if summary["estimator_backlog_peak_bytes"] > 0 and (
            summary["stop"] == "done" or (tt is not None and tt["cause"] == "node")
        ):
            break
        seen.append((summary["safe_state"], tt, summary["estimator_backlog_peak_bytes"]))
    else:
        pytest.fail(f"no attempt was conclusive: {seen}")
    assert code == (0 if summary["stop"] == "done" else 1), stderr
    assert "processes behind the loop" in stdout and "the estimator's" in stdout
    got = pd.read_csv(out / "estimates.csv")
    want = replay_log(log).estimates
    assert len(got) == len(want) >= 5  # every sample reached the estimator
    for col in ("k_g", "d_g", "status"):
        assert list(got[col]) == list(want[col])


HOG = """import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
t = time.monotonic()
while time.monotonic() - t < float(sys.argv[2]):
    pass
"""


def test_hasta_run_tells_a_loop_the_kernel_held_on_its_run_queue(tmp_path):
    """The one-CPU arrangement (``--cpus C --plant inline --robot-rt-priority 40``, the loop
    at ``SCHED_FIFO`` 50) with a thread of higher priority (``SCHED_FIFO`` 60) busy for 60 ms
    on that CPU: the loop waits on the run queue that long (``queued_s``) and the trip is the
    kernel's, not the machine's. An attempt whose trip is not the hold's is made again."""
    import os
    import subprocess
    import sys
    import time

    import pandas as pd

    if not hasattr(os, "sched_setscheduler"):
        pytest.skip("no real-time scheduling on this system")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("SCHED_FIFO is not permitted here (CAP_SYS_NICE)")
    cpu = min(os.sched_getaffinity(0))

    def hog(p):
        time.sleep(2.5)
        subprocess.run([sys.executable, "-c", HOG, str(cpu), "0.06"], check=True)

    args = ONE_CPU
    seen = []
    for attempt in range(4):
        out = tmp_path / str(attempt) / "out"
        code, stdout, _, summary = _disturbed_run(tmp_path / str(attempt), hog, args=args)
        tt = summary["trip_timing"]
        if tt is not None and tt["loop_queued_s"] >= 0.05:  # the hog's 60 ms
            break
        seen.append(summary["safe_state"])
    else:
        pytest.fail(f"no attempt tripped on the hold: {seen}")
    assert code == 1, summary["safe_state"]
    assert tt["cause"] == "kernel" and tt["loop_held_s"] >= 0.05
    assert "waited" in stdout and "to run just before it" in stdout
    timing = pd.read_csv(out / "timing.csv")
    assert "queued_s" in timing.columns and timing["queued_s"].max() >= 0.05
