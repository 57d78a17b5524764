"""The real-time loop's processes: the worker process (calls, results, errors, the end), the
estimator in its own process (the same summaries as in this one), the physics in its own
process (the same states as in this one), real-time scheduling, and a real-time run whose
estimates equal the in-process estimator's on the same samples. Behaviour only, never how
long anything took."""

from __future__ import annotations

import inspect
import json
import math
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.adapters import EstimatorAdapter, ProcessEstimator
from firmware_bridge.clock import cpu_affinity, parse_cpus, realtime_scheduling
from firmware_bridge.session import RunSpec, estimator_config, run_session, session_trip_timing
from firmware_bridge.sim.plant_physics import PlantPhysics
from firmware_bridge.sim.robot import ProcessPhysics
from firmware_bridge.worker import WorkerError, WorkerProcess
from hasta_ctrl.params import HopParams

HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)


@pytest.fixture(autouse=True)
def importable_here(monkeypatch):
    """The workers import this module's classes by name (pickled by reference)."""
    here = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([here, os.environ.get("PYTHONPATH", "")]))


class Counter:
    """A worker's object for the tests: calls are recorded in order."""

    def __init__(self, start: int):
        self.n = start
        self.seen: list = []

    def add(self, k: int) -> int:
        self.n += k
        self.seen.append(k)
        return self.n

    def quiet(self, k: int) -> None:
        self.seen.append(k)

    def fail(self) -> None:
        raise ZeroDivisionError("on purpose")

    def pid(self) -> int:
        return os.getpid()

    def history(self) -> list:
        return list(self.seen)


class Broken:
    def __init__(self):
        raise ValueError("cannot build this")


def test_worker_results_come_back_in_call_order_and_close_gives_the_final_value():
    w = WorkerProcess(Counter, 10)
    try:
        assert w.call_wait("pid") != os.getpid()  # another process
        w.mark_cpu()  # the CPU account starts here
        for k in range(1, 6):
            w.call("add", k)
        w.call("quiet", 99)  # None: no result message
        got = []
        while len(got) < 5:
            got += w.results(wait_s=5.0)
        assert got == [("add", 10 + k * (k + 1) // 2) for k in range(1, 6)]
    finally:
        final = w.close("history")
    assert final == [1, 2, 3, 4, 5, 99]
    assert w.closed and math.isfinite(w.cpu_s) and w.cpu_s >= 0
    with pytest.raises(WorkerError, match="closed"):
        w.call("add", 1)


def test_a_failing_call_is_raised_once_and_the_calls_after_it_are_dropped():
    w = WorkerProcess(Counter, 0)
    try:
        w.call("add", 1)
        w.call("fail")
        w.call("add", 2)  # dropped: the object's state is unknown after a failure
        got = []
        with pytest.raises(WorkerError, match="ZeroDivisionError: on purpose"):
            for _ in range(100):
                got += w.results(wait_s=0.1)
        got += w.results()  # reported once; what came before it is kept
        assert got == [("add", 1)]
        assert w.results(wait_s=0.3) == []  # the call after the failure was dropped
    finally:
        assert w.close("history") is None  # the object failed: no final value


def test_calls_to_a_stopped_worker_wait_in_the_outbox_and_arrive_in_order():
    """A worker that gets no CPU (here stopped with SIGSTOP) never holds the caller: what its
    socket does not take waits in the outbox, and arrives whole and in order once it runs."""
    import signal

    w = WorkerProcess(Counter, 0)
    chunk = "x" * 4096
    calls = 4000  # some 16 MB: far more than a socket's buffer
    done = threading.Event()

    def send_all():
        for k in range(calls):
            w.call("quiet", (k, chunk))
        done.set()

    os.kill(w.pid, signal.SIGSTOP)
    try:
        sender = threading.Thread(target=send_all, daemon=True)
        sender.start()
        sender.join(60.0)  # a guard against the old blocking send, not a timing
        assert done.is_set(), "a call waited for the stopped worker"
        assert w.backlog_bytes > 1 << 20  # most of it still in the outbox
        assert w.backlog_peak_bytes >= w.backlog_bytes
        assert w.results() == []  # and asking for results does not wait either
    finally:
        os.kill(w.pid, signal.SIGCONT)
    final = w.close("history")  # sends the rest, then the worker's answer
    assert final == [(k, chunk) for k in range(calls)]
    assert w.backlog_bytes == 0


def test_a_worker_that_does_not_keep_up_is_an_error_past_the_outbox_limit():
    import signal

    w = WorkerProcess(Counter, 0, max_backlog_bytes=1 << 20)
    os.kill(w.pid, signal.SIGSTOP)
    try:
        with pytest.raises(WorkerError, match="does not keep up: .* MB of calls wait"):
            for _ in range(10_000):
                w.call("quiet", "y" * 4096)
    finally:
        os.kill(w.pid, signal.SIGCONT)
        w.close()


def test_a_worker_that_cannot_start_says_why():
    with pytest.raises(WorkerError, match="ValueError: cannot build this"):
        WorkerProcess(Broken)


def test_a_worker_whose_process_died_is_an_error_not_a_hang():
    w = WorkerProcess(Counter, 0)
    os.kill(w.pid, 9)
    with pytest.raises(WorkerError, match="ended"):
        for _ in range(100):
            w.results(wait_s=0.1)
    w.close()


def _lockstep_samples(hops=6, **kw):
    spec = RunSpec(backend="sim", clock="lockstep", hops=hops, apex_grid=5, **kw)
    s = run_session(spec, None, handle_signals=False)
    return spec, s.controller.sensor_log.rows


def test_the_estimator_in_its_own_process_gives_the_same_summaries(monkeypatch):
    spec, samples = _lockstep_samples(select=False)
    local = EstimatorAdapter(estimator_config(spec))
    want = [r for r in map(local.update, samples) if r is not None]
    assert len(want) >= 5
    remote = ProcessEstimator(estimator_config(spec), batch=7)
    got = []
    for s in samples:
        assert remote.update(s) is None
        got += remote.poll()
    got += remote.close()
    assert got == want  # every number, in order
    assert remote.skipped == local.skipped
    assert remote.leg_changes == local.leg_changes
    assert remote.poll() == [] and remote.close() == []  # closed: nothing more, no error


def test_the_estimators_warm_up_leaves_it_untouched():
    spec, samples = _lockstep_samples(hops=4, select=False)
    warmed = EstimatorAdapter(estimator_config(spec))
    assert warmed.warm() >= 1  # its throwaway twin summarized stances
    assert warmed.estimator.estimates == [] and warmed.leg_changes == []
    fresh = EstimatorAdapter(estimator_config(spec))
    for s in samples:
        assert warmed.update(s) == fresh.update(s)


def test_a_failing_estimator_process_is_raised_by_poll():
    spec, samples = _lockstep_samples(hops=2, select=False)
    remote = ProcessEstimator(estimator_config(spec), leg_update="tick")
    remote.update(samples[0])
    bad = {**samples[0].__dict__, "t": samples[0].t + 1e-3, "leg_compression_m": "x"}
    remote.update(type(samples[0])(**bad))  # the estimator cannot take it
    remote._flush()
    with pytest.raises(RuntimeError, match="the estimator failed"):
        for _ in range(100):
            remote.poll()
            threading.Event().wait(0.05)
    remote.close()


def test_the_physics_in_its_own_process_follows_the_same_states():
    local = PlantPhysics(HP, physics="robot")
    remote = ProcessPhysics(PlantPhysics, HP, physics="robot")
    try:
        assert remote.t == local.t and remote.running == local.running
        ev_local, ev_remote = [], []
        for phys in (local, remote):
            phys.retract()  # the drop
        for k in range(1, 400):
            t = k * 1e-3
            if k == 150:  # a release, then a leg change, as the robot would send them
                local.release()
                remote.release()
            if k == 300:
                local.set_leg(k_l=3351.0)
                remote.set_leg(k_l=3351.0)
            ev_local += local.advance_to(t)
            ev_remote += remote.advance_to(t)
            assert remote.wait_until(t, 30.0)
            ev_remote += remote.take_events()
            assert remote.state() == local.state()
            assert remote.running == local.running
        assert ev_remote == ev_local and len(ev_local) >= 1
    finally:
        truth = remote.close()
    assert json.dumps(truth.to_json()) == json.dumps(local.finish().to_json())  # NaN-safe


def test_realtime_scheduling_is_asked_for_and_given_back():
    with pytest.raises(ValueError, match="0..99"):
        realtime_scheduling(100)
    with realtime_scheduling(0) as how:
        assert how.startswith("normal")
    before = os.sched_getscheduler(0)
    seen = {}
    with realtime_scheduling(20) as how:
        if how == "SCHED_FIFO 20":
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            th = threading.Thread(target=lambda: seen.update(p=os.sched_getscheduler(0)))
            th.start()
            th.join()
            assert seen["p"] == os.SCHED_FIFO  # a thread started inside inherits it
        else:
            assert how.startswith("normal (") and os.sched_getscheduler(0) == before
    assert os.sched_getscheduler(0) == before


def test_cpu_sets_are_parsed_or_refused():
    assert parse_cpus("0") == (0,)
    assert parse_cpus("3,1,1") == (1, 3)
    assert parse_cpus("0-2,5") == (0, 1, 2, 5)
    assert parse_cpus([2, 0]) == (0, 2)
    for bad in ("", "a", "2-1", "-1", "0,,1", [], [-1], [True], 1.5):
        with pytest.raises(ValueError, match="CPU"):
            parse_cpus(bad)
    with pytest.raises(ValueError, match="CPU"):
        RunSpec(cpus="x")
    with pytest.raises(ValueError, match="plant must be"):
        RunSpec(plant="thread")
    with pytest.raises(ValueError, match="robot_rt_priority must be"):
        RunSpec(robot_rt_priority=99)
    assert RunSpec(cpus="1,0").cpus == (0, 1)


def test_cpu_affinity_is_asked_for_inherited_and_given_back():
    import subprocess
    import sys

    before = os.sched_getaffinity(0)
    one = min(before)
    with cpu_affinity(None) as how:
        assert how.startswith("the CPUs the system gives") and os.sched_getaffinity(0) == before
    seen = {}
    with cpu_affinity([one]) as how:
        assert how == f"CPU {one}" and os.sched_getaffinity(0) == {one}
        th = threading.Thread(target=lambda: seen.update(t=os.sched_getaffinity(0)))
        th.start()
        th.join()
        child = subprocess.run(
            [sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
            capture_output=True,
            text=True,
            check=True,
        )
    assert seen["t"] == {one}  # a thread started inside inherits it
    assert child.stdout.strip() == f"[{one}]"  # and a process
    assert os.sched_getaffinity(0) == before
    with pytest.raises(ValueError, match="CPU 4096 is not available"):
        cpu_affinity([4096]).__enter__()
    assert os.sched_getaffinity(0) == before


# Safe states a real-time run can reach only by being late (this shared virtual machine stops
# everything for ~20 ms now and then, the Pico's limit): such a run is run again, at most
# twice; any other safe state fails the test at once.
TIMING_TRIPS = {"pico_late", "pico_silent", "arduino_silent", "esp32_silent", "moteus_no_reply"}


def realtime_session(spec, tmp_path, attempts: int = 5):
    """``run_session(spec)`` in real time, again after a safe state of :data:`TIMING_TRIPS`;
    the session and its log's path. Every attempt late: the test fails, naming the trips."""
    seen = []
    for i in range(attempts):
        log = tmp_path / f"run{i}.blf"
        s = run_session(spec, log, handle_signals=False)
        trips = [st.reason.label for st in s.controller.latch.history]
        trips = [t for t in trips if t != "shutdown"]
        if not set(trips) & TIMING_TRIPS:
            return s, log
        seen.append(trips)
    pytest.fail(f"every real-time attempt was late: {seen}")


ARRANGEMENTS = {
    "default": {},
    # everything on one CPU, the plant in the robot's bus thread, the robot below the loop
    "one-cpu-inline": {"cpus": (min(os.sched_getaffinity(0)),), "plant": "inline"},
}


@pytest.mark.parametrize("arrangement", ARRANGEMENTS, ids=list(ARRANGEMENTS))
def test_a_realtime_run_estimates_exactly_what_the_estimator_gives_on_its_samples(
    tmp_path, arrangement
):
    """The run's summaries are the in-process estimator's on the run's own samples and
    reported tendon switches (as its log holds them: ``hasta replay``), and with the switches'
    times the estimates are near the truth (4420, 35.2): the robot's commands act a sample or
    more after the sample they are decided on, which the robot's schedule would miss. The
    same with the plant in the robot's bus thread, the whole run on one CPU: a command acts at
    the plant's time, the last sample's (no sample is stale). A run the machine made late
    (:data:`TIMING_TRIPS`) is run again."""
    from firmware_bridge.replay import replay_log
    from firmware_bridge.session import SIM_PIPELINE_TICKS, tendon_lag_samples

    kw = ARRANGEMENTS[arrangement]
    if kw:
        kw = {**kw, "robot_rt_priority": 40}
    spec = RunSpec(backend="sim", clock="realtime", hops=8, apex_grid=5, **kw)
    assert estimator_config(spec).tendon_reports
    inline = spec.plant == "inline"
    assert tendon_lag_samples(spec) == (0 if inline else SIM_PIPELINE_TICKS)
    mask = os.sched_getaffinity(0)
    s, log = realtime_session(spec, tmp_path)
    assert os.sched_getaffinity(0) == mask  # given back
    assert s.scheduling.startswith(("SCHED_FIFO", "normal ("))
    assert s.placement == (
        f"CPU {spec.cpus[0]}" if inline else "the CPUs the system gives (not pinned)"
    )
    assert math.isfinite(s.estimator_cpu_s) and math.isfinite(s.robot_cpu_s)
    assert s.robot_ticks > 1000 and 0 <= s.robot_stale_ticks <= s.robot_ticks
    assert 0 <= s.robot_late_ticks <= s.robot_ticks and s.robot_max_tick_lateness_s >= 0
    if inline:
        assert s.robot_stale_ticks == 0  # the bus thread waits for its own plant
    assert 0 <= s.robot_leg_forecast_hits <= s.robot_leg_updates
    # the timing at a trip is told for the timing faults only (firmware_bridge.trip_timing)
    state, tt = s.controller.latch.state, session_trip_timing(s)
    timing_faults = {"pico_silent", "pico_late", "arduino_silent", "esp32_silent"}
    timing_faults.add("moteus_no_reply")
    assert (tt is not None) == (state is not None and state.reason.label in timing_faults)
    if tt is not None:
        assert tt.simulated and tt.cause in ("machine", "node") and tt.bound_s > 0
    if not any(e["kind"] == "stiffness" for e in s.controller.events):
        assert s.robot_leg_forecast_hits == 0  # the bellows never moved: nothing foreseen
    rows = s.controller.estimates
    assert len(rows) >= 5, s.controller.events
    want = replay_log(log).estimates
    assert len(rows) <= len(want)
    # the summaries the run had received by its end, in order, each the in-process estimator's
    for row, (_, est) in zip(rows, want.iterrows(), strict=False):
        assert (row["k_g"], row["d_g"], row["status"]) == (est.k_g, est.d_g, est.status)
    ok = [r for r in rows[1:] if r["status"] == "ok"]  # from the 2nd stance on
    assert len(ok) >= 4
    assert np.median([abs(r["k_g"] / 4420 - 1) for r in ok]) < 0.03
    assert np.median([abs(r["d_g"] / 35.2 - 1) for r in ok]) < 0.10


def test_a_failed_estimator_leaves_the_run_going_at_its_stiffness(monkeypatch):
    import firmware_bridge.adapters as adapters

    class FailingLater(adapters.EstimatorAdapter):
        """In-process, with the seam of an estimator of its own process whose process fails
        at the 300th period."""

        polls = 0

        def update(self, sample):
            return None  # its summaries would come through poll()

        def poll(self):
            FailingLater.polls += 1
            if FailingLater.polls >= 300:
                raise RuntimeError("the estimator failed: its process ended unexpectedly")
            return []

    monkeypatch.setattr(adapters, "EstimatorAdapter", FailingLater)
    spec = RunSpec(backend="sim", clock="lockstep", hops=4, apex_grid=5)
    s = run_session(spec, None, handle_signals=False)
    ev = [e for e in s.controller.events if e["kind"] == "estimator"]
    assert len(ev) == 1 and "its process ended" in ev[0]["detail"]
    assert "stays at 4279 N/m" in ev[0]["detail"]
    assert sum(h.complete for h in s.controller.hops) >= 4  # the run went on
    assert s.controller.stop_reason == "done"


def test_the_frame_log_written_by_its_own_process_holds_every_frame_in_order(tmp_path):
    import can

    from firmware_bridge.canlog import FrameLog, LogError, ProcessFrameLog

    msgs = [
        can.Message(
            timestamp=1.0 + 1e-3 * k,
            arbitration_id=0x100 + k % 7 + (0x18000000 if k % 5 == 0 else 0),
            data=bytes([k % 256, (3 * k) % 256]),
            is_extended_id=k % 5 == 0,
            is_fd=k % 2 == 0,
            bitrate_switch=k % 4 == 0,
            error_state_indicator=k % 8 == 0,
            is_rx=k % 3 != 0,
            channel=k % 2,
        )
        for k in range(1000)
    ]
    msgs += [  # an error frame and a remote frame, as a bus can give them
        can.Message(
            timestamp=2.5,
            arbitration_id=0x20000080,
            is_error_frame=True,
            dlc=8,
            data=bytes(8),
            is_extended_id=True,
        ),
        can.Message(
            timestamp=2.6, arbitration_id=0x321, is_remote_frame=True, dlc=4, is_extended_id=False
        ),
    ]
    local, remote = FrameLog(tmp_path / "a.blf"), ProcessFrameLog(tmp_path / "b.blf")
    for m in msgs:
        local.write(m)
        remote.write(m)
    local.close()
    remote.close()
    remote.close()  # once only
    assert remote.frames == local.frames == len(msgs)
    a = list(can.LogReader(str(tmp_path / "a.blf")))
    b = list(can.LogReader(str(tmp_path / "b.blf")))
    assert len(b) == len(a) == len(msgs)
    for x, y in zip(a, b, strict=True):  # the same as the frames written in this process
        # every field python-can compares (direction and channel included), the time exactly
        assert x.equals(y, timestamp_delta=0.0), (x, y)
    with pytest.raises(LogError):
        ProcessFrameLog(tmp_path / "no-such-folder" / "c.blf")
    # the writer's process builds each message from its record's values by position
    from firmware_bridge.canlog import _FRAME_FIELDS

    params = list(inspect.signature(can.Message).parameters)
    assert params[: len(_FRAME_FIELDS)] == list(_FRAME_FIELDS)
