"""The DAgger/DART progress folder a pipeline stage leaves (``<stage>/progress/``: ``progress.json``
and ``aggregated.npz``) and that later stages read (COIL on DAgger's aggregate, an ensemble recipe's
DAgger starting from its data recipe's labels): verified before every reuse, and shared only with
a run it belongs to.

* :func:`aggregate_problem`: why a finished train stage's progress cannot be reused (None: it
  can). A stage kept without any progress folder (a committed snapshot) is reused unless its
  recipe's COIL trains on that aggregate. The chain is checked all the way down: ``stage.json`` pins ``policy.pt`` by SHA-256, the
  policy records the fingerprint of the data it was trained on (the final aggregate), and
  ``aggregated.npz`` must have that fingerprint and the one ``progress.json`` records.
* :func:`prepare_progress`: before an interactive train stage runs, drop a progress folder that
  is damaged or another run's (with a warning naming it: the stage recomputes), and start from
  another recipe's labels only when they are this run's (same algorithm, settings, initial data).
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Callable, Mapping

from fwuav_drake.fileio import atomic_write_bytes

__all__ = ["PROGRESS_DIR", "PROGRESS_FILES", "aggregate_problem", "progress_problem", "prepare_progress", "workdir_lock"]

PROGRESS_DIR = "progress"
PROGRESS_FILES = ("progress.json", "aggregated.npz")
INTERACTIVE_METHODS = ("dagger", "dart")


def _aggregate(directory: Path) -> Any:
    """The verified aggregate of ``directory`` (:func:`learn.learning_progress.aggregated_demonstrations`,
    after refusing links and missing files), or a one-line ``ValueError``."""
    from learn.learning_progress import aggregated_demonstrations

    for name in PROGRESS_FILES:
        f = directory / name
        if f.is_symlink():
            raise ValueError(f"{f} is a symbolic link")
        if not f.is_file():
            raise ValueError(f"{f} is missing")
    try:
        return aggregated_demonstrations(directory)
    except ValueError:
        raise
    except Exception as err:  # a truncated zip and the like
        raise ValueError(f"{directory / 'aggregated.npz'} is unreadable ({type(err).__name__})") from None


def progress_problem(directory: Path, identity: Mapping[str, Any] | None = None) -> str | None:
    """Why the progress folder ``directory`` cannot be used by the run of ``identity``
    (``progress_identity`` of the learner; None: only its integrity), or None."""
    from learn.learning_progress import check_progress_owner

    if directory.is_symlink():
        return f"{directory} is a symbolic link"
    try:
        _aggregate(directory)
        if identity is not None:
            check_progress_owner(directory, algorithm=identity["algorithm"], hyperparameters=identity["hyperparameters"],
                                 initial_fingerprint=identity["initial_fingerprint"])
    except ValueError as err:
        return str(err)
    return None


def _read_later(settings: Mapping[str, Any]) -> bool:
    """Whether a later stage reads this train stage's aggregate: its recipe's COIL trains on it."""
    from learn.recipes import get_recipe

    own = settings.get("recipe")
    name = own.get("name") if isinstance(own, dict) else None
    if name is None:
        return False  # the paper's recipe: COIL trains on the data set
    try:
        recipe = get_recipe(name)
    except ValueError:
        return True  # an unknown recipe: be strict
    return f"train-{settings.get('method')}" in recipe.coil_input_stages


def aggregate_problem(record: Mapping[str, Any], out_dir: Path) -> str | None:
    """For a finished DAgger/DART train stage (``record`` its ``stage.json``): why the progress
    that later stages read does not belong to the stage's verified ``policy.pt`` (None: it does;
    other stages: always None)."""
    settings = record.get("settings")
    if not isinstance(settings, dict) or settings.get("method") not in INTERACTIVE_METHODS:
        return None
    from learn.checkpoints import read_policy_metadata

    directory = out_dir / PROGRESS_DIR
    if directory.is_symlink():
        return f"{directory} is a symbolic link"
    if not directory.exists() and not _read_later(settings):
        return None  # a snapshot kept without its progress (data/policies/...): nothing reads it
    try:
        demos = _aggregate(directory)
    except ValueError as err:
        return str(err)
    try:
        trained_on = read_policy_metadata(out_dir / "policy.pt").get("dataset_fingerprint")
    except (ValueError, OSError) as err:
        return str(err)
    if trained_on != demos.fingerprint:
        return (f"{directory / 'aggregated.npz'} is not the data {out_dir / 'policy.pt'} was trained on "
                f"({len(demos)} pairs; another run's progress?)")
    return None


def _refuse_links_below(workdir: Path, depth: int = 4) -> None:
    """One ``ValueError`` line, before any stage, for a link in the stage folders of ``workdir``
    (``variant/recipe/stage/progress`` at most): the cache removes and rewrites them, never through
    a link. The lock file is left to the lock's own check."""
    level = [workdir] if workdir.is_dir() else []
    for _ in range(depth):
        below = []
        for d in level:
            for p in sorted(d.iterdir()):
                if p.is_symlink() and p != workdir / ".lock":
                    raise ValueError(f"refusing to run the pipeline in {workdir}: {p} is a symbolic link")
                if p.is_dir():
                    below.append(p)
        level = below


def workdir_lock(workdir: Path) -> Any:
    """One pipeline per work directory: :func:`fwuav_drake.fileio.exclusive_lock` on
    ``workdir/.lock`` (made with the folder); a second run is refused in one line naming the pid."""
    from fwuav_drake.fileio import exclusive_lock

    if workdir.is_symlink() and not workdir.is_dir():
        raise ValueError(f"refusing to run the pipeline in {workdir}: it is a dangling symbolic link")
    _refuse_links_below(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    return exclusive_lock(workdir / ".lock", refusing=f"refusing to run the pipeline in {workdir}",
                          busy=f"work directory {workdir}")


def prepare_progress(progress_dir: Path, identity: Mapping[str, Any], *, source: Path | None,
                     warn: Callable[[str], None], log: Callable[[str], None]) -> None:
    """Before an interactive train stage: keep ``progress_dir`` only if it is intact and this run's
    (else warn, naming it, and remove it: the run starts afresh); then, when there is none and
    ``source`` (another recipe's progress) is intact and this run's, start from a copy of it."""
    if progress_dir.is_symlink():
        raise ValueError(f"refusing to train in {progress_dir.parent}: its progress folder is a symbolic link")
    if progress_dir.exists():
        problem = progress_problem(progress_dir, identity)
        if problem is None:
            return
        warn(f"{progress_dir} cannot be resumed ({problem}); its iterations run again")
        shutil.rmtree(progress_dir)
    if source is None or not (source / "progress.json").exists():
        return
    problem = progress_problem(source, identity)
    if problem is not None:
        log(f"not starting from the labels of {source}: {problem}")
        return
    for name in PROGRESS_FILES:  # written, never linked or copied through a link
        atomic_write_bytes(progress_dir / name, (source / name).read_bytes())
    log(f"starting from the labels of {source}")

