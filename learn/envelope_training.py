"""Conditioned policies trained across the flight envelope (the ``envelope`` recipe, :data:`learn.recipes.ENVELOPE`).

The training set (:func:`envelope_demonstrations`): the expert data sets of the recipe's still-air
orbits (the hover's and one per forward air speed, each made by ``expert.mpc_dataset.generate_dataset``,
verified on load against its orbit), their pairs given the condition of that orbit (heading frame,
:mod:`learn.flight_condition`), zero pairs in the paper's ratio (300 per 1287 expert pairs) per orbit,
then copied into steady winds (:func:`learn.flight_condition.galilean_copies`: the same labels).

The methods: BC (one fit, :class:`learn.algorithms.BC`), DAgger and DART across the envelope
(:class:`~learn.envelope_interactive.EnvelopeDAgger`, :class:`~learn.envelope_interactive.EnvelopeDART`:
per iteration a fit, then on each orbit the MPC expert's labels of the states the policy's, or the
noisy expert's, roll-outs visit) and COIL (:class:`learn.algorithms.COIL` with the constraint
``f(0, c_k) = 0`` in every distinct training condition ``c_k``: ``constraint="training-conditions"``).
COIL trains on the recipe's data set or (``--data dagger-aggregate``) on the committed envelope DAgger
run's aggregated data (its progress folder, verified). Command line::

    python -m learn.envelope_training --method bc --variant consistent --seed 0

writes ``data/policies/<variant>/envelope/train-<method>/policy.pt`` (COIL on DAgger's data:
``train-coil-dagger-data``); DAgger and DART keep each iteration's labels in
``<out>/<method>-progress/`` and a rerun with the same seed resumes after the last finished one
(with ``--iterations`` as many or more: the labels of the iterations done belong to any such run).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .demonstrations import Demonstrations, project_path
from .envelope_interactive import EnvelopeDAgger, EnvelopeDART, at_orbit_start, envelope_orbits, interactive_aggregate
from .flight_condition import FlightEnvelope, galilean_copies, orbit_features
from .recipes import Recipe, get_recipe

__all__ = ["envelope_orbits", "envelope_demonstrations", "EnvelopeDAgger", "EnvelopeDART", "at_orbit_start",
           "METHODS", "COIL_DATA", "train_envelope_policy", "main"]

ROOT = Path(__file__).resolve().parents[1]
#: Zero pairs per expert pair of each orbit (the paper's 300 per 1287).
ZERO_RATIO = 300 / 1287
#: The methods of :func:`train_envelope_policy`.
METHODS = ("bc", "dagger", "dart", "coil")
#: What COIL trains on: the recipe's data set, or the committed envelope DAgger run's aggregated data.
COIL_DATA = ("recipe", "dagger-aggregate")
#: COIL's settings across the envelope where they differ from the hover's (chosen on the proxy,
#: ``lab/NOTES.md``): DAgger's 60 hidden units, 2 outer iterations (each fit costs ~100 s on ~7.4k
#: pairs), the per-condition constraint in the Gauss-Newton metric (the Fisher metric's projections
#: raised the training MSE 5-30x and lost every run).
ENVELOPE_COIL = {"hidden": 60, "iterations": 2, "constraint": "training-conditions", "projection_metric": "gauss-newton"}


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
        xs.append(orbit_features(np.concatenate([e, np.zeros((n_zero, 12))]), orbit))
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


def train_envelope_policy(method: str, *, variant: str, seed: int, out: Path | None = None,
                          recipe: str = "envelope", data: str = "recipe", **settings: Any) -> Path:
    """Train ``method`` (one of :data:`METHODS`) on the recipe's envelope with ``default_rng(seed)``
    and write ``data/policies/<variant>/<recipe>/train-<method>/policy.pt`` (or ``out``); ``data``
    (COIL only, :data:`COIL_DATA`) ``"dagger-aggregate"`` trains on the aggregated data of the
    committed DAgger run (``train-dagger/dagger-progress``; its seed must be ``seed``)."""
    from .algorithms import BC, COIL
    from .checkpoints import save_policy
    from .recipes import record_recipe

    if method not in METHODS:
        raise ValueError(f"envelope training knows {', '.join(METHODS)}, not {method!r}")
    if data not in COIL_DATA or (data != "recipe" and method != "coil"):
        raise ValueError(f"data must be one of {COIL_DATA} ({COIL_DATA[1]!r} for COIL only), got {data!r} for {method}")
    r = get_recipe(recipe)
    rng = np.random.default_rng(seed)
    D = envelope_demonstrations(r, variant, rng=rng)
    home = ROOT / "data" / "policies" / variant / r.name
    if data == "dagger-aggregate":
        D = interactive_aggregate(home / "train-dagger" / "dagger-progress", D)
    name = method if data == "recipe" else f"{method}-dagger-data"
    if settings.get("project"):
        name += "-projected"
    folder = Path(out) if out is not None else home / f"train-{name}"
    tic, cpu = time.perf_counter(), time.process_time()
    if method == "bc":
        policy, _ = BC(**settings).train(D, rng=rng, progress=False)
    elif method == "coil":
        policy, _ = COIL(**{**ENVELOPE_COIL, **settings}).train(D, rng=rng, progress=False)
    else:
        learner = (EnvelopeDAgger if method == "dagger" else EnvelopeDART)(recipe=r, variant=variant, **settings)
        policy = learner.train(D, rng=rng, progress_dir=folder / f"{method}-progress")
    policy.hyperparameters["seed"] = int(seed)
    policy.hyperparameters["wall_s"] = time.perf_counter() - tic
    if method in ("coil", "dart"):  # recorded from these on (the committed BC/DAgger keep their records)
        policy.hyperparameters["cpu_s"] = time.process_time() - cpu
        policy.hyperparameters["data"] = data
    record_recipe(policy, r)
    return save_policy(policy, folder / "policy.pt")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m learn.envelope_training", description=__doc__.splitlines()[0])
    ap.add_argument("--method", choices=METHODS, required=True)
    ap.add_argument("--variant", default="consistent")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None,
                    help="DAgger/DART iterations (a rerun with more continues the run); COIL's outer iterations")
    ap.add_argument("--data", choices=COIL_DATA, default="recipe", help="COIL's training data")
    ap.add_argument("--projection-damping", type=float, default=None, help="COIL's relative metric damping")
    ap.add_argument("--projection-metric", choices=("gauss-newton", "fisher", "euclidean"), default=None,
                    help="COIL's projection metric (default gauss-newton across the envelope)")
    ap.add_argument("--noise-scale", type=float, default=None, help="DART's alpha_d")
    ap.add_argument("--project", action="store_true",
                    help="DAgger/DART: project every fit onto f(0, c_k) = 0 at the training conditions (train-<method>-projected)")
    ap.add_argument("--out", type=Path, default=None, help="policy folder (default: the house layout)")
    args = ap.parse_args(argv)
    settings = {k: v for k, v in (("hidden", args.hidden), ("iterations", args.iterations),
                                  ("projection_damping", args.projection_damping),
                                  ("projection_metric", args.projection_metric),
                                  ("noise_scale", args.noise_scale), ("project", args.project or None)) if v is not None}
    coil_only = "projection_damping" in settings or "projection_metric" in settings
    if (coil_only and args.method != "coil" or "noise_scale" in settings and args.method != "dart"
            or args.project and args.method not in ("dagger", "dart")):
        print("error: --projection-damping and --projection-metric are COIL's, --noise-scale DART's, --project DAgger's and DART's")
        return 2
    try:
        path = train_envelope_policy(args.method, variant=args.variant, seed=args.seed, out=args.out, data=args.data,
                                     **settings)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}")
        return 2
    print(json.dumps({"policy": project_path(path)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
