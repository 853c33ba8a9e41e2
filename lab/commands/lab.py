"""``fwuav lab train|screen|pipeline|report``: the command line of the unadopted work (``lab/``).

* ``fwuav lab train``: ``fwuav train`` with the lab's options (other trainers, COIL's blend and
  re-fit start, the error integral, consequence weights, ad-hoc ensembles and heads, the
  disturbed plants' frequency range, roll-out steps, the expert's slope-effort weight, a progress
  folder); :mod:`lab.commands.train_options`.
* ``fwuav lab screen``: the contraction screen on held-out draws (:mod:`lab.contraction_screen`).
* ``fwuav lab pipeline`` / ``fwuav lab report``: ``fwuav pipeline`` / ``fwuav report`` that also know
  the lab's recipes (:mod:`lab.recipes`).
"""
from __future__ import annotations

import argparse

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    from learn.commands import pipeline

    from .screen import register_screen
    from .train_options import register_train

    p = sub.add_parser("lab", help="unadopted work: other trainers, error integral, consequence weights, screen, "
                                   "lab recipes (lab/NOTES.md)",
                       description="What was measured and not adopted by the shipped results (lab/NOTES.md).")
    lsub = p.add_subparsers(dest="lab_command", metavar="COMMAND")
    lsub.required = True
    register_train(lsub)
    register_screen(lsub)
    pipeline.register(lsub)
    for name, handler in (("pipeline", pipeline.run_pipeline_command), ("report", pipeline.run_report_command)):
        lsub.choices[name].set_defaults(func=_with_lab_recipes(handler))


def _with_lab_recipes(handler):
    def run(args: argparse.Namespace) -> int:
        from lab.recipes import register_lab_recipes

        register_lab_recipes()
        return handler(args)

    return run
