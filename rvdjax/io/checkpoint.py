"""The one checkpoint codec: a pytree of arrays in an ``.npz`` with a versioned JSON header.

A checkpoint is an uncompressed ``.npz`` (``atomic.npz_bytes``: fixed zip timestamps, so
equal trees give equal bytes) written atomically. It holds one array per leaf of the tree,
named by the leaf's path (dictionary keys, attribute names and sequence indices joined by
``/``, e.g. ``estimator/output/kernel`` or ``opt_state/1/0/mu/k1``), and ``__header__``, a
JSON object::

    {"format": FORMAT, "version": VERSION, "leaves": {name: [dtype, shape], ...}, "meta": {...}}

``FORMAT`` and ``VERSION`` are the caller's (e.g. ``"rvdjax-nn"``, 1): loading a file of
another format or version, a file that is not an ``.npz``, one without a header, or one whose
arrays do not match the expected tree (missing, unexpected, or another shape) is a
:class:`CheckpointError` that names the file and what differs. Every file stays readable with
``numpy.load`` alone.

:func:`load` with a ``template`` returns a tree of the template's structure (each leaf cast
to the template leaf's dtype and array type); without one, the flat ``{name: array}`` dict.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from rvdjax._errors import UserError
from rvdjax.io.atomic import atomic_write, json_value, npz_bytes

__all__ = ["CheckpointError", "save", "load", "read_header", "leaf_name", "digest"]

_HEADER = "__header__"


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be loaded (unreadable, other format or version, other tree)."""


def leaf_name(path) -> str:
    """``a/b/0`` from a ``jax.tree_util`` key path (dict keys, attributes, indices)."""
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:  # pragma: no cover - a key type jax adds later
            parts.append(str(k))
    return "/".join(parts)


def digest(tree, h=None):
    """A ``hashlib`` sha256 (``h``, or a new one) updated with every leaf of ``tree``: its
    name, dtype, shape and bytes (PRNG keys by their key data). Returns ``h``."""
    h = hashlib.sha256() if h is None else h
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    for path, x in leaves:
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        a = np.asarray(x)
        h.update(f"{leaf_name(path)}:{a.dtype.str}{a.shape};".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h


def _flatten(tree) -> dict[str, Any]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    out = {leaf_name(p): x for p, x in leaves}
    if len(out) != len(leaves):
        raise ValueError("two leaves of the tree have the same name")  # pragma: no cover
    if _HEADER in out:
        raise ValueError(f"{_HEADER!r} is reserved")
    return out


def save(
    path: str | os.PathLike[str],
    tree: Any,
    *,
    format: str,
    version: int,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write ``tree`` (any pytree of arrays, e.g. a dict of arrays) to ``path``, atomically.

    ``meta``: JSON-ready data stored in the header (non-finite floats become ``null``).
    """
    arrays = {k: np.asarray(v) for k, v in _flatten(tree).items()}
    header = {
        "format": format,
        "version": version,
        "leaves": {k: [a.dtype.str, list(a.shape)] for k, a in arrays.items()},
        "meta": json_value(dict(meta or {})),
    }
    text = json.dumps(header, allow_nan=False, sort_keys=True)
    atomic_write(path, npz_bytes({_HEADER: np.asarray(text), **arrays}))


def _read(path: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    try:
        if not zipfile.is_zipfile(path):  # np.load would try a pickle and say so
            size = os.path.getsize(path)
            raise ValueError("an empty file" if size == 0 else f"{size} bytes, not a zip archive")
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same error
        raise CheckpointError(f"{path}: not a readable .npz checkpoint ({exc})") from None
    if _HEADER not in data:
        raise CheckpointError(f"{path}: not an rvdjax checkpoint (no header)")
    try:
        header = json.loads(str(data.pop(_HEADER)))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: unreadable header ({exc})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: unreadable header (not a JSON object)")
    return header, data


def _check_header(path: str, header: Mapping[str, Any], format: str, version: int) -> None:
    if header.get("format") != format:
        raise CheckpointError(f"{path}: format {header.get('format')!r} is not {format!r}")
    if header.get("version") != version:
        raise CheckpointError(
            f"{path}: format version {header.get('version')!r} is not supported "
            f"(this rvdjax reads version {version} of {format})"
        )


def read_header(path: str | os.PathLike[str], *, format: str, version: int) -> dict[str, Any]:
    """The header of a checkpoint (checked: readable, this format and version)."""
    path = os.fspath(path)
    header, _ = _read(path)
    _check_header(path, header, format, version)
    return header


def load(
    path: str | os.PathLike[str], template: Any = None, *, format: str, version: int
) -> tuple[Any, dict[str, Any]]:
    """``(tree, meta)`` from a checkpoint written by :func:`save` (module doc)."""
    path = os.fspath(path)
    header, arrays = _read(path)
    _check_header(path, header, format, version)
    meta = header.get("meta") or {}
    if template is None:
        return arrays, meta
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = [leaf_name(p) for p, _ in leaves]
    missing = sorted(set(names) - set(arrays))
    extra = sorted(set(arrays) - set(names))
    if missing or extra:
        raise CheckpointError(f"{path}: arrays missing {missing}, unexpected {extra}")
    out = []
    for name, (_, ref) in zip(names, leaves, strict=True):
        a, want = arrays[name], np.shape(ref)
        if a.shape != tuple(want):
            raise CheckpointError(f"{path}: array {name} has shape {a.shape}, expected {want}")
        if isinstance(ref, jax.Array):
            out.append(jax.numpy.asarray(a, dtype=ref.dtype))
        elif isinstance(ref, np.ndarray | np.generic):
            out.append(np.asarray(a, dtype=ref.dtype))
        else:  # a Python scalar leaf
            out.append(type(ref)(a.item()))
    return jax.tree_util.tree_unflatten(treedef, out), meta
