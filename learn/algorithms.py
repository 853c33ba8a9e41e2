"""Imitation-learning algorithms: behaviour cloning, DAgger, DART and COIL.

Each is a small class with a keyword-only constructor and ``train(demonstrations, *, rng,
progress=True) -> (LearnedPolicy, History)``. ``rng`` (``numpy.random.Generator``) drives every random
choice (weight initialisation, data splits, roll-out initial states, DART noise), so the same
seed gives the same policy. Paper-era settings (``reference_learning.md`` sections 3-4,
``decisions.md`` "Learning") are the defaults.

BC and COIL live here; DAgger and DART in :mod:`learn.interactive_learners` (re-exported), their
resumable progress in :mod:`learn.learning_progress`, the shared base in :mod:`learn.algorithm_base`.

History records per iteration: ``iteration``, ``stage``, ``n_pairs`` (data size), ``train_mse``
('standard'-normalised MSE over all data against the original/aggregated targets, as MATLAB's
``perform``), ``f0_norm`` (``||f(0)||_2`` [rad/s]) and the wall times ``wall_train_s``,
``wall_expert_s``, ``wall_rollout_s`` (plus ``wall_fisher_s``, ``wall_projection_s`` for COIL).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from fwuav_drake.progress import progress_bar

from .algorithm_base import History, LearnerBase, check_rng
from .coil import (ProjectionError, constraint_value, fisher_factor, fisher_projection, fisher_samples,
                   gauss_newton_projection, spanning_inputs)
from .demonstrations import Demonstrations
from .interactive_learners import DART, DAgger
from .learned_policy import LearnedPolicy
from .trainers import DEFAULT_THREADS, normalised_mse, torch_threads

__all__ = ["BC", "DAgger", "DART", "COIL", "History", "ALGORITHMS"]


class BC(LearnerBase):
    """Behaviour cloning: one fit (H = 36, ``trainbr`` 25 epochs) on the expert pairs."""

    name = "bc"

    def __init__(self, *, hidden: int = 36, trainer: Any = None, input_pca: bool = True) -> None:
        super().__init__(hidden=hidden, trainer=trainer, input_pca=input_pca)

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        rng = check_rng(rng)
        t0 = time.perf_counter()
        net = self._network(demonstrations)
        bar = progress_bar(total=getattr(self.trainer, "epochs", None), desc="bc", unit="epoch", enabled=progress)
        rep = self.trainer.fit(net, demonstrations.inputs, demonstrations.targets, rng=rng,
                               callback=lambda e, r: (bar.update(1), bar.set_postfix(mse=f"{r['mse']:.4g}")))
        bar.close()
        records = [self._record(net, demonstrations, iteration=0, stage="bc", wall_train_s=rep.wall_s,
                                trainer_report={k: v for k, v in rep.to_dict().items() if k != "per_epoch"})]
        history = History(self.name, tuple(records), self._totals(records, t0))
        return self._policy(net, demonstrations, history), history


class COIL(LearnerBase):
    """Constrained imitation learning (``reference_learning.md`` section 3).

    BC pre-training, then per iteration: (4) a fresh fit on the blended targets
    ``(1 - alpha) Y + alpha Y_hat``; (5) the Fisher matrix over the expert samples with
    ``||X_k|| > fisher_radius``; (6) the Fisher-metric projection onto ``f(0; theta) = 0``
    (:func:`learn.coil.fisher_projection`, to ``projection_tol``); (7) ``Z = f(X; theta_z)``;
    (8) an unconstrained re-fit on ``Z`` (from ``theta_z`` by default, see
    ``refit_from_projection``). Returns the last re-fit, as the paper.

    Args:
        hidden: hidden units (36). alpha: blending weight (0.75). iterations: outer iterations (5).
        trainer: defaults to :class:`BayesianLMTrainer` (``trainbr``, 25 epochs).
        fisher_radius: the Fisher set is ``||X_k||_2 > fisher_radius`` (1).
        projection_metric: ``"fisher"`` (default) or ``"euclidean"`` (the reference's commented-out variant),
            or ``"gauss-newton"`` (the output layer in the metric of the training MSE,
            :func:`learn.coil.gauss_newton_projection`; with ``constraint="training-conditions"``).
        projection_damping: relative damping of the rank-deficient Fisher metric (1e-6).
        projection_tol: ``||f(0; theta_z)||`` to reach [rad/s] (1e-10).
        refit_from_projection: start the step-8 re-fit from ``theta_z`` (default) instead of fresh
            random weights (the reference re-initialises before every fit). Choice, measured on the
            committed data: from random weights 25 LM epochs reproduce ``Z`` only to ~1e-3
            normalised MSE and the returned network loses the constraint (``||f(0)||`` 0.02-0.15);
            from ``theta_z`` the re-fit starts at zero residual and keeps ``f(0) = 0``.
        constraint: ``"origin"`` (the paper's ``f(0) = 0``) or ``"training-conditions"`` (a
            conditioned set, :mod:`learn.flight_condition`: ``f(0, c_k) = 0`` at zero error in every
            distinct condition ``c_k`` of the data, the 18-input rows' last 6 features). The latter
            projects the output layer with the hidden layer held (exact: ``f(0, c)`` is affine in
            it for every ``c``), constrained at a spanning subset of the conditions
            (:func:`learn.coil.spanning_inputs`), and the step-8 re-fit is projected once more
            the same way, so the returned network meets every condition.
    """

    name = "coil"

    def __init__(self, *, hidden: int = 36, alpha: float = 0.75, iterations: int = 5, trainer: Any = None,
                 fisher_radius: float = 1.0, projection_metric: str = "fisher", projection_damping: float = 1e-6,
                 projection_tol: float = 1e-10, projection_max_iterations: int = 100, input_pca: bool = True,
                 refit_from_projection: bool = True, constraint: str = "origin") -> None:
        super().__init__(hidden=hidden, trainer=trainer, input_pca=input_pca)
        if constraint not in ("origin", "training-conditions"):
            raise ValueError(f"constraint must be 'origin' or 'training-conditions', got {constraint!r}")
        self.constraint = constraint
        self.refit_from_projection = bool(refit_from_projection)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if projection_metric not in ("fisher", "euclidean", "gauss-newton"):
            raise ValueError(f"projection_metric must be 'fisher', 'euclidean' or 'gauss-newton', got {projection_metric!r}")
        if projection_metric == "gauss-newton" and constraint == "origin":
            raise ValueError("the gauss-newton projection metric is the output layer's: use it with constraint='training-conditions'")
        self.alpha, self.iterations = float(alpha), int(iterations)
        self.fisher_radius = float(fisher_radius)
        self.projection_metric, self.projection_damping = projection_metric, float(projection_damping)
        self.projection_tol, self.projection_max_iterations = float(projection_tol), int(projection_max_iterations)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "alpha": self.alpha, "iterations": self.iterations,
                "fisher_radius": self.fisher_radius, "projection_metric": self.projection_metric,
                "projection_damping": self.projection_damping, "projection_tol": self.projection_tol,
                "projection_max_iterations": self.projection_max_iterations,
                "refit_from_projection": self.refit_from_projection,
                **({} if self.constraint == "origin" else {"constraint": self.constraint})}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        rng = check_rng(rng)
        t_start = time.perf_counter()
        D = demonstrations
        X, Y = D.inputs, D.targets
        S = fisher_samples(X, D.is_zero_pair, radius=self.fisher_radius)
        if len(S) == 0:
            raise ValueError(f"COIL needs expert samples with ||X|| > {self.fisher_radius} for the Fisher matrix; the data set has none")
        at = None if self.constraint == "origin" else conditions_at_zero_error(X)
        net = self._network(D)
        bar = progress_bar(total=1 + 2 * self.iterations, desc="coil", unit="fit", enabled=progress)
        rep = self.trainer.fit(net, X, Y, rng=rng)
        bar.update(1)
        records = [self._record(net, D, iteration=0, stage="bc", wall_train_s=rep.wall_s)]
        with torch.no_grad():
            Y_hat = net(torch.as_tensor(np.array(X))).numpy()
        for i in range(1, self.iterations + 1):
            # (4) adjustment training on blended targets
            rep_adj = self.trainer.fit(net, X, (1 - self.alpha) * Y + self.alpha * Y_hat, rng=rng)
            bar.update(1)
            # (5) Fisher matrix at theta_z0 with the original targets
            tic = time.perf_counter()
            with torch_threads(DEFAULT_THREADS):
                G = None if self.projection_metric == "gauss-newton" else fisher_factor(net, X[S], Y[S])  # F = G^T G
                t_fisher = time.perf_counter() - tic
                # (6) projection onto f(0) = 0
                proj = self._project(net, G, at, i, X)
            del G
            # (7) projected targets
            with torch.no_grad():
                Z = net(torch.as_tensor(np.array(X))).numpy()
            mse_z = normalised_mse(net, X, Y)
            # (8) unconstrained re-fit on Z
            rep_fit = self.trainer.fit(net, X, Z, rng=rng, initialise=not self.refit_from_projection)
            bar.update(1)
            extra = {}
            if at is not None:  # the re-fit moved the hidden layer: project its output layer again
                extra["f0_max_conditions_refit"] = _largest_output(net, at)
                with torch_threads(DEFAULT_THREADS):
                    G = None if self.projection_metric == "gauss-newton" else fisher_factor(net, X[S], Y[S])
                    again = self._project(net, G, at, i, X)
                extra.update(f0_max_conditions=_largest_output(net, at), final_projection=again.summary(),
                             constrained_conditions=int(len(at)))
            with torch.no_grad():
                Y_hat = net(torch.as_tensor(np.array(X))).numpy()
            rec = self._record(net, D, iteration=i, stage="coil",
                               wall_train_s=rep_adj.wall_s + rep_fit.wall_s, wall_fisher_s=t_fisher,
                               wall_projection_s=proj.wall_s, fisher_samples=int(len(S)),
                               f0_norm_projected=proj.constraint_norm, train_mse_projected=mse_z,
                               mse_to_projected_targets=normalised_mse(net, X, Z), projection=proj.summary(), **extra)
            records.append(rec)
            bar.set_postfix(f0=f"{rec['f0_norm']:.2e}", mse=f"{rec['train_mse']:.4g}")
        bar.close()
        history = History(self.name, tuple(records), self._totals(records, t_start))
        return self._policy(net, D, history), history


    def _project(self, net: Any, G: torch.Tensor | None, at: np.ndarray | None, iteration: int, X: np.ndarray) -> Any:
        """Step 6: the projection onto the constraint (origin; or the conditions ``at``, output layer)."""
        try:
            if at is None:
                return fisher_projection(net, fisher_factor=G, metric=self.projection_metric, damping=self.projection_damping,
                                         tol=self.projection_tol, max_iterations=self.projection_max_iterations)
            if self.projection_metric == "gauss-newton":
                return project_onto_conditions(net, X, at=at, damping=self.projection_damping, tol=self.projection_tol)
            span = at[spanning_inputs(net, at)]
            return fisher_projection(net, fisher_factor=G, metric=self.projection_metric, damping=self.projection_damping,
                                     tol=self.projection_tol, at=torch.as_tensor(span), output_layer_only=True)
        except ProjectionError as err:
            raise RuntimeError(f"COIL iteration {iteration}: {err}") from None


def project_onto_conditions(net: Any, inputs: np.ndarray, *, at: np.ndarray | None = None, damping: float = 1e-6,
                            tol: float = 1e-10) -> Any:
    """Project a conditioned network's output layer onto ``f(0, c_k) = 0`` in every distinct condition
    of ``inputs`` (or at the given zero-error inputs ``at``), in the Gauss-Newton metric of the MSE
    over ``inputs`` (:func:`learn.coil.gauss_newton_projection`, at a spanning subset)."""
    at = conditions_at_zero_error(inputs) if at is None else at
    return gauss_newton_projection(net, inputs, at=torch.as_tensor(at[spanning_inputs(net, at)]), damping=damping, tol=tol)


def conditions_at_zero_error(inputs: np.ndarray) -> np.ndarray:
    """The network inputs (K, 18) of zero error in every distinct condition (the last 6 of the
    18 heading-frame features, :func:`learn.flight_condition.condition_features`) of ``inputs``."""
    x = np.asarray(inputs, dtype=float)
    if x.ndim != 2 or x.shape[1] != 18:
        raise ValueError(f"the 'training-conditions' constraint needs conditioned inputs (N, 18), got shape {x.shape}")
    c = np.unique(x[:, 12:], axis=0)
    return np.concatenate([np.zeros((len(c), 12)), c], 1)


def _largest_output(net: Any, at: np.ndarray) -> float:
    """``max_k ||f(at_k)||_2`` [rad/s]."""
    return float(constraint_value(net, at=torch.as_tensor(at)).reshape(len(at), -1).norm(dim=1).max())


ALGORITHMS = {"bc": BC, "dagger": DAgger, "dart": DART, "coil": COIL}
