"""Policy checkpoints: one ``.pt`` file per policy.

The file is a ``torch.save`` of a plain dictionary (loaded with ``weights_only=True``, so no
code runs on load)::

    format: "fwuav-policy", format_version: 1,
    state_dict: weights and scalings (input min/gain/PCA rotation, output min/gain) as float64,
    architecture, algorithm, hyperparameters, variant, orbit (fingerprint), scales (PV),
    dataset_fingerprint, package_version, history, checksum (SHA-256 of the state_dict bytes).

A policy with a controller state (the second kind, ``format_version: 2`` before version 4: lab's
error integral) is of a kind another package registers (:mod:`learn.checkpoint_kinds`, entry points
``fwuav.policy_kinds``): its settings are the field the kind names (``record_key``, JSON text), its
network has ``12 + n`` inputs. Without the package that provides the kind such a file is refused in
one line.
An ensemble policy (:mod:`learn.ensemble`, the mean of several networks) is the third kind:
``format_version: 3`` and ``ensemble_members: N``, its ``state_dict`` the members' weights
(``members.<i>.<name>``), ``architecture`` the members' one.

A conditioned policy (:mod:`learn.conditioned_policy`: errors plus the flight condition) is the
kind ``"conditioned"`` (version 4): ``orbit`` null and an ``envelope`` field (JSON text of its
:class:`~learn.flight_condition.FlightEnvelope`) instead; its network has 18 inputs.

Since ``format_version: 4`` the version says only the file's layout and a ``kind`` field says what
the policy is (``"network"``, ``"ensemble"`` or a registered kind, :func:`policy_kinds`); a file of
versions 1-3 (every committed checkpoint made before it) is read with the kind its version meant,
and :func:`read_policy_metadata` reports ``kind`` for every file.

:func:`load_policy` verifies the format, the checksum and, when asked, that the policy belongs
to the given orbit and model variant, and names what does not match.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import torch

from fwuav_drake.fileio import atomic_write_bytes
from fwuav_drake.orbit import describe_orbit_mismatch

from .checkpoint_kinds import BUILTIN_KINDS, state_kind, state_kind_of, state_kinds
from .checkpoint_schema import check_content, check_fields, metadata_checksum
from .ensemble_net import EnsembleNet
from .network import Architecture, CascadeForwardNet
from .learned_policy import LearnedPolicy

__all__ = ["save_policy", "load_policy", "load_any_policy", "load_policy_on_its_orbit", "read_policy_metadata",
           "check_same_orbit", "policy_orbit",
           "POLICY_FORMAT", "POLICY_FORMAT_VERSION", "policy_kinds", "policy_kind", "recommended_policy", "RECOMMENDED_FILE"]

POLICY_FORMAT = "fwuav-policy"
#: The version written (4: the layout of 1-3 plus ``kind``); 1, 2 and 3 (kinds network, integral,
#: ensemble, told by the version) are still read.
POLICY_FORMAT_VERSION = 4
#: The kinds versions 1-3 meant (2: the error integral's, registered by ``lab``).
_KIND_OF_VERSION = {1: "network", 2: "integral", 3: "ensemble"}


def policy_kinds() -> tuple[str, ...]:
    """What a checkpoint can hold here: one state-feedback network, an ensemble, and the installed
    controller-state kinds (:func:`learn.checkpoint_kinds.state_kinds`)."""
    return (*BUILTIN_KINDS, *state_kinds())


def _checksum(state_dict: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state_dict):
        t = state_dict[k].detach().contiguous().cpu()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bool else t.to(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_policy(policy: LearnedPolicy, path: str | os.PathLike[str]) -> Path:
    """Write ``policy`` atomically (temporary file in the same folder, then rename)."""
    from fwuav_drake import __version__

    sd = {k: v.detach().clone() for k, v in policy.network.state_dict().items()}
    members = policy.ensemble_members
    state = policy.controller_state
    envelope = getattr(policy, "envelope", None)
    payload = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "kind": "ensemble" if members > 1 else ("conditioned" if envelope is not None else
                                                ("network" if state is None else state_kind_of(state).kind)),
        "state_dict": sd,
        "architecture": policy.network.architecture.to_dict(),
        "algorithm": policy.algorithm,
        "hyperparameters": json.dumps(policy.hyperparameters),
        "variant": policy.variant,
        "orbit": json.dumps(policy.orbit),
        "scales": None if policy.scales is None else [float(s) for s in policy.scales],
        "dataset_fingerprint": policy.dataset_fingerprint,
        "package_version": __version__,
        "history": json.dumps(policy.history),
        "checksum": _checksum(sd),
    }
    if state is not None:
        payload[state.record_key] = json.dumps(state.to_dict())
    if envelope is not None:
        payload["envelope"] = json.dumps(envelope.to_dict())
    if members > 1:
        payload["ensemble_members"] = members
    payload["metadata_checksum"] = metadata_checksum(payload)  # last: it covers every other field
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def _read(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"policy file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises RuntimeError/EOFError/UnpicklingError/zip errors
        # torch's own text runs to ten lines and advises weights_only=False: one line instead
        raise ValueError(f"not a policy checkpoint (or corrupt): {path}") from None
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not an fwuav policy checkpoint (format {payload.get('format') if isinstance(payload, dict) else None!r})")
    check_fields(payload, path)  # every field's type, before any is read
    if int(payload.get("format_version", 0)) > POLICY_FORMAT_VERSION:
        raise ValueError(f"policy file {path} has format_version {payload['format_version']}, newer than this package reads ({POLICY_FORMAT_VERSION})")
    missing = [k for k in ("state_dict", "architecture", "algorithm", "variant", "orbit", "scales", "checksum") if k not in payload]
    if missing:
        raise ValueError(f"policy file {path} is incomplete: missing {', '.join(missing)}")
    if _checksum(payload["state_dict"]) != payload["checksum"]:
        raise ValueError(f"policy file {path} is corrupt: the weights do not match the stored checksum")
    kind = policy_kind(payload, path)
    if kind not in BUILTIN_KINDS:
        key = state_kind(kind, what=f"policy file {path}").record_key
        if key not in payload:
            raise ValueError(f"policy file {path} is incomplete: a checkpoint of kind {kind!r} without its {key}")
    if (kind == "conditioned") != ("envelope" in payload):
        raise ValueError(f"policy file {path} is {'incomplete' if kind == 'conditioned' else 'corrupt'}: "
                         f"{'a conditioned checkpoint without its envelope' if kind == 'conditioned' else f'an envelope in a {kind} checkpoint'}")
    if kind != "ensemble" and "ensemble_members" in payload:
        raise ValueError(f"policy file {path} is corrupt: ensemble_members in a {kind} checkpoint")
    foreign = [cls.record_key for other, cls in state_kinds().items() if other != kind and cls.record_key in payload]
    if kind in ("network", "conditioned") and foreign:
        raise ValueError(f"policy file {path} is corrupt: {', '.join(foreign)} in a {kind} checkpoint")
    if kind == "ensemble":
        n = payload.get("ensemble_members")
        if isinstance(n, bool) or not isinstance(n, int) or n < 2 or foreign:
            raise ValueError(f"policy file {path} is corrupt: an ensemble checkpoint needs ensemble_members >= 2 "
                             f"and no controller state, got ensemble_members={n!r}{''.join(', ' + k for k in foreign)}")
    check_content(payload, path)  # weights fit and finite, metadata checksum
    return payload


def policy_kind(payload: dict[str, Any], path: Path | str = "") -> str:
    """The kind of a checkpoint's payload (:func:`policy_kinds`): its ``kind`` field (version 4 on),
    or the kind its version meant (1-3); refused in one line when neither says a known kind (a
    registered kind whose package is not installed is refused by :func:`learn.checkpoint_kinds.state_kind`)."""
    version = int(payload.get("format_version", 0))
    if version in _KIND_OF_VERSION and "kind" not in payload:
        return _KIND_OF_VERSION[version]
    kind = payload.get("kind")
    if version < 4 or not isinstance(kind, str):
        raise ValueError(f"policy file {path} has format_version {version} and kind {kind!r} (known kinds: "
                         f"{', '.join(policy_kinds())}, from version 4)")
    if kind not in BUILTIN_KINDS:
        state_kind(kind, what=f"policy file {path}")
    return kind


def _state_key(payload: dict[str, Any]) -> str | None:
    """The field of a (checked) payload that holds its controller state's settings, or None."""
    kind = policy_kind(payload)
    return None if kind in BUILTIN_KINDS else state_kind(kind, what="policy file").record_key


def read_policy_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's metadata as JSON-ready data (without the weights)."""
    payload = _read(Path(path))
    return _metadata(payload)


def _metadata(payload: dict[str, Any]) -> dict[str, Any]:
    arch = payload["architecture"]
    net_size = Architecture.from_dict(arch)
    from .network import parameter_count

    return {
        "format": payload["format"],
        "format_version": payload["format_version"],
        "kind": policy_kind(payload),
        "algorithm": payload["algorithm"],
        "architecture": arch,
        "n_parameters": payload.get("ensemble_members", 1) * parameter_count(net_size.hidden, net_size.n_inputs, net_size.n_outputs),
        **({"ensemble_members": payload["ensemble_members"]} if "ensemble_members" in payload else {}),
        "variant": payload["variant"],
        "orbit": json.loads(payload["orbit"]),
        "scales": payload["scales"],
        **({key: json.loads(payload[key])} if (key := _state_key(payload)) else {}),
        **({"envelope": json.loads(payload["envelope"])} if "envelope" in payload else {}),
        "hyperparameters": json.loads(payload.get("hyperparameters", "{}")),
        "dataset_fingerprint": payload.get("dataset_fingerprint"),
        "package_version": payload.get("package_version"),
        "checksum": payload["checksum"],
        "history": json.loads(payload.get("history", "null")),
    }


def _orbit_fingerprint(orbit: Any) -> dict[str, Any]:
    if hasattr(orbit, "fingerprint"):
        return orbit.fingerprint()
    if isinstance(orbit, dict):
        return orbit
    raise TypeError(f"orbit must be a HoverOrbit or its fingerprint dict, got {type(orbit).__name__}")


def check_same_orbit(stored: dict[str, Any] | None, given: dict[str, Any], path: Path, *, what: str = "policy file") -> None:
    """Raise ``ValueError`` (one line) unless the orbit fingerprint ``stored`` in the file ``path``
    (a ``what``) is the ``given`` orbit's (:func:`fwuav_drake.orbit.describe_orbit_mismatch`)."""
    if stored is None:
        raise ValueError(f"{what} {path} records no orbit, so it cannot be checked against the given orbit")
    mismatch = describe_orbit_mismatch(stored, given)
    if mismatch is not None:
        raise ValueError(f"{what} {path} belongs to another orbit: {mismatch}")


def load_policy(path: str | os.PathLike[str], *, orbit: Any = None, variant: str | None = None) -> Any:
    """Read a checkpoint into a :class:`~learn.learned_policy.LearnedPolicy`.

    Args:
        path: the ``.pt`` file.
        orbit: a ``HoverOrbit`` (or its fingerprint dict); when given, the policy's orbit must match.
            A conditioned checkpoint (kind ``"conditioned"``) is then bound to it
            (:meth:`learn.conditioned_policy.ConditionedPolicy.bound`: the orbit's velocity and wind as
            the condition), an ordinary 12-input slope policy; the orbit must be inside its envelope.
            Without ``orbit`` it is the unbound :class:`~learn.conditioned_policy.ConditionedPolicy`.
        variant: when given, the policy's model variant must equal it.

    Raises ``ValueError`` naming the problem for a corrupt/truncated file, a foreign format, a
    checksum mismatch, or a variant/orbit mismatch; ``FileNotFoundError`` for a missing file.
    """
    p = Path(path)
    payload = _read(p)
    if variant is not None and payload["variant"] != variant:
        raise ValueError(f"policy file {p} was trained for the {payload['variant']!r} model variant, not {variant!r}")
    stored_orbit = json.loads(payload["orbit"])
    if policy_kind(payload, p) == "conditioned":
        return _load_conditioned(p, payload, orbit)
    if orbit is not None:
        given = _orbit_fingerprint(orbit)
        if variant is None and given.get("variant") is not None and payload["variant"] not in (None, given["variant"]):
            raise ValueError(f"policy file {p} was trained for the {payload['variant']!r} model variant, "
                             f"the given orbit is {given['variant']!r}")
        check_same_orbit(stored_orbit, given, p)
    try:
        arch = Architecture.from_dict(payload["architecture"])
        net = EnsembleNet.empty(arch, payload["ensemble_members"]) if "ensemble_members" in payload else CascadeForwardNet(arch)
        net.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"policy file {p} has weights that do not fit its architecture: {err}") from None
    meta = _metadata(payload)
    spec = None
    if (key := _state_key(payload)) is not None:
        try:
            spec = state_kind(meta["kind"], what=f"policy file {p}").from_dict(meta[key])
        except (TypeError, ValueError) as err:
            raise ValueError(f"policy file {p} has an unreadable {key}: {err}") from None
    try:
        return LearnedPolicy(net, scales=payload["scales"], variant=payload["variant"], orbit=stored_orbit,
                             algorithm=payload["algorithm"], hyperparameters=meta["hyperparameters"],
                             dataset_fingerprint=payload.get("dataset_fingerprint"), history=meta["history"],
                             controller_state=spec)
    except ValueError as err:
        raise ValueError(f"policy file {p}: {err}") from None


def _load_conditioned(p: Path, payload: dict[str, Any], orbit: Any) -> Any:
    """The conditioned policy of a checked payload, bound to ``orbit`` when one is given."""
    from .conditioned_policy import ConditionedPolicy
    from .flight_condition import FlightEnvelope

    meta = _metadata(payload)
    try:
        envelope = FlightEnvelope.from_dict(meta["envelope"])
        net = CascadeForwardNet(Architecture.from_dict(payload["architecture"]))
        net.load_state_dict(payload["state_dict"], strict=True)
        policy = ConditionedPolicy(net, envelope=envelope, algorithm=payload["algorithm"],
                                   hyperparameters=meta["hyperparameters"],
                                   dataset_fingerprint=payload.get("dataset_fingerprint"), history=meta["history"])
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"policy file {p} is an unusable conditioned policy: {err}") from None
    if orbit is None:
        return policy
    if not hasattr(orbit, "fingerprint"):
        raise ValueError(f"policy file {p} is a conditioned policy: bind it to an orbit (a HoverOrbit), not a fingerprint")
    try:
        return policy.bound(orbit=orbit)
    except ValueError as err:
        raise ValueError(f"policy file {p}: {err}") from None


def load_any_policy(spec: str | os.PathLike[str], *, orbit: Any = None, variant: str | None = None) -> Any:
    """A policy from a command-line style specification: a ``.pt`` checkpoint through
    :func:`load_policy` (checked against ``orbit`` and ``variant`` when given), anything else
    (``"zero"``, ``.npy``/``.json`` slopes) through ``fwuav_drake.slope_policies.load_slope_policy``."""
    from fwuav_drake.slope_policies import load_slope_policy

    if Path(str(spec)).suffix == ".pt":
        kwargs = {k: v for k, v in (("orbit", orbit), ("variant", variant)) if v is not None}
        return load_policy(spec, **kwargs)
    return load_slope_policy(spec)


def load_policy_on_its_orbit(path: str | os.PathLike[str], *, variant: str | None = None) -> tuple[LearnedPolicy, Any]:
    """``(policy, orbit)``: the checkpoint ``path`` (:func:`load_policy`) and the shipped orbit it was
    trained on (:func:`policy_orbit`), which the checkpoint is checked against; ``variant``, when
    given, must be the checkpoint's. Raises ``ValueError`` / ``FileNotFoundError`` (one line)."""
    orbit = policy_orbit(path, variant=variant)
    return load_policy(path, orbit=orbit, variant=orbit.variant), orbit


def policy_orbit(paths: Any, *, variant: str | None = None) -> Any:
    """The orbit the checkpoints ``paths`` (one path or several) were trained on, for a caller given
    no orbit: the shipped orbit their metadata store (:func:`fwuav_drake.orbit.stored_orbit`), so a
    policy trained on ``reference-verbatim`` is flown on it, not on the variant's newer default.

    Raises ``ValueError`` (one line) when a checkpoint is for another model ``variant`` than the
    given one, stores an orbit that is not shipped, or when the checkpoints disagree on the orbit.
    """
    from fwuav_drake.orbit import shipped_orbit_name, stored_orbit

    paths = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
    if not paths:
        raise ValueError("policy_orbit needs at least one checkpoint")
    first_path, first = None, None
    for p in paths:
        meta = read_policy_metadata(p)
        if variant is not None and meta["variant"] != variant:
            raise ValueError(f"policy file {p} was trained for the {meta['variant']!r} model variant, not {variant!r}")
        orbit = stored_orbit(meta["orbit"], variant=meta["variant"], what=f"policy file {p}")
        if first is None:
            first_path, first = p, orbit
        elif describe_orbit_mismatch(orbit.fingerprint(), first.fingerprint()) is not None:
            raise ValueError(f"policy files {first_path} and {p} were trained on different orbits (the shipped "
                             f"{shipped_orbit_name(first.fingerprint())!r} and {shipped_orbit_name(orbit.fingerprint())!r}); "
                             "evaluate them separately")
    return first


#: The file that says which committed policy to use per variant and method (``{variant: {method: path}}``,
#: paths relative to the repository root); read by :func:`recommended_policy`, the examples and the docs.
RECOMMENDED_FILE = Path(__file__).resolve().parents[1] / "data" / "policies" / "recommended.json"


def recommended_policy(variant: str, method: str) -> Path:
    """The committed policy checkpoint to use for ``variant`` and ``method`` (``"bc"``, ``"dagger"``,
    ``"dart"``, ``"coil"``), as :data:`RECOMMENDED_FILE` names it; an unknown pair or a missing file
    is refused in one line."""
    if not RECOMMENDED_FILE.is_file():
        raise FileNotFoundError(f"{RECOMMENDED_FILE} is missing (the committed policies come with a source checkout)")
    table = json.loads(RECOMMENDED_FILE.read_text())
    try:
        rel = table[variant][method]
    except (KeyError, TypeError):
        known = ", ".join(f"{v}/{m}" for v, ms in table.items() for m in ms)
        raise ValueError(f"no recommended policy for variant {variant!r} and method {method!r} (known: {known})") from None
    path = RECOMMENDED_FILE.parents[2] / rel
    if Path(rel).is_absolute() or ".." in Path(rel).parts or not path.is_file():
        raise ValueError(f"{RECOMMENDED_FILE}: {variant}/{method} names {rel!r}, which is no committed checkpoint")
    return path
