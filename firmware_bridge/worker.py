"""An object run in a process of its own, its method calls sent as messages.

The real-time loop keeps slow work out of its interpreter: a thread would share the
interpreter lock with the 1 kHz loop, which then waits for it (``docs/firmware-bridge.md``,
"Real time"). :class:`WorkerProcess` starts ``python -m firmware_bridge.worker --fd N`` with
one end of a socket pair (no ``fork`` of a process with threads, and no re-import of the
caller's ``__main__`` as ``multiprocessing``'s ``spawn`` does), builds the object there
(``factory(*args, **kwargs)``, pickled by reference: a class or function importable by name)
and sends it calls. :func:`serve` is the other side. Each message is a frame: its length
(8 bytes, big-endian) and its pickle, written with one ``send``:

- to the worker: ``(factory, args, kwargs)`` once; then ``("call", name, args, kwargs)`` per
  call, in order; ``("mark",)`` to start the CPU account anew; ``("close", name)`` at the end
  (``name``: a method whose value is the last message, or None);
- back: ``("ready", cpu_s)``; ``("result", name, value)`` for each call whose value is not
  None; ``("error", text)`` when a call raised (the calls after it are dropped: the object's
  state is unknown); ``("marked", cpu_s)``; ``("closed", value, cpu_s)`` (``cpu_s``: the
  worker's CPU seconds so far, ``time.process_time()``).

Results come back in the order of the calls. The worker ends when its connection closes, so it
never outlives the process that started it.

:meth:`WorkerProcess.call` never waits for the worker: what the socket does not take at once
(the worker busy, or starved of the CPU by the real-time threads, for longer than its buffer
lasts) waits in the caller's outbox, in order, and leaves at the next call or
:meth:`~WorkerProcess.results` (a blocking send had held the 1 kHz loop 20-70 ms while the
estimator's and the log writer's processes, at ordinary priority on the loop's CPU, got no
time to read). Only the calls that wait for an answer (:meth:`~WorkerProcess.call_wait`,
:meth:`~WorkerProcess.mark_cpu`, :meth:`~WorkerProcess.close`) wait for the outbox to leave.
"""

from __future__ import annotations

import argparse
import math
import os
import pickle
import select
import socket
import struct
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


#: What _poll waits for when the outbox has something to send.
_IN_OUT = select.POLLIN | select.POLLOUT if hasattr(select, "poll") else 0

#: A frame's header: the pickle's length in bytes.
_HEADER = struct.Struct("!Q")


def _frame(obj) -> bytes:
    """One message as it goes on the socket (module docstring)."""
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(payload)) + payload


def _frames(buf: bytearray) -> list:
    """The messages complete in ``buf``, taken out of it (a frame not yet complete stays)."""
    out, at = [], 0
    while len(buf) - at >= _HEADER.size:
        (n,) = _HEADER.unpack_from(buf, at)
        if len(buf) - at - _HEADER.size < n:
            break
        out.append(pickle.loads(memoryview(buf)[at + _HEADER.size : at + _HEADER.size + n]))
        at += _HEADER.size + n
    del buf[:at]
    return out


class Channel:
    """The worker's side of the socket: :meth:`recv` and :meth:`send` wait (``EOFError`` at
    the end of the connection)."""

    def __init__(self, sock: socket.socket):
        self._sock = sock
        self._buf = bytearray()
        self._ready: list = []

    def send(self, obj) -> None:
        self._sock.sendall(_frame(obj))

    def recv(self):
        while not self._ready:
            chunk = self._sock.recv(1 << 16)
            if not chunk:
                raise EOFError("the connection is closed")
            self._buf += chunk
            self._ready = _frames(self._buf)
        return self._ready.pop(0)


def serve(conn: Channel, *, nice: int = 0, rt_priority: int = 0) -> None:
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


class WorkerProcess:
    """``factory(*args, **kwargs)`` built and run in its own process (module docstring), at
    ``nice`` lower priority. :meth:`call` sends a call and returns at once, without waiting
    for the worker (module docstring); :meth:`results` returns the ``(name, value)`` results
    received so far, in order (the first error raises :class:`WorkerError` there, once);
    :meth:`call_wait` waits for one call's result; :meth:`close` ends the worker and returns
    the value of its ``final`` method. With ``rt_priority`` the worker runs under
    ``SCHED_FIFO`` at that priority where permitted
    (:class:`~firmware_bridge.clock.realtime_scheduling`). :attr:`backlog_peak_bytes` is the
    most that ever waited in the outbox; past ``max_backlog_bytes`` a call raises
    :class:`WorkerError` (the worker does not keep up)."""

    #: The outbox's default limit [bytes] (the estimator's samples of a 1 kHz run come to
    #: about 0.3 MB/s, the frame log's records to about 0.2 MB/s).
    MAX_BACKLOG_BYTES = 256 << 20

    def __init__(
        self,
        factory,
        *args,
        nice: int = 0,
        rt_priority: int = 0,
        start_timeout_s: float = 60.0,
        max_backlog_bytes: int = MAX_BACKLOG_BYTES,
        **kwargs,
    ):
        import subprocess
        import tempfile

        self._name = getattr(factory, "__qualname__", repr(factory))
        self._pending: list[tuple[str, object]] = []
        self._control: dict[str, tuple] = {}  # the last "ready", "marked" or "closed"
        self._error: str | None = None
        self._error_raised = False
        self._eof = False
        self._finished = False  # "closed" came: the end of the connection is expected
        self._closed = False
        self._cpu_ready = self._cpu_closed = math.nan
        self._out = bytearray()  # frames the socket has not taken yet, in order
        self._in = bytearray()  # what has come of a frame not yet complete
        self.max_backlog_bytes = int(max_backlog_bytes)
        self.backlog_peak_bytes = 0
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
        self._sock = ours
        # _poll's poller, and the events it is registered for
        self._poller = select.poll() if hasattr(select, "poll") else None
        self._poll_events = select.POLLIN
        if self._poller is not None:
            self._poller.register(self._sock, self._poll_events)
        try:
            self._post((factory, args, kwargs))
            msg = self._receive(start_timeout_s, until="ready")
        except BaseException:
            self._kill()
            raise
        if msg is None:
            self._kill()
            raise WorkerError(f"{self._name}'s process did not start within {start_timeout_s:g} s")
        if msg[0] != "ready":
            detail = self._error if msg[0] == "error" else None
            self._kill()
            raise WorkerError(
                f"{self._name} did not start: "
                f"{detail or self._stderr_tail() or 'its process ended while starting'}"
            )
        self._cpu_ready = float(msg[1])

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def backlog_bytes(self) -> int:
        """What waits in the outbox now [bytes]."""
        return len(self._out)

    def fileno(self) -> int:
        """The socket's file descriptor: readable when a message has come (every message
        complete before is taken at each :meth:`results`)."""
        return self._sock.fileno()

    @property
    def cpu_s(self) -> float:
        """The CPU seconds the worker used from ready (or the last :meth:`mark_cpu`) to
        closed (NaN until then)."""
        return self._cpu_closed - self._cpu_ready

    def mark_cpu(self, timeout_s: float = 60.0) -> None:
        """Start :attr:`cpu_s`'s account now (once the calls sent so far are done)."""
        self._post(("mark",))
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
        self._sock.close()
        self._stderr.close()

    def _raise(self) -> None:
        if self._error is not None and not self._error_raised:
            self._error_raised = True
            raise WorkerError(self._error)

    def _lost(self, exc: BaseException | None = None) -> None:
        """The worker's process is gone (the connection ended or broke)."""
        self._eof = True
        self._out.clear()
        if self._finished:  # the end that "closed" announced
            return
        what = f" ({exc})" if exc is not None else ""
        self._error = self._error or f"its process ended unexpectedly{what}"

    def _post(self, msg) -> None:
        """``msg`` into the outbox, and as much of the outbox onto the socket as it takes now."""
        if self._eof:
            self._error = self._error or "its process ended unexpectedly"
            return
        self._out += _frame(msg)
        self._pump()
        if len(self._out) > self.backlog_peak_bytes:
            self.backlog_peak_bytes = len(self._out)
            if self.backlog_peak_bytes > self.max_backlog_bytes:
                self._error = self._error or (
                    f"{self._name}'s process does not keep up: "
                    f"{self.backlog_peak_bytes / 1e6:.0f} MB of calls wait for it"
                )

    def _pump(self) -> None:
        """Send what the socket takes of the outbox without waiting (``MSG_DONTWAIT``)."""
        while self._out and not self._eof:
            try:
                n = self._sock.send(self._out, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # the worker is gone: the pipe broke
                self._lost(exc)
                return
            del self._out[:n]

    def _take(self) -> bool:
        """Read what has come, without waiting, and file every complete message; False at
        the end of the connection (after the messages that came before it)."""
        ended: BaseException | bool = False
        while not self._eof and ended is False:
            try:
                chunk = self._sock.recv(1 << 16, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                ended = exc
                break
            if not chunk:
                ended = True
                break
            self._in += chunk
        for msg in _frames(self._in):
            kind = msg[0]
            if kind == "result":
                self._pending.append((msg[1], msg[2]))
                self._control["result:" + msg[1]] = msg
            elif kind == "error":
                self._error = self._error or msg[1]
                self._control["error"] = msg
            else:  # "ready", "marked", "closed"
                self._control[kind] = msg
                self._finished = self._finished or kind == "closed"
        if ended is not False:
            self._lost(None if ended is True else ended)
        return not self._eof

    def _poll(self, wait_s: float, *, outbox: bool = False) -> bool:
        """Wait up to ``wait_s`` (0: not at all) for a message to come or, with ``outbox``,
        for the socket to take more of the outbox; whether either happened. One ``poll(2)``
        on the poller kept for the socket (the controller asks every period)."""
        poller = self._poller
        if poller is None:  # no poll(2) here
            r, w, _ = select.select([self._sock], [self._sock] if outbox else [], [], wait_s)
            return bool(r or w)
        events = _IN_OUT if outbox else select.POLLIN
        if events != self._poll_events:
            poller.modify(self._sock, events)
            self._poll_events = events
        return bool(poller.poll(math.ceil(wait_s * 1e3) if wait_s > 0 else 0))

    def _receive(self, wait_s: float = 0.0, *, until: str | None = None):
        """File the messages that have come (waiting up to ``wait_s`` for one, or for one of
        kind ``until``: ``"ready"``, ``"marked"``, ``"closed"`` or a call's name), sending
        the outbox meanwhile; return that message when it came (an error, or ``("eof",)``
        at the end of the connection), else None."""
        if wait_s <= 0 and until is None and not self._out and not self._poll(0):
            return None  # the fast path: nothing to send, nothing come (one poll(2))
        t_end = time.monotonic() + wait_s
        n0 = len(self._pending)
        self._control.clear()
        while True:
            self._pump()
            alive = self._take()
            if until is None:
                if len(self._pending) > n0 or self._control:
                    return None
            else:
                key = until if until in ("ready", "marked", "closed") else "result:" + until
                for k in (key, "error"):
                    if k in self._control:
                        return self._control.pop(k)
            if not alive:
                return ("eof",)
            left = t_end - time.monotonic()
            if left <= 0:
                return None
            self._poll(left, outbox=bool(self._out))

    def call(self, name: str, *args, **kwargs) -> None:
        """Send the call ``name(*args, **kwargs)``; its result (if not None) comes later. It
        never waits for the worker (module docstring)."""
        if self._closed:
            raise WorkerError("the worker is closed")
        self._post(("call", name, args, kwargs))
        self._raise()

    def results(self, wait_s: float = 0.0) -> list[tuple[str, object]]:
        """The results received so far, in call order (waiting up to ``wait_s`` for one);
        also sends what waits in the outbox, as far as the socket takes it."""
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
        """End the worker once it has done every call sent (the outbox too); return
        ``final()``'s value (None without ``final``). The results not taken stay for
        :meth:`results`."""
        if self._closed:
            return None
        self._closed = True
        value = None
        try:
            self._post(("close", final))
            msg = self._receive(timeout_s, until="closed")
            if msg is not None and msg[0] == "error":  # "final" raised: "closed" follows
                msg = self._receive(max(timeout_s, 1.0), until="closed")
            if msg is not None and msg[0] == "closed":
                value, self._cpu_closed = msg[1], float(msg[2])
            elif msg is None:
                self._error = self._error or (
                    f"{self._name}'s process did not finish within {timeout_s:g} s"
                )
            self._proc.wait(5.0)
        except Exception:  # noqa: BLE001 - the process is killed below
            pass
        finally:
            self._kill()
        self._raise()
        return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fd", type=int, required=True, help="this end of the socket pair")
    ap.add_argument("--nice", type=int, default=0, help="lower this process's priority by")
    ap.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority (0: none)")
    args = ap.parse_args(argv)
    serve(Channel(socket.socket(fileno=args.fd)), nice=args.nice, rt_priority=args.rt_priority)
    return 0


if __name__ == "__main__":
    sys.exit(main())
