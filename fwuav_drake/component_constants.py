"""Per-model constants of the component core, laid out for each way of evaluating it.

Built once per model from ``model._constants`` and kept beside it (not in it, so that pickling a
model, e.g. to send it to a dask worker, carries no caches). Used by the NumPy evaluation
(``dynamics``) and the compiled one (``compiled_kernel``).
"""
from __future__ import annotations

import weakref
from types import SimpleNamespace
from typing import Any

import numpy as np

from ._fast_ops import ARRAY, SCALAR
from .aerodynamics import load_signs, station_weights
from .kinematics import KINEMATICS_PARAMETERS

__all__ = ["core_constants"]


def _sym6(J: np.ndarray) -> tuple:
    J = np.asarray(J, dtype=float)
    return (J[0, 0], J[0, 1], J[0, 2], J[1, 1], J[1, 2], J[2, 2])


#: model -> its component-core constants (kept out of the model so that pickling a model, e.g.
#: to send it to a dask worker, does not carry caches).
_FAST: "weakref.WeakKeyDictionary[Any, SimpleNamespace]" = weakref.WeakKeyDictionary()


_ALLOCATOR_WARMED = False


def _warm_allocator() -> None:
    """Allocate and free one 16 MB array, once per process.

    glibc's malloc returns freed heap memory to the OS beyond a 128 kB "trim threshold", so the
    hundreds of short-lived (B,) temporaries of a batched evaluation keep faulting fresh pages
    in (~12 % of its time). Freeing an mmapped block raises the thresholds dynamically (to that
    block's size, and twice it for trimming; glibc's documented behaviour, the same as after
    any large temporary), which ends the churn. Nothing else changes; elsewhere it is a no-op.
    """
    global _ALLOCATOR_WARMED
    if not _ALLOCATOR_WARMED:
        _ALLOCATOR_WARMED = True
        block = np.ones(2 * 1024 * 1024)  # touched, so really mapped
        del block


def core_constants(model) -> SimpleNamespace:
    """Per-model constants of the component core (built from ``model._constants`` once).

    ``.scalar`` (one state, floats; None if a kinematics parameter is an array of size > 1) and
    ``.array`` (batches) each carry the namespace ``ops``, the kinematics parameters ``kinematics``, the
    appendage constants and the blade-station tables laid out for that path.
    """
    fast = _FAST.get(model)
    if fast is not None:
        return fast
    _warm_allocator()
    c = model._constants
    n = len(c.names)
    multibody = model.mechanics == "multibody"
    apps = []
    for k, name in enumerate(c.names):
        m_k, nu_k, J_k = float(c.m_i[k, 0, 0]), np.asarray(c.nu[k, 0], float), np.asarray(c.J[k, 0], float)
        if multibody:  # inertia about the appendage's centre of mass (J is about its joint)
            J_k = J_k - m_k * (np.dot(nu_k, nu_k) * np.eye(3) - np.outer(nu_k, nu_k))
        apps.append((m_k, tuple(map(float, c.mu[k, 0])), tuple(map(float, nu_k)), tuple(map(float, _sym6(J_k)))))
    J_B = tuple(map(float, _sym6(c.J_B)))
    # constant part of the Schur block: J_B (+ sum m (|mu|^2 I - mu mu^T) for the published form)
    A0 = np.array(c.J_B, dtype=float).copy()
    if not multibody:
        for m_i, mu, _, _ in apps:
            mu = np.array(mu)
            A0 += -m_i * (np.outer(mu, mu) - np.dot(mu, mu) * np.eye(3))
    st = c.stations
    WM = station_weights(st)
    sgn = np.array([1.0, -1.0])
    wing_kinematics = model.kinematics
    kin_arrays = SimpleNamespace(**{k: np.asarray(getattr(wing_kinematics, k), dtype=float) for k in KINEMATICS_PARAMETERS})
    scalar_ok = all(getattr(kin_arrays, k).size == 1 for k in KINEMATICS_PARAMETERS)
    wind = model.wind
    common = dict(
        n=n, has_abdomen=c.has_abdomen, abdomen_fixed=c.abdomen_fixed,
        consistent=model.variant == "consistent", multibody=multibody, m=float(c.m), g=float(c.g), mg=float(c.m) * float(c.g),
        J_B=J_B, A0=tuple(A0.ravel().tolist()), WM=WM,
        wind=None if model._wind_is_zero else wind,
        wind_const=None if (model._wind_is_zero or callable(wind)) else tuple(map(float, wind)),
        model=weakref.ref(model),  # no cycle: the cache must not keep the model alive
    )  # fmt: skip

    def stacked(vals):  # per-appendage constants -> (n, 1) columns
        return np.array(vals, dtype=float).reshape(len(vals), 1)

    arr_apps = (
        stacked([a[0] for a in apps]),
        tuple(stacked([a[1][j] for a in apps]) for j in range(3)),
        tuple(stacked([a[2][j] for a in apps]) for j in range(3)),
        tuple(stacked([a[3][j] for a in apps]) for j in range(6)),
    )
    scalar = None
    if scalar_ok:
        kin_floats = SimpleNamespace(**{k: float(getattr(kin_arrays, k).reshape(-1)[0]) for k in KINEMATICS_PARAMETERS})
        scalar = SimpleNamespace(
            ops=SCALAR, kinematics=kin_floats, groups=apps, wing_mu=[apps[0][1], apps[1][1]],
            r_signed=sgn[:, None] * st.r, signs=load_signs(sgn), **common,
        )  # fmt: skip
    array = SimpleNamespace(
        ops=ARRAY, kinematics=kin_arrays, groups=[arr_apps],
        wing_mu=[tuple(x[:2] for x in arr_apps[1])],
        r_signed=(sgn[:, None] * st.r)[:, None, :], signs=load_signs(sgn)[:, :, None, :], sgn=sgn[:, None], **common,
    )  # fmt: skip
    fast = SimpleNamespace(scalar=scalar, array=array)
    _FAST[model] = fast
    return fast
