"""An object run in a process of its own, its method calls sent as messages.

The real-time loop keeps slow work out of its interpreter: a thread would share the
interpreter lock with the 1 kHz loop, which then waits for it (``docs/firmware-bridge.md``,
"Real time"). :class:`WorkerProcess` starts ``python -m firmware_bridge.worker --fd N`` with
one end of a socket pair (no ``fork`` of a process with threads, and no re-import of the
caller's ``__main__`` as ``multiprocessing``'s ``spawn`` does), builds the object there
(``factory(*args, **kwargs)``, pickled by reference: a class or function importable by name)
and sends it calls. :func:`serve` is the other side. The messages (``multiprocessing.connection``
framing, pickled):

- to the worker: ``(factory, args, kwargs)`` once; then ``("call", name, args, kwargs)`` per
  call, in order; ``("mark",)`` to start the CPU account anew; ``("close", name)`` at the end
  (``name``: a method whose value is the last message, or None);
- back: ``("ready", cpu_s)``; ``("result", name, value)`` for each call whose value is not
  None; ``("error", text)`` when a call raised (the calls after it are dropped: the object's
  state is unknown); ``("marked", cpu_s)``; ``("closed", value, cpu_s)`` (``cpu_s``: the
  worker's CPU seconds so far, ``time.process_time()``).

Results come back in the order of the calls. The worker ends when its connection closes, so it
never outlives the process that started it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

__all__ = ["WorkerError", "WorkerProcess", "child_env", "serve"]


def child_env() -> dict:
    """The environment for a process of the real-time loop: this one's, with the numerical
    libraries' thread pools at one thread unless the user set them (their worker threads would
    run at ordinary priority beside a ``SCHED_FIFO`` thread that waits for them, and the
    matrices here are small)."""
    env = dict(os.environ)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    return env


def _describe(exc: BaseException) -> str:
    """``"Type: message (file.py:line in function)"``: the innermost frame of the traceback in
    this project's code (else the innermost)."""
    import traceback

    tb = traceback.extract_tb(exc.__traceback__)
    ours = [
        f for f in tb if any(p in Path(f.filename).parts for p in ("hasta_ctrl", "firmware_bridge"))
    ]
    f = (ours or tb or [None])[-1]
    where = f" ({Path(f.filename).name}:{f.lineno} in {f.name})" if f is not None else ""
    return f"{type(exc).__name__}: {exc}{where}"


class WorkerError(RuntimeError):
    """The worker's object raised, or its process ended or did not start."""


def serve(conn, *, nice: int = 0, rt_priority: int = 0) -> None:
    """The worker's side of the module docstring's protocol on the connection ``conn``, at
    ``nice`` lower priority or, with ``rt_priority``, under ``SCHED_FIFO`` where permitted."""
    if nice:
        try:
            os.nice(nice)
        except OSError:  # not permitted here: it runs at its parent's priority
            pass
    if rt_priority:
        from firmware_bridge.clock import realtime_scheduling

        realtime_scheduling(rt_priority).__enter__()  # for the process's life
    try:
        factory, args, kwargs = conn.recv()
        obj = factory(*args, **kwargs)
    except (EOFError, OSError):  # the parent is gone
        return
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        conn.send(("error", _describe(exc)))
        return
    conn.send(("ready", time.process_time()))
    failed = False
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg[0] == "mark":
            conn.send(("marked", time.process_time()))
            continue
        if msg[0] == "close":
            try:
                value = getattr(obj, msg[1])() if msg[1] and not failed else None
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                conn.send(("error", _describe(exc)))
                value = None
            conn.send(("closed", value, time.process_time()))
            return
        if failed:
            continue
        _, name, args, kwargs = msg
        try:
            value = getattr(obj, name)(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            failed = True
            conn.send(("error", _describe(exc)))
            continue
        if value is not None:
            conn.send(("result", name, value))


def _poller(fd: int):
    """A ``select.poll`` object watching ``fd`` for input (None where there is none)."""
    import select

    if not hasattr(select, "poll"):
        return None
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return poller


class WorkerProcess:
    """``factory(*args, **kwargs)`` built and run in its own process (module docstring), at
    ``nice`` lower priority. :meth:`call` sends a call and returns at once; :meth:`results`
    returns the ``(name, value)`` results received so far, in order (the first error raises
    :class:`WorkerError` there, once); :meth:`call_wait` waits for one call's result;
    :meth:`close` ends the worker and returns the value of its ``final`` method. With
    ``rt_priority`` the worker runs under ``SCHED_FIFO`` at that priority where permitted
    (:class:`~firmware_bridge.clock.realtime_scheduling`)."""

    def __init__(
        self,
        factory,
        *args,
        nice: int = 0,
        rt_priority: int = 0,
        start_timeout_s: float = 60.0,
        **kwargs,
    ):
        import socket
        import subprocess
        import tempfile
        from multiprocessing.connection import Connection

        self._pending: list[tuple[str, object]] = []
        self._error: str | None = None
        self._error_raised = False
        self._closed = False
        self._cpu_ready = self._cpu_closed = math.nan
        ours, theirs = socket.socketpair()
        self._stderr = tempfile.TemporaryFile()
        cmd = [sys.executable, "-m", "firmware_bridge.worker"]
        cmd += ["--fd", str(theirs.fileno()), "--nice", str(int(nice))]
        cmd += ["--rt-priority", str(int(rt_priority))]
        # its own session: Ctrl-C in the terminal reaches the parent, which ends the worker
        self._proc = subprocess.Popen(
            cmd,
            pass_fds=(theirs.fileno(),),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self._stderr,
            start_new_session=True,
            env=child_env(),
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        self._poller = _poller(self._conn.fileno())
        name = getattr(factory, "__qualname__", repr(factory))
        try:
            self._conn.send((factory, args, kwargs))
            if not self._conn.poll(start_timeout_s):
                raise WorkerError(f"{name}'s process did not start within {start_timeout_s:g} s")
            kind, detail = self._conn.recv()
        except (EOFError, OSError):
            kind, detail = "error", self._stderr_tail() or "its process ended while starting"
        except BaseException:
            self._kill()
            raise
        if kind != "ready":
            self._kill()
            raise WorkerError(f"{name} did not start: {detail}")
        self._cpu_ready = float(detail)

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def closed(self) -> bool:
        return self._closed

    def fileno(self) -> int:
        """The connection's file descriptor: readable when a message has come."""
        return self._conn.fileno()

    @property
    def cpu_s(self) -> float:
        """The CPU seconds the worker used from ready (or the last :meth:`mark_cpu`) to
        closed (NaN until then)."""
        return self._cpu_closed - self._cpu_ready

    def mark_cpu(self, timeout_s: float = 60.0) -> None:
        """Start :attr:`cpu_s`'s account now (once the calls sent so far are done)."""
        self._conn.send(("mark",))
        msg = self._receive(timeout_s, until="marked")
        self._raise()
        if msg is None or msg[0] != "marked":
            raise WorkerError(f"no answer to mark_cpu() within {timeout_s:g} s")
        self._cpu_ready = float(msg[1])

    def _stderr_tail(self) -> str:
        try:
            self._proc.wait(5.0)
            self._stderr.seek(0)
            lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        except Exception:  # noqa: BLE001 - only for a message
            return ""
        return lines[-1] if lines else ""

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        self._poller = None  # its fd is closed now (and may be reused)
        self._conn.close()
        self._stderr.close()

    def _raise(self) -> None:
        if self._error is not None and not self._error_raised:
            self._error_raised = True
            raise WorkerError(self._error)

    def call(self, name: str, *args, **kwargs) -> None:
        """Send the call ``name(*args, **kwargs)``; its result (if not None) comes later."""
        if self._closed:
            raise WorkerError("the worker is closed")
        try:
            self._conn.send(("call", name, args, kwargs))
        except OSError as exc:
            self._error = self._error or f"its process ended ({exc})"
            self._raise()

    def _readable(self, wait_s: float) -> bool:
        """Whether a message (or the end of the pipe) is there, waiting up to ``wait_s``; without
        waiting, one ``poll(2)`` on a poller kept for the pipe (``Connection.poll(0)`` builds a
        selector each time: the controller asks every period)."""
        if wait_s <= 0 and self._poller is not None:
            return bool(self._poller.poll(0))
        return self._conn.poll(max(wait_s, 0.0))

    def _receive(self, wait_s: float = 0.0, *, until: str | None = None):
        """Take the messages waiting (waiting up to ``wait_s`` for the first, or for one of kind
        ``until``); return that message's value when it came, else None."""
        t_end = time.monotonic() + wait_s
        try:
            while self._readable(t_end - time.monotonic()):
                msg = self._conn.recv()
                if msg[0] == "result":
                    self._pending.append((msg[1], msg[2]))
                elif msg[0] == "error":
                    self._error = self._error or msg[1]
                elif msg[0] in ("closed", "marked"):
                    return msg
                if until is None:
                    t_end = 0.0  # only what is already there
                elif msg[0] == "result" and msg[1] == until or msg[0] == "error":
                    return msg
        except (EOFError, OSError):
            self._error = self._error or "its process ended unexpectedly"
            return ("eof",)
        return None

    def results(self, wait_s: float = 0.0) -> list[tuple[str, object]]:
        """The results received so far, in call order (waiting up to ``wait_s`` for one)."""
        if not self._closed:
            self._receive(wait_s)
        self._raise()
        out, self._pending = self._pending, []
        return out

    def call_wait(self, name: str, *args, timeout_s: float = 60.0, **kwargs):
        """Call ``name`` and wait for its value (the results of earlier calls stay for
        :meth:`results`). It must return a value (not None)."""
        self.call(name, *args, **kwargs)
        msg = self._receive(timeout_s, until=name)
        self._raise()
        if msg is None or msg[0] != "result":
            raise WorkerError(f"no answer to {name}() within {timeout_s:g} s")
        value = self._pending.pop()[1]
        return value

    def close(self, final: str | None = None, timeout_s: float = 30.0):
        """End the worker once it has done every call sent; return ``final()``'s value (None
        without ``final``). The results not taken stay for :meth:`results`."""
        if self._closed:
            return None
        self._closed = True
        value = None
        try:
            self._conn.send(("close", final))
            t_end = time.monotonic() + timeout_s
            while (left := t_end - time.monotonic()) > 0:
                msg = self._receive(left, until="closed")
                if msg is not None and msg[0] in ("closed", "eof"):
                    if msg[0] == "closed":
                        value, self._cpu_closed = msg[1], float(msg[2])
                    break
            self._proc.wait(max(t_end - time.monotonic(), 0.1))
        except Exception:  # noqa: BLE001 - the process is killed below
            pass
        finally:
            self._kill()
        self._raise()
        return value


def main(argv=None) -> int:
    from multiprocessing.connection import Connection

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fd", type=int, required=True, help="this end of the socket pair")
    ap.add_argument("--nice", type=int, default=0, help="lower this process's priority by")
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority (0: none)")
    args = ap.parse_args(argv)
    serve(Connection(args.fd), nice=args.nice, rt_priority=args.rt_priority)
    return 0


if __name__ == "__main__":
    sys.exit(main())
