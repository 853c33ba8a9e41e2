"""Drake's custom-gradient pattern: a ``MathematicalProgram`` cost or constraint whose derivatives
the project supplies, so that neither Drake nor the solver differentiates the Python function.

Drake evaluates a generic cost or constraint either on floats (values only) or on ``AutoDiffXd``
(values and derivatives with respect to the program's variables). On ``AutoDiffXd`` the evaluator
returns ``InitializeAutoDiff(value, D @ ExtractGradient(x))``: the project's derivative ``D`` with
respect to ``x``, chained to the program's variables.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["with_supplied_derivatives"]


def with_supplied_derivatives(value: Callable[[np.ndarray], Any],
                              value_and_derivative: Callable[[np.ndarray], tuple[Any, np.ndarray]]
                              ) -> Callable[[np.ndarray], Any]:
    """An evaluator for ``prog.AddConstraint`` / ``prog.AddCost`` with project-supplied derivatives.

    Args:
        value: ``x`` (n,) floats -> the value: an (m,) array (a constraint) or a float (a cost).
        value_and_derivative: ``x`` (n,) floats -> ``(value, D)`` with ``D`` the Jacobian (m, n)
            of a constraint or the gradient (n,) of a cost.
    """
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

    def evaluate(x: np.ndarray) -> Any:
        if x.dtype != object:  # floats: the value only
            return value(np.asarray(x, dtype=float))
        f, D = value_and_derivative(ExtractValue(x).ravel())
        if np.ndim(f) == 0:  # a cost: one scalar AutoDiffXd
            return InitializeAutoDiff(np.array([f]), np.asarray(D)[None] @ ExtractGradient(x))[0, 0]
        return InitializeAutoDiff(f, D @ ExtractGradient(x)).ravel()

    return evaluate
