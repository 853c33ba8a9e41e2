"""Drake systems of the flapping-wing MAV.

* :class:`FlappingWingPlant`: the model as a discrete-time ``LeafSystem`` (one Crouch-Grossman
  step per update).
* :class:`WingDeviationSchedule`: 60 slopes per period -> ``[Delta(t), slope(t)]``.
* :class:`PeriodicPolicyController`: once per period, measured state -> policy -> slopes.
* :class:`SlopeSequenceSource`: open-loop per-period slopes.
* :class:`FlappingWingGeometry`: the insect in a ``SceneGraph`` for Drake's ``MeshcatVisualizer``.
* :func:`period_map_system`, :func:`period_map_jacobians`: an orbit's linearised period map.
* The plant, the schedule and the controller are ``TemplateSystem``s (float, ``AutoDiffXd``):
  ``FlappingWingPlant_[T]``, ... (``ToAutoDiffXd``, ``Linearize``, ``DirectTranscription``, ``Clone``).
* :func:`build_closed_loop`, :func:`simulate_diagram`: the usual diagram
  (optionally on a disturbed plant), run for N periods; :func:`simulate_with_replay`: the same,
  recorded into a standalone Meshcat page.

See ``docs/drake_systems.md`` for the timing semantics and an example.
"""
from .builders import ClosedLoop, build_closed_loop, simulate_diagram, simulate_with_replay
from .controller import NOISE_KINDS, PeriodicPolicyController, PeriodicPolicyController_, check_policy_belongs
from .geometry import FlappingWingGeometry
from .period_map import PeriodMapJacobians, period_map_jacobians, period_map_system
from .plant import (SCALAR_TYPES, WING_DEVIATION_SIZE, AppendagePoses, FlappingWingPlant, FlappingWingPlant_,
                    FlappingWingState, appendage_poses)
from .schedule import SlopeSequenceSource, WingDeviationSchedule, WingDeviationSchedule_, step_index

__all__ = [
    "AppendagePoses",
    "ClosedLoop",
    "FlappingWingGeometry",
    "FlappingWingPlant",
    "FlappingWingPlant_",
    "FlappingWingState",
    "NOISE_KINDS",
    "PeriodMapJacobians",
    "PeriodicPolicyController",
    "PeriodicPolicyController_",
    "SCALAR_TYPES",
    "SlopeSequenceSource",
    "WING_DEVIATION_SIZE",
    "WingDeviationSchedule",
    "WingDeviationSchedule_",
    "appendage_poses",
    "check_policy_belongs",
    "period_map_jacobians",
    "period_map_system",
    "build_closed_loop",
    "simulate_diagram",
    "simulate_with_replay",
    "step_index",
]
