"""Chunked sweeps on a Dask cluster (``hasta sweep --dask [SCHEDULER_ADDRESS]``).

The chunks of a :class:`hasta_ctrl.study.chunked.Plan` run as Dask tasks
(:func:`hasta_ctrl.study.chunked.run_chunk`, which also encodes each chunk's table, CSV text or
Parquet bytes, on the worker); this process receives the encoded chunks and writes them in
chunk order through the same :class:`~hasta_ctrl.study.chunked.TableSink` as the serial path,
so the table is byte for byte the serial one. At most ``window`` chunks are in flight or waiting
to be written, which bounds this process's memory; each worker holds one chunk at a time
(``threads_per_worker=1``), which bounds the workers'.

Without an address, a ``distributed.LocalCluster`` of ``n_workers`` worker processes on
127.0.0.1 (one thread each, no dashboard) is started and closed afterwards. With an address
(``tcp://host:8786``), the running cluster is used; its workers must have hasta-ctrl installed
(``pip install -e .`` of the same version), and the output is written here, not on the workers.
Start such workers without Dask's default ``MALLOC_TRIM_THRESHOLD_=65536`` (Dask config
``distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null``): with it this code runs
about 30 % slower; the local cluster is started that way.
``dask``/``distributed`` are imported only when this runs.
"""

from __future__ import annotations

import logging
import uuid
from contextlib import contextmanager

from hasta_ctrl.study.chunked import Plan, SweepSummary, collect, run_chunk

__all__ = ["run_dask", "dask_client"]


@contextmanager
def dask_client(address: str | None = None, n_workers: int = 2, memory_limit: str = "4GiB"):
    """A ``distributed.Client``: connected to ``address``, or to a new local cluster of
    ``n_workers`` processes (127.0.0.1, one thread each, no dashboard) closed on exit."""
    if isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1:
        raise ValueError(
            f"the number of Dask workers must be a positive integer, got {n_workers!r}"
        )
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - a dependency of the project
        raise ValueError(f"--dask needs dask[distributed] ({exc})") from None
    if address is not None:
        try:
            client = Client(address, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc return
    # freed memory at once; this NumPy-heavy code (many medium temporaries) then runs about 30 %
    # slower. Unset it for our workers (their memory stays bounded by the chunk size).
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            memory_limit=memory_limit,
            silence_logs=logging.ERROR,
        )
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


def _ordered(client, job, chunks, window: int):
    """Submit the chunks (at most ``window`` ahead of the next one to write) and yield their
    results in chunk order."""
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    index = {}
    finished = {}
    queue = as_completed()
    submitted = 0

    def submit():
        nonlocal submitted
        start, stop = chunks[submitted]
        fut = client.submit(run_chunk, job, start, stop, key=f"hasta-chunk-{token}-{submitted}")
        index[fut.key] = submitted
        queue.add(fut)
        submitted += 1

    while submitted < min(window, len(chunks)):
        submit()
    nxt = 0
    for fut in queue:
        finished[index.pop(fut.key)] = fut.result()
        fut.release()
        while nxt in finished:
            yield finished.pop(nxt)
            nxt += 1
            if submitted < len(chunks):
                submit()


def run_dask(
    plan: Plan,
    out=None,
    kind=None,
    progress=None,
    *,
    address: str | None = None,
    n_workers: int = 2,
    memory_limit: str = "4GiB",
    window: int | None = None,
    client=None,
) -> SweepSummary:
    """Run ``plan``'s chunks on a Dask cluster and stream them to ``out`` (see the module
    docstring); the summary is the serial path's (:func:`hasta_ctrl.study.chunked.run_serial`).
    ``client``: an open ``distributed.Client`` to use instead of connecting or starting one."""
    if client is not None:
        return _run(client, plan, out, kind, progress, window)
    with dask_client(address, n_workers, memory_limit) as own:
        return _run(own, plan, out, kind, progress, window)


def _run(client, plan, out, kind, progress, window):
    threads = sum(client.nthreads().values()) or 1
    job = client.scatter(plan.job, broadcast=True)
    results = _ordered(client, job, plan.chunks, window or 2 * threads + 1)
    return collect(results, plan, out, kind, progress)
