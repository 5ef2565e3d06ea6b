"""Versioned JSON documents: the one file format twipjax reads and writes (never pickle).

Every document is an object ``{"schema": NAME, "version": INT, ...}``. :func:`check_document`
validates the header before any field is read, and :func:`atomic_write_json` writes through a
temporary file and ``os.replace`` so that a crash never leaves a half-written file. This module is
the only place in the package that touches the file system; it is host-side code, like MJX's
``io.py``, and never runs under ``jit``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


def check_document(doc: Any, schema: str, version: int) -> dict:
    """Raise ``ValueError`` unless ``doc`` is a dict with this schema name and version."""
    if not isinstance(doc, dict):
        raise ValueError(f"{schema}: expected a JSON object, got {type(doc).__name__}")
    if doc.get("schema") != schema:
        raise ValueError(f"field 'schema': expected {schema!r}, got {doc.get('schema')!r}")
    if doc.get("version") != version:
        raise ValueError(
            f"field 'version': {schema} schema version {doc.get('version')!r} is not supported "
            f"(this twipjax reads version {version})"
        )
    return doc


def finite_float(value: Any, name: str) -> float:
    """``float(value)``, or ``ValueError`` naming ``name`` if it is not a finite real number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"field {name!r}: expected a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:  # an integer beyond the double range
        raise ValueError(f"field {name!r}: must be finite, got an integer of "
                         f"{len(str(abs(value)))} digits") from None
    if not math.isfinite(value):
        raise ValueError(f"field {name!r}: must be finite, got {value}")
    return value


def number_in(value: Any, name: str, low: float, high: float, *, low_open: bool = False,
              high_open: bool = False) -> float:
    """:func:`finite_float` within the plausible range ``[low, high]`` (ends open where asked).

    The message names the field and the range, so a user sees what the loader expects.
    """
    value = finite_float(value, name)
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    if not (above and below):
        lo, hi = ("(" if low_open else "["), (")" if high_open else "]")
        raise ValueError(f"field {name!r}: must lie in {lo}{low:g}, {high:g}{hi}, got {value:g}")
    return value


def checksum(doc: dict) -> str:
    """SHA-256 of ``doc`` without its ``"sha256"`` field, serialised canonically (sorted keys)."""
    body = {k: v for k, v in doc.items() if k != "sha256"}
    text = json.dumps(body, sort_keys=True, default=_default, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def with_checksum(doc: dict) -> dict:
    """``doc`` with a ``"sha256"`` field that :func:`verify_checksum` checks on load."""
    return {**doc, "sha256": checksum(doc)}


def verify_checksum(doc: Any, where: str) -> dict:
    """Return ``doc`` if its ``"sha256"`` matches its contents, else raise ``ValueError``."""
    if not isinstance(doc, dict) or not isinstance(doc.get("sha256"), str):
        raise ValueError(f"{where}: no checksum (not written by this twipjax, or damaged)")
    if doc["sha256"] != checksum(doc):
        raise ValueError(f"{where}: checksum mismatch: the file was modified or damaged")
    return doc


def _default(obj):
    try:
        import numpy as np

        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
    except ImportError:  # pragma: no cover
        pass
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def dumps(doc: dict) -> str:
    """Serialise ``doc`` (numpy and JAX arrays become lists). NaN/inf are refused."""
    return json.dumps(doc, indent=2, sort_keys=False, default=_default, allow_nan=False) + "\n"


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    return atomic_write_bytes(path, text.encode())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide results from other users
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_json(path: str | os.PathLike, doc: dict) -> Path:
    """Serialise ``doc`` with :func:`dumps` and write it atomically."""
    return atomic_write_text(path, dumps(doc))


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; a syntax error becomes a ``ValueError`` that names the file.

    Python's parser reads the non-standard ``NaN`` and ``Infinity`` as floats; the loaders then
    refuse them naming the field (:func:`finite_float`)."""
    path = Path(path)
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: malformed JSON ({e})") from e
    except RecursionError:
        raise ValueError(f"{path}: malformed JSON (nested too deeply)") from None

