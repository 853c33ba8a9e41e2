"""Conditioned policies trained across the flight envelope (the ``envelope`` recipe, :data:`learn.recipes.ENVELOPE`).

The training set (:func:`envelope_demonstrations`): the expert data sets of the recipe's still-air
orbits (the hover's and one per forward air speed, each made by ``expert.mpc_dataset.generate_dataset``,
verified on load against its orbit), their pairs given the condition of that orbit (heading frame,
:mod:`learn.flight_condition`), zero pairs in the paper's ratio (300 per 1287 expert pairs) per orbit,
then copied into steady winds (:func:`learn.flight_condition.galilean_copies`: the same labels).

The methods: BC (one fit, :class:`learn.algorithms.BC`) and DAgger across the envelope
(:class:`EnvelopeDAgger`: per iteration a fit, then roll-outs of the policy bound to each orbit and the
MPC expert's labels of the visited states on that orbit). Command line::

    python -m learn.envelope_training --method bc --variant consistent --seed 0

writes ``data/policies/<variant>/envelope/train-<method>/policy.pt``; DAgger keeps each iteration's
labels in ``<out>/dagger-progress/`` and a rerun with the same seed resumes after the last finished one
(with ``--iterations`` as many or more: the labels of the iterations done belong to any such run).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fwuav_drake.closed_loop_period import state_in_orbit_frame

from .demonstrations import Demonstrations, project_path
from .flight_condition import CONDITION_SIZE, FlightEnvelope, condition_features, condition_of_orbit, galilean_copies
from .recipes import Recipe, get_recipe

__all__ = ["envelope_orbits", "envelope_demonstrations", "EnvelopeDAgger", "at_orbit_start", "train_envelope_policy", "main"]

ROOT = Path(__file__).resolve().parents[1]
#: Zero pairs per expert pair of each orbit (the paper's 300 per 1287).
ZERO_RATIO = 300 / 1287


def envelope_orbits(recipe: Recipe, variant: str) -> list[tuple[float, Any]]:
    """``(air speed [m/s], still-air orbit)`` of the recipe's envelope, the hover first."""
    from fwuav_drake.orbit import default_orbit, shipped_orbit

    return [(a, default_orbit(variant) if a == 0 else shipped_orbit(variant, velocity=(a, 0.0, 0.0)))
            for a in recipe.air_speeds]


def envelope_of(recipe: Recipe, variant: str) -> FlightEnvelope:
    return FlightEnvelope(variant=variant, air_speeds=recipe.air_speeds, wind_max=recipe.wind_max)


def envelope_demonstrations(recipe: Recipe, variant: str, *, rng: np.random.Generator, data_root: Path = ROOT,
                            random_copies: int = 1) -> Demonstrations:
    """The recipe's conditioned training set (see the module docstring); ``rng`` draws the zero-pair
    subsets' order and the copies' winds."""
    from expert.mpc_dataset import load_dataset

    envelope = envelope_of(recipe, variant)
    xs, ys, zs, sources = [], [], [], []
    for a, orbit in envelope_orbits(recipe, variant):
        path = data_root / "data" / "expert" / recipe.envelope_data_name(variant, a)
        ds = load_dataset(path, orbit=orbit, variant=variant, allow_incomplete=False)
        e, y = ds.inputs[~ds.is_zero], ds.targets[~ds.is_zero]
        n_zero = int(round(ZERO_RATIO * len(e)))
        c = np.broadcast_to(condition_of_orbit(orbit), (len(e) + n_zero, CONDITION_SIZE))
        xs.append(condition_features(np.concatenate([e, np.zeros((n_zero, 12))]), c))
        ys.append(np.concatenate([y, np.zeros((n_zero, 60))]))
        zs.append(np.r_[np.zeros(len(e), bool), np.ones(n_zero, bool)])
        sources.append({"air_speed": a, "data_set": project_path(path), "expert_pairs": int(len(e)), "zero_pairs": n_zero})
    x, y, z = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs)
    copies, rows = galilean_copies(x, wind_max=recipe.wind_max, rng=rng, random_copies=random_copies)
    meta = {"variant": variant, "orbit": None, "scales": None, "envelope": envelope.to_dict(), "recipe": recipe.name,
            "sources": sources, "galilean_copies": {"wind_max": recipe.wind_max, "random_copies": int(random_copies),
                                                    "n_copies": int(len(copies))}}
    return Demonstrations(inputs=np.concatenate([x, copies]), targets=np.concatenate([y, y[rows]]),
                          is_zero_pair=np.concatenate([z, z[rows]]), metadata=meta)


class EnvelopeDAgger:
    """DAgger across the envelope: per iteration a fresh fit of the conditioned network on the current
    data, roll-outs of the policy bound to each orbit of the envelope (``n_directions`` x
    ``perturbation_scales`` initial states, ``periods`` periods, the core's period), and the MPC expert's
    labels (``expert.expert_policy.ExpertPolicy`` on that orbit with the recipe's MPC settings) of the
    visited period-end states with normalised error ``<= label_radius``, added with that orbit's
    condition. Returns a final fit on all the aggregated data (the paper's DAgger returns the fit made at
    the start of its last iteration; a final fit makes a resumed run end with the same policy)."""

    name = "dagger"

    def __init__(self, *, recipe: Recipe, variant: str, hidden: int = 60, iterations: int = 2, periods: int = 3,
                 n_directions: int = 5, perturbation_scales: tuple[float, ...] = (1.0, 0.1),
                 label_radius: float = 1.0) -> None:
        from .algorithms import BC

        if min(iterations, periods, n_directions, hidden) < 1 or not perturbation_scales:
            raise ValueError("iterations, periods, n_directions and hidden must be >= 1, perturbation_scales non-empty")
        self.recipe, self.variant = recipe, variant
        self.bc = BC(hidden=hidden)
        self.iterations, self.periods, self.n_directions = int(iterations), int(periods), int(n_directions)
        self.perturbation_scales, self.label_radius = tuple(float(s) for s in perturbation_scales), float(label_radius)

    def hyperparameters(self) -> dict[str, Any]:
        return {**self.bc.hyperparameters(), "algorithm": self.name, "iterations": self.iterations,
                "periods": self.periods, "n_directions": self.n_directions,
                "perturbation_scales": list(self.perturbation_scales), "label_radius": self.label_radius}

    def train(self, demonstrations: Demonstrations, *, rng: np.random.Generator, progress_dir: Path | None = None,
              log: Any = print) -> Any:
        from expert.expert_policy import ExpertPolicy

        from .rollout import initial_states, query_expert, rollout

        D, records, done = demonstrations, [], 0
        if progress_dir is not None:
            D, records, done = _resume(progress_dir, demonstrations, rng, self.hyperparameters())
        orbits = envelope_orbits(self.recipe, self.variant)
        config = self.recipe.mpc_config()
        for it in range(done + 1, self.iterations + 1):
            tic = time.perf_counter()
            policy, _ = self.bc.train(D, rng=rng, progress=False)
            rec = {"iteration": it, "n_pairs": len(D), "wall_train_s": time.perf_counter() - tic, "orbits": []}
            new_x, new_y = [], []
            for a, orbit in orbits:
                bound = policy.bound(orbit=orbit)
                X0 = initial_states(orbit, rng, n_directions=self.n_directions, scales=self.perturbation_scales)
                ro = rollout(model=orbit.model(), orbit=orbit, policy=bound, X0=X0, periods=self.periods)
                states, errors = at_orbit_start(orbit, ro.states[:, 1:]).reshape(-1, 18), ro.errors[:, 1:].reshape(-1, 12)
                finite = ro.alive[:, 1:].reshape(-1)
                cand = finite & (np.linalg.norm(np.where(finite[:, None], errors, np.inf), axis=1) <= self.label_radius)
                tic = time.perf_counter()
                labels, ok = query_expert(ExpertPolicy(orbit=orbit, config=config), states[cand], errors[cand])
                c = np.broadcast_to(condition_of_orbit(orbit), (int(ok.sum()), CONDITION_SIZE))
                new_x.append(condition_features(errors[cand][ok], c))
                new_y.append(labels[ok])
                rec["orbits"].append({"air_speed": a, "diverged_rollouts": int((~ro.alive[:, -1]).sum()),
                                      "labelled": int(ok.sum()), "in_ball": int(cand.sum()),
                                      "wall_expert_s": time.perf_counter() - tic})
                log(f"dagger iteration {it}, air speed {a:g} m/s: {rec['orbits'][-1]}")
            x, y = np.concatenate(new_x), np.concatenate(new_y)
            copies, rows = galilean_copies(x, wind_max=self.recipe.wind_max, rng=rng)
            block_x, block_y = np.concatenate([x, copies]), np.concatenate([y, y[rows]])
            D = D.append(block_x, block_y, source=f"dagger-{it}")
            records.append(rec)
            if progress_dir is not None:
                _save_progress(progress_dir, it, block_x, block_y, D, records, rng, self.hyperparameters())
        tic = time.perf_counter()
        policy, _ = self.bc.train(D, rng=rng, progress=False)  # the final fit, on every label (also on a resume)
        records.append({"iteration": self.iterations + 1, "stage": "final-fit", "n_pairs": len(D),
                        "wall_train_s": time.perf_counter() - tic})
        policy.hyperparameters = self.hyperparameters()
        policy.history = {"algorithm": self.name, "records": records}
        return policy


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
    same = lambda h: {k: v for k, v in json.loads(json.dumps(h)).items() if k != "iterations"}  # noqa: E731
    if same(state["hyperparameters"]) != same(hyperparameters):
        raise ValueError(f"{progress_dir} holds the progress of another DAgger run (other settings); remove it or use its settings")
    if int(state["iteration"]) > int(hyperparameters["iterations"]):
        raise ValueError(f"{progress_dir} holds {state['iteration']} DAgger iterations, more than the "
                         f"{hyperparameters['iterations']} asked: ask at least as many")
    for it in range(1, int(state["iteration"]) + 1):
        with np.load(Path(progress_dir) / f"labels-{it}.npz") as z:
            D = D.append(z["inputs"], z["targets"], source=f"dagger-{it}")
    if D.fingerprint != state["fingerprint"]:
        raise ValueError(f"{progress_dir}: the saved labels and the initial set do not give the recorded aggregate "
                         "(another data set or seed)")
    rng.bit_generator.state = state["rng_state"]
    return D, state["records"], int(state["iteration"])


def train_envelope_policy(method: str, *, variant: str, seed: int, out: Path | None = None,
                          recipe: str = "envelope", **settings: Any) -> Path:
    """Train ``method`` (``"bc"`` or ``"dagger"``) on the recipe's envelope with ``default_rng(seed)``
    and write ``data/policies/<variant>/<recipe>/train-<method>/policy.pt`` (or ``out``)."""
    from .algorithms import BC
    from .checkpoints import save_policy
    from .recipes import record_recipe

    r = get_recipe(recipe)
    rng = np.random.default_rng(seed)
    D = envelope_demonstrations(r, variant, rng=rng)
    folder = Path(out) if out is not None else ROOT / "data" / "policies" / variant / r.name / f"train-{method}"
    tic = time.perf_counter()
    if method == "bc":
        policy, _ = BC(**settings).train(D, rng=rng, progress=False)
    elif method == "dagger":
        policy = EnvelopeDAgger(recipe=r, variant=variant, **settings).train(D, rng=rng, progress_dir=folder / "dagger-progress")
    else:
        raise ValueError(f"envelope training knows bc and dagger, not {method!r}")
    policy.hyperparameters["seed"] = int(seed)
    policy.hyperparameters["wall_s"] = time.perf_counter() - tic
    record_recipe(policy, r)
    return save_policy(policy, folder / "policy.pt")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m learn.envelope_training", description=__doc__.splitlines()[0])
    ap.add_argument("--method", choices=("bc", "dagger"), required=True)
    ap.add_argument("--variant", default="consistent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None, help="DAgger iterations (a rerun with more continues the run)")
    ap.add_argument("--out", type=Path, default=None, help="policy folder (default: the house layout)")
    args = ap.parse_args(argv)
    settings = {k: v for k, v in (("hidden", args.hidden), ("iterations", args.iterations)) if v is not None}
    try:
        path = train_envelope_policy(args.method, variant=args.variant, seed=args.seed, out=args.out, **settings)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}")
        return 2
    print(json.dumps({"policy": project_path(path)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
