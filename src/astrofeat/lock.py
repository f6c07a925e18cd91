"""One writer per output folder: an advisory lock held for the whole run of a writing command.

``render``, ``prepare``, ``import``, ``extract``, ``evaluate``, ``train`` and ``tune`` take
:func:`output_lock` on their output before they read any state there, so two runs into one folder
cannot interleave their files (two renders with different seeds would otherwise both pass the
config check and mix their pairs). The lock is ``fcntl.flock`` on ``<folder>/.astrofeat.lock``,
which holds the holder's pid and command; a second writer is refused with a message naming that
pid. The kernel drops a flock when its process dies, however it dies, so the lock of a killed run
is stale by construction and the next run simply takes it over. Where the filesystem has no
flock (some network filesystems) the pid in the file decides: a live pid refuses, a dead one is
taken over.

A folder that cannot hold the file because it is read-only (a finished dataset on a read-only
copy) is not locked: nobody can write into it, and the command fails on its first write, if any,
naming that file.
"""
from __future__ import annotations

import errno
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

LOCK_FILE = ".astrofeat.lock"


class FolderLocked(OSError):
    """Another live process holds the output lock; the message names its pid and command."""

    def __str__(self) -> str:
        return self.args[0]


def _holder(fd: int) -> tuple[int | None, str]:
    """(pid, command) written in the lock file, (None, "") if unreadable."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 4096).decode("utf-8", "replace").strip()
        pid, _, command = text.partition(" ")
        return int(pid), command
    except (OSError, ValueError):
        return None, ""


def _alive(pid: int | None) -> bool:
    if pid is None or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _refuse(folder: Path, lock: Path, pid: int | None, command: str) -> FolderLocked:
    who = f"pid {pid}" if pid is not None else "an unknown pid"
    what = f" ({command})" if command else ""
    return FolderLocked(f"{folder}: another astrofeat process, {who}{what}, is writing here (lock {lock}); "
                        f"wait for it to finish, stop it, or write into another folder")


def _acquire(lock: Path, folder: Path, command: str) -> int | None:
    """An fd holding the lock on ``lock``, or None where the folder is read-only."""
    import fcntl

    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                return None
            raise OSError(e.errno, f"{lock}: cannot create the lock file ({e.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid, cmd = _holder(fd)
            os.close(fd)
            raise _refuse(folder, lock, pid, cmd) from None
        except OSError as e:
            if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                os.close(fd)
                raise
            # no flock here: fall back to the pid in the file
            pid, cmd = _holder(fd)
            if pid != os.getpid() and _alive(pid):
                os.close(fd)
                raise _refuse(folder, lock, pid, cmd) from None
        # a releasing holder unlinks the file; if we locked an unlinked inode, start again
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, f"{os.getpid()} {command}\n".encode())
        return fd


@contextmanager
def output_lock(folder: str | Path, command: str, lock_name: str = LOCK_FILE) -> Iterator[Path]:
    """Hold the writer lock of ``folder`` (created if missing) for the ``with`` block.

    Raises :class:`FolderLocked` naming the holder when another live process has it. ``lock_name``
    lets a file output (``extract -o F.h5``) lock only itself: ``.F.h5.lock`` beside it.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if e.errno not in (errno.EROFS, errno.EACCES, errno.EPERM) or not folder.is_dir():
            raise
    lock = folder / lock_name
    fd = _acquire(lock, folder, command)
    try:
        yield lock
    finally:
        if fd is not None:
            try:
                os.unlink(lock)  # while still locked: a waiting opener then retries on a fresh file
            except OSError:
                pass
            os.close(fd)


def file_lock(path: str | Path, command: str):
    """:func:`output_lock` for a single output file: ``.<name>.lock`` in its folder."""
    path = Path(path)
    return output_lock(path.parent, command, lock_name=f".{path.name}.lock")
