"""Several consoles may record into one dataset. Each holds an exclusive lock (flock) on every
.partial file it writes, from before the file's name appears until it is renamed into place, so
that a console starting up (or `data recover`) rebuilds only the partial files whose writer is
gone. The kernel drops a dead process's locks, even after SIGKILL."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

# A file system without hard links (some FUSE mounts): the file is made under its own name and
# locked at once, which leaves a starting console a moment to take it for a crash's.
NO_LINKS = (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK)


def create_locked(path: Path, opener: Any = open) -> IO[bytes]:
    """A new file at `path` for writing, locked by this process before its name appears: made under
    a private name, locked, then linked into place. FileExistsError if `path` is taken."""
    private = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}")
    stream: IO[bytes] = opener(private, "xb")
    try:
        fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # a fresh file: nobody else holds it
        try:
            os.link(private, path)
        except OSError as error:
            if error.errno not in NO_LINKS:
                raise
            stream.close()
            stream = opener(path, "xb")
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BaseException:
        stream.close()
        raise
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(private)
    return stream


@contextlib.contextmanager
def abandoned(path: Path) -> Iterator[bool]:
    """Whether the file at `path` has no writer any more: True holds its lock for the block, so no
    console can take it meanwhile; False while a console writes it, or once it is gone (renamed
    into place by its writer)."""
    try:
        stream = open(path, "rb")  # noqa: SIM115  closed below
    except FileNotFoundError:
        yield False
        return
    with stream:
        try:
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            same = os.stat(path).st_ino == os.fstat(stream.fileno()).st_ino
        except FileNotFoundError:
            same = False  # finished and renamed between the open and the lock
        yield same
