"""Files that appear whole or not at all: written beside their place, then renamed into it.

A crash, a full disk or a killed process mid-write leaves the file as it was (or absent), never
half of it, and the temporary file is removed on any failure. ``storage`` keeps its own (its blob
store and exports), since it never imports the model library.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, mode: int = 0o644, durable: bool = False) -> Iterator[Path]:
    """A fresh temporary path in ``path``'s folder to write to; when the block ends without an
    error it becomes ``path`` (an atomic rename), with ``mode`` (a file meant to be shared: the
    temporary file is private); on any error it is removed and the error goes on. ``durable``:
    the file's bytes and the rename are flushed to the disk before returning."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if durable:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
        if durable:
            dir_fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(
    path: str | os.PathLike, data: bytes | str, *, mode: int = 0o644, durable: bool = False
) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` whole or not at all (:func:`atomic_path`)."""
    with atomic_path(path, mode=mode, durable=durable) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)
