"""The fast proxy: which initial conditions it takes, and that its runs are the full set's runs."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake.slope_policies import ZeroPolicy
from learn.evaluation import ClosedLoopConfig, evaluation_initial_conditions, run_evaluation
from learn.evaluation.proxy import ProxySettings, proxy_initial_conditions, run_proxy


@pytest.fixture(scope="module")
def kept(consistent_orbit_module):
    return evaluation_initial_conditions(consistent_orbit_module, n_base=40).kept_only()


@pytest.fixture(scope="module")
def consistent_orbit_module():
    from fwuav_drake.orbit import default_orbit

    return default_orbit("consistent")


def test_proxy_takes_the_hardest_and_a_spread(kept):
    s = ProxySettings(n_hardest=30, n_spread=40, periods=5)
    sub = proxy_initial_conditions(kept, s)
    assert len(sub) == 70 and len(np.unique(sub.run_index)) == 70
    assert np.all(np.diff(sub.run_index) > 0)  # the set's own order
    # the 30 largest initial errors of the whole kept set are all in it
    top = np.sort(kept.initial_error)[-30:]
    assert np.all(np.isin(top, sub.initial_error))
    assert sub.info["proxy"]["min_hardest_initial_error"] == pytest.approx(top.min())
    # the spread part covers every scale that has conditions left after the hardest
    rest_scales = set(kept.scale_index[~np.isin(kept.run_index, sub.run_index)].tolist())
    assert rest_scales <= set(range(len(kept.info["scales"])))
    assert len(set(sub.scale_index.tolist())) >= len(set(kept.scale_index.tolist())) - 1
    # deterministic
    again = proxy_initial_conditions(kept, s)
    assert np.array_equal(again.run_index, sub.run_index)


def test_proxy_refuses_bad_requests(kept, consistent_orbit_module):
    with pytest.raises(ValueError, match="asks for"):
        proxy_initial_conditions(kept, ProxySettings(n_hardest=len(kept), n_spread=1))
    with pytest.raises(ValueError, match="non-negative"):
        ProxySettings(n_hardest=-1)
    with pytest.raises(ValueError, match="at least one"):
        ProxySettings(n_hardest=0, n_spread=0)
    full = evaluation_initial_conditions(consistent_orbit_module, n_base=40)
    with pytest.raises(ValueError, match="kept evaluation set"):
        proxy_initial_conditions(full, ProxySettings(n_hardest=2, n_spread=2))


def test_proxy_runs_are_the_full_sets_runs(kept, consistent_orbit_module):
    """The proxy evaluates the same closed loop from the same states: its error rows equal the
    rows of an evaluation of the whole set at the same run indices (to round-off: the batch
    composition changes the last bits)."""
    orbit = consistent_orbit_module
    s = ProxySettings(n_hardest=4, n_spread=4, periods=2)
    cfg = ClosedLoopConfig(periods=2, steps_per_period=20)
    out = run_proxy({"zero": ZeroPolicy()}, orbit, kept, settings=s, config=cfg)
    full = run_evaluation(ZeroPolicy(), orbit, kept, cfg, progress=False)
    sub = proxy_initial_conditions(kept, s)
    rows = np.searchsorted(full.run_index, sub.run_index)
    proxy = run_evaluation(ZeroPolicy(), orbit, sub, cfg, progress=False)
    np.testing.assert_allclose(proxy.errors, full.errors[rows], rtol=1e-12, atol=0)
    m = out["methods"]["zero"]
    assert out["n_runs"] == 8 and m["diverged"] == int(np.sum(proxy.diverged))
    assert m["worst_final_error"] == pytest.approx(float(np.max(proxy.errors[:, -1])))
