"""Figures drawn on every core: independent figure jobs run in a small process pool.

A :class:`FigureJob` names a module-level function that draws one or more PNG files into the
folder it is given and returns their path(s); its ``stage`` groups jobs for timing (e.g.
``"figures"``, ``"calibration figures"``). :class:`FigurePool` runs jobs in worker processes,
one per core (at most :data:`MAX_WORKERS`), so matplotlib, which is single-threaded, uses the
whole machine; on one core (or with ``workers=0``) a job runs in this process when submitted.

The workers are started early (:meth:`FigurePool.start`) and import matplotlib (``Agg``) while
the main process computes; they run at a lower priority (:data:`WORKER_NICENESS`) so that the
main process keeps a core. They ignore SIGINT: Ctrl-C reaches the main process, whose
:class:`FigurePool` context cancels pending jobs and terminates the workers at once
(:meth:`FigurePool.terminate`); a worker whose parent disappears exits by itself. A job may
write only into its ``out_dir``: a returned path outside it is an error.

Times: each job measures its wall time and CPU time (:func:`time.process_time` in the process
that ran it); :meth:`FigurePool.stage_times` sums them per stage.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "FigureJob",
    "JobResult",
    "StageTime",
    "FigurePool",
    "run_job",
    "describe_error",
    "MAX_WORKERS",
    "WORKER_NICENESS",
]

#: Upper bound on worker processes (a study has about ten figure jobs).
MAX_WORKERS = 4
#: Workers run this much nicer than the main process: when every core is busy, the main
#: process (whose work the others wait for) keeps its core and the workers share the rest.
WORKER_NICENESS = 5


@dataclass(frozen=True, eq=False)
class FigureJob:
    """``func(*args, out_dir, **kwargs)`` draws into ``out_dir`` and returns a path or a list."""

    stage: str
    name: str
    func: Callable
    args: tuple = ()
    out_dir: Path = Path(".")
    kwargs: dict = field(default_factory=dict)


@dataclass
class JobResult:
    """What one job wrote and what it cost (``cpu_s``: CPU seconds of the process that ran
    it; ``startup_cpu_s``: that worker's own start-up, reported with its first job only)."""

    stage: str
    name: str
    paths: list
    wall_s: float
    cpu_s: float
    pid: int
    startup_cpu_s: float = 0.0


@dataclass(frozen=True)
class StageTime:
    """Wall seconds from a stage's start to its end, and CPU seconds summed over processes."""

    wall_s: float
    cpu_s: float


def run_job(job: FigureJob) -> JobResult:
    """Run ``job`` in this process; raises what the job raises, or ``RuntimeError`` if it
    returns a path outside its ``out_dir`` (created if missing; its parent must exist)."""
    global _STARTUP_CPU_S
    t0, c0 = time.perf_counter(), time.process_time()
    out = Path(job.out_dir)
    out.mkdir(exist_ok=True)  # not its parents: a folder removed meanwhile stays removed
    got = job.func(*job.args, out, **job.kwargs)
    paths = [Path(got)] if isinstance(got, str | os.PathLike) else [Path(p) for p in got]
    root = out.resolve()
    for p in paths:
        if not p.resolve().is_relative_to(root):
            raise RuntimeError(f"figure job {job.name} wrote {p}, outside its folder {out}")
    startup, _STARTUP_CPU_S = _STARTUP_CPU_S, 0.0
    return JobResult(
        job.stage,
        job.name,
        paths,
        time.perf_counter() - t0,
        time.process_time() - c0,
        os.getpid(),
        startup,
    )


def describe_error(exc: BaseException) -> str:
    """``Type: message (file:line)``, the line where it was raised, also for an exception
    raised in a worker (its traceback travels as the ``__cause__``'s text)."""
    where = ""
    remote = getattr(exc.__cause__, "tb", None)
    if isinstance(remote, str):
        frames = [ln.strip() for ln in remote.splitlines() if ln.strip().startswith('File "')]
        if frames:  # File "/path/x.py", line 12, in f
            parts = frames[-1].split('"')
            line = frames[-1].split("line ")[-1].split(",")[0]
            where = f" ({Path(parts[1]).name}:{line})"
    else:
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})"
    return f"{type(exc).__name__}: {exc}{where}"


# ---------------------------------------------------------------------------------------------
# worker side
_STARTUP_CPU_S = 0.0


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(0.25)
        if os.getppid() != parent_pid:
            os._exit(1)


def _worker_init() -> None:
    """Runs once in each worker: signals, parent watch, and matplotlib loaded and warm."""
    global _STARTUP_CPU_S
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a forked worker must not run the parent's
    parent_pid = os.getppid()
    try:  # the main process's own work (e.g. fits) is on the critical path: it goes first
        os.nice(WORKER_NICENESS)
    except OSError:  # pragma: no cover - not permitted
        pass
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    import io

    import matplotlib

    matplotlib.use("Agg")
    import pandas  # noqa: F401  (the jobs' tables)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))  # fonts, mathtext and the PNG writer, loaded once
    FigureCanvasAgg(fig)
    fig.add_subplot().set_title("$k_l$ [N/m]")
    fig.savefig(io.BytesIO(), format="png", dpi=20)
    _STARTUP_CPU_S = time.process_time()


def _noop() -> None:
    return None


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


# ---------------------------------------------------------------------------------------------
class FigurePool:
    """Run :class:`FigureJob` s on ``workers`` processes (default: one per core, at most
    :data:`MAX_WORKERS`, none on a one-core machine); with 0 workers each job runs in this
    process when submitted.

    Use as a context manager: leaving it normally waits for the workers; leaving it by an
    exception (Ctrl-C included) cancels pending jobs and terminates the workers.
    """

    def __init__(self, workers: int | None = None):
        if workers is None:
            n = min(_cores(), MAX_WORKERS)
            workers = n if n > 1 else 0
        self.workers = max(int(workers), 0)
        self._executor = None
        self._items = []  # [job, future or None, result or exception, t_submit, t_done]
        self._lock = threading.Lock()

    def __enter__(self) -> FigurePool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()

    def start(self) -> FigurePool:
        """Start the workers now (they warm up while the caller computes)."""
        if self.workers and self._executor is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
            self._executor = ProcessPoolExecutor(
                self.workers, mp_context=ctx, initializer=_worker_init
            )
            self._executor.submit(_noop)  # with fork, every worker starts on the first submit
        return self

    def submit(self, jobs) -> None:
        """Queue ``jobs`` (in order); in-process mode runs each now."""
        for job in jobs:
            item = [job, None, None, time.perf_counter(), float("nan")]
            self._items.append(item)
            if not self.workers:
                try:
                    item[2] = run_job(job)
                except Exception as exc:  # noqa: BLE001 - handed to the caller in results()
                    item[2] = exc
                item[4] = time.perf_counter()
                continue
            self.start()
            fut = self._executor.submit(run_job, job)
            item[1] = fut
            fut.add_done_callback(lambda f, it=item: self._done(it, f))

    def _done(self, item, fut) -> None:
        with self._lock:
            item[4] = time.perf_counter()

    def results(self, stage: str | None = None) -> list:
        """Wait for the jobs of ``stage`` (all when None); ``[(job, JobResult or exception)]``
        in submission order."""
        out = []
        for item in self._items:
            job, fut = item[0], item[1]
            if stage is not None and job.stage != stage:
                continue
            if fut is not None and item[2] is None:
                try:
                    item[2] = fut.result()
                except Exception as exc:  # noqa: BLE001 - the job's error, for the caller
                    item[2] = exc
            out.append((job, item[2]))
        return out

    def stage_times(self) -> dict[str, StageTime]:
        """Per stage (after :meth:`results`): wall from its first submission to its last
        completion, CPU summed over the jobs and, once, the start-up of the workers
        (``"figure workers start-up"``)."""
        stages, startup = {}, 0.0
        for job, _fut, res, t_sub, t_done in self._items:
            lo, hi, cpu = stages.get(job.stage, (t_sub, t_done, 0.0))
            if isinstance(res, JobResult):
                cpu += res.cpu_s
                startup += res.startup_cpu_s
            stages[job.stage] = (min(lo, t_sub), max(hi, t_done), cpu)
        times = {s: StageTime(hi - lo, cpu) for s, (lo, hi, cpu) in stages.items()}
        if self.workers:
            times["figure workers start-up"] = StageTime(float("nan"), startup)
        return times

    def close(self) -> None:
        """Wait for every queued job and stop the workers."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def terminate(self) -> None:
        """Cancel pending jobs and stop the workers now (what an interrupt calls)."""
        ex, self._executor = self._executor, None
        if ex is None:
            return
        procs = list((getattr(ex, "_processes", None) or {}).values())
        # The executor's own thread cancels the pending jobs (cancel_futures): a future
        # cancelled from here could race with its handling of the workers terminated below,
        # whose set_exception then raised InvalidStateError in that thread on Python 3.11
        # (CPython gh-107219, fixed in 3.12), printed on stderr after the interrupt's line.
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(2.0)
            if p.is_alive():  # pragma: no cover - SIGTERM is not ignored by the workers
                p.kill()
                p.join(1.0)
