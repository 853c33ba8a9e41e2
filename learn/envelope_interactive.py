"""The interactive learners across the flight envelope: DAgger and DART on every orbit of an envelope
recipe (:mod:`learn.envelope_training`), resumable from a progress folder.

Both run the same loop (:class:`_EnvelopeInteractive`): per iteration a fresh fit of the conditioned
network on the current data, then on each orbit of the envelope (the hover first) new pairs labelled
by the MPC expert on that orbit (``expert.expert_policy.ExpertPolicy`` with the recipe's MPC
settings), given that orbit's still-air condition and copied into steady winds
(:func:`learn.flight_condition.galilean_copies`); the run ends with a fit on all the aggregated data
(so a resumed run ends with the same policy). With ``project=True`` every fit is projected onto
``f(0, c_k) = 0`` at the training conditions before it flies or is returned (COIL's constraint inside
DAgger: its roll-outs then visit the orbit's neighbourhood, not a standing error's). What is labelled differs:

* :class:`EnvelopeDAgger`: the period-end states of the policy's own roll-outs, bound to the orbit,
  inside the label ball;
* :class:`EnvelopeDART`: every period start of the expert's roll-outs with DART's noise on its slopes
  (:func:`learn.interactive_learners.noisy_expert_rollout`, the noise of
  :func:`learn.interactive_learners.dart_noise` from the iteration's fit on all the data).

The expert solves from ``t = 0``, so the states of a moving orbit are translated back by the orbit's
motion first (:func:`at_orbit_start`; exact, the model and the orbit being invariant). After each
iteration its labelled rows (with their copies), the records and the rng state are written to the
progress folder; a rerun with the same settings and seed resumes after the last finished iteration
(refused, one line, when the folder holds another run's settings or labels that do not give the
recorded aggregate).
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from fwuav_drake.closed_loop_period import state_in_orbit_frame

from .demonstrations import Demonstrations
from .flight_condition import galilean_copies, orbit_features

__all__ = ["EnvelopeDAgger", "EnvelopeDART", "at_orbit_start", "envelope_orbits", "interactive_aggregate"]


def envelope_orbits(recipe: Any, variant: str) -> list[tuple[float, Any]]:
    """``(air speed [m/s], still-air orbit)`` of the recipe's envelope, the hover first."""
    from .evaluation.envelope import envelope_orbit

    return [(a, envelope_orbit(variant, a)) for a in recipe.air_speeds]


class _EnvelopeInteractive:
    """The shared loop (module docstring). ``expert_for(orbit)`` (default: the MPC expert on the orbit
    with the recipe's MPC settings) is the labeller: anything :func:`learn.rollout.query_expert` takes."""

    name = "base"

    def __init__(self, *, recipe: Any, variant: str, hidden: int, iterations: int, periods: int, n_directions: int,
                 perturbation_scales: tuple[float, ...], expert_for: Any = None, orbits: Any = None,
                 project: bool = False) -> None:
        from .algorithms import BC

        if min(iterations, periods, n_directions, hidden) < 1 or not perturbation_scales:
            raise ValueError("iterations, periods, n_directions and hidden must be >= 1, perturbation_scales non-empty")
        self.recipe, self.variant = recipe, variant
        self.bc = BC(hidden=hidden)
        self.iterations, self.periods, self.n_directions = int(iterations), int(periods), int(n_directions)
        self.perturbation_scales = tuple(float(s) for s in perturbation_scales)
        self.expert_for, self._orbits, self.project = expert_for, orbits, bool(project)

    def hyperparameters(self) -> dict[str, Any]:
        out = {**self.bc.hyperparameters(), "algorithm": self.name, "iterations": self.iterations,
               "periods": self.periods, "n_directions": self.n_directions,
               "perturbation_scales": list(self.perturbation_scales)}
        if self.project:  # only then: the committed DAgger's progress keeps its settings
            out["projection"] = "gauss-newton at the training conditions"
        return out

    def _fit(self, D: Demonstrations, rng: np.random.Generator) -> tuple[Any, dict[str, Any]]:
        """A fresh fit on ``D``; with ``project``, projected onto ``f(0, c_k) = 0`` at every training
        condition (:func:`learn.algorithms.project_onto_conditions`)."""
        from .algorithms import project_onto_conditions

        tic = time.perf_counter()
        policy, _ = self.bc.train(D, rng=rng, progress=False)
        rec = {"n_pairs": len(D), "wall_train_s": time.perf_counter() - tic}
        if self.project:
            rec["projection"] = project_onto_conditions(policy.network, D.inputs).summary()
        return policy, rec

    def orbits(self) -> list[tuple[float, Any]]:
        """``(air speed, orbit)`` of the envelope (given ones for tests)."""
        return list(self._orbits) if self._orbits is not None else envelope_orbits(self.recipe, self.variant)

    def expert(self, orbit: Any) -> Any:
        if self.expert_for is not None:
            return self.expert_for(orbit)
        from expert.expert_policy import ExpertPolicy

        return ExpertPolicy(orbit=orbit, config=self.recipe.mpc_config())

    def label_orbit(self, policy: Any, D: Demonstrations, orbit: Any, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The new ``(errors (N, 12), labels (N, 60), record)`` of one orbit in one iteration."""
        raise NotImplementedError

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress_dir: Path | None = None,
              log: Any = print) -> Any:
        from .algorithm_base import check_rng

        check_rng(rng)
        D, records, done = demonstrations, [], 0
        if progress_dir is not None:
            D, records, done = _resume(progress_dir, demonstrations, rng, self.hyperparameters())
        orbits = self.orbits()
        for it in range(done + 1, self.iterations + 1):
            policy, fit = self._fit(D, rng)
            rec = {"iteration": it, **fit, "orbits": []}
            new_x, new_y = [], []
            for a, orbit in orbits:
                e, y, orbit_rec = self.label_orbit(policy, D, orbit, rng)
                new_x.append(orbit_features(e, orbit))
                new_y.append(y)
                rec["orbits"].append({"air_speed": a, **orbit_rec})
                log(f"{self.name} iteration {it}, air speed {a:g} m/s: {rec['orbits'][-1]}")
            x, y = np.concatenate(new_x), np.concatenate(new_y)
            copies, rows = galilean_copies(x, wind_max=self.recipe.wind_max, rng=rng)
            block_x, block_y = np.concatenate([x, copies]), np.concatenate([y, y[rows]])
            D = D.append(block_x, block_y, source=f"{self.name}-{it}")
            records.append(rec)
            if progress_dir is not None:
                _save_progress(progress_dir, it, block_x, block_y, D, records, rng, self.hyperparameters())
        policy, fit = self._fit(D, rng)  # the final fit, on every label (also on a resume)
        records.append({"iteration": self.iterations + 1, "stage": "final-fit", **fit})
        policy.algorithm = self.name
        policy.hyperparameters = self.hyperparameters()
        policy.history = {"algorithm": self.name, "records": records}
        return policy


class EnvelopeDAgger(_EnvelopeInteractive):
    """DAgger across the envelope: roll-outs of the policy bound to each orbit (``n_directions`` x
    ``perturbation_scales`` initial states, ``periods`` periods, the core's period), and the expert's
    labels of the visited period-end states with normalised error ``<= label_radius``. Returns the
    final fit on all the aggregated data (the paper's DAgger returns the fit made at the start of
    its last iteration)."""

    name = "dagger"

    def __init__(self, *, recipe: Any, variant: str, hidden: int = 60, iterations: int = 2, periods: int = 3,
                 n_directions: int = 5, perturbation_scales: tuple[float, ...] = (1.0, 0.1),
                 label_radius: float = 1.0, expert_for: Any = None, orbits: Any = None, project: bool = False) -> None:
        super().__init__(recipe=recipe, variant=variant, hidden=hidden, iterations=iterations, periods=periods,
                         n_directions=n_directions, perturbation_scales=perturbation_scales, expert_for=expert_for,
                         orbits=orbits, project=project)
        if not label_radius > 0:
            raise ValueError(f"label_radius must be positive, got {label_radius!r}")
        self.label_radius = float(label_radius)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "label_radius": self.label_radius}

    def label_orbit(self, policy, D, orbit, rng):
        from .interactive_learners import label_candidates
        from .rollout import initial_states, query_expert, rollout

        X0 = initial_states(orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
        ro = rollout(model=orbit.model(), orbit=orbit, policy=policy.bound(orbit=orbit), X0=X0, periods=self.periods)
        states = at_orbit_start(orbit, ro.states[:, 1:]).reshape(-1, 18)
        errors, _, cand = label_candidates(ro, self.label_radius)
        tic = time.perf_counter()
        labels, ok = query_expert(self.expert(orbit), states[cand], errors[cand])
        rec = {"diverged_rollouts": int((~ro.alive[:, -1]).sum()), "labelled": int(ok.sum()), "in_ball": int(cand.sum()),
               "wall_expert_s": time.perf_counter() - tic}
        return errors[cand][ok], labels[ok], rec


class EnvelopeDART(_EnvelopeInteractive):
    """DART across the envelope (``reference_learning.md`` section 4.2, per orbit): the noise
    covariance ``noise_scale * Sigma_hat`` from the iteration's fit over all the data, then on each
    orbit ``n_directions`` x ``perturbation_scales`` runs of the expert with that noise on its
    slopes for ``periods`` periods, every period start labelled with its clean slopes. The first
    iteration's fit is BC on the recipe's data (the paper's DART starts from it)."""

    name = "dart"

    def __init__(self, *, recipe: Any, variant: str, hidden: int = 60, iterations: int = 2, periods: int = 3,
                 n_directions: int = 5, perturbation_scales: tuple[float, ...] = (1.0, 0.01),
                 noise_scale: float = 1e-4, expert_for: Any = None, orbits: Any = None, project: bool = False) -> None:
        super().__init__(recipe=recipe, variant=variant, hidden=hidden, iterations=iterations, periods=periods,
                         n_directions=n_directions, perturbation_scales=perturbation_scales, expert_for=expert_for,
                         orbits=orbits, project=project)
        if not (np.isfinite(noise_scale) and noise_scale >= 0):
            raise ValueError(f"noise_scale (alpha_d) must be a non-negative number, got {noise_scale!r}")
        self.noise_scale = float(noise_scale)
        self._noise: tuple | None = None  # (fit, data, dart_noise of them)

    def hyperparameters(self) -> dict[str, Any]:
        return {**super().hyperparameters(), "noise_scale": self.noise_scale}

    def label_orbit(self, policy, D, orbit, rng):
        from fwuav_drake.slope_policies import slope_bound

        from .interactive_learners import dart_noise, noisy_expert_rollout
        from .rollout import initial_states

        if self._noise is None or self._noise[0] is not policy or self._noise[1] is not D:
            # the iteration's fit and data, the same on every orbit: one covariance per iteration
            self._noise = (policy, D, dart_noise(policy.network, D.inputs, D.targets, self.noise_scale))
        noise_factor, sigma = self._noise[2]
        X0 = initial_states(orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
        model = orbit.model()
        x, y, ro, t_expert = noisy_expert_rollout(
            expert=self.expert(orbit), model=model, orbit=orbit, X0=X0, noise_factor=noise_factor, rng=rng,
            periods=self.periods, steps_per_period=orbit.steps_per_period, zero_sum_projection=True, clip=True,
            bound=slope_bound(model.frequency), expert_frame=lambda X, p: state_in_orbit_frame(X, orbit, p * orbit.period))
        rec = {"diverged_rollouts": int((~ro.alive[:, -1]).sum()), "labelled": int(len(x)),
               "runs_x_periods": int(len(X0) * self.periods), "noise_trace": float(np.trace(sigma)),
               "wall_expert_s": t_expert}
        return x, y, rec


def at_orbit_start(orbit: Any, states: np.ndarray) -> np.ndarray:
    """Period-end states (B, P, 18) of periods 1..P translated back by the distance the orbit moved
    by then: the states relative to the orbit's start, which the expert (solving from ``t = 0``)
    labels; exact, the orbit and the model being invariant under the translation."""
    return state_in_orbit_frame(states, orbit, np.arange(1, states.shape[1] + 1) * orbit.period)


def _progress_file(progress_dir: Path) -> Path:
    return Path(progress_dir) / "progress.json"


def _save_progress(progress_dir: Path, it: int, block_x: np.ndarray, block_y: np.ndarray, D: Demonstrations,
                   records: list, rng: np.random.Generator, hyperparameters: dict[str, Any]) -> None:
    """After iteration ``it``: its labelled rows (with their copies) and the run's state; the initial
    set is not stored (it is the recipe's, rebuilt from the same seed)."""
    from fwuav_drake.fileio import atomic_savez, atomic_write_json

    Path(progress_dir).mkdir(parents=True, exist_ok=True)
    atomic_savez(Path(progress_dir) / f"labels-{it}.npz", inputs=block_x, targets=block_y)
    atomic_write_json(_progress_file(progress_dir), {"iteration": it, "records": records, "rng_state": rng.bit_generator.state,
                                                     "hyperparameters": hyperparameters, "fingerprint": D.fingerprint})


def _resume(progress_dir: Path, D: Demonstrations, rng: np.random.Generator,
            hyperparameters: dict[str, Any]) -> tuple[Demonstrations, list, int]:
    """``(aggregated data, records, iterations done)`` of an earlier run's progress (none: ``D``, [], 0);
    the labels are checked against the recorded fingerprint of the aggregated data."""
    f = _progress_file(progress_dir)
    if not f.exists():
        return D, [], 0
    state = json.loads(f.read_text())
    name = hyperparameters["algorithm"]
    same = lambda h: {k: v for k, v in json.loads(json.dumps(h)).items() if k != "iterations"}  # noqa: E731
    if same(state["hyperparameters"]) != same(hyperparameters):
        raise ValueError(f"{progress_dir} holds the progress of another {name} run (other settings); remove it or use its settings")
    if int(state["iteration"]) > int(hyperparameters["iterations"]):
        raise ValueError(f"{progress_dir} holds {state['iteration']} {name} iterations, more than the "
                         f"{hyperparameters['iterations']} asked: ask at least as many")
    D = _aggregate(progress_dir, D, state)
    rng.bit_generator.state = state["rng_state"]
    return D, state["records"], int(state["iteration"])


def _aggregate(progress_dir: Path, D: Demonstrations, state: dict[str, Any]) -> Demonstrations:
    """``D`` with the labels of the progress folder's finished iterations, checked against its
    recorded fingerprint of the aggregate."""
    name = state["hyperparameters"]["algorithm"]
    for it in range(1, int(state["iteration"]) + 1):
        with np.load(Path(progress_dir) / f"labels-{it}.npz") as z:
            D = D.append(z["inputs"], z["targets"], source=f"{name}-{it}")
    if D.fingerprint != state["fingerprint"]:
        raise ValueError(f"{progress_dir}: the saved labels and the initial set do not give the recorded aggregate "
                         "(another data set or seed)")
    return D


def interactive_aggregate(progress_dir: Path, D: Demonstrations) -> Demonstrations:
    """The aggregated data of a finished envelope DAgger or DART run: ``D`` (its initial set, the
    recipe's with the run's seed) and the labels in ``progress_dir``, verified."""
    f = _progress_file(progress_dir)
    if not f.exists():
        raise FileNotFoundError(f"{progress_dir} holds no envelope DAgger/DART progress (no progress.json)")
    return _aggregate(progress_dir, D, json.loads(f.read_text()))


