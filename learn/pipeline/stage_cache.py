"""The pipeline's stage cache: finished stages on disk, their keys, and the check of what is reused.

A stage lives in a record folder ``<workdir>/<variant>/<stage>/`` that holds ``stage.json`` (a
finished stage: its key, the SHA-256 of every output, the wall time and a summary) or
``pending.json`` (a stage started under a key and not finished; its partial work is kept for the
same key). The outputs are in the record folder too, except for the report, whose outputs are the
published folder ``<workdir>/report/<variant>/``.

A stage's key is the SHA-256 of its name, variant and settings and of the output digests of the
stages it reads, so a stage whose input changed gets a new key, and so does every stage after it.
A finished stage is reused only when its key is the same **and** every output still has the
SHA-256 recorded in its ``stage.json``; an output that is missing or was changed is named in a
warning and the stage runs again (and, through the keys, every stage that read it). What later
stages read besides the outputs is verified too (``progress_checks.aggregate_problem``: a DAgger/DART
stage's aggregate must be the data its verified policy was trained on). A ``stage.json`` that is
not UTF-8 JSON, or records no ``outputs`` or ``digests``, counts as a truncated one; a stage folder
that is a symbolic link is refused.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from fwuav_drake.fileio import atomic_write_json

from .pipeline_config import PIPELINE_FORMAT
from .progress_checks import aggregate_problem

__all__ = ["StageCache", "StageRecord", "digest", "file_digest", "utc_now"]

STAGE_FILE = "stage.json"
PENDING_FILE = "pending.json"


def digest(obj: Any) -> str:
    """SHA-256 (hex) of ``obj``'s canonical JSON (sorted keys; non-JSON values by ``str``)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _json_ready(obj: Any) -> Any:
    from learn.evaluation import json_ready

    return json_ready(obj)


@dataclass
class StageRecord:
    """What happened to one stage in this invocation."""

    name: str
    variant: str | None
    status: str  # "run" | "skipped"
    wall_s: float
    outputs: dict[str, str] = field(default_factory=dict)


class StageCache:
    """Runs a stage or reuses its finished result (see the module docstring).

    Args:
        log: prints one progress line (``"(i/n) variant/stage: ..."``).
        warn: reports one warning (said on standard error and kept in the run's summary).
    """

    def __init__(self, *, log: Callable[[str], None], warn: Callable[[str], None], root: Path | None = None) -> None:
        self.log, self.warn = log, warn
        self.root = None if root is None else Path(root)
        self.records: list[StageRecord] = []

    def _refuse_links(self, *dirs: Path) -> None:
        """One ``ValueError`` line when a stage folder (or a folder between ``root`` and it) is a
        symbolic link: the cache removes and rewrites these folders, never through a link."""
        for d in dirs:
            chain = [d]
            if self.root is not None and self.root in d.parents:
                chain += [p for p in d.parents if self.root in p.parents]
            for p in chain:
                if p.is_symlink():
                    raise ValueError(f"refusing to use the stage folder {p}: it is a symbolic link")

    @staticmethod
    def key(name: str, variant: str, settings: Mapping[str, Any], inputs: Mapping[str, Mapping[str, Any]]) -> str:
        """The stage key: its name, variant and settings and the output digests of the stages it reads."""
        return digest({"stage": name, "variant": variant, "settings": settings,
                       "inputs": {k: v["digests"] for k, v in sorted(inputs.items())}})

    def finished(self, record_dir: Path, out_dir: Path | None = None, *, key: str | None = None,
                 consequence: str) -> dict[str, Any] | None:
        """The ``stage.json`` of a finished stage (of ``key``, when given) whose outputs all match their
        recorded SHA-256, else None. A missing or changed output is warned about, naming the file and
        saying ``consequence``."""
        p = record_dir / STAGE_FILE
        if not p.exists():
            return None
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            self.warn(f"{p} is corrupt; {consequence}")
            return None
        if not isinstance(rec, dict) or not isinstance(rec.get("outputs"), dict):
            self.warn(f"{p} records no outputs; {consequence}")
            return None
        if not isinstance(rec.get("digests"), dict) or rec["digests"] != rec["outputs"]:
            self.warn(f"{p} records no digests of its outputs (or other ones); {consequence}")
            return None
        if key is not None and rec.get("key") != key:
            return None  # other settings or inputs: the stage runs again anyway
        out_dir = record_dir if out_dir is None else out_dir
        for name, sha in rec["outputs"].items():
            f = out_dir / name
            if not f.is_file():
                self.warn(f"{f} is missing (recorded in {p}); {consequence}")
                return None
            if file_digest(f) != sha:
                self.warn(f"{f} no longer matches the SHA-256 recorded in {p}; {consequence}")
                return None
        problem = aggregate_problem(rec, out_dir)
        if problem is not None:
            self.warn(f"{problem}; {consequence}")
            return None
        return rec

    def run(self, *, variant: str, name: str, counter: str, record_dir: Path, key: str, settings: Mapping[str, Any],
            outputs: tuple[str, ...] | None, fn: Callable[[Path], dict[str, Any] | None],
            out_dir: Path | None = None, force: bool = False) -> dict[str, Any]:
        """Run ``fn(out_dir)`` unless a verified finished stage of the same ``key`` exists (or ``force``);
        returns the stage's record (``stage.json``).

        Args:
            variant, name: the stage (``variant/name`` in the progress lines); counter: ``"i/n"``.
            record_dir: where ``stage.json``/``pending.json`` live; out_dir: where the outputs are
                written (default ``record_dir``).
            outputs: the files ``fn`` must write (names in ``out_dir``); None: every file it wrote.
        """
        label = f"{variant}/{name}"
        out_dir = record_dir if out_dir is None else out_dir
        self._refuse_links(record_dir, out_dir)
        old = None if force else self.finished(record_dir, out_dir, key=key, consequence=f"recomputing {label}")
        if old is not None:
            self.log(f"({counter}) {label}: up to date, skipped")
            self.records.append(StageRecord(name, variant, "skipped", 0.0,
                                            {f: str(out_dir / f) for f in old["outputs"]}))
            return old
        pending = record_dir / PENDING_FILE
        try:
            same = pending.exists() and json.loads(pending.read_text(encoding="utf-8")).get("key") == key
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            same = False
        if force or not same:  # results or partial work of other settings, or outputs that fail the check
            for d in {record_dir, out_dir}:
                if d.exists():
                    shutil.rmtree(d)
        record_dir.mkdir(parents=True, exist_ok=True)
        out_dir.mkdir(parents=True, exist_ok=True)
        if not pending.exists():
            atomic_write_json(pending, {"key": key, "started_utc": utc_now()})
        self.log(f"({counter}) {label}: running")
        tic = time.perf_counter()
        info = fn(out_dir) or {}
        wall = time.perf_counter() - tic
        if outputs is None:
            bookkeeping = {record_dir / STAGE_FILE, record_dir / PENDING_FILE}
            outputs = tuple(sorted(str(f.relative_to(out_dir)) for f in out_dir.rglob("*")
                                   if f.is_file() and f not in bookkeeping))
        missing = [f for f in outputs if not (out_dir / f).exists()]
        if missing:
            raise RuntimeError(f"stage {label} finished without writing {missing}")
        rec = {"format": PIPELINE_FORMAT, "stage": name, "variant": variant, "key": key, "settings": dict(settings),
               "outputs": {f: file_digest(out_dir / f) for f in outputs}, "wall_s": wall, "finished_utc": utc_now(),
               "info": _json_ready(info)}
        rec["digests"] = rec["outputs"]
        atomic_write_json(record_dir / STAGE_FILE, rec)
        pending.unlink(missing_ok=True)
        self.log(f"({counter}) {label}: done in {wall:.1f} s")
        self.records.append(StageRecord(name, variant, "run", wall, {f: str(out_dir / f) for f in outputs}))
        return rec
