"""Atomic output files: written to a temporary file beside the target, renamed into place only
once complete, so no reader ever sees a partial result."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "default_mode"]


def default_mode(full: int = 0o666) -> int:
    """``full`` less the process umask: the mode a plain ``open``/``mkdir`` would give
    (``0o666`` for files, ``0o777`` for folders); ``mkstemp``/``mkdtemp`` make theirs private."""
    umask = os.umask(0)
    os.umask(umask)
    return full & ~umask


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder; on success it replaces ``path`` (with the
    usual permissions), on any error it is removed and ``path`` is left as it was."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, default_mode())
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
