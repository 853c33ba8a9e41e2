"""Drake systems of the flapping-wing MAV.

* :class:`FlappingWingPlant`: the model as a discrete-time ``LeafSystem`` (one Crouch-Grossman
  step per update).
* :class:`WingDeviationSchedule`: 60 slopes per period -> ``[Delta(t), slope(t)]``.
* :class:`PeriodicPolicyController`: once per period, measured state -> policy -> slopes.
* :class:`SlopeSequenceSource`: open-loop per-period slopes.
* :func:`build_closed_loop`, :func:`simulate_diagram`: the usual diagram
  (optionally on a disturbed plant), run for N periods; :func:`simulate_with_replay`: the same,
  recorded into a standalone Meshcat page.

See ``docs/drake_systems.md`` for the timing semantics and an example.
"""
from .builders import ClosedLoop, build_closed_loop, simulate_diagram, simulate_with_replay
from .controller import NOISE_KINDS, PeriodicPolicyController
from .plant import WING_DEVIATION_SIZE, AppendagePoses, FlappingWingPlant, appendage_poses
from .schedule import SlopeSequenceSource, WingDeviationSchedule, step_index

__all__ = [
    "AppendagePoses",
    "ClosedLoop",
    "FlappingWingPlant",
    "NOISE_KINDS",
    "PeriodicPolicyController",
    "SlopeSequenceSource",
    "WING_DEVIATION_SIZE",
    "WingDeviationSchedule",
    "appendage_poses",
    "build_closed_loop",
    "simulate_diagram",
    "simulate_with_replay",
    "step_index",
]
