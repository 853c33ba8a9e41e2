"""Checkpoint kinds that other packages add: a policy with a controller state.

``learn`` itself writes three kinds of checkpoint (:mod:`learn.checkpoints`): ``network`` (one
state-feedback network, the paper's), ``ensemble`` and ``conditioned`` (a network that also takes
the flight condition, :mod:`learn.conditioned_policy`). A policy that carries a controller state
(the core's hook, :func:`fwuav_drake.slope_policies.policy_state`) is a third kind that ``learn``
does not define: a package above it registers the state's class under the entry point group
:data:`ENTRY_POINT_GROUP` (``pyproject.toml``; the name is the kind), the way the command line
finds its commands (``fwuav.commands``), so ``learn`` never imports that package.

A registered class (its instances are a :class:`~learn.learned_policy.LearnedPolicy`'s
``controller_state``) has, besides the core's ``size``, ``initial``, ``update`` and ``policy_input``:

* ``kind``: the checkpoint kind it is registered as (the entry point's name);
* ``record_key``: the checkpoint field (and metadata key) that holds its settings;
* ``to_dict()`` (JSON-ready settings) and ``from_dict(data)`` (a classmethod, ``ValueError`` for bad data).

A checkpoint of a kind whose package is not installed is refused in one line.
"""
from __future__ import annotations

import functools
from importlib.metadata import entry_points
from typing import Any, Mapping

__all__ = ["ENTRY_POINT_GROUP", "state_kinds", "state_kind", "state_kind_of", "state_record", "state_from_record",
           "BUILTIN_KINDS"]

#: The entry point group of the controller-state kinds (``name = "package.module:Class"``).
ENTRY_POINT_GROUP = "fwuav.policy_kinds"
#: The kinds ``learn`` writes itself.
BUILTIN_KINDS = ("network", "ensemble", "conditioned")
_REQUIRED = ("kind", "record_key", "to_dict", "from_dict", "size", "initial", "update", "policy_input")


@functools.lru_cache(maxsize=1)
def state_kinds() -> Mapping[str, type]:
    """``{kind: class}`` of the installed controller-state kinds (the entry points whose package
    imports; a kind whose package is missing is absent, and its checkpoints are refused)."""
    out: dict[str, type] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            cls = ep.load()
        except ImportError:
            continue
        missing = [m for m in _REQUIRED if not hasattr(cls, m)]
        if missing or cls.kind != ep.name or ep.name in BUILTIN_KINDS:
            raise TypeError(f"the {ENTRY_POINT_GROUP} entry point {ep.name!r} ({ep.value}) is no controller-state kind "
                            f"of that name (missing {', '.join(missing) or 'nothing'}, kind {getattr(cls, 'kind', None)!r})")
        out[ep.name] = cls
    return out


def state_kind(kind: str, *, what: str) -> type:
    """The class of the controller-state ``kind``; ``ValueError`` (one line naming ``what``, e.g. the
    file) when no installed package provides it."""
    kinds = state_kinds()
    if kind not in kinds:
        known = ", ".join((*BUILTIN_KINDS, *kinds))
        raise ValueError(f"{what} is a policy of kind {kind!r}, which no installed package provides "
                         f"(entry points {ENTRY_POINT_GROUP}; known kinds: {known})")
    return kinds[kind]


def state_kind_of(state: Any) -> type:
    """The registered class of the controller ``state`` (a policy's ``controller_state``); ``TypeError``
    for a state of no registered kind, which could be saved but never loaded."""
    cls = state_kinds().get(getattr(state, "kind", None))
    if cls is None or not isinstance(state, cls):
        raise TypeError(f"a controller state of type {type(state).__name__} is of no registered kind "
                        f"(entry points {ENTRY_POINT_GROUP}: {', '.join(state_kinds()) or 'none'})")
    return cls


def state_record(state: Any) -> dict[str, Any]:
    """``{"kind": kind, "settings": state.to_dict()}``: how a data set's metadata records the state."""
    state_kind_of(state)
    return {"kind": state.kind, "settings": state.to_dict()}


def state_from_record(record: Mapping[str, Any], *, what: str) -> Any:
    """The controller state a :func:`state_record` describes (``ValueError``, one line, when its kind
    is not installed or the settings are bad)."""
    if not isinstance(record, Mapping) or set(record) != {"kind", "settings"}:
        raise ValueError(f"{what} records a controller state as {record!r}, not {{'kind': ..., 'settings': ...}}")
    cls = state_kind(record["kind"], what=what)
    try:
        return cls.from_dict(record["settings"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} has an unreadable {record['kind']} controller state: {err}") from None
