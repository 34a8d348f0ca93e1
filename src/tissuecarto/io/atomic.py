"""Atomic file writes: write to a temporary file beside the target, then rename over it.

Temporary files and folders are created with the modes ``open`` and ``mkdir`` would give
(0666 / 0777 less the umask), so the finished outputs follow the umask like any other file
(0644 under the usual umask 022) and lab-mates on a shared server can read them.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from pathlib import Path

__all__ = ["atomic_dir", "atomic_path", "atomic_write_bytes", "atomic_write_text"]


def _temp_name(path: Path, tail: str) -> Path:
    return path.parent / f".{path.name}.{secrets.token_hex(4)}{tail}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path in the target's folder; on success rename it to ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was, so a reader
    never sees a half-written file. The temporary name ends with ``suffix`` (default: the
    target's own suffix) so that writers which choose the format by extension keep working.
    The file is created empty with mode 0666 less the umask (``tempfile.mkstemp`` would give
    0600 whatever the umask).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tail = ".part" + (path.suffix if suffix is None else suffix)
    while True:
        tmp_path = _temp_name(path, tail)
        try:
            fd = os.open(tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:  # pragma: no cover - a 32-bit random name already taken
            continue
        os.close(fd)
        break
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a new empty temporary folder beside ``path``; on success it replaces ``path``.

    For outputs that are folders (OME-Zarr). An existing ``path`` is moved aside, the new
    folder renamed into place, then the old one removed; on an exception the temporary folder
    is removed and ``path`` is left as it was. The folder is made with mode 0777 less the
    umask, like ``mkdir``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = _temp_name(path, ".part")
        try:
            os.mkdir(tmp)
        except FileExistsError:  # pragma: no cover
            continue
        break
    try:
        yield tmp
        old = None
        if path.exists():
            old = _temp_name(path, ".old")
            os.replace(path, old)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically and return the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))
