"""Atomic file writes: finished work is either fully on disk or not there at all.

Every artefact of the project (orbits, data-set shards and manifests, policy checkpoints,
evaluation results) is written through :func:`atomic_write_bytes`: a temporary file in the same
folder, flushed and fsynced, then renamed over the target, so a crash or SIGKILL at any moment
leaves either the old file or the new one, never a truncated one. The temporary file is made by
``tempfile.mkstemp`` (``O_CREAT | O_EXCL | O_NOFOLLOW``: never an existing file or a link) and the
rename replaces a link at the target by the file, never writing through it. :func:`json_ready` and
:func:`strict_json` give strictly valid JSON (no bare ``NaN``) for every printed summary.
"""
from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "atomic_savez", "json_ready", "strict_json",
           "read_json_file"]


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating the folder) and return the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix="." + p.name, suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; results are ordinary files
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """UTF-8 text through :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int = 1) -> Path:
    """JSON (with a final newline) through :func:`atomic_write_bytes`."""
    return atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``numpy.savez`` through :func:`atomic_write_bytes`."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def json_ready(obj: Any) -> Any:
    """``obj`` with numpy scalars made plain and non-finite floats written as strict JSON allows:
    ``"inf"``/``"-inf"`` for infinities (a diverged run), ``None`` for NaN; arrays become lists."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        if np.isnan(f):
            return None
        return f if np.isfinite(f) else ("inf" if f > 0 else "-inf")
    return obj


def strict_json(obj: Any, **kw: Any) -> str:
    """``json.dumps`` of :func:`json_ready` ``(obj)`` with ``allow_nan=False``: strictly valid JSON
    (never a bare ``NaN``/``Infinity``)."""
    return json.dumps(json_ready(obj), allow_nan=False, **kw)


def read_json_file(path: str | os.PathLike[str], what: str) -> Any:
    """The JSON content of ``path``: ``FileNotFoundError`` ("WHAT not found: PATH") or ``ValueError``
    ("WHAT PATH is not valid JSON: ...") naming ``what`` (e.g. ``"orbit file"``) and the file."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {p}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{what} {p} is not valid JSON: {err}") from None
