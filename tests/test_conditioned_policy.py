"""The conditioned policy (errors plus flight condition): its heading-frame features against the yaw
symmetry of the model, its envelope (inside accepted, outside refused in one line, by the core's
generic belongs-check too), its checkpoint round trip, the Drake controller with the condition port
against the numpy bound policy over periods of the core, and same seed same result."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fwuav_drake.orbit import shipped_orbit
from fwuav_drake.periodic_orbit import turned_orbit
from fwuav_drake.state import pack_state, unpack_state
from fwuav_drake.tracking import normalised_error, perturb_states, sample_unit_blocks
from learn.conditioned_policy import BoundConditionedPolicy, ConditionedPolicy
from learn.flight_condition import FlightEnvelope, condition_features, condition_of_orbit, galilean_copies

ENVELOPE = FlightEnvelope(variant="consistent", air_speeds=(0.0, 0.3, 0.5, 1.0), wind_max=0.5)


def _demos(seed: int):
    """Synthetic conditioned demonstrations: slopes a fixed smooth function of the heading-frame features."""
    from learn.demonstrations import Demonstrations

    rng = np.random.default_rng(seed)
    e = rng.uniform(-1, 1, size=(160, 12))
    c = np.concatenate([rng.uniform(0, 1, size=(160, 1)), np.zeros((160, 5))], 1)
    x = condition_features(e, c)
    x = np.concatenate([x, galilean_copies(x, wind_max=0.5, rng=rng)[0][:40]])
    M = np.random.default_rng(99).normal(size=(18, 60)) * 0.05
    return Demonstrations(inputs=x, targets=np.tanh(x @ M), metadata={"variant": "consistent", "orbit": None,
                                                                    "envelope": ENVELOPE.to_dict()})


def _trained(seed: int = 0) -> ConditionedPolicy:
    from learn.algorithms import BC
    from learn.trainers import BayesianLMTrainer

    policy, _ = BC(hidden=6, trainer=BayesianLMTrainer(epochs=4)).train(_demos(0), rng=np.random.default_rng(seed),
                                                                         progress=False)
    assert isinstance(policy, ConditionedPolicy)
    return policy


@pytest.fixture(scope="module")
def policy() -> ConditionedPolicy:
    return _trained()


def _turn_state(X: np.ndarray, psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    b = unpack_state(X)
    return pack_state(b.x @ Rz.T, Rz @ b.R, b.xdot @ Rz.T, b.Omega)


@pytest.mark.parametrize("psi", [np.pi / 2, np.pi, -2.0])
def test_heading_frame_features_are_those_of_the_turned_orbit(psi):
    """Heading is a symmetry of the model: a state and orbit turned together give the network the same inputs."""
    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    turned = turned_orbit(orbit, psi)
    X = perturb_states(orbit.X0, 0.5 * sample_unit_blocks(np.random.default_rng(3), 4) * orbit.scales)
    f = condition_features(normalised_error(X, orbit.X0, orbit.scales), np.tile(condition_of_orbit(orbit), (4, 1)))
    g = condition_features(normalised_error(_turn_state(X, psi), turned.X0, turned.scales),
                           np.tile(condition_of_orbit(turned), (4, 1)))
    np.testing.assert_allclose(g, f, atol=1e-12)
    assert turned in ENVELOPE  # a turned forward orbit flies its air velocity's direction


def test_galilean_copies_keep_the_air_velocity_and_labels():
    rng = np.random.default_rng(0)
    x = condition_features(np.ones((5, 12)), np.array([[a, 0, 0, 0, 0, 0] for a in (0, 0.3, 0.5, 1.0, 0.2)]))
    copies, rows = galilean_copies(x, wind_max=0.5, rng=rng)
    np.testing.assert_allclose(copies[:, 12:15] - copies[:, 15:18], x[rows, 12:15] - x[rows, 15:18], atol=1e-15)
    np.testing.assert_array_equal(copies[:, :12], x[rows, :12])
    assert np.all(np.linalg.norm(copies[:, 15:18], axis=1) <= 0.5 + 1e-12)
    held = copies[: len(rows) - len(x)]
    assert np.all(held[:, 12:15] == 0) and sorted(rows[: len(held)].tolist()) == [1, 2, 4]  # 0 < a <= 0.5 only
    again, rows2 = galilean_copies(x, wind_max=0.5, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again, copies)
    np.testing.assert_array_equal(rows2, rows)


@pytest.mark.parametrize("velocity,wind", [((0, 0, 0), (0, 0, 0)), ((0.5, 0, 0), (0, 0, 0)), ((1.0, 0, 0), (0, 0, 0)),
                                           ((0, 0, 0), (0.3, 0, 0)), ((0, 0, 0), (0, 0.3, 0)), ((0, 0, 0), (-0.5, 0, 0))])
def test_orbits_inside_the_envelope_are_accepted(velocity, wind):
    orbit = shipped_orbit("consistent", velocity=velocity, wind=wind)
    assert ENVELOPE.refusal(orbit) is None


@pytest.mark.parametrize("name,velocity,wind,why", [
    ("consistent", (1.5, 0, 0), (0, 0, 0), "beyond the envelope's 1 m/s"),
    ("consistent", (0, 0, 0.3), (0, 0, 0), "not horizontal"),
    ("consistent", (0.2, 0, 0), (0.6, 0, 0), "wind 0.6 m/s is beyond"),
    ("reference", (0.2, 0, 0), (0, 0, 0), "'reference'"),
])
def test_orbits_outside_the_envelope_are_refused_in_one_line(policy, name, velocity, wind, why):
    from fwuav_drake.systems import build_closed_loop

    orbit = shipped_orbit(name, velocity=velocity, wind=wind)
    for attempt in (lambda: policy.bound(orbit=orbit), lambda: build_closed_loop(orbit=orbit, policy=policy)):
        with pytest.raises(ValueError, match=why) as err:
            attempt()
        assert "\n" not in str(err.value)


def test_an_estimate_that_turns_the_heading_is_refused(policy):
    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    with pytest.raises(ValueError, match="not its condition's air velocity"):
        policy.bound(orbit=orbit, wind_estimate=(0, 0.3, 0))
    bound = policy.bound(orbit=orbit, wind_estimate=(0.1, 0, 0))  # same heading, another estimate: the input differs
    assert not np.allclose(bound(np.zeros((1, 12))), policy.bound(orbit=orbit)(np.zeros((1, 12))))


def test_round_trip_and_binding_on_load(policy, tmp_path):
    from learn.checkpoints import load_any_policy, load_policy, read_policy_metadata, save_policy

    path = save_policy(policy, tmp_path / "policy.pt")
    meta = read_policy_metadata(path)
    assert meta["kind"] == "conditioned" and meta["envelope"] == ENVELOPE.to_dict() and meta["orbit"] is None
    loaded = load_policy(path)
    assert isinstance(loaded, ConditionedPolicy) and loaded.envelope == ENVELOPE
    x = np.random.default_rng(1).normal(size=(7, 18))
    np.testing.assert_array_equal(loaded(x), policy(x))
    orbit = shipped_orbit("consistent", velocity=(0, 0, 0), wind=(0.3, 0, 0))
    bound = load_any_policy(path, orbit=orbit)
    assert isinstance(bound, BoundConditionedPolicy) and bound.orbit == orbit.fingerprint()
    e = x[:, :12]
    np.testing.assert_array_equal(bound(e), policy(np.c_[e, np.tile([0, 0, 0, 0.3, 0, 0], (7, 1))]))
    with pytest.raises(ValueError, match=r"policy\.pt: policy .* beyond"):
        load_policy(path, orbit=shipped_orbit("consistent", velocity=(1.2, 0, 0)))
    with pytest.raises(ValueError, match="bind it to an orbit"):
        loaded(e)  # unbound: the 12 errors alone are not its input


def test_tampered_envelope_is_refused(policy, tmp_path):
    import json

    from learn.checkpoints import load_policy, save_policy

    path = save_policy(policy, tmp_path / "policy.pt")
    payload = torch.load(path, weights_only=True)
    payload["envelope"] = json.dumps(dict(ENVELOPE.to_dict(), wind_max=2.0))
    torch.save(payload, path)
    with pytest.raises(ValueError, match="metadata do not match"):
        load_policy(path)
    del payload["envelope"]
    torch.save(payload, path)
    with pytest.raises(ValueError, match="conditioned checkpoint without its envelope"):
        load_policy(path)


def test_drake_condition_port_matches_the_bound_policy_in_the_core_period(policy):
    """Two periods in a Diagram (condition on the port) against ``advance_period`` with the bound policy."""
    from fwuav_drake.closed_loop_period import PeriodSettings, advance_period
    from fwuav_drake.systems import build_closed_loop, simulate_diagram

    orbit = shipped_orbit("consistent", velocity=(0, 0, 0), wind=(0.3, 0, 0))  # holds its place: X_d fixed
    bound = policy.bound(orbit=orbit)
    X0 = perturb_states(orbit.X0, 0.3 * sample_unit_blocks(np.random.default_rng(5), 1) * orbit.scales)
    X, delta, raw = X0, np.zeros((1, 6)), []
    for p in range(2):
        out = advance_period(orbit.model(), X, delta, period_index=p, settings=PeriodSettings(), orbit=orbit, policy=bound)
        X, delta = out.X, out.deviation
        raw.append(out.raw_slopes[0])
    cl = build_closed_loop(orbit=orbit, policy=policy)
    tr = simulate_diagram(cl, X0[0], periods=2, condition=condition_of_orbit(orbit))
    np.testing.assert_allclose(tr.X[-1], X[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(tr.parameters["raw_slopes"]), np.array(raw), rtol=0, atol=1e-12)
    assert np.max(np.abs(raw[0])) > 0  # the policy acted
    with pytest.raises(ValueError, match="give condition="):
        simulate_diagram(cl, X0[0], periods=1)


def test_drake_controller_keeps_the_condition_it_saw(policy):
    from fwuav_drake.systems import build_closed_loop, simulate_diagram

    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    cl = build_closed_loop(orbit=orbit, policy=policy)
    assert cl.controller.condition_input.size() == 6
    from pydrake.systems.analysis import Simulator

    sim = Simulator(cl.diagram)
    ctx = sim.get_mutable_context()
    cl.diagram.GetInputPort("condition").FixValue(ctx, condition_of_orbit(orbit))
    sim.Initialize()
    sim.AdvanceTo(0.5 * orbit.period)
    got = cl.controller.condition_output.Eval(cl.controller.GetMyContextFromRoot(ctx))
    np.testing.assert_array_equal(got, condition_of_orbit(orbit))
    assert simulate_diagram(cl, periods=1, condition=condition_of_orbit(orbit)).X.shape[1] == 18


def test_same_seed_same_policy():
    a, b = _trained(3), _trained(3)
    for (k, u), (_, v) in zip(a.network.state_dict().items(), b.network.state_dict().items()):
        assert torch.equal(u, v), k


def test_envelope_training_set_from_the_committed_data_sets():
    """The recipe's set: each data set's pairs under its orbit's condition, zero pairs in the paper's ratio,
    and the wind copies carrying their originals' labels; the same seed gives the same set."""
    from learn.envelope_training import envelope_demonstrations
    from learn.recipes import ENVELOPE

    D = envelope_demonstrations(ENVELOPE, "consistent", rng=np.random.default_rng(0))
    sources = D.metadata["sources"]
    assert [s["air_speed"] for s in sources] == [0.0, 0.3, 0.5, 1.0]
    assert [s["expert_pairs"] for s in sources] == [1287, 300, 645, 300]
    assert [s["zero_pairs"] for s in sources] == [300, 70, 150, 70]
    n = sum(s["expert_pairs"] + s["zero_pairs"] for s in sources)
    x, y = D.inputs[:n], D.targets[:n]
    assert np.all(x[:, 13:] == 0) and sorted(np.unique(x[:, 12]).tolist()) == [0.0, 0.3, 0.5, 1.0]
    copies = D.inputs[n:]
    assert len(copies) == D.metadata["galilean_copies"]["n_copies"] == len(D) - n
    # every copy's label is the label of a still-air pair with the same errors and air velocity
    key = lambda a: [tuple(np.round(r, 12)) for r in np.c_[a[:, :12], a[:, 12:15] - a[:, 15:18]]]  # noqa: E731
    labels = dict(zip(key(x), map(tuple, y)))
    for k, t in zip(key(copies[::97]), D.targets[n:][::97]):
        assert labels[k] == tuple(t)
    assert D.fingerprint == envelope_demonstrations(ENVELOPE, "consistent", rng=np.random.default_rng(0)).fingerprint


def test_the_pipeline_refuses_the_envelope_recipe():
    from learn.recipes import ENVELOPE

    with pytest.raises(ValueError, match="learn.envelope_training makes them"):
        ENVELOPE.check_methods(("bc",))


def test_dagger_labels_states_relative_to_the_orbit_start(policy):
    """A roll-out's period-end states on a moving orbit, translated back, have the errors the policy saw
    against the orbit's start: what the expert (solving from t = 0) is asked to label."""
    from learn.envelope_training import at_orbit_start
    from learn.rollout import rollout

    orbit = shipped_orbit("consistent", velocity=(0.5, 0, 0))
    X0 = perturb_states(orbit.X0, 0.2 * sample_unit_blocks(np.random.default_rng(2), 3) * orbit.scales)
    ro = rollout(model=orbit.model(), orbit=orbit, policy=policy.bound(orbit=orbit), X0=X0, periods=2)
    back = at_orbit_start(orbit, ro.states[:, 1:])
    np.testing.assert_allclose(normalised_error(back, orbit.X0, orbit.scales), ro.errors[:, 1:], atol=1e-9)
    assert np.max(np.abs(ro.states[:, 2, 0] - X0[:, 0])) > 0.05  # it did move (0.5 m/s x 2 periods = 85 mm)
