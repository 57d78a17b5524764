"""Outputs that appear whole or not at all, and interrupts that clean up after themselves.

- :func:`atomic_path`: one file, written to a temporary file beside its target and renamed into
  place only once complete, so no reader ever sees a partial result.
- :class:`Staging`: a folder of outputs (files and subfolders) built in a hidden staging folder
  and published at the end; on any error, Ctrl-C or SIGTERM nothing is published and the staging
  folder is removed.
- :func:`sigterm_as_interrupt`: SIGTERM (what ``timeout``, ``kill`` and CI cancellation send)
  raises :class:`Terminated`, a ``KeyboardInterrupt``, so the same clean-up runs as for Ctrl-C.

Output paths that are symbolic links are written through: the file (or folder) the link points
to is replaced, the link stays. A link to something that is not a regular file (a device, a
FIFO) is refused. Write failures raise :class:`OutputError` (an ``OSError``) whose message is
one line naming the output path as the user gave it, never a temporary name.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import stat
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "LEDGER",
    "SIGINT_EXIT_STATUS",
    "SIGTERM_EXIT_STATUS",
    "OutputError",
    "Staging",
    "Terminated",
    "atomic_path",
    "default_mode",
    "resolve_output",
    "same_file",
    "sigterm_as_interrupt",
]

#: Exit statuses of the ``hasta`` command after Ctrl-C (SIGINT) and SIGTERM: 128 + the signal.
SIGINT_EXIT_STATUS = 130
SIGTERM_EXIT_STATUS = 143
#: The list of the files hasta wrote into a published folder, with their SHA-256 (see Staging).
LEDGER = ".hasta-outputs.json"
_LEDGER_SCHEMA = "hasta-outputs/1"
#: errno values that mean the storage itself failed (full, over quota, too large, read-only, I/O).
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO})


class OutputError(OSError):
    """An output could not be written; ``str()`` is one line naming the path."""

    def __init__(self, message: str, errno_: int | None = None, filename=None) -> None:
        super().__init__(errno_, message)
        self.filename = None if filename is None else str(filename)

    def __str__(self) -> str:
        return str(self.strerror)


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived inside :func:`sigterm_as_interrupt` (a ``KeyboardInterrupt``, so every
    ``finally`` and clean-up that runs for Ctrl-C runs for it too)."""


def _reason(exc: BaseException) -> str:
    return (getattr(exc, "strerror", None) or str(exc)).strip() or type(exc).__name__


def default_mode(full: int = 0o666) -> int:
    """``full`` less the process umask: the mode a plain ``open``/``mkdir`` would give
    (``0o666`` for files, ``0o777`` for folders); ``mkstemp``/``mkdtemp`` make theirs private."""
    umask = os.umask(0)
    os.umask(umask)
    return full & ~umask


def resolve_output(path: str | os.PathLike) -> Path:
    """The file an output path names: a symbolic link is followed (written through, never
    replaced by a regular file); any other path is returned as given."""
    p = Path(path)
    return Path(os.path.realpath(p)) if p.is_symlink() else p


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two output paths name the same file: equal after resolving ``.``, ``..`` and
    symbolic links, or (when both exist) the same inode (hard links)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_regular(target: Path, shown) -> None:
    if os.path.lexists(target) and not target.is_file():
        kind = "a folder" if target.is_dir() else "not a regular file"
        raise OutputError(f"cannot write {shown}: {target} is {kind}", errno.EINVAL, shown)


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so format inference by suffix works);
    on success it replaces ``path`` (keeping an existing file's permissions, else the usual
    ones), on any error it is removed and ``path`` is left as it was. A symbolic link is written
    through. ``OSError`` inside the block becomes :class:`OutputError` naming ``path``."""
    target = resolve_output(path)
    _check_regular(target, path)
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{target.stem}.tmp-", suffix=target.suffix, dir=target.parent
        )
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {_reason(exc)}", exc.errno, path) from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode) if target.is_file() else default_mode()
        os.chmod(tmp, mode)
        yield tmp
        os.replace(tmp, target)
    except OutputError:
        raise
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {_reason(exc)}", exc.errno, path) from None
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


# ------------------------------------------------------------------------------------- signals
_handler_pid: int | None = None


def _on_sigterm(signum, frame) -> None:
    if os.getpid() != _handler_pid:  # a forked worker inherited the handler: die as usual
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
        return
    raise Terminated("SIGTERM")


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread instead of
    killing the process (only where SIGTERM has its default action; nested use is a no-op).
    Forked worker processes that inherit the handler still die on SIGTERM as usual."""
    global _handler_pid
    if not _main_thread() or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    _handler_pid = os.getpid()
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def _signals_held(deliver: bool = True) -> Iterator[None]:
    """Defer SIGINT and SIGTERM until the block ends (a short step that must not be cut half-way:
    publishing, undoing, cleaning up); then deliver the first one (``deliver``) or drop it."""
    if not _main_thread():
        yield
        return
    got: list[int] = []

    def record(signum, frame) -> None:
        got.append(signum)

    old = {}
    for s in (signal.SIGINT, signal.SIGTERM):
        old[s] = signal.signal(s, record)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)
        if got and deliver:
            signal.raise_signal(got[0])


# ------------------------------------------------------------------------------------- staging
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_ledger(folder: Path) -> dict[str, str]:
    """The files an earlier run recorded in ``folder`` (empty if none or unreadable)."""
    try:
        data = json.loads((folder / LEDGER).read_text(encoding="utf-8"))
        files = data["files"] if data.get("schema") == _LEDGER_SCHEMA else {}
        return {str(k): str(v) for k, v in files.items()}
    except (OSError, ValueError, TypeError, AttributeError, KeyError, RecursionError):
        return {}


def _inside(rel: str) -> bool:
    parts = Path(rel).parts
    return bool(parts) and not Path(rel).is_absolute() and ".." not in parts


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _put(src: Path, dst: Path) -> None:
    """Move ``src`` onto ``dst`` in one step (a copy renamed into place across file systems)."""
    try:
        os.replace(src, dst)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
        fd, tmp = tempfile.mkstemp(prefix=f".{dst.stem}.tmp-", suffix=dst.suffix, dir=dst.parent)
        os.close(fd)
        try:
            shutil.copyfile(src, tmp)
            os.chmod(tmp, stat.S_IMODE(os.stat(src).st_mode))
            os.replace(tmp, dst)
        finally:
            if os.path.lexists(tmp):
                os.unlink(tmp)


class Staging:
    """Build a folder of outputs aside and publish it whole::

        with Staging(out, label="--out") as stage:
            ...  # write files and subfolders into stage.path
            stage.publish(last=("mapping.json",))

    - A new ``out`` (missing parents included) is staged in a hidden sibling folder in its
      deepest existing ancestor; :meth:`publish` creates the missing parents and renames the
      staging folder into place: one step, nothing of it is visible before.
    - An existing ``out`` is staged inside it (``.<name>.tmp-*``). :meth:`publish` replaces only
      the names this run writes, with SIGINT/SIGTERM held off; if any step fails, the steps done
      are undone, so the folder holds the complete old set or the complete new set. Other files
      are never touched, except files that an earlier run recorded in the folder's ledger
      (:data:`LEDGER`: names and SHA-256) and that this run does not write again: those are
      removed while they are unchanged (e.g. figure pages of an earlier, larger run).
    - Leaving the block without :meth:`publish` (an error, Ctrl-C, SIGTERM) runs the
      :meth:`on_abort` hooks, then removes the staging folder; nothing else has changed.
      Create worker pools that write into ``stage.path`` inside the block, so that they are
      shut down before the staging folder is removed.
    - Inside the block SIGTERM raises :class:`Terminated` (see :func:`sigterm_as_interrupt`).

    ``out`` a symbolic link: the folder it points to is published into. A failure raises
    :class:`OutputError` naming ``out``; ``OSError`` messages that name files in the staging
    folder are rewritten to name their place in ``out``.
    """

    def __init__(self, out: str | os.PathLike, *, label: str = "the output folder") -> None:
        self.out = Path(out)
        self.label = label
        self.target = Path(os.path.realpath(self.out))
        self._hooks: list[Callable[[], object]] = []
        self.published = False
        self._keep = False
        self._sigterm = None
        if os.path.lexists(self.target) and not self.target.is_dir():
            self._fail(f"{self.out} exists and is not a folder", errno.ENOTDIR)
        root = self.target
        while not root.exists():
            root = root.parent
        if not root.is_dir():
            self._fail(f"{root} is not a folder", errno.ENOTDIR)
        self._root = root
        try:
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.target.name}.tmp-", dir=root))
        except OSError as exc:
            self._fail(_reason(exc), exc.errno)

    def _fail(self, why: str, errno_: int | None = None):
        raise OutputError(f"cannot write to {self.label} {self.out}: {why}", errno_, self.out)

    # -- use
    def __enter__(self) -> Staging:
        self._sigterm = sigterm_as_interrupt()
        self._sigterm.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close(interrupted=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))
        finally:
            if self._sigterm is not None:
                self._sigterm.__exit__(None, None, None)
                self._sigterm = None
        if isinstance(exc, OutputError) and str(self.path) in str(exc):
            shown = self.final(exc.filename) if exc.filename else self.out
            raise OutputError(self._rewrite(str(exc)), exc.errno, shown) from None
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            name = getattr(exc, "filename", None)
            stage = str(self.path)
            if stage in str(exc) or (name is not None and stage in str(name)):
                shown = self.final(name) if name is not None else self.out
                reason = exc.strerror or self._rewrite(str(exc))
                raise OutputError(f"cannot write {shown}: {reason}", exc.errno, shown) from None
            if exc.errno in DISK_ERRNOS:
                raise OutputError(
                    f"cannot write to {self.label} {self.out}: {_reason(exc)}", exc.errno, self.out
                ) from None

    def on_abort(self, hook: Callable[[], object]) -> None:
        """Call ``hook()`` before the staging folder is removed on failure (e.g. terminate a
        worker pool that writes into it)."""
        self._hooks.append(hook)

    def final(self, path: str | os.PathLike) -> Path:
        """Where a path inside the staging folder will be once published (as the user spelled
        ``out``); other paths are returned unchanged."""
        p = Path(path)
        try:
            return self.out / p.relative_to(self.path)
        except ValueError:
            return p

    def owns(self, exc: BaseException) -> bool:
        """Whether ``exc`` is a failure to write the outputs (a storage error such as a full
        disk, or an ``OSError`` about a file in the staging folder); such errors should end
        the run rather than be reported as one failed step."""
        if not isinstance(exc, OSError):
            return False
        if isinstance(exc, OutputError) or exc.errno in DISK_ERRNOS:
            return True
        return str(self.path) in f"{exc} {getattr(exc, 'filename', '')}"

    def _rewrite(self, text: str) -> str:
        return text.replace(str(self.path), str(self.out))

    def close(self, interrupted: bool = False) -> None:
        """Remove the staging folder (after the abort hooks if nothing was published)."""
        if not self.published:
            for hook in self._hooks:
                try:
                    hook()
                except Exception:  # noqa: BLE001, S110 - clean-up goes on regardless
                    pass
        if self._keep:
            return
        with _signals_held(deliver=not interrupted):
            shutil.rmtree(self.path, ignore_errors=True)

    # -- publishing
    def publish(self, last: tuple[str, ...] = ()) -> Path:
        """Publish the staging folder's content into ``out`` (see the class doc); ``last``:
        top-level names published after every other (a reader that sees them sees the rest).
        Returns ``out``."""
        files = sorted(
            Path(root, f).relative_to(self.path).as_posix()
            for root, _dirs, names in os.walk(self.path)
            for f in names
        )
        ledger = {rel: _sha256(self.path / rel) for rel in files if Path(rel).name != LEDGER}
        ledger_text = json.dumps({"schema": _LEDGER_SCHEMA, "files": ledger}, indent=1)
        with _signals_held():
            (self.path / LEDGER).write_text(ledger_text + "\n", encoding="utf-8")
            if not self.target.exists() and self._publish_new():
                self.published = True
                return self.out
            self._merge(files, last)
        self.published = True
        return self.out

    def _publish_new(self) -> bool:
        """Rename the staging folder into place, creating missing parents; False if ``out``
        appeared meanwhile (then it is merged into)."""
        created = []
        try:
            missing = []
            p = self.target.parent
            while not p.exists():
                missing.append(p)
                p = p.parent
            for d in reversed(missing):
                os.mkdir(d)
                created.append(d)
            os.chmod(self.path, default_mode(0o777))  # mkdtemp makes it private; out/ should not be
            os.rename(self.path, self.target)
            return True
        except OSError as exc:
            for d in reversed(created):
                try:
                    os.rmdir(d)
                except OSError:
                    pass
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY) and self.target.is_dir():
                return False
            self._fail(_reason(exc), exc.errno)
        return False  # pragma: no cover

    def _merge(self, files: list[str], last: tuple[str, ...]) -> None:
        target = self.target
        new = set(files) | {LEDGER}
        stale = []
        for rel, digest in _read_ledger(target).items():
            p = target / rel
            if rel in new or not _inside(rel) or p.is_symlink() or not p.is_file():
                continue
            try:
                if _sha256(p) == digest:
                    stale.append(rel)
            except OSError:
                continue
        # -- check everything before changing anything
        tops = sorted({Path(rel).parts[0] for rel in files} | {LEDGER})
        for rel in files + [LEDGER]:
            parts = Path(rel).parts
            for k in range(1, len(parts)):
                d = target.joinpath(*parts[:k])
                if os.path.lexists(d) and not d.is_dir():
                    self._fail(f"{self.out.joinpath(*parts[:k])} exists and is not a folder")
            dst = target / rel
            if dst.is_dir():
                self._fail(f"{self.out / rel} is a folder")
            real = resolve_output(dst)
            if os.path.lexists(real) and not real.is_file():
                self._fail(f"{self.out / rel} is not a regular file")
        if not os.access(target, os.W_OK | os.X_OK):
            self._fail("permission denied", errno.EACCES)

        backup = Path(tempfile.mkdtemp(prefix=".replaced-", dir=self.path))
        journal: list[tuple[str, Path, Path | None]] = []

        def place(rel: str) -> None:
            src, dst = self.path / rel, target / rel
            if src.is_dir() and not src.is_symlink():
                if not os.path.lexists(dst):
                    os.rename(src, dst)
                    journal.append(("dir", dst, src))
                    return
                for child in sorted(os.listdir(src)):
                    place(f"{rel}/{child}")
                return
            real = resolve_output(dst)
            if os.path.lexists(real):
                bak = backup / rel
                _link_or_copy(real, bak)
                journal.append(("replaced", real, bak))
            else:
                journal.append(("added", real, None))
            _put(src, real)

        try:
            for top in tops:
                if top not in last and top != LEDGER:
                    place(top)
            for rel in stale:
                bak = backup / rel
                bak.parent.mkdir(parents=True, exist_ok=True)
                os.replace(target / rel, bak)
                journal.append(("removed", target / rel, bak))
            for top in [t for t in last if t in tops] + [LEDGER]:
                place(top)
        except BaseException as exc:
            try:
                self._undo(journal)
            except OSError as undo:
                self._keep = True
                raise OutputError(
                    f"cannot write to {self.label} {self.out}: publishing failed "
                    f"({_reason(exc)}) and could not be fully undone ({_reason(undo)}); the "
                    f"files it replaced are kept in {backup}",
                    getattr(exc, "errno", None),
                    self.out,
                ) from None
            if isinstance(exc, OSError):
                self._fail(f"publishing failed, nothing changed ({_reason(exc)})", exc.errno)
            raise

    @staticmethod
    def _undo(journal) -> None:
        for kind, dst, other in reversed(journal):
            if kind == "dir":
                os.rename(dst, other)
            elif kind == "added":
                if os.path.lexists(dst):
                    os.unlink(dst)
            else:  # replaced or removed: the original is back in place
                os.replace(other, dst)
