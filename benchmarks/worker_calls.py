"""Benchmark: what a call to a worker process costs the real-time loop, and whether a worker
that gets no CPU holds it; :class:`firmware_bridge.worker.WorkerProcess` against the stdlib's
``multiprocessing.connection.Connection`` on a socket pair (what the worker's calls went
through before 14 December), side by side in this process.

Each side sends the estimator's kind of call (a batch of 16 Pico samples, ``update_many``,
about 1.7 kB pickled) to a worker, and asks for results with nothing come (the controller
does so every period). Then the worker is stopped (``SIGSTOP``, as a process at ordinary
priority starved by the real-time threads on its CPU) and the same calls are sent for
``--stall`` seconds, 62.5 a second as a 1 kHz run sends them: printed is the longest single
call (a blocking send waits until the worker runs again, once the socket's buffer is full: a
watchdog resumes the worker after ``--stall`` s) and how many calls took over 10 ms (the
moteus reply timeout). Each of these calls comes after a 16 ms sleep, its caches cold: on
this virtual machine such a call costs 0.1-0.7 ms either way. Every call arrives, in order,
on both sides (checked).

    python benchmarks/worker_calls.py [--calls 20000] [--stall 4]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from firmware_bridge.hooks import SensorSample
from firmware_bridge.worker import WorkerProcess

ECHO = """import pickle, socket, sys
from multiprocessing.connection import Connection
conn = Connection(int(sys.argv[1]))
n = 0
while True:
    try:
        msg = conn.recv()
    except EOFError:
        break
    if msg[0] in ("close", "sync"):
        conn.send(n)
        if msg[0] == "close":
            break
        continue
    n += 1
"""


class Recorder:
    """The worker's object: counts the batches and the first counter of each."""

    def __init__(self):
        self.firsts: list[int] = []

    def update_many(self, samples) -> None:
        self.firsts.append(samples[0].counter)

    def history(self) -> list[int]:
        return self.firsts

    def count(self) -> int:
        return len(self.firsts)


def batch(k: int) -> list:
    return [
        SensorSample(
            t=(16 * k + i) / 1000.0,
            counter=16 * k + i,
            touch=1,
            leg_compression_m=0.01,
            touch_v=1.2,
            pressure_1_kpa=101.0,
            pressure_2_kpa=102.0,
            pressure_3_kpa=103.0,
            k_l=4279.0,
        )
        for i in range(16)
    ]


def us(seconds: float) -> str:
    return f"{seconds * 1e6:8.2f} us"


#: The estimator's calls a second in a 1 kHz run (a batch of 16 samples each).
RATE_HZ = 62.5


def stalled(send, pid: int, n_calls: int, stall_s: float) -> tuple[float, float]:
    """Stop ``pid``, make ``n_calls`` calls with ``send``, :data:`RATE_HZ` a second (a
    watchdog resumes ``pid`` after ``stall_s``); (the longest call [s], the calls over 10 ms,
    the moteus reply timeout)."""
    os.kill(pid, signal.SIGSTOP)
    watchdog = threading.Timer(stall_s, os.kill, (pid, signal.SIGCONT))
    watchdog.start()
    took, t_all = [], time.perf_counter()
    try:
        for k in range(n_calls):
            time.sleep(max(0.0, t_all + k / RATE_HZ - time.perf_counter()))
            t = time.perf_counter()
            send(k)
            took.append(time.perf_counter() - t)
    finally:
        watchdog.join()
    return max(took), sum(d > 0.010 for d in took)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000, help="calls timed per side")
    ap.add_argument("--stall", type=float, default=4.0, help="the worker stopped this long [s]")
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    os.environ["PYTHONPATH"] = os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])
    batches = [batch(k) for k in range(64)]
    n_stall = int(RATE_HZ * args.stall * 0.95)  # the last ones before the worker resumes

    # the stdlib's Connection on a socket pair, a worker that only counts
    from multiprocessing.connection import Connection

    ours, theirs = socket.socketpair()
    proc = subprocess.Popen(
        [sys.executable, "-c", ECHO, str(theirs.fileno())], pass_fds=(theirs.fileno(),)
    )
    theirs.close()
    conn = Connection(ours.detach())

    def std_send(k):
        conn.send(("call", "update_many", (batches[k % 64],), {}))

    t = time.perf_counter()
    for k in range(args.calls):
        std_send(k)
    std_call = (time.perf_counter() - t) / args.calls
    t = time.perf_counter()
    for _ in range(args.calls):
        conn.poll(0)
    std_poll = (time.perf_counter() - t) / args.calls
    conn.send(("sync",))
    assert conn.recv() == args.calls  # the worker has taken them all: the socket is empty
    std_longest, std_over = stalled(std_send, proc.pid, n_stall, args.stall)
    conn.send(("close",))
    std_got = conn.recv()
    proc.wait()
    assert std_got == args.calls + n_stall, (std_got, args.calls + n_stall)

    # WorkerProcess: the outbox (its object imported by name in the worker: this module's
    # Recorder as worker_calls.Recorder, not __main__'s)
    import worker_calls

    w = WorkerProcess(worker_calls.Recorder)

    def out_send(k):
        w.call("update_many", batches[k % 64])

    t = time.perf_counter()
    for k in range(args.calls):
        out_send(k)
    out_call = (time.perf_counter() - t) / args.calls
    assert w.call_wait("count") == args.calls  # the worker has done them all: nothing waits
    w.backlog_peak_bytes = 0  # the stall's own peak below
    t = time.perf_counter()
    for _ in range(args.calls):
        w.results()
    out_poll = (time.perf_counter() - t) / args.calls
    out_longest, out_over = stalled(out_send, w.pid, n_stall, args.stall)
    peak = w.backlog_peak_bytes
    got = w.close("history")
    want = [16 * (k % 64) for k in range(args.calls)] + [16 * (k % 64) for k in range(n_stall)]
    assert got == want, "a call was lost or out of order"

    print(f"{args.calls} calls of update_many (16 samples), then {n_stall} with the worker stopped")
    print(f"{args.stall:g} s (SIGSTOP), every call arrived in order on both sides")
    head = f"{'':27s}{'call':>11s}   {'results, nothing come':>21s}   stalled: longest call"
    print(head + ", calls over 10 ms")
    std = f"{us(std_call)}   {us(std_poll):>21s}   {std_longest * 1e3:.1f} ms, {std_over}"
    out = f"{us(out_call)}   {us(out_poll):>21s}   {out_longest * 1e3:.3f} ms, {out_over}"
    print(f"stdlib Connection (before) {std}")
    print(f"WorkerProcess outbox       {out}")
    print(f"the outbox while the worker was stopped: at most {peak / 1e3:.0f} kB waiting")
    print(f"stalled_longest_call_ms: {out_longest * 1e3:.3f} (stdlib {std_longest * 1e3:.1f})")


if __name__ == "__main__":
    main()
