"""The period-map Jacobian's in-process cache (``fwuav_drake.systems.period_map``): one AutoDiffXd
computation per orbit, model and step count, reused only after its arrays re-hash to the stored
digest; read-only arrays; another orbit, model or step count, or ``cache=False``, recomputes.
(The Jacobians themselves are cross-checked in tests/test_scalar_conversion.py.)"""
from __future__ import annotations

import numpy as np
import pytest

import fwuav_drake.systems.period_map as home
from fwuav_drake.orbit import default_orbit


@pytest.fixture()
def counted(monkeypatch):
    """The computation replaced by a cheap one that counts its calls; an empty cache."""
    calls = []

    def fake(orbit, model, K):
        calls.append((orbit.variant, K))
        A, B, r = np.eye(12) * (1 + len(calls)), np.zeros((12, 60)), np.zeros(12)
        for a in (A, B, r):
            a.setflags(write=False)
        return home.PeriodMapJacobians(A=A, B=B, residual=r, period=model.period, steps_per_period=K)

    monkeypatch.setattr(home, "_compute_jacobians", fake)
    monkeypatch.setattr(home, "_COMPUTED", {})
    return calls


def test_a_repeated_call_reuses_the_verified_result(counted):
    orbit = default_orbit("consistent")
    first = home.period_map_jacobians(orbit)
    assert home.period_map_jacobians(orbit) is first and len(counted) == 1
    assert home.period_map_jacobians(orbit, cache=False) is not first and len(counted) == 2
    home.period_map_jacobians(orbit, steps_per_period=200)
    home.period_map_jacobians(orbit, model=orbit.model(wind=np.array([0.1, 0.0, 0.0])))
    home.period_map_jacobians(default_orbit("reference"))
    assert len(counted) == 5
    assert home.period_map_jacobians(orbit) is first and len(counted) == 5


def test_a_stored_result_that_no_longer_matches_its_digest_is_recomputed(counted):
    orbit = default_orbit("consistent")
    first = home.period_map_jacobians(orbit)
    (key,) = home._COMPUTED
    A = np.array(first.A)
    A[0, 0] += 1.0
    home._COMPUTED[key] = (home.PeriodMapJacobians(A=A, B=first.B, residual=first.residual, period=first.period,
                                                   steps_per_period=first.steps_per_period), home._COMPUTED[key][1])
    again = home.period_map_jacobians(orbit)
    assert len(counted) == 2 and again is not first


def test_cached_arrays_are_read_only_and_a_callable_wind_is_never_cached(counted):
    orbit = default_orbit("consistent")
    J = home.period_map_jacobians(orbit)
    with pytest.raises(ValueError, match="read-only"):
        J.A[0, 0] = 0.0
    gusty = orbit.model(wind=lambda t: np.zeros(np.shape(t) + (3,)))
    home.period_map_jacobians(orbit, model=gusty)
    home.period_map_jacobians(orbit, model=gusty)
    assert len(counted) == 3
