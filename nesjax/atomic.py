"""Atomic file writes: a file appears whole or not at all, even if the process is
killed mid-write (a temporary sibling, fsync, ``os.replace``). The bottom floor: it
imports nothing of nesjax, so every layer (physics' system files, a map's store, the
studies' checkpoints, the result writers of ``nesjax.io``) can use it."""

from __future__ import annotations

import os
import pathlib
import tempfile


def atomic_path(path: str | os.PathLike) -> tuple[pathlib.Path, pathlib.Path]:
    """A temporary sibling of ``path`` to write first and ``commit`` after (the file
    appears whole or not at all, even if the process is killed mid-write)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    return path, pathlib.Path(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def commit(tmp: str | os.PathLike, path: str | os.PathLike) -> pathlib.Path:
    """Give ``tmp`` the permissions of a newly created file (0666 less the user's
    umask: ``mkstemp`` makes 0600 files) and move it onto ``path`` atomically."""
    tmp, path = pathlib.Path(tmp), pathlib.Path(path)
    mode = 0o777 if tmp.is_dir() else 0o666
    os.chmod(tmp, mode & ~_umask())
    os.replace(tmp, path)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (temporary sibling, fsync, rename)."""
    path, tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        return commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode())
