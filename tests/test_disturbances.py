"""Plant disturbances (fwuav_drake.disturbances): wind against Galilean invariance, mass scaling
against the momentum balance and the mass-density equivalence, gusts, the morphology factors,
validation and JSON."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from fwuav_drake.backends import use_backend
from fwuav_drake.disturbances import Disturbance, OneCosineGust, PlantPerturbation, SineTurbulence, WindField
from fwuav_drake.integrators import _compiled_trajectories, simulate_model
from fwuav_drake.orbit import default_orbit
from fwuav_drake.tracking import perturb_states


@pytest.fixture(scope="module")
def orbit():
    return default_orbit("consistent")


@pytest.fixture(scope="module")
def states(orbit):
    rng = np.random.default_rng(3)
    return perturb_states(orbit.X0, rng.uniform(-0.5, 0.5, (4, 12)) * orbit.scales)


WIND = np.array([0.3, -0.2, 0.1])


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_constant_wind_is_the_plant_moving_against_still_air(orbit, states, backend):
    """Galilean invariance: with wind w the air sees the body at xdot - w; the dynamics do not depend
    on x, so every load and the acceleration equal those of still air at xdot - w."""
    windy = Disturbance(wind=tuple(WIND)).plant_model(orbit.model())
    still = orbit.model()
    moved = states.copy()
    moved[:, 12:15] -= WIND
    t = np.array([0.0, 0.013, 0.031, 0.07])
    delta = np.random.default_rng(0).uniform(-0.05, 0.05, (4, 6))
    a, b = windy.terms(t, states, delta), still.terms(t, moved, delta)
    for name in ("F_R", "F_L", "M_R", "M_L", "f_a", "acceleration"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-14 * np.abs(getattr(b, name)).max(),
                                   err_msg=name)
    with use_backend(backend):
        np.testing.assert_allclose(windy.acceleration(t, states, delta), still.acceleration(t, moved, delta),
                                   rtol=1e-11, atol=1e-11)


def test_constant_wind_trajectory_is_the_still_air_one_carried_by_the_wind(orbit, states):
    """Over a period, x_w(t) = x_0(t) + w t and xdot_w = xdot_0 + w, the rest equal (compiled one-call path)."""
    windy = Disturbance(wind=tuple(WIND)).plant_model(orbit.model())
    assert _compiled_trajectories(windy)  # the fast path keeps constant wind
    moved = states.copy()
    moved[:, 12:15] -= WIND
    a = simulate_model(windy, states, periods=1, steps_per_period=100)
    b = simulate_model(orbit.model(), moved, periods=1, steps_per_period=100)
    shift = np.zeros((len(a.t), 18))
    shift[:, 0:3] = a.t[:, None] * WIND
    shift[:, 12:15] = WIND
    np.testing.assert_allclose(a.X, b.X + shift[None], rtol=0, atol=1e-12)


def test_mass_scaling_of_every_body_is_the_same_plant_in_thinner_air(orbit, states):
    """All masses and inertias x k (a denser insect) is, exactly, the nominal insect in air of
    density rho / k: the equations are k (inertial terms) = aerodynamics(rho) + k gravity."""
    k = 1.07
    heavy = Disturbance(parameters=PlantPerturbation(thorax_mass=k, abdomen_mass=k, wing_mass=k)).plant_model(orbit.model())
    thin = orbit.model(morphology=dataclasses.replace(orbit.morphology, rho=orbit.morphology.rho / k))
    assert heavy.mass == pytest.approx(k * orbit.model().mass, rel=1e-14)
    a = simulate_model(heavy, states, periods=1, steps_per_period=100)
    b = simulate_model(thin, states, periods=1, steps_per_period=100)
    np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-11)
    assert np.max(np.abs(a.X[:, -1] - simulate_model(orbit.model(), states, periods=1).X[:, -1])) > 1e-4


def test_heavier_thorax_breaks_the_hover_thrust_balance_by_its_extra_weight(orbit):
    """On the nominal orbit the period-mean aerodynamic force balances the weight (the orbit is
    periodic, so is the momentum); the plant with a 5 % heavier thorax is short of Delta m g."""
    nominal = orbit.model()
    heavy = Disturbance(parameters=PlantPerturbation(thorax_mass=1.05)).plant_model(nominal)
    dm = 0.05 * orbit.morphology.m_B
    K = 1000  # the stroke reversals need fine sampling; the mean converges to ~3e-5 of the weight
    X, t = orbit.reference_states(K, 1)[:-1], np.arange(K) * orbit.period / K
    tn, th = nominal.terms(t, X), heavy.terms(t, X)
    np.testing.assert_array_equal(tn.f_a, th.f_a)  # the air does not see the mass
    g = orbit.morphology.g
    assert np.mean(tn.f_a[:, 2] + tn.f_g[:, 2]) == pytest.approx(0.0, abs=1e-4 * nominal.mass * g)
    assert np.mean(th.f_a[:, 2] + th.f_g[:, 2]) == pytest.approx(dm * g, rel=5e-3)


def _centre_of_mass_height(model, t, X):
    from fwuav_drake.kinematics import abdomen_motion, wing_motion
    from fwuav_drake.state import unpack_state

    mo, k, tt = model.morphology, model.kinematics, np.array([t])
    s = unpack_state(X[None])
    b = (mo.m_R * (mo.mu_R + wing_motion(k, tt, "right").Q[0] @ mo.nu_R)
         + mo.m_L * (mo.mu_L + wing_motion(k, tt, "left").Q[0] @ mo.nu_L)
         + mo.m_A * (mo.mu_A + abdomen_motion(k, tt).Q[0] @ mo.nu_A))
    return float((s.x[0] + s.R[0] @ b / model.mass)[2])


def test_without_control_a_heavier_thorax_sinks_and_a_lighter_one_rises(orbit):
    """Sign and rough size over one period: the centre of mass (z down) of the heavier plant sinks,
    by less than free fall under the extra weight, 0.5 (Delta m g / m') T^2 (the air damps the sink
    and the shifted centre of mass pitches the body), and by more than a tenth of it."""
    T = orbit.period
    sinks = {}
    for k in (1.05, 0.95):
        plant = Disturbance(parameters=PlantPerturbation(thorax_mass=k)).plant_model(orbit.model())
        end = simulate_model(plant, orbit.X0, periods=1, steps_per_period=100).X[-1]
        sinks[k] = _centre_of_mass_height(plant, T, end) - _centre_of_mass_height(plant, 0.0, orbit.X0)
        dm = (k - 1) * orbit.morphology.m_B
        free_fall = 0.5 * dm * orbit.morphology.g / plant.mass * T**2
        assert 0.1 * abs(free_fall) < abs(sinks[k]) < abs(free_fall)
        assert np.sign(sinks[k]) == np.sign(dm)
    assert sinks[1.05] == pytest.approx(-sinks[0.95], rel=0.2)  # first order in Delta m


def test_one_cosine_gust_is_zero_outside_its_window_and_peaks_at_its_peak():
    g = OneCosineGust(start=0.3, duration=0.2, peak=(0.1, -0.05, 0.02))
    t = np.array([0.0, 0.2999999, 0.3, 0.35, 0.4, 0.45, 0.5, 0.5000001, 2.0])
    v = g.velocity(t)
    assert v.shape == (9, 3)
    np.testing.assert_array_equal(v[[0, 1, 7, 8]], 0.0)
    np.testing.assert_allclose(v[[2, 6]], 0.0, atol=1e-18)
    np.testing.assert_allclose(v[4], g.peak, rtol=1e-15)  # the middle of the window
    np.testing.assert_allclose(v[3], 0.5 * np.array(g.peak), rtol=1e-12)  # a quarter in: (1 - cos(pi/2)) / 2
    np.testing.assert_allclose(v[3], v[5], rtol=1e-12)
    dense = np.linspace(0.0, 1.0, 100001)
    assert np.max(np.linalg.norm(g.velocity(dense), axis=1)) == pytest.approx(np.linalg.norm(g.peak), rel=1e-9)


def test_turbulence_has_its_rms_and_is_fixed_by_its_seed():
    tb = SineTurbulence(rms=(0.05, 0.02, 0.0), f_min=0.5, f_max=5.0, n_sines=12, seed=7)
    t = np.linspace(0.0, 200.0, 400001)
    v = tb.velocity(t)
    np.testing.assert_allclose(np.sqrt(np.mean(v**2, axis=0)), [0.05, 0.02, 0.0], rtol=0.03, atol=1e-15)
    np.testing.assert_array_equal(v[:100], SineTurbulence(rms=(0.05, 0.02, 0.0), f_min=0.5, f_max=5.0, n_sines=12,
                                                           seed=7).velocity(t[:100]))
    assert not np.allclose(v[:100], dataclasses.replace(tb, seed=8).velocity(t[:100]))


def test_wind_field_sums_its_parts_and_describes_itself(orbit):
    g = OneCosineGust(start=0.0, duration=1.0, peak=(0.0, 0.2, 0.0))
    d = Disturbance(wind=(0.1, 0.0, 0.0), gusts=(g,))
    plant = d.plant_model(orbit.model())
    assert isinstance(plant.wind, WindField) and not _compiled_trajectories(plant)
    np.testing.assert_allclose(plant.wind_velocity(np.array([0.5, 2.0])), [[0.1, 0.2, 0.0], [0.1, 0.0, 0.0]])
    other = Disturbance(wind=(0.1, 0.0, 0.0), gusts=(dataclasses.replace(g, start=0.1),)).plant_model(orbit.model())
    assert plant.describe()["wind"]["gusts"][0]["start"] == 0.0
    assert plant.describe() != other.describe()  # fingerprints tell two gusts apart
    json.dumps(plant.describe())


def test_zero_disturbance_is_the_nominal_model_itself(orbit):
    nominal = orbit.model()
    assert Disturbance().is_zero and Disturbance().plant_model(nominal) is nominal
    assert PlantPerturbation().morphology(orbit.morphology) is orbit.morphology


def test_wing_size_scales_the_planform_geometrically_at_fixed_mass(orbit):
    s = 1.05
    m0 = orbit.morphology
    m1 = PlantPerturbation(wing_size=s).morphology(m0)
    r = np.linspace(0.0, m0.l, 7)
    np.testing.assert_allclose(m1.chord(s * r), s * m0.chord(r), rtol=1e-12)  # c'(r) = s c(r/s)
    assert (m1.l, m1.S, m1.r_cp) == pytest.approx((s * m0.l, s**2 * m0.S, s * m0.r_cp), rel=1e-14)
    np.testing.assert_allclose(m1.J_R, s**2 * m0.J_R, rtol=1e-14)
    np.testing.assert_allclose(m1.nu_L, s * m0.nu_L, rtol=1e-14)
    assert (m1.m_R, m1.m_B) == (m0.m_R, m0.m_B)
    np.testing.assert_array_equal(m1.mu_R, m0.mu_R)
    # the blade-element sum grows as s^4 (chord x span x speed^2 ~ s * s * s^2) at the same flapping
    from fwuav_drake.aerodynamics import blade_stations

    w0, w1 = blade_stations(m0), blade_stations(m1)
    assert np.sum(w1.weight * w1.r**2) == pytest.approx(s**4 * np.sum(w0.weight * w0.r**2), rel=1e-12)


def test_inertia_factor_scales_the_inertia_about_the_centre_of_mass_only(orbit):
    m0 = orbit.morphology
    m1 = PlantPerturbation(thorax_inertia=1.1, abdomen_inertia=0.9, wing_inertia=0.8).morphology(m0)

    def central(J, m, nu):
        return J - m * (np.dot(nu, nu) * np.eye(3) - np.outer(nu, nu))

    np.testing.assert_allclose(m1.J_B, 1.1 * m0.J_B, rtol=1e-14)
    np.testing.assert_allclose(central(m1.J_A, m1.m_A, m1.nu_A), 0.9 * central(m0.J_A, m0.m_A, m0.nu_A), rtol=1e-12)
    np.testing.assert_allclose(central(m1.J_R, m1.m_R, m1.nu_R), 0.8 * central(m0.J_R, m0.m_R, m0.nu_R), rtol=1e-9)
    assert (m1.m_A, m1.m_R) == (m0.m_A, m0.m_R)
    np.testing.assert_array_equal(m1.nu_A, m0.nu_A)


def test_frequency_factor_makes_the_wings_beat_faster(orbit):
    plant = Disturbance(parameters=PlantPerturbation(frequency=1.02)).plant_model(orbit.model())
    assert plant.frequency == pytest.approx(1.02 * orbit.frequency, rel=1e-15)
    assert plant.morphology is orbit.morphology


def test_json_round_trip():
    d = Disturbance(wind=(0.1, 0.0, -0.02), gusts=(OneCosineGust(0.5, 0.25, (0.0, 0.1, 0.0)),),
                    turbulence=SineTurbulence(rms=(0.01, 0.01, 0.0), seed=4),
                    parameters=PlantPerturbation(thorax_mass=1.05, wing_size=0.95, frequency=1.01))
    back = Disturbance.from_dict(json.loads(json.dumps(d.to_dict())))
    assert back == d and back.to_dict() == d.to_dict()
    assert Disturbance.from_dict({"wind": [0.1, 0, 0]}) == Disturbance(wind=(0.1, 0.0, 0.0))
    assert Disturbance.steady_wind(0.2, (0.0, 3.0, 0.0)).wind == pytest.approx((0.0, 0.2, 0.0), rel=1e-15)
    assert "thorax mass x1.05" in d.describe() and Disturbance().describe() == "nominal"


@pytest.mark.parametrize("make, words", [
    (lambda: Disturbance(wind=(float("nan"), 0.0, 0.0)), "steady wind"),
    (lambda: Disturbance(wind=(0.1, 0.0)), "steady wind"),
    (lambda: PlantPerturbation(thorax_mass=0.0), "thorax mass scale factor must be positive"),
    (lambda: PlantPerturbation(wing_size=-1.05), "wing size scale factor must be positive"),
    (lambda: PlantPerturbation(frequency=float("inf")), "frequency scale factor must be a finite number"),
    (lambda: PlantPerturbation(wing_inertia="1.1"), "wing inertia scale factor must be a finite number"),
    (lambda: OneCosineGust(start=-0.1, duration=0.2, peak=(0.1, 0, 0)), "gust start"),
    (lambda: OneCosineGust(start=0.1, duration=0.0, peak=(0.1, 0, 0)), "gust duration"),
    (lambda: OneCosineGust(start=0.1, duration=0.2, peak=(0.1, np.nan, 0)), "gust peak"),
    (lambda: SineTurbulence(rms=(0.0, 0.0, 0.0)), "turbulence rms"),
    (lambda: SineTurbulence(rms=(0.1, 0.0, 0.0), f_min=2.0, f_max=1.0), "below f_min"),
    (lambda: SineTurbulence(rms=(0.1, 0.0, 0.0), n_sines=0), "n_sines"),
    (lambda: Disturbance(gusts=[{"start": 0}]), "gusts must be a sequence"),
    (lambda: Disturbance.steady_wind(0.1, (0.0, 0.0, 0.0)), "non-zero"),
    (lambda: Disturbance.from_dict({"wind": [0, 0, 0], "gust": []}), "unknown fields ['gust']"),
    (lambda: Disturbance.from_dict({"parameters": {"thorax_mas": 1.1}}), "unknown fields ['thorax_mas']"),
])
def test_bad_disturbances_are_refused_with_one_line(make, words):
    with pytest.raises(ValueError) as err:
        make()
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_windy_nominal_model_is_refused(orbit):
    with pytest.raises(ValueError, match="already has a wind"):
        Disturbance(wind=(0.1, 0.0, 0.0)).plant_model(orbit.model(wind=[0.0, 0.1, 0.0]))
