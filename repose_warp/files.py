"""Output files: every file repose-warp writes goes through :func:`atomic_output`.

A writer fills a temporary file beside the target (``.tmp-<pid>-<random>-<name>``); on success it is
flushed to disk (fsync), given plain umask permissions and renamed over the target, and the folder entry is
synced too, so a reader sees the old file or the complete new one, never half of it. On error the temporary is
removed; temporaries left by a process that was killed are removed by the next write into the same folder.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile

__all__ = ["atomic_output", "atomic_write_bytes", "remove_stale_temporaries", "fresh_path"]

_TMP = re.compile(r"^\.tmp-(\d+)-")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[str]:
    """Remove ``.tmp-<pid>-*`` files in ``folder`` whose writing process no longer runs; returns their paths."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        match = _TMP.match(name)
        if match and not _alive(int(match.group(1))):
            path = os.path.join(folder, name)
            with contextlib.suppress(OSError):
                os.unlink(path)
                removed.append(path)
    return removed


def _fsync_path(path: str, directory: bool = False):
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, overwrite: bool = False, suffix: str | None = None):
    """Context yielding a temporary path beside ``path``; on success it is synced and renamed to ``path``.

    Args:
        path: the file to write (its folder is created if needed).
        overwrite: replace an existing ``path``; otherwise FileExistsError (nothing is written).
        suffix: end of the temporary's name (default: ``path``'s base name), for writers that go by extension.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; choose another output path (nothing was overwritten)")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    remove_stale_temporaries(folder)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".tmp-{os.getpid()}-",
                               suffix="-" + (os.path.basename(path) if suffix is None else suffix))
    os.close(fd)
    try:
        yield tmp
        _fsync_path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600
        os.replace(tmp, path)
        _fsync_path(folder, directory=True)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = False) -> str:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_output`); returns the path."""
    with atomic_output(path, overwrite) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return os.fspath(path)


def fresh_path(path: str | os.PathLike) -> str:
    """``path`` if nothing is there, else the first free ``stem-2.ext``, ``stem-3.ext``, ... beside it."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return path
    stem, ext = os.path.splitext(path)
    k = 2
    while os.path.exists(f"{stem}-{k}{ext}"):
        k += 1
    return f"{stem}-{k}{ext}"
