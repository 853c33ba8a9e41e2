"""``FlappingWingGeometry``: the insect's shapes registered with Drake's ``SceneGraph``, so that
Drake's own visualisers (``MeshcatVisualizer``) draw it with no glue code, as
``QuadrotorGeometry`` does for Drake's quadrotor.

The shapes have one home, :func:`insect_shapes` (thorax and abdomen ellipsoids, wing planform
meshes from the morphology's leading- and trailing-edge polynomials), used here and by the
project's own Meshcat replay (:func:`fwuav_drake.visualization.add_flapping_wing_geometry`).

Frames: SceneGraph's world is z-up; the model's inertial frame is ``e3`` down. The geometry's
frame poses are ``X_WM X_MP`` with ``X_WM`` the rotation by pi about x (:data:`MODEL_TO_WORLD`)
and ``X_MP`` the plant's pose outputs (thorax, wing roots, abdomen joint).

    builder = DiagramBuilder()
    plant = builder.AddSystem(FlappingWingPlant.from_orbit(orbit))
    scene_graph = builder.AddSystem(SceneGraph())
    FlappingWingGeometry.AddToBuilder(builder, plant, scene_graph)
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from pydrake.common import MemoryFile
from pydrake.common.value import AbstractValue
from pydrake.geometry import (Ellipsoid, FramePoseVector, GeometryFrame, GeometryInstance, InMemoryMesh,
                              MakePhongIllustrationProperties, Mesh, Rgba)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem

from ..model import FlappingWingModel
from ..morphology import Morphology

__all__ = ["FlappingWingGeometry", "InsectShape", "insect_shapes", "wing_mesh", "MODEL_TO_WORLD", "PART_FRAMES"]

#: The moving frames, in the order body, right wing, left wing, abdomen (the plant's pose outputs).
PART_FRAMES = ("body", "right_wing", "left_wing", "abdomen")

#: Model inertial frame (x forward, y right, z down) -> a z-up world: the rotation by pi about x.
MODEL_TO_WORLD = np.diag([1.0, -1.0, -1.0])

COLOURS = {
    "thorax": Rgba(0.25, 0.15, 0.08, 1.0),
    "abdomen": Rgba(0.35, 0.22, 0.10, 1.0),
    "wing": Rgba(0.95, 0.50, 0.05, 0.85),
}


class InsectShape(NamedTuple):
    """One drawn shape: its part frame (:data:`PART_FRAMES`), a name, the Drake shape (an
    ``Ellipsoid``, or None for a mesh), the mesh ``(vertices (3, n), faces (3, m))`` [m] (or None),
    its pose in the part frame and its colour."""

    frame: str
    name: str
    shape: Any
    mesh: tuple[np.ndarray, np.ndarray] | None
    pose: RigidTransform
    colour: Rgba


def wing_mesh(morphology: Morphology, side: str, *, stations: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """The wing planform as a triangle mesh in its wing frame [m].

    The outline is the leading- and trailing-edge polynomials ``c_LE(r)``, ``c_TE(r)`` (cm units,
    highest power first, times ``morphology.scale``) over the span ``0 <= r <= l``: chordwise along
    the wing ``x``, spanwise along ``+y`` (right wing) or ``-y`` (left wing), flat in ``z = 0``.

    Returns ``(vertices (3, 2 n), faces (3, 2 (n - 1)))`` for ``n = stations``.
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if stations < 2:
        raise ValueError("a wing mesh needs at least 2 stations")
    sc = morphology.scale
    r_cm = np.linspace(0.0, morphology.l / sc, stations)
    le = np.polyval(morphology.cr_LE_poly, r_cm) * sc
    te = np.polyval(morphology.cr_TE_poly, r_cm) * sc
    y = (1.0 if side == "right" else -1.0) * r_cm * sc
    verts = np.zeros((3, 2 * stations))
    verts[0, 0::2], verts[1, 0::2] = le, y
    verts[0, 1::2], verts[1, 1::2] = te, y
    i = np.arange(stations - 1)
    a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
    faces = np.concatenate([np.stack([a, b, c]), np.stack([b, d, c])], axis=1).astype(np.int32)
    return verts, faces


def insect_shapes(model: FlappingWingModel) -> list[InsectShape]:
    """The shapes of ``model``'s insect (its morphology): the thorax ellipsoid
    ``(h_B/2, w_B/2, w_B/2)`` at the body frame, the two wing planforms at the wing roots and,
    unless the model has no abdomen, the abdomen ellipsoid ``(h_A/2, w_A/2, w_A/2)`` centred at
    ``nu_A`` in the abdomen frame."""
    m = model.morphology
    shapes = [InsectShape("body", "thorax", Ellipsoid(m.h_B / 2, m.w_B / 2, m.w_B / 2), None, RigidTransform(),
                          COLOURS["thorax"])]
    for side in ("right", "left"):
        shapes.append(InsectShape(f"{side}_wing", "planform", None, wing_mesh(m, side), RigidTransform(),
                                  COLOURS["wing"]))
    if model.abdomen != "absent":
        shapes.append(InsectShape("abdomen", "shape", Ellipsoid(m.h_A / 2, m.w_A / 2, m.w_A / 2), None,
                                  RigidTransform(np.asarray(m.nu_A, dtype=float)), COLOURS["abdomen"]))
    return shapes


def _obj_mesh(name: str, vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    """An in-memory OBJ mesh, both windings (a planform is seen from both sides)."""
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices.T]
    for a, b, c in faces.T:
        lines.append(f"f {a + 1} {b + 1} {c + 1}")
        lines.append(f"f {a + 1} {c + 1} {b + 1}")
    return Mesh(InMemoryMesh(mesh_file=MemoryFile("\n".join(lines) + "\n", ".obj", name)))


class FlappingWingGeometry(LeafSystem):
    """Registers the insect with a ``SceneGraph`` and outputs the poses of its four frames.

    Args:
        scene_graph: the ``SceneGraph`` (double) to register with.
        model: the plant's model (the morphology and abdomen mode give the shapes).
        name: the geometry source's name.

    Ports: abstract ``RigidTransform`` inputs ``body_pose``, ``right_wing_pose``,
    ``left_wing_pose``, ``abdomen_pose`` (the plant's outputs, model inertial frame) and the
    ``geometry_pose`` output (``FramePoseVector``, z-up world) for the scene graph's source pose
    port. Use :meth:`AddToBuilder`.
    """

    def __init__(self, scene_graph: Any, model: FlappingWingModel, *, name: str = "flapping_wing") -> None:
        super().__init__()
        self.source_id = scene_graph.RegisterSource(name)
        self.frame_ids = {part: scene_graph.RegisterFrame(self.source_id, GeometryFrame(f"{name}::{part}"))
                          for part in PART_FRAMES}
        self.geometry_ids = {}
        for s in insect_shapes(model):
            shape = s.shape if s.mesh is None else _obj_mesh(f"{name}_{s.frame}", *s.mesh)
            instance = GeometryInstance(s.pose, shape, f"{name}::{s.frame}::{s.name}")
            c = s.colour
            instance.set_illustration_properties(MakePhongIllustrationProperties(np.array([c.r(), c.g(), c.b(), c.a()])))
            self.geometry_ids[s.frame] = scene_graph.RegisterGeometry(self.source_id, self.frame_ids[s.frame], instance)
        self.pose_inputs = {part: self.DeclareAbstractInputPort(f"{part}_pose", AbstractValue.Make(RigidTransform()))
                            for part in PART_FRAMES}
        self.X_WM = RigidTransform(RotationMatrix(MODEL_TO_WORLD), np.zeros(3))
        self.geometry_pose_output = self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self.CalcFramePoseOutput)

    def CalcFramePoseOutput(self, context: Context, output: AbstractValue) -> None:
        poses = output.get_mutable_value()
        poses.clear()
        for part in PART_FRAMES:
            poses.set_value(self.frame_ids[part], self.X_WM @ self.pose_inputs[part].Eval(context))

    @staticmethod
    def AddToBuilder(builder: DiagramBuilder, plant: Any, scene_graph: Any, *,
                     name: str = "flapping_wing") -> "FlappingWingGeometry":
        """Add the geometry of ``plant`` (a :class:`~fwuav_drake.systems.FlappingWingPlant`) to
        ``scene_graph`` and wire the plant's pose outputs through it to the scene graph."""
        geometry = builder.AddNamedSystem(f"{name}_geometry", FlappingWingGeometry(scene_graph, plant.model, name=name))
        builder.Connect(plant.body_pose_output, geometry.pose_inputs["body"])
        builder.Connect(plant.right_wing_pose_output, geometry.pose_inputs["right_wing"])
        builder.Connect(plant.left_wing_pose_output, geometry.pose_inputs["left_wing"])
        builder.Connect(plant.abdomen_pose_output, geometry.pose_inputs["abdomen"])
        builder.Connect(geometry.geometry_pose_output, scene_graph.get_source_pose_port(geometry.source_id))
        return geometry
