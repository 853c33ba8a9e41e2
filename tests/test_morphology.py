"""Morphology: stored values for ``reference``, derivation from the raw table for ``consistent``."""
from __future__ import annotations

import numpy as np
import pytest

from fwuav_drake import Morphology, monarch_morphology


def test_reference_variant_uses_stored_values_verbatim(reference_json):
    stored = Morphology.from_dict(reference_json["morphology"])
    assert monarch_morphology("reference") == stored


FIELDS = ["l", "S", "J_R", "J_L", "J_B", "J_A", "nu_A", "mu_R", "mu_L", "mu_A", "cr_poly",
          "cr_LE_poly", "cr_TE_poly", "tilde_r_2", "tilde_r_3", "r_cp", "m_B", "m_A", "m_R"]  # fmt: skip


@pytest.mark.parametrize("name", FIELDS)
def test_derived_matches_stored(reference_json, name):
    derived = getattr(Morphology.derived(), name)
    stored = np.asarray(reference_json["morphology"][name], dtype=float)
    rel = np.max(np.abs(derived - stored)) / np.max(np.abs(stored))
    assert rel <= 1e-8, f"{name}: relative difference {rel:.2e}"


def test_derived_centroid_is_twice_the_stored_halved_one(reference_json):
    derived, stored = Morphology.derived(), reference_json["morphology"]
    assert derived.nu_R[1] == pytest.approx(2 * stored["nu_R"][1], rel=1e-8)
    assert derived.nu_L[1] == pytest.approx(2 * stored["nu_L"][1], rel=1e-8)
    assert derived.nu_R[0] == pytest.approx(stored["nu_R"][0], rel=1e-8)
    assert derived.nu_R[1] == pytest.approx(0.030353, abs=5e-7)  # true centroid, model.md


def test_spec_values():
    m = Morphology.derived()
    assert m.l == pytest.approx(0.060997, rel=1e-12)
    assert m.S == pytest.approx(1.2751313292703765e-3, rel=1e-8)
    assert m.m == pytest.approx(3.079e-4, rel=1e-12)
    assert m.tilde_r_2 == pytest.approx(0.5433244625385116, rel=1e-8)
    assert m.r_cp == pytest.approx(0.06514819797973116, rel=1e-8)
    np.testing.assert_allclose(m.J_L, m.J_R * [[1, -1, 1], [-1, 1, 1], [1, 1, 1]])


def test_round_trip_dict():
    m = Morphology.derived()
    assert Morphology.from_dict(m.to_dict()) == m


def test_bad_morphology_is_refused():
    d = Morphology.derived().to_dict()
    d["J_R"] = [[1, 2, 0], [0, 1, 0], [0, 0, 1]]
    with pytest.raises(ValueError, match="J_R is not symmetric"):
        Morphology.from_dict(d)
    d = Morphology.derived().to_dict()
    del d["nu_R"]
    with pytest.raises(ValueError, match="missing fields: nu_R"):
        Morphology.from_dict(d)
    with pytest.raises(ValueError, match="unknown model variant"):
        monarch_morphology("other")
