"""One owner per run folder: an exclusive advisory lock on ``DIR/.rvdjax.lock``, held for a run.

Two runs pointed at one output directory would mix their files (one run's chunks with the
other's manifest); a resumable run (a Monte Carlo sweep, a tuning run) therefore takes the
folder's lock before it writes anything and keeps it until it returns. A second process
trying meanwhile gets :class:`LockError`, one line naming the holder (pid, host, command,
since when) as the holder wrote it into the file. The lock is ``flock`` on the open file
(``fcntl``; on NFS the kernel maps it to a POSIX byte-range lock across hosts), so the kernel
releases it when the holder dies, however it dies: a lock file left by a dead process is not
held, and the next run takes it over (and says whose it was, :attr:`Held.stale`). The file
is never removed (removing it would let two processes lock two different files). Within one
process the lock is re-entrant (the command line and the study it calls both take it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from rvdjax._errors import UserError

__all__ = ["LOCK_NAME", "LockError", "Held", "hold", "holder_text"]

#: The lock file inside a run folder.
LOCK_NAME = ".rvdjax.lock"


class LockError(UserError, RuntimeError):
    """The run folder is held by another process (or cannot be locked)."""


@dataclasses.dataclass
class Held:
    """A lock this process holds: ``path`` of the file; ``stale``: the holder a dead process
    left in it (its text), or None."""

    path: Path
    stale: str | None
    fd: int
    count: int = 1


_held: dict[str, Held] = {}

#: errno values of a file system without ``flock``: then the lock is only the holder's record
#: (a live holder on this host refuses; see :func:`_record_alive`).
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


def holder_text(info: dict) -> str:
    """``pid P on HOST (COMMAND), since TIME``, from a lock file's record."""
    cmd = str(info.get("command", ""))[:160]
    since = info.get("since")
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(since)) if since else "?"
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')} ({cmd}), since {when}"


def _read(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 65536)
        info = json.loads(data.decode("utf-8")) if data.strip() else {}
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def _record_alive(info: dict) -> bool:
    """Whether the recorded holder is a live process of this host other than this one."""
    if info.get("host") != socket.gethostname() or not isinstance(info.get("pid"), int):
        return bool(info)  # another host's holder: cannot be checked, taken as alive
    if info["pid"] == os.getpid():
        return False
    try:
        os.kill(info["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_fd(fd: int) -> bool | None:
    """Take the exclusive lock without waiting: True, False when another process holds it;
    None where the file system has no locks."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as exc:
        if exc.errno in _NO_LOCKS:
            return None
        raise
    return True


@contextlib.contextmanager
def hold(directory: str | os.PathLike[str], what: str = "") -> Iterator[Held]:
    """Hold the lock of ``directory`` (created if missing) for the block; ``what``: the text
    of this run in the record (default: the command line). Raises :class:`LockError` naming
    the holder when another process holds it."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LockError(f"{directory}: cannot create the run folder: {exc.strerror}") from None
    key = os.path.realpath(directory)
    if key in _held:
        _held[key].count += 1
        try:
            yield _held[key]
        finally:
            _held[key].count -= 1
        return
    path = directory / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise LockError(f"{path}: cannot open the run folder's lock: {exc.strerror}") from None
    try:
        got = _lock_fd(fd)
        old = _read(fd)
        if got is False or (got is None and _record_alive(old)):
            fresh = old and (got is None or _record_alive(old))
            who = holder_text(old) if fresh else "another process (starting: no record yet)"
            raise LockError(
                f"{directory} is in use by {who}: one run per output directory; wait for it "
                "to finish (or stop it), or choose another --out"
            )
        stale = holder_text(old) if old and old.get("pid") != os.getpid() else None
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": what or " ".join(sys.argv)[:300],
            "since": time.time(),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode("utf-8"), 0)
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        raise
    held = Held(path, stale, fd)
    _held[key] = held
    try:
        yield held
    finally:
        del _held[key]
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)  # released: no record left to read as a holder
        os.close(fd)  # closing releases the flock
