"""Atomic file output shared by every writer in rvdjax (configs, runs, sweeps, checkpoints).

A file is written to a uniquely named temporary file in the same directory, flushed and
fsynced, then moved over the target with ``os.replace``, so a reader never sees a partial
file and an interrupted run leaves either the old file or the new one. Temporary files are
named ``.<name>.<hex>.tmp`` and removed on any failure.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import secrets
import stat
from typing import Any

import numpy as np

__all__ = ["atomic_write", "atomic_write_npz", "atomic_write_json", "json_value"]


def _fsync_dir(directory: str) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], data: bytes, *, keep_mode: bool = False) -> None:
    """Write ``data`` to ``path`` atomically; ``keep_mode`` keeps an existing file's mode."""
    directory, base = os.path.split(os.path.abspath(os.fspath(path)))
    while True:
        tmp = os.path.join(directory, f".{base}.{secrets.token_hex(6)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            break
        except FileExistsError:  # pragma: no cover
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if keep_mode:
            with contextlib.suppress(FileNotFoundError):
                os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(directory)


def atomic_write_npz(path: str | os.PathLike[str], arrays: dict[str, Any]) -> None:
    """``np.savez`` of ``arrays`` to ``path``, atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def json_value(v: Any) -> Any:
    """Strict JSON: non-finite floats (never settled, diverged) -> ``None``; numpy -> Python."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_value(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_value(v.tolist())
    if isinstance(v, np.generic):
        return json_value(v.item())
    return v


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Strict JSON (see ``json_value``), indented, atomically."""
    text = json.dumps(json_value(obj), indent=2, allow_nan=False) + "\n"
    atomic_write(path, text.encode("utf-8"))
