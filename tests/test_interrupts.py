"""Nothing partial, nothing of the user's destroyed: ``hasta reproduce`` and ``hasta
calibrate-emulator`` run as real processes, interrupted half-way by real SIGINT and SIGTERM, and
run out of disk space (a small tmpfs where the machine allows mounting one, and always a
file-size limit set with setrlimit, which the kernel enforces on every write of the process and
its workers)."""

import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "data" / "emulator" / "manifest.csv"
#: ``hasta`` with Table I's grid replaced by a 72-run one (the rest of reproduce unchanged).
TINY_HASTA = """
import sys
import numpy as np
import hasta_ctrl.study.sweep as sweep
TINY = {"k_l": [3000.0, 5000.0], "d_l": [30.0, 40.0], "E_in": [1.0, 2.25],
        "k_g": [2400.0, 3900.0, 5400.0], "d_g": [15.0, 45.0, 75.0]}
sweep.default_grid = lambda: {k: np.array(v) for k, v in TINY.items()}
from hasta_ctrl.cli import main
sys.exit(main(sys.argv[1:]))
"""
PATIENCE_S = 300  # generous: the machine is shared; the tests check outcomes, never speed


def snapshot(folder):
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = os.path.join(root, name)
            rel = os.path.relpath(p, folder)
            out[rel] = None if os.path.isdir(p) else Path(p).read_bytes()
    return out


def start(args, cwd, preexec_fn=None):
    return subprocess.Popen(
        [sys.executable, "-c", TINY_HASTA, *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=preexec_fn,
    )


def wait_for(proc, condition, what):
    deadline = time.monotonic() + PATIENCE_S
    while not condition():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended (status {proc.returncode}) before {what}:\n{out}\n{err}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"gave up waiting for {what}")
        time.sleep(0.02)


def staged(parent, pattern):
    """Files matching ``pattern`` inside a staging folder below ``parent``."""
    return lambda: any(parent.glob(f".*.tmp-*/{pattern}"))


def finish(proc):
    out, err = proc.communicate(timeout=PATIENCE_S)
    return proc.returncode, out, err


def leftovers(*folders):
    return [p for f in folders if f.exists() for p in f.rglob(".*.tmp-*")]


SIGNALS = [
    (signal.SIGINT, 130, "interrupted"),
    (signal.SIGTERM, 143, "terminated (SIGTERM)"),
]


# ------------------------------------------------------------------------------ reproduce
@pytest.mark.parametrize("sig, status, word", SIGNALS, ids=["SIGINT", "SIGTERM"])
def test_reproduce_interrupted_half_way_writes_nothing(tmp_path, sig, status, word):
    """Signalled once the sweep tables are staged: no out/, no staging folder, one line."""
    proc = start(["reproduce", "--out", "out", "--no-progress"], tmp_path)
    wait_for(proc, staged(tmp_path, "best_leg.csv"), "the sweep tables to be staged")
    proc.send_signal(sig)
    code, out, err = finish(proc)
    assert code == status, err
    assert err == f"hasta reproduce: {word}\n"
    assert list(tmp_path.iterdir()) == [], "partial output or staging folder left"


def test_reproduce_sigterm_during_the_calibration_keeps_the_existing_folder(tmp_path):
    """SIGTERM while the nested calibration stage is filling: the earlier contents of out/
    (a user's file and an earlier run's table) stay exactly as they were."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.md").write_text("my notes")
    (out / "sweep.csv").write_text("an earlier table\n")
    before = snapshot(out)
    proc = start(["reproduce", "--out", "out", "--no-progress"], tmp_path)
    wait_for(proc, staged(out, ".calibration.tmp-*"), "the calibration to start")
    proc.send_signal(signal.SIGTERM)
    code, _, err = finish(proc)
    assert code == 143 and err == "hasta reproduce: terminated (SIGTERM)\n"
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# --------------------------------------------------------------------- calibrate-emulator
@pytest.fixture
def small_manifest(tmp_path):
    """The shipped synthetic set's first 30 trials (two figure pages), copied into tmp_path."""
    lines = MANIFEST.read_text().splitlines()[:31]
    folder = tmp_path / "set"
    (folder / "trials").mkdir(parents=True)
    for line in lines[1:]:
        name = line.split(",")[0]
        shutil.copyfile(MANIFEST.parent / name, folder / name)
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")
    return folder / "manifest.csv"


def test_calibrate_sigterm_while_drawing_keeps_the_folder_and_the_users_pages(
    tmp_path, small_manifest
):
    out = tmp_path / "cal"
    out.mkdir()
    (out / "trials_03.png").write_bytes(b"the user's own page")
    before = snapshot(out)
    args = ["calibrate-emulator", str(small_manifest), "--out", "cal", "--no-progress"]
    proc = start(args, tmp_path)
    wait_for(proc, staged(out, "trials_01.png"), "the first figure page")
    proc.send_signal(signal.SIGTERM)
    code, _, err = finish(proc)
    assert code == 143 and err == "hasta calibrate-emulator: terminated (SIGTERM)\n"
    assert snapshot(out) == before
    assert not leftovers(tmp_path)


@pytest.mark.parametrize("sig, status, word", SIGNALS, ids=["SIGINT", "SIGTERM"])
def test_calibrate_interrupted_while_fitting_leaves_no_folders(
    tmp_path, small_manifest, sig, status, word
):
    args = ["calibrate-emulator", str(small_manifest), "--out", "new/deeper/cal", "--no-progress"]
    proc = start(args, tmp_path)
    wait_for(proc, lambda: any(tmp_path.glob(".cal.tmp-*")), "the staging folder")
    proc.send_signal(sig)
    code, _, err = finish(proc)
    assert code == status and err == f"hasta calibrate-emulator: {word}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


# -------------------------------------------------------------------------------- full disk
def _can_mount_tmpfs() -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    probe = tempfile.mkdtemp()
    try:
        ok = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", probe], capture_output=True
        )
        if ok.returncode != 0:
            return False
        subprocess.run(["umount", probe], check=True)
        return True
    finally:
        os.rmdir(probe)


DISKS = ["file-size-limit"] + (["small-tmpfs"] if _can_mount_tmpfs() else [])


@pytest.fixture(params=DISKS)
def small_disk(request, tmp_path):
    """(folder, preexec_fn): a folder where writing ~40 kB works and more fails with a disk
    error: ENOSPC on a 64 kB tmpfs, or EFBIG from a per-process file-size limit."""
    folder = tmp_path / "disk"
    folder.mkdir()
    if request.param == "small-tmpfs":
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)], check=True)
        yield folder, None
        subprocess.run(["umount", str(folder)], check=True)
    else:

        def limit():
            resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))

        yield folder, limit


def test_reproduce_on_a_full_disk_exits_2_naming_the_path(small_disk):
    folder, preexec = small_disk
    proc = start(["reproduce", "--out", "out", "--no-progress"], folder, preexec)
    code, out, err = finish(proc)
    assert code == 2, (out, err)
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("hasta reproduce: error: cannot write ")
    assert str(folder / "out") in err or "out/" in err
    assert "No space left on device" in err or "File too large" in err
    assert ".tmp-" not in err  # the path the user knows, not a staging name
    assert "ERROR" not in out  # not reported as a failed step on stdout
    assert list(folder.iterdir()) == []


def test_calibrate_on_a_full_disk_exits_2_and_keeps_the_old_result(tmp_path, small_manifest):
    folder = tmp_path / "disk"
    folder.mkdir()

    def preexec():  # fits.csv of 30 trials is about 9 kB
        resource.setrlimit(resource.RLIMIT_FSIZE, (4_000, 4_000))

    out = folder / "cal"
    out.mkdir()
    (out / "fits.csv").write_text("earlier fits\n")
    before = snapshot(out)
    args = ["calibrate-emulator", str(small_manifest), "--out", "cal", "--no-progress"]
    args.append("--no-figures")
    proc = start(args, folder, preexec)
    code, _, err = finish(proc)
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith("hasta calibrate-emulator: error: cannot write ") and "cal" in err
    assert snapshot(out) == before
