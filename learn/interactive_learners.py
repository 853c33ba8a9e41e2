"""The interactive imitation learners, DAgger and DART (``reference_learning.md`` section 4): an
expert (the MPC by default, :class:`expert.expert_policy.ExpertPolicy`, labelling through its
executor when it has one) queried on batched roll-outs, with per-iteration progress that a rerun
resumes (:mod:`learn.learning_progress`)."""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from fwuav_drake.progress import progress_bar

from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.slope_policies import slope_bound

from .algorithm_base import History, LearnerBase, check_rng
from .demonstrations import Demonstrations
from .learned_policy import LearnedPolicy
from .learning_progress import load_progress, redo_fit, save_progress
from .rollout import initial_states, query_expert, rollout

__all__ = ["DAgger", "DART", "dart_noise", "label_candidates", "noisy_expert_rollout"]


class _Interactive(LearnerBase):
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

    def _save(self, checkpoint_dir: Any, iteration: int, demos: Demonstrations, records: list[dict[str, Any]],
              rng: np.random.Generator, initial_fp: str, last_fit: dict[str, Any], elapsed_s: float) -> None:
        """The progress after a finished iteration (nothing without ``checkpoint_dir``)."""
        if checkpoint_dir is not None:
            save_progress(checkpoint_dir, algorithm=self.name, hyperparameters=self.hyperparameters(),
                          iteration=iteration, demos=demos, records=records, rng=rng, initial_fingerprint=initial_fp,
                          last_fit=last_fit, elapsed_s=elapsed_s)

    def _check_data(self, demos: Demonstrations) -> None:
        v = demos.metadata.get("variant")
        if v is not None and v != self.orbit.variant:
            raise ValueError(f"the data set was made with the {v!r} variant but the orbit is {self.orbit.variant!r}")
        pv = demos.metadata.get("scales")
        if pv is not None and not np.allclose(pv, self.orbit.scales, rtol=1e-9):
            raise ValueError("the data set's perturbation scales differ from the orbit's")

    def progress_identity(self, demonstrations: Demonstrations) -> dict[str, Any]:
        """What a progress folder of this run records (:func:`~learn.learning_progress.check_progress_owner`)."""
        return {"algorithm": self.name, "hyperparameters": self.hyperparameters(),
                "initial_fingerprint": self._metadata_demos(demonstrations).fingerprint}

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

    On disturbed plants (the paper's DAgger without): ``disturbances``, a
    :class:`learn.training_disturbances.SteadyDisturbanceBox`, draws ``n_disturbances`` plants per
    iteration (after the initial states, from the same ``rng``); the roll-outs are dealt to them in
    turn (run ``i`` flies plant ``i mod n_disturbances``) and each plant's visited states are
    labelled by ``expert``, or with ``expert_knows_disturbance=True`` by ``expert.knowing(d)``
    (the MPC whose prediction model is that plant, :meth:`expert.expert_policy.ExpertPolicy.knowing`). With data of
    a controller state (``demonstrations.controller_state``) the network sees ``[e, z]``, ``z``
    carried along each roll-out, and the new pairs are ``([e, z], label)``.
    """

    name = "dagger"

    def __init__(self, *, expert: Any = None, orbit: HoverOrbit, hidden: int = 60, trainer: Any = None,
                 iterations: int = 5, periods: int = 5, n_directions: int = 10,
                 perturbation_scales: tuple[float, ...] = (1.0, 0.1, 0.01), label_radius: float = 1.0,
                 final_fit: bool = False, zero_sum_projection: bool = True, clip: bool = True,
                 steps_per_period: int | None = None, model: Any = None, input_pca: bool = True,
                 disturbances: Any = None, n_disturbances: int = 1, expert_knows_disturbance: bool = False) -> None:
        super().__init__(expert=expert, orbit=orbit, hidden=hidden, trainer=trainer, iterations=iterations,
                         periods=periods, n_directions=n_directions, perturbation_scales=perturbation_scales,
                         zero_sum_projection=zero_sum_projection, clip=clip, steps_per_period=steps_per_period,
                         model=model, input_pca=input_pca)
        self.label_radius, self.final_fit = float(label_radius), bool(final_fit)
        if disturbances is None and (expert_knows_disturbance or n_disturbances != 1):
            raise ValueError("expert_knows_disturbance and n_disturbances belong to disturbances (a SteadyDisturbanceBox)")
        if expert_knows_disturbance and not hasattr(self.expert, "knowing"):
            raise TypeError(f"expert_knows_disturbance needs an expert with a knowing(disturbance) method "
                            f"(the MPC expert), got {type(self.expert).__name__}")
        if disturbances is not None and not hasattr(disturbances, "draw"):
            raise TypeError(f"disturbances must be a SteadyDisturbanceBox, got {type(disturbances).__name__}")
        if int(n_disturbances) != n_disturbances or n_disturbances < 1:
            raise ValueError(f"n_disturbances must be a positive integer, got {n_disturbances!r}")
        self.disturbances, self.n_disturbances = disturbances, int(n_disturbances)
        self.expert_knows_disturbance = bool(expert_knows_disturbance)

    def hyperparameters(self) -> dict[str, Any]:
        out = {**super().hyperparameters(), "label_radius": self.label_radius, "final_fit": self.final_fit}
        if self.disturbances is not None:  # only then: the paper's DAgger keeps its records
            out.update(disturbances=self.disturbances.to_dict(), n_disturbances=self.n_disturbances,
                       expert_knows_disturbance=self.expert_knows_disturbance)
        return out

    def _visit(self, policy: LearnedPolicy, X0: np.ndarray, rng: np.random.Generator
               ) -> tuple[list[tuple[Any, np.ndarray, np.ndarray, np.ndarray]], int, int, float]:
        """Roll the ``policy`` out from ``X0`` on the iteration's plants; per plant ``(expert, states,
        errors, inputs)`` of the candidate period-end states, then ``(candidates, diverged roll-outs,
        roll-out wall time)``."""
        plants = [(self.model, self.expert, np.arange(len(X0)))]
        if self.disturbances is not None:
            draws = self.disturbances.draw(rng, self.n_disturbances)
            runs = np.arange(len(X0))
            plants = [(d.plant_model(self.model), self.expert.knowing(d) if self.expert_knows_disturbance else self.expert,
                       runs[j::len(draws)]) for j, d in enumerate(draws)]
        spec = policy.controller_state
        groups, candidates, diverged, t_roll = [], 0, 0, 0.0
        for plant, expert, rows in plants:
            if rows.size == 0:
                continue
            tic = time.perf_counter()
            if spec is None:
                ro = rollout(model=plant, orbit=self.orbit, controller=lambda X, e, p: policy(e), X0=X0[rows],
                             periods=self.periods, steps_per_period=self.steps_per_period,
                             zero_sum_projection=self.zero_sum_projection, clip=self.clip, bound=self.bound)
            else:
                ro = rollout(model=plant, orbit=self.orbit, policy=policy, X0=X0[rows], periods=self.periods,
                             steps_per_period=self.steps_per_period, zero_sum_projection=self.zero_sum_projection,
                             clip=self.clip, bound=self.bound)
            t_roll += time.perf_counter() - tic
            states = ro.states[:, 1:].reshape(-1, 18)
            errors, finite, cand = label_candidates(ro, self.label_radius)
            inputs = errors if spec is None else spec.policy_input(errors, ro.controller_states[:, 1:].reshape(-1, spec.size))
            groups.append((expert, states[cand], errors[cand], inputs[cand]))
            candidates += int(finite.size)
            diverged += int((~ro.alive[:, -1]).sum())
        return groups, candidates, diverged, t_roll

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress: bool = True,
              checkpoint_dir: Any = None) -> tuple[LearnedPolicy, History]:
        """Run DAgger. With ``checkpoint_dir``, the aggregated data, the records and the rng state
        are written after every iteration, and a rerun with the same arguments resumes after the
        last finished iteration (its expert labels are kept) and ends with the same policy."""
        rng = check_rng(rng)
        self._check_data(demonstrations)
        t_start = time.perf_counter()
        D = self._metadata_demos(demonstrations)
        net = self._network(D)  # scalings from the initial data, also on resume
        initial_fp = D.fingerprint
        done, D_saved, records, last_fit, earlier_s = load_progress(checkpoint_dir, algorithm=self.name, rng=rng,
                                                          hyperparameters=self.hyperparameters(), initial_fingerprint=initial_fp)
        if D_saved is not None:
            D = D_saved
            if done == self.iterations:
                redo_fit(self.trainer, net, D, rng, last_fit)
        bar = progress_bar(range(done + 1, self.iterations + 1), desc="dagger", unit="iter", enabled=progress,
                       initial=done, total=self.iterations)
        for it in bar:
            last_fit = {"rng_state": rng.bit_generator.state, "n_pairs": len(D)}
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            policy = LearnedPolicy(net, scales=self.orbit.scales, variant=self.orbit.variant,
                                   controller_state=D.controller_state)
            X0 = initial_states(self.orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
            groups, n_candidates, n_diverged, t_roll = self._visit(policy, X0, rng)
            tic = time.perf_counter()
            new_x, new_y, in_ball = [], [], 0
            for expert, states, errors, inputs in groups:
                labels, accepted = query_expert(expert, states, errors)
                new_x.append(inputs[accepted])
                new_y.append(labels[accepted])
                in_ball += len(states)
            t_expert = time.perf_counter() - tic
            new_x = np.concatenate(new_x) if new_x else np.zeros((0, D.n_inputs))
            new_y = np.concatenate(new_y) if new_y else np.zeros((0, 60))
            rec = self._record(net, D, iteration=it, stage="dagger", wall_train_s=rep.wall_s, wall_rollout_s=t_roll,
                               wall_expert_s=t_expert, candidates=n_candidates, in_ball=in_ball,
                               labelled=int(len(new_x)), diverged_rollouts=n_diverged)
            D = D.append(new_x, new_y, source=f"dagger-{it}")
            rec["n_pairs_after"] = len(D)
            records.append(rec)
            bar.set_postfix(n=len(D), mse=f"{rec['train_mse']:.4g}")
            self._save(checkpoint_dir, it, D, records, rng, initial_fp, last_fit, earlier_s + time.perf_counter() - t_start)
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
        rng = check_rng(rng)
        if demonstrations.controller_state is not None:
            raise ValueError("DART labels the expert's own noisy runs, which carry no controller state; "
                             "train a policy with a controller state by DAgger")
        self._check_data(demonstrations)
        t_start = time.perf_counter()
        D = self._metadata_demos(demonstrations)
        net = self._network(D)
        initial_fp = D.fingerprint
        done, D_saved, records, last_fit, earlier_s = load_progress(checkpoint_dir, algorithm=self.name, rng=rng,
                                                          hyperparameters=self.hyperparameters(), initial_fingerprint=initial_fp)
        if D_saved is None:
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            records = [self._record(net, D, iteration=0, stage="bc", wall_train_s=rep.wall_s)]
        else:  # the network of the last finished iteration: redo its fit
            D = D_saved
            redo_fit(self.trainer, net, D, rng, last_fit)
        bar = progress_bar(range(done + 1, self.iterations + 1), desc="dart", unit="iter", enabled=progress,
                       initial=done, total=self.iterations)
        for it in bar:
            tic = time.perf_counter()
            noise_factor, sigma = dart_noise(net, D.inputs, D.targets, self.noise_scale)
            t_cov = time.perf_counter() - tic
            X0 = initial_states(self.orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
            tic = time.perf_counter()
            new_x, new_y, ro, t_expert = noisy_expert_rollout(
                expert=self.expert, model=self.model, orbit=self.orbit, X0=X0, noise_factor=noise_factor, rng=rng,
                periods=self.periods, steps_per_period=self.steps_per_period,
                zero_sum_projection=self.zero_sum_projection, clip=self.clip, bound=self.bound)
            t_roll = time.perf_counter() - tic - t_expert
            D = D.append(new_x, new_y, source=f"dart-{it}")
            last_fit = {"rng_state": rng.bit_generator.state, "n_pairs": len(D)}
            rep = self.trainer.fit(net, D.inputs, D.targets, rng=rng)
            rec = self._record(net, D, iteration=it, stage="dart", wall_train_s=rep.wall_s, wall_rollout_s=t_roll,
                               wall_expert_s=t_expert, wall_covariance_s=t_cov,
                               candidates=int(self.periods * X0.shape[0]), labelled=int(len(new_x)),
                               noise_trace=float(np.trace(sigma)), diverged_rollouts=int((~ro.alive[:, -1]).sum()))
            records.append(rec)
            bar.set_postfix(n=len(D), mse=f"{rec['train_mse']:.4g}")
            self._save(checkpoint_dir, it, D, records, rng, initial_fp, last_fit, earlier_s + time.perf_counter() - t_start)
        history = History(self.name, tuple(records), self._totals(records, t_start, earlier_s))
        return self._policy(net, D, history), history


def label_candidates(ro: Any, label_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DAgger's candidates in a roll-out ``ro``: the states at the ends of periods 1..P, as
    ``(errors (N, 12), finite (N,), candidate (N,))``, a candidate finite and inside the label ball
    (normalised error at most ``label_radius``); N = runs x P, run-major as ``ro.states[:, 1:]``."""
    errors = ro.errors[:, 1:].reshape(-1, 12)
    finite = ro.alive[:, 1:].reshape(-1)
    cand = finite & (np.linalg.norm(np.where(finite[:, None], errors, np.inf), axis=1) <= label_radius)
    return errors, finite, cand


def dart_noise(net: Any, inputs: np.ndarray, targets: np.ndarray, noise_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """DART's noise (``reference_learning.md`` section 4.2): ``(factor L (60, 60), Sigma)`` with
    ``Sigma = noise_scale * mean (f(X) - Y)(f(X) - Y)^T`` over the data [rad^2/s^2] and ``L L^T = Sigma``."""
    with torch.no_grad():
        resid = net(torch.as_tensor(np.array(inputs))).numpy() - targets
    sigma = noise_scale * (resid.T @ resid) / len(resid)
    w, v = np.linalg.eigh(sigma)
    return v * np.sqrt(np.clip(w, 0.0, None)), sigma


def noisy_expert_rollout(*, expert: Any, model: Any, orbit: HoverOrbit, X0: np.ndarray, noise_factor: np.ndarray,
                         rng: np.random.Generator, periods: int, steps_per_period: int, zero_sum_projection: bool,
                         clip: bool, bound: float, expert_frame: Any = None
                         ) -> tuple[np.ndarray, np.ndarray, Any, float]:
    """DART's roll-outs: the expert flies ``orbit`` from ``X0`` for ``periods`` periods with the
    noise ``L n`` (``n`` standard normal from ``rng``) added to its slopes, and each period start
    is labelled with its clean slopes. ``expert_frame(states, period) -> states`` is what the
    expert is given (default: the states; a moving orbit's expert solving from its start takes
    them translated back, :func:`fwuav_drake.closed_loop_period.state_in_orbit_frame`). Returns
    ``(errors (N, 12), labels (N, 60), the roll-out, expert wall time [s])``, the accepted labels."""
    pairs_x, pairs_y, expert_time = [], [], [0.0]

    def noisy_expert(X, e, p):
        tic = time.perf_counter()
        u_star, ok = query_expert(expert, X if expert_frame is None else expert_frame(X, p), e)
        expert_time[0] += time.perf_counter() - tic
        pairs_x.append(e[ok])
        pairs_y.append(u_star[ok])
        s = u_star + rng.standard_normal((X.shape[0], 60)) @ noise_factor.T
        if not zero_sum_projection:
            s = s - s.mean(axis=1, keepdims=True)  # the reference's scalar re-centring
        return s

    ro = rollout(model=model, orbit=orbit, controller=noisy_expert, X0=X0, periods=periods,
                 steps_per_period=steps_per_period, zero_sum_projection=zero_sum_projection, clip=clip, bound=bound)
    new_x = np.concatenate(pairs_x) if pairs_x else np.zeros((0, 12))
    new_y = np.concatenate(pairs_y) if pairs_y else np.zeros((0, 60))
    return new_x, new_y, ro, expert_time[0]


def _default_expert(orbit: HoverOrbit) -> Any:
    """The MPC expert of the ``expert`` package (``expert.expert_policy.ExpertPolicy``) for ``orbit``."""
    try:
        from expert.expert_policy import ExpertPolicy
    except ImportError as err:
        raise RuntimeError(f"no expert given and the MPC expert (expert.expert_policy.ExpertPolicy) is not importable ({err})") from None
    return ExpertPolicy(orbit=orbit)
