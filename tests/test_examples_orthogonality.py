"""The orthogonality comparison (``fwuav_drake.orthogonality``) and its front end
``examples/orthogonality_error.py``: runs, writes its outputs, and RK4 leaves SO(3) while CG4 does not."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from fwuav_drake import orthogonality

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "orthogonality_error.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("orthogonality_error", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def test_two_periods_write_plot_and_summary(example, tmp_path):
    out = tmp_path / "plots" / "orth.png"
    summary = example.main(["--variant", "reference", "--periods", "2", "--batch", "2", "--out", str(out), "--quiet"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads(out.with_suffix(".json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert on_disk["variant"] == "reference" and on_disk["steps_per_period"] == 100
    cg4, rk4 = on_disk["methods"]["cg4"], on_disk["methods"]["rk4"]
    assert cg4["all_finite"] and rk4["all_finite"]
    assert len(cg4["trajectories"]) == 2
    assert cg4["max_error"] <= 1e-13  # the geometric update stays on SO(3) to round-off
    assert rk4["final_error_max"] > 1e3 * cg4["final_error_max"]  # RK4 drifts off SO(3)
    assert rk4["nominal"]["error_at_period"]["1"] > 1e-9


def test_divergence_is_recorded_not_raised(example):
    """A trajectory that overflows stops at the first non-finite state; errors after it are NaN."""
    orbit = example.default_orbit("reference")
    model = orbit.model()
    X0 = np.array(orbit.X0, dtype=float)[None].repeat(2, 0)
    X0[1, 15:18] = 1e200  # overflows within the first period
    h = orthogonality.orthogonality_history(model, X0, method="rk4", periods=2, steps_per_period=20,
                                            samples_per_period=2)  # fmt: skip
    assert h.diverged_in_period == [None, 1]
    assert np.all(np.isfinite(h.error[0])) and np.all(np.isnan(h.error[1, 1:]))


def test_bad_arguments_are_refused(example, tmp_path):
    with pytest.raises(ValueError, match="samples-per-period"):
        example.main(["--periods", "1", "--samples-per-period", "7", "--out", str(tmp_path / "x.png"), "--quiet"])
    with pytest.raises(ValueError, match="batch"):
        example.main(["--periods", "1", "--batch", "0", "--out", str(tmp_path / "x.png"), "--quiet"])


def test_a_core_exception_isolates_the_failing_trajectory(example, monkeypatch):
    """The core can raise LinAlgError on an overflowed batch member (seen with RK4 near blow-up);
    the example then re-runs that period one trajectory at a time and marks only that one."""
    real = orthogonality.simulate_model

    def flaky(model, X, **kw):
        if np.any(np.abs(X[:, 15:18]) > 1e100):
            raise np.linalg.LinAlgError("Singular matrix")
        return real(model, X, **kw)

    monkeypatch.setattr(orthogonality, "simulate_model", flaky)
    orbit = example.default_orbit("reference")
    X0 = np.array(orbit.X0, dtype=float)[None].repeat(3, 0)
    X0[2, 15] = 1e150
    h = orthogonality.orthogonality_history(orbit.model(), X0, method="cg4", periods=1, steps_per_period=20,
                                            samples_per_period=2)  # fmt: skip
    assert h.diverged_in_period == [None, None, 1]
    np.testing.assert_array_equal(h.error[0], h.error[1])


def test_histories_round_trip_and_a_corrupt_file_is_named(tmp_path):
    from fwuav_drake.orbit import default_orbit

    orbit = default_orbit("consistent")
    hist, summary = orthogonality.compare_orthogonality(orbit, periods=1, steps_per_period=20, samples_per_period=2)
    path = orthogonality.save_histories(hist, tmp_path / "o.npz", period=orbit.period, steps_per_period=20,
                                        samples_per_period=2)  # fmt: skip
    back, grid = orthogonality.load_histories(path)
    assert grid == {"period_s": orbit.period, "steps_per_period": 20, "samples_per_period": 2, "periods": 1}
    for m in orthogonality.METHODS:
        np.testing.assert_array_equal(back[m].error, hist[m].error)
        assert back[m].diverged_in_period == hist[m].diverged_in_period == [None]
    assert summary["methods"]["cg4"]["max_error"] < 1e-13 < summary["methods"]["rk4"]["max_error"]
    (tmp_path / "bad.npz").write_bytes(b"no")
    with pytest.raises(ValueError, match="bad.npz: unreadable orthogonality"):
        orthogonality.load_histories(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="need rng"):
        orthogonality.compare_orthogonality(orbit, periods=1, batch=2)
