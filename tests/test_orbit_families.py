"""The shipped orbit families: every member re-checked on the model, hashes verified, picking by
velocity and wind (heading turned into the air's motion), and refusals of bad requests."""
from __future__ import annotations

import json

import numpy as np
import pytest
from _floquet_estimate import richardson_moduli

from expert.floquet import floquet_analysis
from fwuav_drake import orbit_families
from fwuav_drake.cli import main
from fwuav_drake.integrators import simulate_model
from fwuav_drake.orbit import orbit_from_dict, shipped_orbit
from fwuav_drake.orbit_families import FAMILY_DIRECTIONS, family_path, load_family
from fwuav_drake.state import unpack_state
from fwuav_drake.tracking import weighted_error_norm

STARTS = ("consistent", "reference-cg4")
# Recorded moduli against the Richardson estimate at 1e-6 PV, relative to the largest: steps this
# small straddle no lift switch of any member (at the check's 3e-5 PV, 11 of the 122 members have a
# switch that close to X0), and round-off keeps the estimate to 7e-6 (measured, consistent climb).
RICHARDSON_STEP, TOL = 1e-6, 2e-5


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("family", sorted(FAMILY_DIRECTIONS))
def test_every_member_closes_on_the_model_and_records_what_it_is(start, family):
    data = load_family(family_path(start, family))
    speeds = [m["record"]["speed_m_s"] for m in data["members"]]
    assert speeds[0] == 0.0 and np.all(np.diff(speeds) > 0) and np.max(np.diff(speeds)) <= 0.1 + 1e-12
    direction = np.array(FAMILY_DIRECTIONS[family])
    for m in data["members"]:
        orbit = orbit_from_dict(m["orbit"], "member")
        np.testing.assert_allclose(orbit.velocity, m["record"]["speed_m_s"] * direction, atol=1e-12)
        # closure recomputed independently of the orbit's own helpers: one period, translation removed
        X_T = simulate_model(orbit.model(), orbit.X0, periods=1, steps_per_period=100).X[-1]
        target = orbit.X0.copy()
        target[0:3] += orbit.velocity * orbit.period
        closure = float(weighted_error_norm(X_T, target, orbit.scales))
        assert closure <= 1e-9
        assert m["record"]["closure_weighted"] == pytest.approx(closure, rel=1e-6, abs=1e-13)
        assert len(m["record"]["floquet"]["multiplier_moduli"]) == 12
    reached, requested = speeds[-1], data["requested_to_m_s"]
    assert reached >= (1.5 if family == "forward" else 0.5) - 1e-9  # the envelope
    if reached < requested - 1e-9:  # an early end is named and measured
        end = data["end"]
        assert end is not None and reached < end["speed_failed_m_s"] <= requested and end["summary"]
        assert end["widened_bounds"]  # whether widening moves it was tried
    else:
        assert data["end"] is None


def test_forward_reaches_1p5_and_climb_0p5_on_both_variants():
    for start in STARTS:
        for family, goal in (("forward", 1.5), ("climb", 0.5)):
            speeds = [m["record"]["speed_m_s"] for m in load_family(family_path(start, family))["members"]]
            assert speeds[-1] >= goal - 1e-9 and np.isclose(speeds, goal).any()


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("family", sorted(FAMILY_DIRECTIONS))
def test_recorded_floquet_multipliers_are_the_independent_estimate(start, family):
    """Every member's recorded multipliers (the exact AutoDiffXd Jacobian's) against Richardson
    differences of the integrator's period at steps below the lift switches."""
    for m in load_family(family_path(start, family))["members"]:
        orbit = orbit_from_dict(m["orbit"], "member")
        rec = m["record"]["floquet"]
        rho = rec["spectral_radius"]
        np.testing.assert_allclose(rec["multiplier_moduli"], richardson_moduli(orbit, rel_step=RICHARDSON_STEP),
                                   rtol=0, atol=TOL * rho)


def test_recorded_floquet_multipliers_are_the_orbits():
    orbit = shipped_orbit("reference", velocity=(1.0, 0.0, 0.0))
    data = load_family(family_path("reference-cg4", "forward"))
    rec = data["members"][orbit.info["family_member"]]["record"]["floquet"]
    np.testing.assert_allclose(floquet_analysis(orbit).to_dict()["multiplier_moduli"], rec["multiplier_moduli"],
                               rtol=1e-9)


def test_heading_turns_into_the_air_and_the_turned_orbit_is_an_orbit():
    side = shipped_orbit("consistent", velocity=(0.0, 0.5, 0.0))
    assert side.info["heading_deg"] == pytest.approx(90.0)
    assert side.closure() <= 1e-9 and np.array_equal(side.velocity, [0.0, 0.5, 0.0])
    # crosswind met in place by turning into it: the body's x axis points against the wind
    hold = shipped_orbit("consistent", velocity=(0.0, 0.0, 0.0), wind=(0.0, 0.3, 0.0))
    assert hold.info["heading_deg"] == pytest.approx(-90.0)
    assert not hold.is_moving and hold.closure() <= 1e-9
    R0 = unpack_state(hold.X0).R
    assert (R0 @ [1.0, 0.0, 0.0])[1] < -0.5  # nose toward -y, into the wind blowing toward +y
    run = simulate_model(hold.model(), hold.X0, periods=2)
    assert np.max(np.abs(run.X[-1, 0:3])) < 1e-9  # holds its place
    assert shipped_orbit("consistent", velocity=(0.0, 0.0, 0.0)).fingerprint() == shipped_orbit("consistent").fingerprint()


def test_requests_outside_the_families_are_refused_by_name():
    with pytest.raises(ValueError, match="outside the shipped 'consistent' forward family"):
        shipped_orbit("consistent", velocity=(2.5, 0.0, 0.0))
    with pytest.raises(ValueError, match="outside the shipped 'consistent' forward family"):
        shipped_orbit("consistent", velocity=(0.55, 0.0, 0.0))
    with pytest.raises(ValueError, match="both horizontal and vertical"):
        shipped_orbit("consistent", velocity=(0.5, 0.0, -0.5))
    with pytest.raises(ValueError, match="three finite numbers"):
        shipped_orbit("consistent", velocity=(np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="no shipped orbit is named"):
        shipped_orbit("hover", velocity=(0.5, 0.0, 0.0))


def _tampered(tmp_path, change):
    data = json.loads(family_path("consistent", "forward").read_text())
    change(data)
    p = tmp_path / "fam.json"
    p.write_text(json.dumps(data))
    return p


@pytest.mark.parametrize("change, message", [
    (lambda d: d["members"][3]["orbit"]["X0"].__setitem__(12, 0.1), "member 3 does not match its sha256"),
    (lambda d: d.__setitem__("end", {"summary": "x"}), "does not match its sha256"),
    (lambda d: d.pop("sha256"), "missing field 'sha256'"),
])  # fmt: skip
def test_tampered_family_files_are_refused(tmp_path, change, message):
    p = _tampered(tmp_path, change)
    with pytest.raises(ValueError, match="orbit family file .* is invalid") as err:
        load_family(p)
    assert message in str(err.value)


def test_cli_refusals_are_one_line_exit_2_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "o.json"
    cases = [
        (["orbit", "pick", "consistent", "--velocity", "nan,0,0", "--out", str(out)], "three finite numbers"),
        (["orbit", "pick", "consistent", "--velocity", "0.5,0", "--out", str(out)], "three finite numbers"),
        (["orbit", "pick", "consistent", "--velocity", "0.5,0,0", "--wind", "inf,0,0", "--out", str(out)],
         "three finite numbers"),
        (["orbit", "pick", "consistent", "--velocity", "2.5,0,0", "--out", str(out)], "outside the shipped"),
        (["orbit", "solve", "--velocity", "1,x,0", "--out", str(out)], "three finite numbers"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
        assert not out.exists()
    bad = _tampered(tmp_path, lambda d: d["members"][5]["record"].__setitem__("speed_m_s", 0.55))
    monkeypatch.setattr(orbit_families, "family_path", lambda name, family: bad)
    assert main(["orbit", "pick", "consistent", "--velocity", "0.5,0,0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "does not match its sha256" in err and err.count("\n") == 1 and not out.exists()


def test_cli_pick_writes_the_orbit(tmp_path, capsys):
    out = tmp_path / "o.json"
    assert main(["orbit", "pick", "reference", "--velocity", "0,0,-0.3", "--out", str(out)]) == 0
    from fwuav_drake.orbit import load_orbit

    orbit = load_orbit(out)
    assert np.array_equal(orbit.velocity, [0.0, 0.0, -0.3]) and orbit.variant == "reference"
    assert orbit.closure() <= 1e-9


def test_a_turned_orbit_has_the_same_floquet_multipliers():
    """Heading is a symmetry: the monodromy of the turned orbit is the original's conjugated by the
    rotation, so the moduli agree (exact Jacobians: to round-off)."""
    ahead = shipped_orbit("consistent", velocity=(0.5, 0.0, 0.0))
    side = shipped_orbit("consistent", velocity=(-0.3, 0.4, 0.0))
    assert side.info["heading_deg"] == pytest.approx(np.degrees(np.arctan2(0.4, -0.3)))
    np.testing.assert_allclose(np.abs(floquet_analysis(side).multipliers), np.abs(floquet_analysis(ahead).multipliers),
                               rtol=1e-8, atol=1e-9)


def test_the_docs_tables_are_the_generated_ones():
    from pathlib import Path

    from expert.orbit_family_plot import family_table

    doc = (Path(__file__).resolve().parents[1] / "docs" / "orbits.md").read_text()
    for start in STARTS:
        for family in sorted(FAMILY_DIRECTIONS):
            assert f"**{start}, {family}**\n\n{family_table(start, family)}\n\n" in doc


def _without(data, speed):
    from fwuav_drake.orbit_families import content_hash

    body = {k: v for k, v in data.items() if k != "sha256"}
    body["members"] = [m for m in data["members"] if not np.isclose(m["record"]["speed_m_s"], speed)]
    body["sha256"] = content_hash(body)
    return body


@pytest.mark.parametrize("start", STARTS)
def test_the_0p25_forward_member_is_the_continuation_from_its_neighbours(start):
    """The inserted member is what the continuation gives again from the 0.1 and 0.2 m/s members
    (Newton from the same secant predictor), its record is recomputed independently (closure by the
    integrator, multipliers by the Floquet analysis), and inserting it kept every other member."""
    from expert.orbit_continuation import family_with_member

    data = load_family(family_path(start, "forward"))
    orbit = shipped_orbit(start, velocity=(0.25, 0.0, 0.0))
    entry = data["members"][orbit.info["family_member"]]
    assert entry["record"]["speed_m_s"] == 0.25 and orbit.info["family_member"] == 3
    X_T = simulate_model(orbit.model(), orbit.X0, periods=1, steps_per_period=100).X[-1]
    target = orbit.X0.copy()
    target[0:3] += orbit.velocity * orbit.period
    closure = float(weighted_error_norm(X_T, target, orbit.scales))
    assert closure <= 1e-9 and entry["record"]["closure_weighted"] == pytest.approx(closure, rel=1e-6, abs=1e-13)
    np.testing.assert_allclose(floquet_analysis(orbit).to_dict()["multiplier_moduli"],
                               entry["record"]["floquet"]["multiplier_moduli"], rtol=1e-9)

    again = family_with_member(_without(data, 0.25), 0.25)
    assert [m["sha256"] for i, m in enumerate(again["members"]) if i != 3] == \
        [m["sha256"] for i, m in enumerate(data["members"]) if i != 3]
    new = orbit_from_dict(again["members"][3]["orbit"], "re-made member")
    np.testing.assert_allclose(new.X0, orbit.X0, rtol=0, atol=1e-9 * np.max(np.abs(orbit.X0)))
    assert new.frequency == pytest.approx(orbit.frequency, rel=1e-10)
    rec, want = again["members"][3]["record"], entry["record"]
    np.testing.assert_allclose(rec["floquet"]["multiplier_moduli"], want["floquet"]["multiplier_moduli"], rtol=1e-6)
    assert rec["at_bounds"] == want["at_bounds"] and rec["active_inequalities"] == want["active_inequalities"]
    assert rec["mean_aerodynamic_power_W"] == pytest.approx(want["mean_aerodynamic_power_W"], rel=1e-8)


def test_inserting_a_member_refuses_speeds_outside_or_taken_in_one_line(tmp_path, capsys):
    out = tmp_path / "fam.json"
    for speed, message in (("0.25", "already a member"), ("3", "not between the family's first and last members")):
        assert main(["orbit", "family", "consistent", "--direction", "forward", "--insert", speed, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not out.exists()
