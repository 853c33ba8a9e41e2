"""Imitation-learning algorithms: behaviour cloning, DAgger, DART and COIL.

Each is a small class with a keyword-only constructor and ``train(demonstrations, *, rng,
progress=True) -> (LearnedPolicy, History)``. ``rng`` (``numpy.random.Generator``) drives every random
choice (weight initialisation, data splits, roll-out initial states, DART noise), so the same
seed gives the same policy. Paper-era settings (``reference_learning.md`` sections 3-4,
``decisions.md`` "Learning") are the defaults.

History records per iteration: ``iteration``, ``stage``, ``n_pairs`` (data size), ``train_mse``
('standard'-normalised MSE over all data against the original/aggregated targets, as MATLAB's
``perform``), ``f0_norm`` (``||f(0)||_2`` [rad/s]) and the wall times ``wall_train_s``,
``wall_expert_s``, ``wall_rollout_s`` (plus ``wall_fisher_s``, ``wall_projection_s`` for COIL).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from fwuav_drake.progress import progress_bar

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import slope_bound

from .coil import ProjectionError, constraint_value, fisher_factor, fisher_projection, fisher_samples
from .demonstrations import Demonstrations
from .network import Architecture, CascadeForwardNet
from .learned_policy import LearnedPolicy
from .rollout import initial_states, query_expert, rollout
from .trainers import DEFAULT_THREADS, BayesianLMTrainer, normalised_mse, torch_threads

__all__ = ["BC", "DAgger", "DART", "COIL", "History", "ALGORITHMS"]


@dataclass(frozen=True)
class History:
    """Per-iteration records of one algorithm run (JSON-ready)."""

    algorithm: str
    records: tuple[dict[str, Any], ...]
    totals: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm, "records": list(self.records), "totals": dict(self.totals)}

    @property
    def final(self) -> dict[str, Any]:
        return self.records[-1]


def _save_progress(directory: Any, *, algorithm: str, hyperparameters: dict[str, Any], iteration: int,
                   demos: Demonstrations, records: list[dict[str, Any]], rng: np.random.Generator,
                   initial_fingerprint: str, last_fit: dict[str, Any], elapsed_s: float) -> None:
    """Atomically write the state after a finished iteration (aggregated data, records, rng, and
    ``elapsed_s``, the wall time [s] of the run so far over all its processes)."""
    import json
    from pathlib import Path

    from fwuav_drake.fileio import atomic_write_text

    from .demonstrations import save_demonstrations

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_demonstrations(demos, d / "aggregated.npz")
    state = {"format": "fwuav-learning-progress", "algorithm": algorithm, "hyperparameters": hyperparameters,
             "initial_dataset_fingerprint": initial_fingerprint, "iteration": iteration,
             "aggregated_fingerprint": demos.fingerprint, "records": records, "rng_state": rng.bit_generator.state,
             "last_fit": last_fit, "elapsed_s": float(elapsed_s)}
    atomic_write_text(d / "progress.json", json.dumps(state, default=float))


def _load_progress(directory: Any, *, algorithm: str, hyperparameters: dict[str, Any], initial_fingerprint: str,
                   rng: np.random.Generator) -> tuple[int, Demonstrations | None, list[dict[str, Any]], dict[str, Any], float]:
    """Resume point: ``(iterations done, aggregated data, records, last fit, elapsed [s])``; ``rng``
    is restored in place. ``last fit`` holds the rng state and data size of the last network fit, to
    redo it; ``elapsed`` is the wall time of the finished iterations in earlier processes (a progress
    file from before this field was recorded gives the sum of its records' phase times).
    A progress file of another run (algorithm, settings or initial data) is refused by name."""
    import json
    from pathlib import Path

    from .demonstrations import _read_npz

    if directory is None or not (Path(directory) / "progress.json").exists():
        return 0, None, [], {}, 0.0
    p = Path(directory) / "progress.json"
    try:
        state = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"progress file {p} is corrupt: {err}") from None
    for key, mine in (("algorithm", algorithm), ("initial_dataset_fingerprint", initial_fingerprint),
                      ("hyperparameters", json.loads(json.dumps(hyperparameters, default=float)))):
        if state.get(key) != mine:
            raise ValueError(f"progress in {directory} belongs to another run: its {key} differs "
                             f"(use another directory or delete it)")
    demos = _read_npz(Path(directory) / "aggregated.npz")
    if demos.fingerprint != state["aggregated_fingerprint"]:
        raise ValueError(f"progress in {directory} is inconsistent: aggregated.npz does not match progress.json")
    rng.bit_generator.state = state["rng_state"]
    records = list(state["records"])
    elapsed = state.get("elapsed_s")
    if elapsed is None:
        elapsed = sum(v for r in records for k, v in r.items() if k.startswith("wall_"))
    return int(state["iteration"]), demos, records, dict(state["last_fit"]), float(elapsed)


def _redo_fit(trainer: Any, net: CascadeForwardNet, demos: Demonstrations, rng: np.random.Generator,
              last_fit: dict[str, Any]) -> None:
    """Re-run a saved fit bit-exactly (same rng state, same data prefix), leaving ``rng`` as it is."""
    after = rng.bit_generator.state
    rng.bit_generator.state = last_fit["rng_state"]
    n = int(last_fit["n_pairs"])
    trainer.fit(net, demos.inputs[:n], demos.targets[:n], rng=rng)
    rng.bit_generator.state = after


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (e.g. numpy.random.default_rng(seed)), got {type(rng).__name__}")
    return rng


class _Base:
    name = "base"

    def __init__(self, *, hidden: int, trainer: Any, input_pca: bool) -> None:
        if int(hidden) < 1:
            raise ValueError(f"hidden size must be >= 1, got {hidden}")
        self.hidden = int(hidden)
        self.trainer = BayesianLMTrainer() if trainer is None else trainer
        self.input_pca = bool(input_pca)

    def _network(self, demos: Demonstrations) -> CascadeForwardNet:
        net = CascadeForwardNet(Architecture(hidden=self.hidden, input_pca=self.input_pca))
        return net.configure(demos.inputs, demos.targets)  # frozen from the initial data set

    def hyperparameters(self) -> dict[str, Any]:
        return {"algorithm": self.name, "hidden": self.hidden, "input_pca": self.input_pca,
                "trainer": self.trainer.hyperparameters()}

    def _record(self, net: CascadeForwardNet, demos: Demonstrations, **kw: Any) -> dict[str, Any]:
        rec = {"n_pairs": len(demos), "train_mse": normalised_mse(net, demos.inputs, demos.targets),
               "f0_norm": float(torch.linalg.norm(constraint_value(net)))}
        rec.update(kw)
        return rec

    def _policy(self, net: CascadeForwardNet, demos: Demonstrations, history: History) -> LearnedPolicy:
        meta = demos.metadata
        return LearnedPolicy(net, scales=meta.get("scales"), variant=meta.get("variant"), orbit=meta.get("orbit"),
                      algorithm=self.name, hyperparameters=self.hyperparameters(),
                      dataset_fingerprint=demos.fingerprint, history=history.to_dict())

    @staticmethod
    def _totals(records: list[dict[str, Any]], t0: float, earlier_s: float = 0.0) -> dict[str, float]:
        """Phase times summed over the records, and ``wall_s``: this process's wall time since ``t0``
        plus ``earlier_s``, the finished iterations of earlier processes (a resumed run)."""
        keys = sorted({k for r in records for k in r if k.startswith("wall_")})
        out = {k: float(sum(r.get(k, 0.0) for r in records)) for k in keys}
        out["wall_s"] = earlier_s + time.perf_counter() - t0
        return out


class BC(_Base):
    """Behaviour cloning: one fit (H = 36, ``trainbr`` 25 epochs) on the expert pairs."""

    name = "bc"

    def __init__(self, *, hidden: int = 36, trainer: Any = None, input_pca: bool = True) -> None:
        super().__init__(hidden=hidden, trainer=trainer, input_pca=input_pca)

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        rng = _check_rng(rng)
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


class COIL(_Base):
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
        projection_metric: ``"fisher"`` (default) or ``"euclidean"`` (the reference's commented-out variant).
        projection_damping: relative damping of the rank-deficient Fisher metric (1e-6).
        projection_tol: ``||f(0; theta_z)||`` to reach [rad/s] (1e-10).
        refit_from_projection: start the step-8 re-fit from ``theta_z`` (default) instead of fresh
            random weights (the reference re-initialises before every fit). Choice, measured on the
            committed data: from random weights 25 LM epochs reproduce ``Z`` only to ~1e-3
            normalised MSE and the returned network loses the constraint (``||f(0)||`` 0.02-0.15);
            from ``theta_z`` the re-fit starts at zero residual and keeps ``f(0) = 0``.
    """

    name = "coil"

    def __init__(self, *, hidden: int = 36, alpha: float = 0.75, iterations: int = 5, trainer: Any = None,
                 fisher_radius: float = 1.0, projection_metric: str = "fisher", projection_damping: float = 1e-6,
                 projection_tol: float = 1e-10, projection_max_iterations: int = 100, input_pca: bool = True,
                 refit_from_projection: bool = True) -> None:
        super().__init__(hidden=hidden, trainer=trainer, input_pca=input_pca)
        self.refit_from_projection = bool(refit_from_projection)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if projection_metric not in ("fisher", "euclidean"):
            raise ValueError(f"projection_metric must be 'fisher' or 'euclidean', got {projection_metric!r}")
        self.alpha, self.iterations = float(alpha), int(iterations)
        self.fisher_radius = float(fisher_radius)
        self.projection_metric, self.projection_damping = projection_metric, float(projection_damping)
        self.projection_tol, self.projection_max_iterations = float(projection_tol), int(projection_max_iterations)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "alpha": self.alpha, "iterations": self.iterations,
                "fisher_radius": self.fisher_radius, "projection_metric": self.projection_metric,
                "projection_damping": self.projection_damping, "projection_tol": self.projection_tol,
                "projection_max_iterations": self.projection_max_iterations,
                "refit_from_projection": self.refit_from_projection}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator,
              progress: bool = True) -> tuple[LearnedPolicy, History]:
        rng = _check_rng(rng)
        t_start = time.perf_counter()
        D = demonstrations
        X, Y = D.inputs, D.targets
        S = fisher_samples(X, D.is_zero_pair, radius=self.fisher_radius)
        if len(S) == 0:
            raise ValueError(f"COIL needs expert samples with ||X|| > {self.fisher_radius} for the Fisher matrix; the data set has none")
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
                G = fisher_factor(net, X[S], Y[S])  # F = G^T G, never formed densely
                t_fisher = time.perf_counter() - tic
                # (6) projection onto f(0) = 0
                try:
                    proj = fisher_projection(net, fisher_factor=G, metric=self.projection_metric, damping=self.projection_damping,
                                             tol=self.projection_tol, max_iterations=self.projection_max_iterations)
                except ProjectionError as err:
                    raise RuntimeError(f"COIL iteration {i}: {err}") from None
            del G
            # (7) projected targets
            with torch.no_grad():
                Z = net(torch.as_tensor(np.array(X))).numpy()
            mse_z = normalised_mse(net, X, Y)
            # (8) unconstrained re-fit on Z
            rep_fit = self.trainer.fit(net, X, Z, rng=rng, initialise=not self.refit_from_projection)
            bar.update(1)
            with torch.no_grad():
                Y_hat = net(torch.as_tensor(np.array(X))).numpy()
            rec = self._record(net, D, iteration=i, stage="coil",
                               wall_train_s=rep_adj.wall_s + rep_fit.wall_s, wall_fisher_s=t_fisher,
                               wall_projection_s=proj.wall_s, fisher_samples=int(len(S)),
                               f0_norm_projected=proj.constraint_norm, train_mse_projected=mse_z,
                               mse_to_projected_targets=normalised_mse(net, X, Z), projection=proj.summary())
            records.append(rec)
            bar.set_postfix(f0=f"{rec['f0_norm']:.2e}", mse=f"{rec['train_mse']:.4g}")
        bar.close()
        history = History(self.name, tuple(records), self._totals(records, t_start))
        return self._policy(net, D, history), history


class _Interactive(_Base):
    """Shared setup of DAgger and DART: an expert, an orbit and batched roll-outs."""

    def __init__(self, *, expert: Any, orbit: HoverOrbit, hidden: int, trainer: Any, iterations: int,
                 periods: int, n_directions: int, perturbation_scales: tuple[float, ...],
                 zero_sum_projection: bool, clip: bool, steps_per_period: int | None, model: Any,
                 input_pca: bool) -> None:
        super().__init__(hidden=hidden, trainer=trainer, input_pca=input_pca)
        if not isinstance(orbit, HoverOrbit):
            raise TypeError(f"orbit must be a HoverOrbit, got {type(orbit).__name__}")
        if expert is None:
            expert = _default_expert(orbit)
        if not (callable(expert) or hasattr(expert, "label")):
            raise TypeError(f"the expert must be callable or have a label() method, got {type(expert).__name__}")
        if int(iterations) < 1 or int(periods) < 1 or int(n_directions) < 1 or not perturbation_scales:
            raise ValueError("iterations, periods and n_directions must be >= 1 and perturbation_scales non-empty")
        self.expert, self.orbit = expert, orbit
        self.iterations, self.periods, self.n_directions = int(iterations), int(periods), int(n_directions)
        self.perturbation_scales = tuple(float(s) for s in perturbation_scales)
        self.zero_sum_projection, self.clip = bool(zero_sum_projection), bool(clip)
        self.steps_per_period = int(steps_per_period or orbit.steps_per_period)
        self.model = orbit.model() if model is None else model
        self.bound = slope_bound(self.model.frequency)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "iterations": self.iterations, "periods": self.periods,
                "n_directions": self.n_directions, "perturbation_scales": list(self.perturbation_scales),
                "zero_sum_projection": self.zero_sum_projection, "clip": self.clip,
                "steps_per_period": self.steps_per_period, "expert": getattr(self.expert, "name", type(self.expert).__name__)}

    def _check_data(self, demos: Demonstrations) -> None:
        v = demos.metadata.get("variant")
        if v is not None and v != self.orbit.variant:
            raise ValueError(f"the data set was made with the {v!r} variant but the orbit is {self.orbit.variant!r}")
        pv = demos.metadata.get("scales")
        if pv is not None and not np.allclose(pv, self.orbit.scales, rtol=1e-9):
            raise ValueError("the data set's perturbation scales differ from the orbit's")

    def _metadata_demos(self, demos: Demonstrations) -> Demonstrations:
        meta = dict(demos.metadata)
        meta.setdefault("variant", self.orbit.variant)
        meta.setdefault("orbit", self.orbit.fingerprint())
        meta.setdefault("scales", self.orbit.scales.tolist())
        return Demonstrations(inputs=demos.inputs, targets=demos.targets, is_zero_pair=demos.is_zero_pair, metadata=meta)


class DAgger(_Interactive):
    """DAgger (``reference_learning.md`` section 4.1): per iteration, a fresh fit on the current
    data, roll-outs of the network from ``n_directions x perturbation_scales`` initial states for
    ``periods`` periods, and expert labels for the visited period-end states with normalised
    error ``<= label_radius``. As in the reference, the returned network is the one trained at
    the start of the last iteration (its labels are in the returned data size but were not
    trained on) unless ``final_fit=True``.
    """

    name = "dagger"

    def __init__(self, *, expert: Any = None, orbit: HoverOrbit, hidden: int = 60, trainer: Any = None,
                 iterations: int = 5, periods: int = 5, n_directions: int = 10,
                 perturbation_scales: tuple[float, ...] = (1.0, 0.1, 0.01), label_radius: float = 1.0,
                 final_fit: bool = False, zero_sum_projection: bool = True, clip: bool = True,
                 steps_per_period: int | None = None, model: Any = None, input_pca: bool = True) -> None:
        super().__init__(expert=expert, orbit=orbit, hidden=hidden, trainer=trainer, iterations=iterations,
                         periods=periods, n_directions=n_directions, perturbation_scales=perturbation_scales,
                         zero_sum_projection=zero_sum_projection, clip=clip, steps_per_period=steps_per_period,
                         model=model, input_pca=input_pca)
        self.label_radius, self.final_fit = float(label_radius), bool(final_fit)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "label_radius": self.label_radius, "final_fit": self.final_fit}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress: bool = True,
              checkpoint_dir: Any = None) -> tuple[LearnedPolicy, History]:
        """Run DAgger. With ``checkpoint_dir``, the aggregated data, the records and the rng state
        are written after every iteration, and a rerun with the same arguments resumes after the
        last finished iteration (its expert labels are kept) and ends with the same policy."""
        rng = _check_rng(rng)
        self._check_data(demonstrations)
        t_start = time.perf_counter()
        D = self._metadata_demos(demonstrations)
        net = self._network(D)  # scalings from the initial data, also on resume
        initial_fp = D.fingerprint
        done, D_saved, records, last_fit, earlier_s = _load_progress(checkpoint_dir, algorithm=self.name, rng=rng,
                                                          hyperparameters=self.hyperparameters(), initial_fingerprint=initial_fp)
        if D_saved is not None:
            D = D_saved
            if done == self.iterations:
                _redo_fit(self.trainer, net, D, rng, last_fit)
        bar = progress_bar(range(done + 1, self.iterations + 1), desc="dagger", unit="iter", enabled=progress,
                           initial=done, total=self.iterations)
        for it in bar:
            last_fit = {"rng_state": rng.bit_generator.state, "n_pairs": len(D)}
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            policy = LearnedPolicy(net, scales=self.orbit.scales, variant=self.orbit.variant)
            X0 = initial_states(self.orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
            tic = time.perf_counter()
            ro = rollout(model=self.model, orbit=self.orbit, controller=lambda X, e, p: policy(e), X0=X0,
                         periods=self.periods, steps_per_period=self.steps_per_period,
                         zero_sum_projection=self.zero_sum_projection, clip=self.clip, bound=self.bound)
            t_roll = time.perf_counter() - tic
            # candidates: states at the ends of periods 1..P, finite and inside the label ball
            states = ro.states[:, 1:].reshape(-1, 18)
            errors = ro.errors[:, 1:].reshape(-1, 12)
            finite = ro.alive[:, 1:].reshape(-1)
            cand = finite & (np.linalg.norm(np.where(finite[:, None], errors, np.inf), axis=1) <= self.label_radius)
            tic = time.perf_counter()
            labels, accepted = query_expert(self.expert, states[cand], errors[cand])
            t_expert = time.perf_counter() - tic
            rec = self._record(net, D, iteration=it, stage="dagger", wall_train_s=rep.wall_s, wall_rollout_s=t_roll,
                               wall_expert_s=t_expert, candidates=int(finite.size), in_ball=int(cand.sum()),
                               labelled=int(accepted.sum()), diverged_rollouts=int((~ro.alive[:, -1]).sum()))
            D = D.append(errors[cand][accepted], labels[accepted], source=f"dagger-{it}")
            rec["n_pairs_after"] = len(D)
            records.append(rec)
            bar.set_postfix(n=len(D), mse=f"{rec['train_mse']:.4g}")
            if checkpoint_dir is not None:
                _save_progress(checkpoint_dir, algorithm=self.name, hyperparameters=self.hyperparameters(), iteration=it,
                               demos=D, records=records, rng=rng, initial_fingerprint=initial_fp, last_fit=last_fit,
                               elapsed_s=earlier_s + time.perf_counter() - t_start)
        if self.final_fit:
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            records.append(self._record(net, D, iteration=self.iterations + 1, stage="final-fit", wall_train_s=rep.wall_s))
        history = History(self.name, tuple(records), self._totals(records, t_start, earlier_s))
        return self._policy(net, D, history), history


class DART(_Interactive):
    """DART (``reference_learning.md`` section 4.2): BC on the initial data, then per iteration
    the noise covariance ``alpha_d Sigma_hat`` (``Sigma_hat`` the mean outer product of the
    policy-expert discrepancy over all data), ``n_directions x perturbation_scales`` noisy-expert
    closed-loop runs of ``periods`` periods, each period start labelled with the clean expert
    slopes, aggregation and a fresh fit.

    The applied noisy slopes go through the same post-processing as a learned policy's
    (per-channel zero-sum projection and clipping); with ``zero_sum_projection=False`` the noise
    draw is re-centred by its scalar mean as in the reference.
    """

    name = "dart"

    def __init__(self, *, expert: Any = None, orbit: HoverOrbit, hidden: int = 36, trainer: Any = None,
                 iterations: int = 5, periods: int = 5, n_directions: int = 15,
                 perturbation_scales: tuple[float, ...] = (1.0, 0.01), noise_scale: float = 1e-4,
                 zero_sum_projection: bool = True, clip: bool = True, steps_per_period: int | None = None,
                 model: Any = None, input_pca: bool = True) -> None:
        super().__init__(expert=expert, orbit=orbit, hidden=hidden, trainer=trainer, iterations=iterations,
                         periods=periods, n_directions=n_directions, perturbation_scales=perturbation_scales,
                         zero_sum_projection=zero_sum_projection, clip=clip, steps_per_period=steps_per_period,
                         model=model, input_pca=input_pca)
        if not noise_scale >= 0:
            raise ValueError(f"noise_scale (alpha_d) must be >= 0, got {noise_scale}")
        self.noise_scale = float(noise_scale)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "noise_scale": self.noise_scale}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress: bool = True,
              checkpoint_dir: Any = None) -> tuple[LearnedPolicy, History]:
        """Run DART; ``checkpoint_dir`` makes it resumable after every iteration (see :meth:`DAgger.train`)."""
        rng = _check_rng(rng)
        self._check_data(demonstrations)
        t_start = time.perf_counter()
        D = self._metadata_demos(demonstrations)
        net = self._network(D)
        initial_fp = D.fingerprint
        done, D_saved, records, last_fit, earlier_s = _load_progress(checkpoint_dir, algorithm=self.name, rng=rng,
                                                          hyperparameters=self.hyperparameters(), initial_fingerprint=initial_fp)
        if D_saved is None:
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            records = [self._record(net, D, iteration=0, stage="bc", wall_train_s=rep.wall_s)]
        else:  # the network of the last finished iteration: redo its fit
            D = D_saved
            _redo_fit(self.trainer, net, D, rng, last_fit)
        bar = progress_bar(range(done + 1, self.iterations + 1), desc="dart", unit="iter", enabled=progress,
                           initial=done, total=self.iterations)
        for it in bar:
            tic = time.perf_counter()
            with torch.no_grad():
                resid = net(torch.as_tensor(np.array(D.inputs))).numpy() - D.targets
            sigma = self.noise_scale * (resid.T @ resid) / len(D)
            w, v = np.linalg.eigh(sigma)
            noise_factor = v * np.sqrt(np.clip(w, 0.0, None))
            t_cov = time.perf_counter() - tic
            X0 = initial_states(self.orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
            pairs_x, pairs_y = [], []
            expert_time = [0.0]

            def noisy_expert(X, e, p):
                tic = time.perf_counter()
                u_star, ok = query_expert(self.expert, X, e)
                expert_time[0] += time.perf_counter() - tic
                pairs_x.append(e[ok])
                pairs_y.append(u_star[ok])
                s = u_star + rng.standard_normal((X.shape[0], 60)) @ noise_factor.T
                if not self.zero_sum_projection:
                    s = s - s.mean(axis=1, keepdims=True)  # the reference's scalar re-centring
                return s

            tic = time.perf_counter()
            ro = rollout(model=self.model, orbit=self.orbit, controller=noisy_expert, X0=X0, periods=self.periods,
                         steps_per_period=self.steps_per_period, zero_sum_projection=self.zero_sum_projection,
                         clip=self.clip, bound=self.bound)
            t_roll = time.perf_counter() - tic - expert_time[0]
            new_x = np.concatenate(pairs_x) if pairs_x else np.zeros((0, 12))
            new_y = np.concatenate(pairs_y) if pairs_y else np.zeros((0, 60))
            D = D.append(new_x, new_y, source=f"dart-{it}")
            last_fit = {"rng_state": rng.bit_generator.state, "n_pairs": len(D)}
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            rec = self._record(net, D, iteration=it, stage="dart", wall_train_s=rep.wall_s, wall_rollout_s=t_roll,
                               wall_expert_s=expert_time[0], wall_covariance_s=t_cov,
                               candidates=int(self.periods * X0.shape[0]), labelled=int(len(new_x)),
                               noise_trace=float(np.trace(sigma)), diverged_rollouts=int((~ro.alive[:, -1]).sum()))
            records.append(rec)
            bar.set_postfix(n=len(D), mse=f"{rec['train_mse']:.4g}")
            if checkpoint_dir is not None:
                _save_progress(checkpoint_dir, algorithm=self.name, hyperparameters=self.hyperparameters(), iteration=it,
                               demos=D, records=records, rng=rng, initial_fingerprint=initial_fp, last_fit=last_fit,
                               elapsed_s=earlier_s + time.perf_counter() - t_start)
        history = History(self.name, tuple(records), self._totals(records, t_start, earlier_s))
        return self._policy(net, D, history), history


def _default_expert(orbit: HoverOrbit) -> Any:
    """The MPC expert of the ``expert`` package (``expert.expert_policy.ExpertPolicy``) for ``orbit``."""
    try:
        from expert.expert_policy import ExpertPolicy
    except ImportError as err:
        raise RuntimeError(f"no expert given and the MPC expert (expert.expert_policy.ExpertPolicy) is not importable ({err})") from None
    return ExpertPolicy(orbit=orbit)


ALGORITHMS = {"bc": BC, "dagger": DAgger, "dart": DART, "coil": COIL}
