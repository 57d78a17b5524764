"""The controller's two clocks: simulated lockstep time and the wall clock.

Both give the controller the same three things: ``now()`` [s since the start], ``sleep_until(t)``
and ``transact(awaitable, timeout_s)`` (a request/reply exchange bounded by a timeout), plus
``frame_time(msg)``, a received frame's time on the same axis.

:class:`RealtimeClock`: ``time.monotonic()``. asyncio's own timers wake up to a millisecond
late on Linux (epoll rounds its timeout up to whole milliseconds), too coarse for a 1 kHz loop,
so it waits otherwise. ``timer="timerfd"`` (Linux; the default there, ``"auto"``): a kernel
timer file descriptor (``timerfd_create(CLOCK_MONOTONIC)`` through libc) that the event loop
watches like a socket: the kernel's high-resolution timer wakes the loop itself, with no second
thread. It is armed with an absolute deadline; once three deadlines in a row are a period apart
it repeats with that period (``it_interval``), and while the deadlines stay on that grid (a
periodic loop, late periods skipped included) it is not armed again: a wake-up resolves the
sleep whose deadline has come (a foreign call per period less; the kernel's grid has no
drift). ``timer="thread"`` (the default elsewhere):
a helper thread sleeps to each deadline with ``time.sleep`` (nanosleep) and wakes the event loop
through ``call_soon_threadsafe`` (two thread switches and the interpreter lock handed over every
period: an empty 1 kHz loop used about twice the CPU of the timerfd's). ``timer="asyncio"``
uses ``asyncio.sleep``.

:class:`LockstepClock`: simulated time in integer nanoseconds, advanced in ticks (1 ms, the
Pico's sample period) only when the controller waits, by a *world* (the simulated robot and its
bus) that the backend attaches. One tick of the world is::

    world.service()       the robot acts on every frame it has received, at the current time
    world.before_tick()   frames waiting for the controller are stamped with the current time
    t += tick
    world.tick(t)         physics to t, the nodes send their samples for t, delayed frames due

``sleep_until(t)`` runs ticks until ``now() >= t``. ``transact(aw, timeout)`` first lets the
request go out and the robot answer at the current time (no simulated time passes while the
exchange completes); if the robot did not answer, ticks run until it does or ``timeout`` of
simulated time has passed (then ``TimeoutError``). Everything happens in this one thread, in
this order: the buses are ``hasta_virtual`` buses (``firmware_bridge.sim.vbus``), which the
moteus transport's ``can.Notifier`` watches from the event loop instead of a thread, so a
lockstep run is deterministic.
"""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from typing import Protocol

__all__ = [
    "Clock",
    "LockstepClock",
    "LockstepError",
    "RealtimeClock",
    "RunQueueWait",
    "World",
    "collector_paused",
    "cpu_affinity",
    "realtime_scheduling",
]


class cpu_affinity:  # noqa: N801 - used as a context manager, like open()
    """Within ``with cpu_affinity(cpus) as how:``, the calling thread, and every thread and
    process it starts meanwhile, runs only on the CPUs ``cpus`` (``os.sched_setaffinity``, as
    ``taskset -c`` does; None: leave it as it is). On a virtual machine whose hypervisor takes
    a large share of the time once both of its CPUs are busy, one CPU for the whole real-time
    arrangement can leave the control loop far less late (docs/firmware-bridge.md, "Real
    time"). ``how``: ``"CPUs 0"`` or why nothing changed. A CPU the process may not use is a
    ``ValueError``. The thread's own set comes back at the end."""

    def __init__(self, cpus):
        self.cpus = None if cpus is None else parse_cpus(cpus)
        self._old = None

    def __enter__(self) -> str:
        import os

        if self.cpus is None:
            return "the CPUs the system gives (not pinned)"
        if not hasattr(os, "sched_setaffinity"):
            return "the CPUs the system gives (no CPU affinity on this system)"
        old = os.sched_getaffinity(0)
        missing = sorted(set(self.cpus) - old)
        if missing:
            have = ",".join(str(c) for c in sorted(old))
            raise ValueError(
                f"CPU {','.join(str(c) for c in missing)} is not available to this process "
                f"(it may use {have})"
            )
        os.sched_setaffinity(0, self.cpus)
        self._old = old
        return "CPU" + ("s " if len(self.cpus) > 1 else " ") + ",".join(map(str, self.cpus))

    def __exit__(self, *exc) -> None:
        import os

        if self._old is not None:
            os.sched_setaffinity(0, self._old)
            self._old = None


def parse_cpus(cpus) -> tuple[int, ...]:
    """A CPU set from ``"0"``, ``"0,1"``, ``"0-3"`` or integers: sorted, each once; a
    ``ValueError`` for anything else (an empty set, a negative number, a word)."""
    if isinstance(cpus, str):
        out: set[int] = set()
        for part in cpus.split(","):
            part = part.strip()
            lo, sep, hi = part.partition("-")
            try:
                a = int(lo)
                b = int(hi) if sep else a
            except ValueError:
                raise ValueError(f"a CPU list is like 0 or 0,1 or 0-3, got {cpus!r}") from None
            if a < 0 or b < a:
                raise ValueError(f"a CPU list is like 0 or 0,1 or 0-3, got {cpus!r}")
            out.update(range(a, b + 1))
        return tuple(sorted(out))
    try:
        items = list(cpus)
    except TypeError:
        raise ValueError(f"a CPU set is a list of CPU numbers, got {cpus!r}") from None
    if not items or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in items):
        raise ValueError(f"a CPU set is a non-empty list of CPU numbers, got {cpus!r}")
    return tuple(sorted(set(items)))


class realtime_scheduling:  # noqa: N801 - used as a context manager, like open()
    """Within ``with realtime_scheduling(priority) as how:``, the calling thread, and every
    thread it starts meanwhile, runs under the kernel's real-time policy ``SCHED_FIFO`` at
    ``priority`` (1-99): it takes a core the moment it wakes, ahead of every ordinary process,
    as a robot's control loop is usually run (``chrt -f``; ros2_control does the same). Where
    that is not permitted (no ``CAP_SYS_NICE``, not Linux) or ``priority`` is 0, nothing
    changes. ``how`` says which: ``"SCHED_FIFO 50"`` or ``"normal (...why...)"``. The thread's
    own policy comes back at the end. Processes started meanwhile inherit the policy: start
    the ones that compute (the estimator) before."""

    def __init__(self, priority: int):
        if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
            raise ValueError(f"the real-time priority must be an integer 0..99, got {priority!r}")
        self.priority = priority
        self._old = None

    def __enter__(self) -> str:
        import os

        if self.priority == 0:
            return "normal (real-time priority 0: not asked for)"
        if not hasattr(os, "sched_setscheduler"):
            return "normal (no real-time scheduling on this system)"
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
        except OSError as exc:
            return f"normal (SCHED_FIFO not permitted: {exc.strerror or exc})"
        self._old = old
        return f"SCHED_FIFO {self.priority}"

    def __exit__(self, *exc) -> None:
        import os

        if self._old is not None:
            try:
                os.sched_setscheduler(0, *self._old)
            except OSError:
                pass
            self._old = None


class RunQueueWait:
    """How long the thread that made it has waited to run so far [s]: runnable but not on a
    CPU, the kernel running something else first (a real-time thread of the same or a higher
    priority, or every real-time thread of the CPU held because together they filled it: the
    kernel's ``sched_rt_runtime_us``). Linux's ``run_delay`` (the second field of
    ``/proc/thread-self/schedstat``, ``CONFIG_SCHED_INFO``), read with one ``pread`` (about
    1.5 us). Time the hypervisor takes from a virtual machine's CPU, or a blocking call,
    is not in it: the thread is then neither running nor waiting to run. :meth:`total_s` is
    NaN where the system does not tell; :meth:`close` at the end."""

    PATH = "/proc/thread-self/schedstat"

    def __init__(self):
        try:
            self._fd: int | None = os.open(self.PATH, os.O_RDONLY)
        except OSError:
            self._fd = None
        if self._fd is not None and not math.isfinite(self.total_s()):
            self.close()

    def total_s(self) -> float:
        if self._fd is None:
            return math.nan
        try:
            return int(os.pread(self._fd, 96, 0).split()[1]) * 1e-9
        except (OSError, ValueError, IndexError):
            return math.nan

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class collector_paused:  # noqa: N801 - used as a context manager, like open()
    """Within ``with collector_paused():``, Python's cyclic garbage collector never runs: what
    exists at the start is collected once and moved out of its reach (``gc.freeze()``), then
    the collector is off; at the end both are undone. For a loop that must not be late: full
    collections had held the 1 kHz loop for up to 60 ms, young ones over what a run
    accumulates for 4-5 ms. What the loop leaves as cycles is collected after it."""

    def __enter__(self) -> collector_paused:
        import gc

        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        return self

    def __exit__(self, *exc) -> None:
        import gc

        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


class LockstepError(RuntimeError):
    """The lockstep simulation lost track of a frame (a bug, never a timing effect)."""


class World(Protocol):
    """What a :class:`LockstepClock` drives (implemented by the simulated backend)."""

    def service(self) -> int:
        """Act on the frames received (at the current time); return how many there were."""

    def before_tick(self) -> None: ...

    def tick(self, t: float) -> None: ...


class Clock(Protocol):
    lockstep: bool

    def now(self) -> float: ...

    def frame_time(self, msg) -> float: ...

    async def sleep_until(self, t: float) -> None: ...

    async def transact(self, aw, timeout_s: float): ...


class _TimerFd:
    """A ``CLOCK_MONOTONIC`` timer file descriptor (``timerfd_create``, libc via ctypes), armed
    with absolute deadlines on ``time.monotonic()``'s axis; None from :meth:`create` where the
    system has none."""

    CLOCK_MONOTONIC, TFD_NONBLOCK, TFD_CLOEXEC, TFD_TIMER_ABSTIME = 1, 0o4000, 0o2000000, 1

    @classmethod
    def create(cls):
        import ctypes
        import sys

        if not sys.platform.startswith("linux"):
            return None
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            create, settime = libc.timerfd_create, libc.timerfd_settime
        except (OSError, AttributeError):
            return None

        class Timespec(ctypes.Structure):
            _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

        class Itimerspec(ctypes.Structure):
            _fields_ = [("it_interval", Timespec), ("it_value", Timespec)]

        create.argtypes = [ctypes.c_int, ctypes.c_int]
        settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(Itimerspec), ctypes.c_void_p]
        fd = create(cls.CLOCK_MONOTONIC, cls.TFD_NONBLOCK | cls.TFD_CLOEXEC)
        if fd < 0:
            return None
        return cls(fd, settime, Itimerspec(), ctypes)

    def __init__(self, fd, settime, spec, ctypes):
        self.fd, self._settime, self._spec, self._ctypes = fd, settime, spec, ctypes
        # made once, not per period: the deadline's fields (a view of the struct's memory)
        # and the pointer to the struct
        self._value = spec.it_value
        self._interval = spec.it_interval
        self._ref = ctypes.byref(spec)

    def arm(self, deadline: float, interval_ns: int = 0) -> None:
        """Fire at ``deadline`` (``time.monotonic()`` seconds; at once if it has passed), and
        every ``interval_ns`` after it if that is > 0."""
        sec = math.floor(deadline)
        ns = min(int((deadline - sec) * 1e9), 999_999_999)
        value = self._value
        if sec < 0 or (sec == 0 and ns == 0):  # all zero disarms: fire at the first instant
            value.tv_sec, value.tv_nsec = 0, 1
        else:
            value.tv_sec, value.tv_nsec = sec, ns
        every = self._interval
        every.tv_sec, every.tv_nsec = divmod(max(int(interval_ns), 0), 1_000_000_000)
        if self._settime(self.fd, self.TFD_TIMER_ABSTIME, self._ref, None) != 0:
            err = self._ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")

    def take(self) -> bool:
        """Read the expirations; whether it had fired."""
        try:
            os.read(self.fd, 8)
        except BlockingIOError:
            return False
        return True

    def close(self) -> None:
        os.close(self.fd)


class RealtimeClock:
    """Wall-clock time (see the module docstring); ``timer`` is ``"auto"`` (``"timerfd"`` where
    the system has it, else ``"thread"``), ``"timerfd"``, ``"thread"`` or ``"asyncio"``."""

    lockstep = False

    def __init__(self, *, timer: str = "auto"):
        if timer not in ("auto", "timerfd", "thread", "asyncio"):
            raise ValueError(
                f"timer must be 'auto', 'timerfd', 'thread' or 'asyncio', got {timer!r}"
            )
        self._tfd = None
        if timer in ("auto", "timerfd"):
            self._tfd = _TimerFd.create()
            if self._tfd is None and timer == "timerfd":
                raise ValueError("timer 'timerfd' needs Linux's timerfd_create (not available)")
            timer = "timerfd" if self._tfd is not None else "thread"
        self._tfd_loop = None  # the event loop watching the timer's descriptor
        self._tfd_fut = None
        self._tfd_deadline = math.inf  # the waiting sleep's deadline (monotonic seconds)
        self._tfd_last_ns = None  # the previous deadline [ns]
        self._tfd_step = 0  # the spacing of the two before [ns]
        self._tfd_grid = None  # (first expiry, period) [ns] while it repeats
        self.timer = timer
        self._t0 = time.monotonic()
        self._epoch0 = time.time()
        self._thread: threading.Thread | None = None
        self._cv = threading.Condition()
        self._request: tuple[float, asyncio.AbstractEventLoop, asyncio.Future] | None = None
        self._closed = False

    def now(self) -> float:
        return time.monotonic() - self._t0

    def frame_time(self, msg) -> float:
        """A received frame's timestamp (epoch seconds) on the clock's axis."""
        return float(msg.timestamp) - self._epoch0

    def wall_to_epoch(self, t: float) -> float:
        return t + self._epoch0

    async def sleep_until(self, t: float) -> None:
        delay = t - self.now()
        if delay <= 0:
            await asyncio.sleep(0)
            return
        if self.timer == "asyncio":
            await asyncio.sleep(delay)
            return
        if self.timer == "timerfd":
            await self._sleep_timerfd(self._t0 + t)
            return
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._ensure_thread()
        with self._cv:
            if self._request is not None:
                raise RuntimeError("RealtimeClock.sleep_until has one waiter at a time")
            self._request = (self._t0 + t, loop, fut)
            self._cv.notify()
        try:
            await fut
        finally:
            with self._cv:
                if self._request is not None and self._request[2] is fut:
                    self._request = None

    async def _sleep_timerfd(self, deadline: float) -> None:
        if self._closed:
            raise RuntimeError("RealtimeClock is closed")
        if self._tfd_fut is not None and not self._tfd_fut.done():
            raise RuntimeError("RealtimeClock.sleep_until has one waiter at a time")
        loop = asyncio.get_running_loop()
        if self._tfd_loop is not loop:
            self._unwatch()
            loop.add_reader(self._tfd.fd, self._timer_fired)
            self._tfd_loop = loop
        fut = self._tfd_fut = loop.create_future()
        self._tfd_deadline = deadline
        self._arm_timerfd(deadline)
        try:
            await fut
        finally:
            self._tfd_fut = None
            self._tfd_deadline = math.inf

    def _arm_timerfd(self, deadline: float) -> None:
        """Arm for ``deadline`` unless the repeating timer comes there anyway (module
        docstring); repeating once the last three deadlines were equally spaced."""
        d_ns = round(deadline * 1e9)
        grid, last, self._tfd_last_ns = self._tfd_grid, self._tfd_last_ns, d_ns
        if grid is not None:
            first, period = grid
            off = (d_ns - first) % period
            if d_ns >= first and (off <= 1 or off >= period - 1):
                return  # an expiry of the grid is this deadline (to the nanosecond)
        step = d_ns - last if last is not None else 0
        same, self._tfd_step = abs(step - self._tfd_step) <= 1, step
        if same and 0 < step <= self.MAX_REPEAT_NS:
            self._tfd_grid = (d_ns, step)
            self._tfd.arm(deadline, step)
        else:
            self._tfd_grid = None
            self._tfd.arm(deadline)

    #: The longest period the timer repeats with [ns]; a longer gap is armed each time.
    MAX_REPEAT_NS = 100_000_000

    def _timer_fired(self) -> None:
        # every expiry is read (a stale one, of a sleep cancelled or of the grid while the
        # loop was busy, included); the sleep ends once its deadline has come (to the 1 ns the
        # timer's nanoseconds round it by, as a deadline armed alone)
        if not self._tfd.take():
            return
        fut = self._tfd_fut
        if fut is not None and not fut.done() and time.monotonic() >= self._tfd_deadline - 2e-9:
            fut.set_result(None)

    def _unwatch(self) -> None:
        if self._tfd_loop is not None:
            try:
                self._tfd_loop.remove_reader(self._tfd.fd)
            except (RuntimeError, ValueError):  # that loop is closed already
                pass
            self._tfd_loop = None

    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name="realtime-clock", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._request is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                deadline, loop, fut = self._request
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            with self._cv:
                if self._request is not None and self._request[2] is fut:
                    self._request = None
            try:
                loop.call_soon_threadsafe(_resolve, fut)
            except RuntimeError:  # the loop is closed
                return

    async def transact(self, aw, timeout_s: float):
        return await asyncio.wait_for(aw, timeout_s)

    def close(self) -> None:
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify()
        if self._tfd is not None:
            self._unwatch()
            self._tfd.close()


def _resolve(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


class LockstepClock:
    """Simulated time advanced tick by tick by an attached :class:`World` (module docstring)."""

    lockstep = True
    #: Event-loop iterations without a frame for the robot after which an exchange that is not
    #: complete waits for the next tick.
    QUIET_SPINS = 24

    def __init__(self, tick_s: float = 0.001):
        if not (math.isfinite(tick_s) and tick_s > 0):
            raise ValueError(f"tick_s must be a positive number, got {tick_s!r}")
        self.tick_ns = int(round(tick_s * 1e9))
        self._t_ns = 0
        self.world: World | None = None
        self.ticks = 0

    def attach(self, world: World) -> None:
        self.world = world

    def now(self) -> float:
        return self._t_ns * 1e-9

    @property
    def tick_s(self) -> float:
        return self.tick_ns * 1e-9

    def frame_time(self, msg) -> float:
        return float(msg.timestamp)

    def _need_world(self) -> World:
        if self.world is None:
            raise LockstepError("a LockstepClock needs a world (the simulated backend)")
        return self.world

    async def _tick(self) -> None:
        world = self._need_world()
        world.service()
        world.before_tick()
        self._t_ns += self.tick_ns
        self.ticks += 1
        world.tick(self.now())
        await asyncio.sleep(0)

    async def sleep_until(self, t: float) -> None:
        target_ns = int(math.ceil(t * 1e9 - 0.5))
        await asyncio.sleep(0)
        while self._t_ns < target_ns:
            await self._tick()

    async def _settle(self, task: asyncio.Future) -> None:
        """Let ``task`` send its request and the robot answer, at the current time: run the
        event loop, the robot acting on what it receives, until ``task`` is done or nothing
        has reached the robot for :attr:`QUIET_SPINS` loop iterations (a reply needs about
        seven: the moteus transport's reader, its handler task, the futures it resolves)."""
        world = self._need_world()
        quiet = 0
        while not task.done() and quiet < self.QUIET_SPINS:
            await asyncio.sleep(0)
            quiet = 0 if world.service() else quiet + 1

    async def transact(self, aw, timeout_s: float):
        task = asyncio.ensure_future(aw)
        deadline_ns = self._t_ns + int(round(timeout_s * 1e9))
        try:
            while True:
                await self._settle(task)
                if task.done():
                    return task.result()
                if self._t_ns >= deadline_ns:
                    raise TimeoutError(f"no reply within {timeout_s:g} s (simulated)")
                await self._tick()
        finally:
            if not task.done():
                task.cancel()
                try:
                    await task
                except (asyncio.CancelledError, Exception):
                    pass
