"""Reading an input file without trusting it: a regular file only (a FIFO or device is refused before it
is opened, and again after, in case it was swapped in between), never more than a stated size."""

from __future__ import annotations

import os
import stat
from pathlib import Path


class FileRefused(Exception):
    """Why a file was not read: `reason` is 'missing', 'unreadable', 'not a regular file' or 'too large'
    (`size` when its stat already said so, `strerror` for an OS error)."""

    def __init__(self, reason: str, size: int | None = None, strerror: str | None = None):
        super().__init__(reason)
        self.reason, self.size, self.strerror = reason, size, strerror


def read_regular_file(path: Path, limit: int) -> bytes:
    """The bytes of `path` if it is a regular file of at most `limit` bytes; FileRefused otherwise."""
    try:
        info = os.stat(path)
    except FileNotFoundError as exc:
        raise FileRefused("missing", strerror=exc.strerror) from None
    except OSError as exc:
        raise FileRefused("unreadable", strerror=exc.strerror) from None
    if not stat.S_ISREG(info.st_mode):
        raise FileRefused("not a regular file")
    if info.st_size > limit:
        raise FileRefused("too large", size=info.st_size)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):  # replaced between the stat and the open
                raise FileRefused("not a regular file")
            data = fh.read(limit + 1)
    except OSError as exc:
        raise FileRefused("unreadable", strerror=exc.strerror) from None
    if len(data) > limit:  # grew after the stat
        raise FileRefused("too large")
    return data
