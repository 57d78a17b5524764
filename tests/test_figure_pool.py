"""The figure pool (hasta_ctrl.figure_pool): jobs in workers, errors, folders, interrupts."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hasta_ctrl.figure_pool import FigureJob, FigurePool, JobResult, describe_error, run_job


def draw_png(tag, out_dir):
    """A real (small) matplotlib PNG named after ``tag``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1.5))
    FigureCanvasAgg(fig)
    fig.add_subplot().plot([0, 1, 2], [1, 0, 1])
    path = Path(out_dir) / f"{tag}.png"
    fig.savefig(path)
    return path


def fail(message, out_dir):
    raise ValueError(message)


def escape(out_dir):
    path = Path(out_dir).parent / "escaped.png"
    path.write_bytes(b"x")
    return path


def sleep_then_draw(marker, seconds, out_dir):
    Path(marker).write_text(str(os.getpid()))
    time.sleep(seconds)
    return draw_png("late", out_dir)


def _job(func, *args, out, stage="figures", name=None):
    return FigureJob(stage, name or func.__name__, func, args, out)


def _dead(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            state = [line for line in fh if line.startswith("State")][0].split()[1]
    except OSError:
        return True
    return state == "Z"


@pytest.mark.parametrize("workers", [0, 2])
def test_jobs_run_and_report_their_files(tmp_path, workers):
    out = tmp_path / "figs"
    jobs = [_job(draw_png, f"f{i}", out=out, name=f"f{i}") for i in range(4)]
    jobs.append(_job(draw_png, "cal", out=tmp_path / "cal", stage="calibration figures"))
    with FigurePool(workers) as pool:
        pool.start()
        pool.submit(jobs)
        results = pool.results()
        times = pool.stage_times()
    assert [job.name for job, _ in results] == ["f0", "f1", "f2", "f3", "draw_png"]
    for job, res in results:
        assert isinstance(res, JobResult), res
        (path,) = res.paths
        assert path.parent == job.out_dir and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert res.cpu_s > 0 and res.wall_s > 0
        assert (res.pid == os.getpid()) == (workers == 0)
    assert times["figures"].cpu_s >= sum(r.cpu_s for j, r in results if j.stage == "figures")
    assert times["calibration figures"].wall_s > 0
    assert ("figure workers start-up" in times) == (workers > 0)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_failing_job_does_not_stop_the_others(tmp_path, workers):
    with FigurePool(workers) as pool:
        pool.submit([_job(fail, "no data", out=tmp_path), _job(draw_png, "ok", out=tmp_path)])
        (_, bad), (_, good) = pool.results()
    assert isinstance(bad, ValueError) and "no data" in str(bad)
    text = describe_error(bad)
    assert text.startswith("ValueError: no data (test_figure_pool.py:"), text
    assert isinstance(good, JobResult) and good.paths[0].is_file()


def test_a_job_may_not_write_outside_its_folder(tmp_path):
    with pytest.raises(RuntimeError, match="outside its folder"):
        run_job(_job(escape, out=tmp_path / "inside"))
    with FigurePool(1) as pool:
        pool.submit([_job(escape, out=tmp_path / "inside")])
        ((_, res),) = pool.results()
    assert isinstance(res, RuntimeError) and "outside its folder" in str(res)


def test_an_exception_in_the_main_process_stops_the_workers(tmp_path):
    marker = tmp_path / "started"
    pool = FigurePool(1)
    with pytest.raises(KeyboardInterrupt):
        with pool:
            pool.submit([_job(sleep_then_draw, str(marker), 60.0, out=tmp_path)])
            while not marker.exists():
                time.sleep(0.02)
            raise KeyboardInterrupt
    worker = int(marker.read_text())
    for _ in range(200):  # terminate() has joined the workers; allow the reaper a moment
        if _dead(worker):
            break
        time.sleep(0.02)
    assert _dead(worker)
    assert not (tmp_path / "late.png").exists()


_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    import time
    from pathlib import Path
    from hasta_ctrl.figure_pool import FigurePool
    from test_figure_pool import _job, sleep_then_draw

    out = Path({out!r})
    try:
        with FigurePool(1) as pool:
            pool.submit([_job(sleep_then_draw, str(out / "started"), 60.0, out=out)])
            pool.results()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    """
)


def _run_script(tmp_path):
    script = tmp_path / "script.py"
    script.write_text(_SCRIPT.format(tests=str(Path(__file__).parent), out=str(tmp_path)))
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    marker = tmp_path / "started"
    for _ in range(1500):
        if marker.exists() and marker.read_text():
            break
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    assert marker.exists(), proc.communicate()
    return proc, int(marker.read_text())


def test_ctrl_c_reaches_the_main_process_only_and_stops_the_workers(tmp_path):
    proc, worker = _run_script(tmp_path)
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal sends: the whole process group
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert err.strip() == "interrupted", err  # no tracebacks from the workers
    for _ in range(250):
        if _dead(worker):
            break
        time.sleep(0.02)
    assert _dead(worker)


def test_workers_exit_when_the_main_process_dies(tmp_path):
    proc, worker = _run_script(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    for _ in range(250):
        if _dead(worker):
            break
        time.sleep(0.02)
    assert _dead(worker)
