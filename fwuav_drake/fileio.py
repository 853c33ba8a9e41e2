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

import contextlib
import errno
import io
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "atomic_savez", "json_ready", "strict_json",
           "read_json_file", "read_json_object", "exclusive_lock"]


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


def read_json_object(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """:func:`read_json_file`, which must hold a JSON object (else one ``ValueError`` line)."""
    obj = read_json_file(path, what)
    if not isinstance(obj, dict):
        raise ValueError(f"{what} {path} does not hold a JSON object (it holds a {type(obj).__name__})")
    return obj


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike[str], *, refusing: str, busy: str) -> Iterator[None]:
    """One holder at a time: an advisory POSIX record lock (``lockf``) on the file ``path``,
    released when the holder ends (also when it is killed). A record lock, unlike ``flock``, is not
    inherited by forked pool workers, which may outlive an interrupted holder for a moment. The
    file is opened with ``O_NOFOLLOW`` and must be a plain file: a link (a prepared folder pointing
    it at another file) or a special file is refused, and nothing is written through it. The
    holder's pid is written in it and named in the refusal of a second holder.

    Messages (``RuntimeError``, one line): ``"{refusing}: its lock file PATH is a symbolic link;
    remove it"`` and ``"{busy} is being written by pid N; wait for it or stop it"``."""
    import fcntl

    p = Path(path)
    if p.is_symlink():  # also where O_NOFOLLOW does not exist
        raise RuntimeError(f"{refusing}: its lock file {p} is a symbolic link; remove it")
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags, 0o644)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise RuntimeError(f"{refusing}: its lock file {p} is a symbolic link; remove it") from None
        raise
    with os.fdopen(fd, "r+") as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise RuntimeError(f"{refusing}: its lock file {p} is not a plain file "
                               "(a special file or one with other hard links); remove it")
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # EAGAIN/EACCES: held by another process
            owner = fh.read().strip() or "another process"
            raise RuntimeError(f"{busy} is being written by {owner}; wait for it or stop it") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        yield
