"""Floquet multipliers of the shipped orbits: structure, the one home's exact Jacobian against an
independent estimate (Richardson-extrapolated differences of the compiled integrator), stored values
against that estimate."""
from __future__ import annotations

import numpy as np
import pytest

from _floquet_estimate import richardson_moduli

from expert.floquet import floquet_analysis, monodromy_matrix
from fwuav_drake.orbit import default_orbit, shipped_orbit


@pytest.fixture(scope="module", params=["reference-verbatim", "reference-cg4", "consistent"])
def analysed(request):
    orbit = shipped_orbit(request.param)
    return orbit, floquet_analysis(orbit)


def test_position_is_neutral(analysed):
    """The dynamics do not depend on the position: its three columns of the monodromy matrix are
    the identity columns, and 1 is a multiplier three times."""
    _, res = analysed
    np.testing.assert_allclose(res.monodromy[:, 0:3], np.eye(12)[:, 0:3], atol=1e-6)
    assert np.sum(np.abs(np.abs(res.multipliers) - 1.0) < 1e-6) >= 3


def test_hover_is_open_loop_unstable_and_its_exact_multipliers_are_the_differences(analysed):
    orbit, res = analysed
    assert res.spectral_radius > 1.2
    # the exact (AutoDiffXd) monodromy against Richardson differences at steps below the lift
    # switches (measured 3.8e-10 .. 4.9e-9 of the dominant modulus)
    rho = res.spectral_radius
    np.testing.assert_allclose(np.abs(res.multipliers), np.abs(res.multipliers_check), rtol=0, atol=1e-7 * rho)
    # steps of 4e-3 PV (the former differences') straddle lift switches on the reference variant:
    # there they overstate the dominant modulus by 4 % (Richardson; plain central differences by
    # 6 %: 14.96 instead of 14.12); on the consistent one they agree to 1e-5
    coarse = richardson_moduli(orbit, rel_step=4e-3)[0]
    assert (abs(coarse / rho - 1) > 0.02) == (orbit.variant == "reference")
    assert orbit.variant == "reference" or abs(coarse / rho - 1) < 1e-5
    d = res.to_dict()
    assert d["n_unstable"] >= 1 and d["e_folding_time_s"] > 0


def test_lateral_and_longitudinal_decouple(analysed):
    """A symmetric hover: longitudinal errors (x, z, pitch, xdot_x, xdot_z, Omega_y) do not excite
    the lateral ones to first order."""
    _, res = analysed
    lon = [0, 2, 4, 6, 8, 10]
    lat = [1, 3, 5, 7, 9, 11]
    assert np.max(np.abs(res.monodromy[np.ix_(lat, lon)])) < 1e-6 * np.max(np.abs(res.monodromy))


def test_a_hover_file_keeps_its_solve_time_record_which_the_one_home_corrects(analysed):
    """The three shipped hover files keep the Floquet record written when they were solved (central
    differences at 4e-3 PV), byte for byte: the pipeline's orbit stage hashes the file, and the
    committed stage keys must not move (docs/orbits.md, "Floquet multipliers"). On the consistent
    variant that record is the exact spectrum to 1e-5; on the reference variant its steps straddle
    the lift switches and overstate the dominant modulus by 5-6 % (14.96 against 14.12), which
    ``floquet_analysis`` (the one home) gives right."""
    orbit, res = analysed
    stored = orbit.info["floquet"]
    assert stored["steps_per_period"] == 100 and stored["rel_step_of_PV"] == 4e-3
    exact = richardson_moduli(orbit)
    np.testing.assert_allclose(np.abs(res.multipliers), exact, rtol=0, atol=1e-7 * res.spectral_radius)
    ratio = stored["spectral_radius"] / exact[0]
    if orbit.variant == "consistent":
        assert abs(ratio - 1) < 1e-5
    else:
        assert 1.04 < ratio < 1.07


def test_monodromy_shapes_and_finite():
    orbit = default_orbit("consistent")
    M, M_check = monodromy_matrix(orbit, rel_step=4e-3)
    assert M.shape == (12, 12) and np.all(np.isfinite(M)) and np.all(np.isfinite(M_check))


def test_heading_symmetry_gives_a_fourth_unit_multiplier():
    """Rotating the whole hover about the gravity axis gives another periodic orbit, so besides
    the three position multipliers a fourth multiplier is 1 (exactly periodic consistent orbit)."""
    res = floquet_analysis(default_orbit("consistent"))
    assert np.sum(np.abs(res.multipliers - 1.0) < 1e-4) == 4
