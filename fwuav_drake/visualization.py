"""Meshcat view of the flapping-wing MAV: geometry from the morphology, a visualiser system,
offline replay of a :class:`~fwuav_drake.integrators.Trajectory`, recording and standalone HTML.

Scene tree (``prefix`` = ``"fwuav"`` by default)::

    /fwuav                 display transform: model inertial frame (e3 down) -> Meshcat (z up),
                           times a zoom factor (the insect is 12 cm across), lifted 8 cm
                           (model scale) above the ground grid
    /fwuav_ground          the ground grid (thin boxes in the display's z = 0 plane, under the
                           motion; Meshcat's own grid and axes are hidden), see frame_insect
    /fwuav/body            thorax pose; child "thorax": ellipsoid (h_B/2, w_B/2, w_B/2)
    /fwuav/right_wing      right-wing frame (origin at the root); child "planform": triangle mesh
    /fwuav/left_wing       left-wing frame;  child "planform"
    /fwuav/abdomen         abdomen frame (origin at its joint); child "shape": ellipsoid
                           (h_A/2, w_A/2, w_A/2) centred at nu_A

The shapes are :func:`fwuav_drake.systems.geometry.insect_shapes`, the same that
``FlappingWingGeometry`` registers with a ``SceneGraph`` for Drake's ``MeshcatVisualizer``.

Only the four frames move, so a recording holds one animated track per frame. The camera frames the
insect and its motion (:func:`frame_insect`); :func:`save_html` can name the run in the page. Meshcat binds to
``localhost`` (:func:`make_meshcat`).
"""
from __future__ import annotations

import os
from pathlib import Path
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Meshcat, MeshcatAnimation, MeshcatParams, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import Context, DiagramBuilder, EventStatus, LeafSystem

from .fileio import atomic_write_text
from .integrators import Trajectory
from .model import FlappingWingModel
from .systems.geometry import MODEL_TO_WORLD, insect_shapes, wing_mesh
from .systems.plant import AppendagePoses, FlappingWingPlant, appendage_poses

__all__ = [
    "make_meshcat",
    "wing_mesh",
    "add_flapping_wing_geometry",
    "FlappingWingVisualizer",
    "replay_trajectory",
    "publish_recording",
    "save_html",
    "frame_insect",
    "follow_insect",
    "to_display",
    "FRAME_NAMES",
    "MODEL_TO_DISPLAY",
]

#: The moving frames under the prefix, in the order body, right wing, left wing, abdomen.
FRAME_NAMES = ("body", "right_wing", "left_wing", "abdomen")

#: Model inertial frame (x forward, y right, z down) -> Meshcat world (z up): rotation by pi about x.
MODEL_TO_DISPLAY = MODEL_TO_WORLD

_COLOURS = {"ground": Rgba(0.10, 0.25, 0.55, 1.0)}  # blue: apart from the insect's browns and oranges


def make_meshcat(port: int | None = None) -> Meshcat:
    """A ``Meshcat`` server bound to ``localhost`` (``port`` None: the first free from 7000)."""
    params = MeshcatParams()
    params.host = "localhost"
    if port is not None:
        params.port = int(port)
    return Meshcat(params)


#: The insect hovers this high [m, model scale] above the ground grid.
HOVER_HEIGHT = 0.08
#: Ground grid: half-width [m, model scale] around the insect, line spacing, line width.
GROUND_HALF_WIDTH, GROUND_SPACING, GROUND_LINE_WIDTH = 0.15, 0.025, 0.0005
#: Camera: from behind, to the left and above the insect (display frame, x forward, z up), at
#: this many wing reaches (wing length plus the half body) from the centre of the motion, which
#: makes the insect about half the width of a 4:3 view.
CAMERA_DIRECTION = np.array([-1.0, 0.75, 0.6])
CAMERA_DISTANCE_IN_REACHES = 1.6


def _display_matrix(zoom: float) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = float(zoom) * MODEL_TO_DISPLAY
    M[2, 3] = float(zoom) * HOVER_HEIGHT
    return M


def to_display(positions: np.ndarray, *, zoom: float = 10.0) -> np.ndarray:
    """Model-frame positions [m] (..., 3) (``e3`` down) -> Meshcat world positions (z up), as drawn."""
    M = _display_matrix(zoom)
    return np.asarray(positions, dtype=float) @ M[:3, :3].T + M[:3, 3]


def frame_insect(meshcat: Meshcat, model: FlappingWingModel, positions: np.ndarray | None = None, *,
                 prefix: str = "fwuav", zoom: float = 10.0, follow: bool = False) -> None:
    """Point the camera at the insect and its motion, and lay the ground grid below it.

    ``positions`` (N, 3) are body positions [m] in the model frame (``e3`` down) the insect passes
    through (default: the origin, where the shipped orbits start). The camera looks at the centre of
    their bounding box from :data:`CAMERA_DIRECTION`, far enough for the box plus one wing reach on
    every side; the grid (``/{prefix}_ground``, thin boxes, so it draws in every WebGL
    implementation; Meshcat's own line grid and axes are hidden) lies in the display's ``z = 0``
    plane, :data:`HOVER_HEIGHT` below the start, centred under the motion. ``follow``: the camera
    frames the first position only, for a replay whose scene follows the insect (:func:`follow_insect`)."""
    m = model.morphology
    reach = float(m.l + 0.5 * m.h_B)
    P = np.zeros((1, 3)) if positions is None else np.asarray(positions, dtype=float).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if P.size == 0:
        P = np.zeros((1, 3))
    D = to_display(P, zoom=zoom)
    lo, hi = D.min(0), D.max(0)
    centre = 0.5 * (lo + hi)
    size = float(np.linalg.norm(hi - lo)) / float(zoom)  # model scale
    distance = float(zoom) * (CAMERA_DISTANCE_IN_REACHES * reach + (0.0 if follow else 0.8 * size))
    direction = CAMERA_DIRECTION / np.linalg.norm(CAMERA_DIRECTION)
    target = D[0] if follow else centre
    meshcat.SetCameraPose(target + distance * direction, target)
    meshcat.SetProperty("/Grid", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)
    ground = f"/{prefix}_ground"
    meshcat.Delete(ground)
    half = float(zoom) * (GROUND_HALF_WIDTH + 0.5 * size)
    n = int(np.ceil(half / (float(zoom) * GROUND_SPACING)))
    w = float(zoom) * GROUND_LINE_WIDTH
    grid = np.arange(-n, n + 1) * float(zoom) * GROUND_SPACING
    for i, c in enumerate(grid):
        meshcat.SetObject(f"{ground}/x{i}", Box(2 * half, w, w), _COLOURS["ground"])
        meshcat.SetTransform(f"{ground}/x{i}", RigidTransform([centre[0], centre[1] + c, 0.0]))
        meshcat.SetObject(f"{ground}/y{i}", Box(w, 2 * half, w), _COLOURS["ground"])
        meshcat.SetTransform(f"{ground}/y{i}", RigidTransform([centre[0] + c, centre[1], 0.0]))


def add_flapping_wing_geometry(meshcat: Meshcat, model: FlappingWingModel, *, prefix: str = "fwuav",
                               zoom: float = 10.0, positions: np.ndarray | None = None) -> None:
    """Draw thorax, wings and (unless absent) abdomen under ``/prefix``, set the display
    transform (model frame -> z-up, scaled by ``zoom``) on ``/prefix``, and frame the view
    (:func:`frame_insect` with ``positions``)."""
    root = f"/{prefix}"
    meshcat.SetTransform(root, _display_matrix(zoom))
    for s in insect_shapes(model):  # the shapes' one home, also the SceneGraph's (FlappingWingGeometry)
        path = f"{root}/{s.frame}/{s.name}"
        if s.mesh is None:
            meshcat.SetObject(path, s.shape, s.colour)
        else:
            meshcat.SetTriangleMesh(path, *s.mesh, s.colour)
        if not s.pose.IsExactlyIdentity():
            meshcat.SetTransform(path, s.pose)
    frame_insect(meshcat, model, positions, prefix=prefix, zoom=zoom)


def _transform(R: np.ndarray, p: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix.MakeUnchecked(np.asarray(R)), np.asarray(p))


class FlappingWingVisualizer(LeafSystem):
    """Publishes the plant's body, wing and abdomen poses to Meshcat.

    Args:
        meshcat: the ``Meshcat`` instance.
        model: the plant's model (for the geometry).
        steps_per_period: the plant's steps per period (publishing is aligned with its steps).
        publish_every: publish every this many steps.
        prefix: scene-tree prefix.
        playback_slowdown: recorded time = simulated time times this (e.g. 50 makes one
            11.76 Hz wing beat last 4.25 s in the replay).
        zoom: display scale factor.

    Input ports (abstract ``RigidTransform``, model inertial frame): ``body_pose``,
    ``right_wing_pose``, ``left_wing_pose``, ``abdomen_pose``; :meth:`connect_to` wires them to
    a :class:`FlappingWingPlant`. To record: ``meshcat.StartRecording(...)`` before simulating,
    then :func:`save_html`.
    """

    def __init__(self, meshcat: Meshcat, model: FlappingWingModel, *, steps_per_period: int = 100,
                 publish_every: int = 1, prefix: str = "fwuav", playback_slowdown: float = 1.0,
                 zoom: float = 10.0) -> None:
        super().__init__()
        if publish_every < 1:
            raise ValueError(f"publish_every must be >= 1, got {publish_every}")
        if not (np.isfinite(playback_slowdown) and playback_slowdown > 0):
            raise ValueError(f"playback_slowdown must be positive, got {playback_slowdown}")
        self.meshcat = meshcat
        self.prefix = prefix
        self.zoom = float(zoom)
        self.playback_slowdown = float(playback_slowdown)
        self.has_abdomen = model.abdomen != "absent"
        add_flapping_wing_geometry(meshcat, model, prefix=prefix, zoom=zoom)
        self.pose_inputs = {
            name: self.DeclareAbstractInputPort(f"{name}_pose", AbstractValue.Make(RigidTransform()))
            for name in FRAME_NAMES
        }
        period = model.period / steps_per_period * publish_every
        self.DeclarePeriodicPublishEvent(period, 0.0, self.DoPublishPoses)

    def connect_to(self, builder: DiagramBuilder, plant: FlappingWingPlant) -> None:
        """Connect the plant's four pose outputs to this visualiser's inputs."""
        builder.Connect(plant.body_pose_output, self.pose_inputs["body"])
        builder.Connect(plant.right_wing_pose_output, self.pose_inputs["right_wing"])
        builder.Connect(plant.left_wing_pose_output, self.pose_inputs["left_wing"])
        builder.Connect(plant.abdomen_pose_output, self.pose_inputs["abdomen"])

    def DoPublishPoses(self, context: Context) -> EventStatus:
        t_rec = context.get_time() * self.playback_slowdown
        for name in FRAME_NAMES:
            if name == "abdomen" and not self.has_abdomen:
                continue
            X = self.pose_inputs[name].Eval(context)
            self.meshcat.SetTransform(f"/{self.prefix}/{name}", X, time_in_recording=t_rec)
        return EventStatus.Succeeded()


def follow_insect(meshcat: Meshcat, times_in_recording: np.ndarray, positions: np.ndarray, *, window: int,
                  prefix: str = "fwuav", zoom: float = 10.0) -> np.ndarray:
    """Record a scene that follows the insect: at each recorded time (N,) the display transform of
    ``/prefix`` and the ground ``/prefix_ground`` are moved back by the display offset of the
    followed point from its start, so the insect stays where the camera looks (framed by
    :func:`frame_insect` with ``follow=True``) while the ground passes under it. Meshcat's recorded
    animation holds transforms and properties, and the camera's view target is not one of them
    (``SetCameraPose`` and ``SetCameraTarget`` take no ``time_in_recording``), hence a moving parent frame. The followed
    point is the body position ``positions`` (N, 3) [m, model frame] averaged over ``window``
    samples centred on each (one period: the wing beat's wobble stays visible). Returns it (N, 3)."""
    P = np.asarray(positions, dtype=float)
    w = max(1, int(window))
    pad = np.concatenate([np.repeat(P[:1], w // 2, 0), P, np.repeat(P[-1:], w - 1 - w // 2, 0)])
    kernel = np.ones(w) / w
    followed = np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(3)], axis=1)
    shift = to_display(followed, zoom=zoom) - to_display(followed[:1], zoom=zoom)
    M = _display_matrix(zoom)
    turn = RotationMatrix(MODEL_TO_DISPLAY)  # the recorded track holds position and rotation; the zoom stays set
    for t_rec, d in zip(np.asarray(times_in_recording, dtype=float), shift):
        meshcat.SetTransform(f"/{prefix}", RigidTransform(turn, M[:3, 3] - d), time_in_recording=float(t_rec))
        meshcat.SetTransform(f"/{prefix}_ground", RigidTransform(-d), time_in_recording=float(t_rec))
    return followed


def replay_trajectory(
    meshcat: Meshcat,
    model: FlappingWingModel,
    trajectory: Trajectory,
    *,
    prefix: str = "fwuav",
    playback_slowdown: float = 50.0,
    frames_per_second: float = 64.0,
    zoom: float = 10.0,
    loop: bool = True,
    poses: AppendagePoses | None = None,
    follow_window: int | None = None,
) -> MeshcatAnimation:
    """Record a finished single trajectory as a Meshcat animation (one keyframe per sample).

    ``trajectory.delta`` (if any) deviates the wings. The previous recording of ``meshcat`` is
    replaced. Returns the published animation. ``poses``: the parts' poses at the samples when
    they are not ``model``'s (a flight plan's per-period kinematics,
    :func:`fwuav_drake.systems.flight_plan.plan_poses`). ``follow_window``: the scene follows the
    insect, averaged over this many samples (:func:`follow_insect`); None: a fixed view of the motion.
    """
    X = np.asarray(trajectory.X)
    if X.ndim != 2:
        raise ValueError(f"replay needs one trajectory (N, 18), got shape {X.shape}")
    if not (np.isfinite(playback_slowdown) and playback_slowdown > 0):
        raise ValueError(f"playback_slowdown must be positive, got {playback_slowdown}")
    finite = np.all(np.isfinite(X), axis=1)
    if not np.all(finite):
        n_ok = int(np.argmin(finite))
        if n_ok < 1:
            raise ValueError("the trajectory is not finite at its first sample")
        X = X[:n_ok]
    t = np.asarray(trajectory.t)[: len(X)]
    delta = None if trajectory.delta is None else np.asarray(trajectory.delta)[: len(X)]
    if poses is None:
        poses = appendage_poses(model, t, X, delta)
    elif len(poses.body_p) < len(X):
        raise ValueError(f"{len(poses.body_p)} poses for {len(X)} samples")
    else:
        poses = AppendagePoses(*(a[: len(X)] for a in poses))
    add_flapping_wing_geometry(meshcat, model, prefix=prefix, zoom=zoom, positions=X[:, 0:3])
    if follow_window is not None:
        frame_insect(meshcat, model, X[:, 0:3], prefix=prefix, zoom=zoom, follow=True)
    meshcat.DeleteRecording()
    meshcat.StartRecording(frames_per_second=frames_per_second, set_visualizations_while_recording=False)
    tracks = {
        "body": (poses.body_R, poses.body_p),
        "right_wing": (poses.right_R, poses.right_p),
        "left_wing": (poses.left_R, poses.left_p),
    }
    if model.abdomen != "absent":
        tracks["abdomen"] = (poses.abdomen_R, poses.abdomen_p)
    t_rec = (t - t[0]) * playback_slowdown
    if follow_window is not None:
        follow_insect(meshcat, t_rec, X[:, 0:3], window=follow_window, prefix=prefix, zoom=zoom)
    for i in range(len(t)):
        for name, (R, p) in tracks.items():
            meshcat.SetTransform(f"/{prefix}/{name}", _transform(R[i], p[i]), time_in_recording=float(t_rec[i]))
    return publish_recording(meshcat, loop=loop)


def publish_recording(meshcat: Meshcat, *, loop: bool = True) -> MeshcatAnimation:
    """Stop recording, set the animation to repeat (``loop``) and publish it to the browsers and
    to :meth:`Meshcat.StaticHtml`. Returns the animation."""
    meshcat.StopRecording()
    anim = meshcat.get_mutable_recording()
    if loop:
        anim.set_loop_mode(MeshcatAnimation.LoopMode.kLoopRepeat)
        anim.set_repetitions(1000)
    meshcat.PublishRecording()
    return anim


def save_html(meshcat: Meshcat, path: str | os.PathLike[str], *, title: str | None = None) -> Path:
    """Write ``meshcat.StaticHtml()`` (scene and recorded animation, viewable offline) to
    ``path`` atomically and return the path. ``title`` (e.g. "COIL policy, consistent model,
    initial error 0.5, 4 periods") names the run: the page title and a caption over the view."""
    html = meshcat.StaticHtml()
    if title:
        html = _with_caption(html, title)
    return atomic_write_text(path, html)


def _with_caption(html: str, title: str) -> str:
    """``html`` with ``<title>`` set to ``title`` and a caption box at the top left of the view."""
    import html as html_lib
    import re

    text = html_lib.escape(title)
    if re.search(r"<title>.*?</title>", html, flags=re.S):
        html = re.sub(r"<title>.*?</title>", lambda _: f"<title>{text}</title>", html, count=1, flags=re.S)
    else:
        html = html.replace("<head>", f"<head><title>{text}</title>", 1)
    caption = (f'<div id="fwuav-caption" style="position:fixed;top:8px;left:8px;z-index:10;padding:4px 8px;'
               f'background:rgba(255,255,255,0.85);font:14px sans-serif;color:#222;border-radius:3px">{text}</div>')
    return re.sub(r"<body([^>]*)>", lambda m: f"<body{m.group(1)}>{caption}", html, count=1)
