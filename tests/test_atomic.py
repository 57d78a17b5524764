"""hasta_ctrl.atomic: single files and whole folders appear complete or not at all, symbolic
links are written through, nothing of the user's is touched, SIGTERM cleans up like Ctrl-C."""

import errno
import json
import os
import signal
import stat

import pandas as pd
import pytest

from hasta_ctrl import atomic
from hasta_ctrl.atomic import (
    LEDGER,
    OutputError,
    Staging,
    Terminated,
    atomic_path,
    same_file,
    sigterm_as_interrupt,
)
from hasta_ctrl.study.sweep import write_table


def snapshot(folder):
    """Every entry below ``folder``: links as their target, files as their bytes."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = os.path.join(root, name)
            rel = os.path.relpath(p, folder)
            if os.path.islink(p):
                out[rel] = ("link", os.readlink(p))
            elif os.path.isdir(p):
                out[rel] = ("dir",)
            else:
                with open(p, "rb") as fh:
                    out[rel] = ("file", fh.read())
    return out


# ------------------------------------------------------------------------------- one file
def test_atomic_path_writes_through_a_symlink(tmp_path):
    real = tmp_path / "real.csv"
    real.write_text("old\n")
    real.chmod(0o600)
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    with atomic_path(link) as tmp:
        tmp.write_text("new\n")
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text() == "new\n"
    assert stat.S_IMODE(real.stat().st_mode) == 0o600  # an existing file keeps its permissions
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.csv", "real.csv"]


def test_write_table_through_a_symlink_keeps_the_link(tmp_path):
    real = tmp_path / "data" / "table.csv"
    real.parent.mkdir()
    link = tmp_path / "t.csv"
    link.symlink_to(real)  # dangling: the table is created where the link points
    write_table(pd.DataFrame({"a": [1.0]}), link)
    assert link.is_symlink() and pd.read_csv(real)["a"].tolist() == [1.0]
    write_table(pd.DataFrame({"a": [2.0]}), link)
    assert link.is_symlink() and pd.read_csv(real)["a"].tolist() == [2.0]


def test_a_link_to_something_not_a_regular_file_is_refused(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "t.csv"
    link.symlink_to(fifo)
    with pytest.raises(OutputError, match="is not a regular file"):
        with atomic_path(link) as tmp:
            tmp.write_text("x")
    with pytest.raises(ValueError, match="is not a regular file"):
        write_table(pd.DataFrame({"a": [1.0]}), link)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and link.is_symlink()


def test_atomic_path_failure_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "t.csv"
    target.write_text("old\n")
    with pytest.raises(OutputError, match=r"cannot write .*t\.csv: No space left on device"):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_same_file_sees_spellings_links_and_hard_links(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d").mkdir()
    (tmp_path / "a.csv").write_text("x")
    os.link("a.csv", "hard.csv")
    os.symlink("a.csv", "soft.csv")
    for other in (
        "a.csv",
        "./a.csv",
        "d/../a.csv",
        str(tmp_path / "a.csv"),
        "hard.csv",
        "soft.csv",
    ):
        assert same_file("a.csv", other), other
    assert not same_file("a.csv", "b.csv")
    assert same_file("new.csv", "./d/../new.csv")  # neither exists yet


# ----------------------------------------------------------------------------- a new folder
def test_new_folder_and_its_parents_appear_only_on_publish(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with Staging(out) as stage:
        (stage.path / "x.txt").write_text("x")
        (stage.path / "sub").mkdir()
        (stage.path / "sub" / "y.txt").write_text("y")
        assert not (tmp_path / "a").exists()  # staged in the deepest existing folder
        assert stage.path.parent == tmp_path
        stage.publish()
    assert (out / "x.txt").read_text() == "x" and (out / "sub" / "y.txt").read_text() == "y"
    assert stat.S_IMODE(out.stat().st_mode) == atomic.default_mode(0o777)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]
    ledger = json.loads((out / LEDGER).read_text())
    assert sorted(ledger["files"]) == ["sub/y.txt", "x.txt"]


def test_failure_before_publish_leaves_no_folder_and_no_parents(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError):
        with Staging(out) as stage:
            (stage.path / "x.txt").write_text("x")
            raise RuntimeError("a step failed")
    assert list(tmp_path.iterdir()) == []


def test_staging_below_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match=r"cannot write to --out .*file/out: .*is not a folder"):
        Staging(tmp_path / "file" / "out", label="--out")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        Staging(tmp_path / "file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# ------------------------------------------------------------------------ an existing folder
def _earlier_run(out):
    with Staging(out) as stage:
        for name in ("fits.csv", "mapping.json", "trials_01.png", "trials_02.png"):
            (stage.path / name).write_text(f"old {name}")
        stage.publish(last=("mapping.json",))


def test_existing_folder_keeps_the_users_files_and_removes_only_our_unchanged_leftovers(tmp_path):
    out = tmp_path / "cal"
    _earlier_run(out)
    (out / "notes.txt").write_text("mine")
    (out / "trials_07.png").write_text("my own page")  # named like ours, never written by us
    (out / "trials_02.png").write_text("edited by the user after the run")
    with Staging(out) as stage:
        assert stage.path.parent == out  # staged inside the folder itself
        for name in ("fits.csv", "mapping.json"):
            (stage.path / name).write_text(f"new {name}")
        stage.publish(last=("mapping.json",))
    assert (out / "fits.csv").read_text() == "new fits.csv"
    assert (out / "mapping.json").read_text() == "new mapping.json"
    assert not (out / "trials_01.png").exists()  # ours, unchanged, not written again
    assert (out / "trials_02.png").read_text() == "edited by the user after the run"
    assert (out / "trials_07.png").read_text() == "my own page"
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [LEDGER]


@pytest.mark.parametrize("fail_at", [1, 2, 3, 4, 5, 6])
def test_a_failure_while_publishing_is_undone_completely(tmp_path, monkeypatch, fail_at):
    """Publishing into an existing folder is a few renames; if one fails, those done are
    undone: the folder holds exactly the old set (nothing mixed), the user's files untouched."""
    out = tmp_path / "cal"
    _earlier_run(out)
    (out / "notes.txt").write_text("mine")
    (out / "figs").mkdir()
    (out / "figs" / "a.png").write_text("old a")
    before = snapshot(out)
    calls = {"n": 0}
    real_put = atomic._put

    def failing_put(src, dst):
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(dst))
        real_put(src, dst)

    monkeypatch.setattr(atomic, "_put", failing_put)
    with pytest.raises(OutputError, match=r"cannot write to the output folder .*cal: publishing"):
        with Staging(out) as stage:
            for name in ("fits.csv", "mapping.json", "extra.csv"):
                (stage.path / name).write_text(f"new {name}")
            (stage.path / "figs").mkdir()
            (stage.path / "figs" / "a.png").write_text("new a")
            (stage.path / "figs" / "b.png").write_text("new b")
            stage.publish(last=("mapping.json",))
    assert calls["n"] == fail_at
    assert snapshot(out) == before


def test_publishing_into_a_symlinked_folder_and_through_symlinked_files(tmp_path):
    real = tmp_path / "real"
    _earlier_run(real)
    kept = tmp_path / "elsewhere.csv"
    kept.write_text("old fits elsewhere")
    (real / "fits.csv").unlink()
    (real / "fits.csv").symlink_to(kept)
    out = tmp_path / "out"
    out.symlink_to(real)
    with Staging(out) as stage:
        (stage.path / "fits.csv").write_text("new fits")
        (stage.path / "mapping.json").write_text("new map")
        stage.publish()
    assert out.is_symlink() and (real / "fits.csv").is_symlink()
    assert kept.read_text() == "new fits"
    assert (real / "mapping.json").read_text() == "new map"


def test_errors_naming_staged_files_name_their_published_place(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputError) as err:
        with Staging(out) as stage:
            raise OSError(errno.ENOSPC, "No space left on device", str(stage.path / "f" / "x.png"))
    assert str(err.value) == f"cannot write {out / 'f' / 'x.png'}: No space left on device"
    with pytest.raises(OutputError, match=r"cannot write to the output folder .*out: No space"):
        with Staging(out):
            raise OSError(errno.ENOSPC, "No space left on device")
    with pytest.raises(FileNotFoundError):  # not about the outputs: passed on unchanged
        with Staging(out):
            open(tmp_path / "missing-input.txt")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------- signals
def test_sigterm_inside_a_staging_block_is_an_interrupt_that_cleans_up(tmp_path):
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    hooks = []
    with pytest.raises(Terminated):
        with Staging(tmp_path / "out") as stage:
            stage.on_abort(lambda: hooks.append("pool stopped"))
            (stage.path / "x.txt").write_text("x")
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs at the next bytecode boundary
                pass
    assert hooks == ["pool stopped"]
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored
    assert issubclass(Terminated, KeyboardInterrupt)


def test_signals_during_publish_are_held_until_it_is_done(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _earlier_run(out)
    real_put = atomic._put

    def put_then_signal(src, dst):
        real_put(src, dst)
        os.kill(os.getpid(), signal.SIGINT)  # arrives half-way through publishing

    monkeypatch.setattr(atomic, "_put", put_then_signal)
    with pytest.raises(KeyboardInterrupt):
        with Staging(out) as stage:
            for name in ("fits.csv", "mapping.json"):
                (stage.path / name).write_text(f"new {name}")
            stage.publish(last=("mapping.json",))
    # the interrupt came after the whole set was published, never in between
    assert (out / "fits.csv").read_text() == "new fits.csv"
    assert (out / "mapping.json").read_text() == "new mapping.json"
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [LEDGER]


def test_sigterm_as_interrupt_leaves_other_handlers_alone():
    def mine(signum, frame):
        pass

    old = signal.signal(signal.SIGTERM, mine)
    try:
        with sigterm_as_interrupt():
            assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, old)
