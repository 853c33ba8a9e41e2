"""``FlappingWingGeometry`` (issue 32, item 3): the insect registered with Drake's ``SceneGraph``,
drawn by Drake's ``MeshcatVisualizer`` with no glue code; the project's replay draws the same shapes."""
from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import MeshcatVisualizer, Role, SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from fwuav_drake.orbit import default_orbit
from fwuav_drake.systems import FlappingWingPlant
from fwuav_drake.systems.geometry import MODEL_TO_WORLD, FlappingWingGeometry, insect_shapes
from fwuav_drake.visualization import add_flapping_wing_geometry, make_meshcat


@pytest.fixture(scope="module")
def meshcat():
    return make_meshcat()


def _diagram(orbit, meshcat, **plant_options):
    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant.from_orbit(orbit, **plant_options))
    scene_graph = builder.AddSystem(SceneGraph())
    geometry = FlappingWingGeometry.AddToBuilder(builder, plant, scene_graph)
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    return builder.Build(), plant, scene_graph, geometry


def test_the_scene_graph_holds_the_insect_at_the_plants_poses(meshcat):
    orbit = default_orbit("consistent")
    diagram, plant, scene_graph, geometry = _diagram(orbit, meshcat)
    inspector = scene_graph.model_inspector()
    names = sorted(inspector.GetName(g) for g in inspector.GetAllGeometryIds())
    assert names == sorted(f"flapping_wing::{s.frame}::{s.name}" for s in insect_shapes(plant.model))
    assert len(names) == (4 if plant.model.abdomen != "absent" else 3)
    assert all(inspector.GetProperties(g, Role.kIllustration) is not None for g in inspector.GetAllGeometryIds())
    sim = Simulator(diagram)
    sim.AdvanceTo(0.37 * orbit.period)
    ctx = sim.get_context()
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(ctx))
    pctx = plant.GetMyContextFromRoot(ctx)
    X_WM = RigidTransform(RotationMatrix(MODEL_TO_WORLD), np.zeros(3))
    for part, port in (("body", plant.body_pose_output), ("right_wing", plant.right_wing_pose_output),
                       ("left_wing", plant.left_wing_pose_output), ("abdomen", plant.abdomen_pose_output)):
        expected = (X_WM @ port.Eval(pctx)).GetAsMatrix4()
        np.testing.assert_allclose(query.GetPoseInWorld(geometry.frame_ids[part]).GetAsMatrix4(), expected, atol=1e-15)
    # the wings flap: the right wing's frame turned by a large angle over the third of a stroke
    R0 = (X_WM @ plant.right_wing_pose_output.Eval(plant.CreateDefaultContext())).rotation()
    angle = np.arccos(np.clip((np.trace(R0.inverse().multiply(query.GetPoseInWorld(
        geometry.frame_ids["right_wing"]).rotation()).matrix()) - 1) / 2, -1, 1))
    assert angle > 0.5
    assert meshcat.HasPath("/drake/visualizer/flapping_wing")  # Drake's visualiser drew the source


def test_a_model_without_abdomen_registers_three_shapes_and_the_replay_draws_the_same(meshcat):
    orbit = default_orbit("consistent")
    model = orbit.model(abdomen="absent")
    shapes = insect_shapes(model)
    assert [s.frame for s in shapes] == ["body", "right_wing", "left_wing"]
    add_flapping_wing_geometry(meshcat, orbit.model(), prefix="replay_check")
    for s in insect_shapes(orbit.model()):
        assert meshcat.HasPath(f"/replay_check/{s.frame}/{s.name}")
    meshcat.Delete("/replay_check")
    meshcat.Delete("/replay_check_ground")
    assert "localhost" in meshcat.web_url()
