"""Imitation learning for the flapping-wing MAV: the cascade-forward policy network, the
``trainbr``-equivalent trainer, BC / DAgger / DART / COIL, policy checkpoints, and the Monte-Carlo
evaluation (``learn.evaluation``). See ``docs/learning.md``.

Submodules are imported on demand (``from learn.algorithms import COIL``) so that ``import learn``
stays light.
"""
