"""Load a learned policy and fly it in the closed-loop Drake Diagram, with a Meshcat replay.

With ``--policy PATH.pt`` (or ``--recommended``: the committed policy ``data/policies/recommended.json``
names for ``--variant`` and ``--algorithm``, :func:`learn.checkpoints.recommended_policy`) the
checkpoint is loaded and flown on the shipped orbit it was trained on (read from the checkpoint:
e.g. ``reference-verbatim`` for ``data/policies/reference/paper-verbatim-orbit/``; ``--variant`` only
checks its variant, and a mismatch or a bad file is one line of error).
Without it, a policy is trained on the spot (on ``--variant``, default ``consistent``) so the
script runs anywhere: demonstrations of the LQR period-map expert (``learn.experts.lqr_expert``,
a cheap stand-in for the MPC) at random perturbations, cloned by COIL (or ``--algorithm bc``),
saved, and loaded back. Then the same perturbed start is flown with the learned policy and with
the nominal kinematics (zero policy) through ``fwuav_drake.systems.build_closed_loop``, and the
weighted error ``||X(t) - X_d(t)||_W`` against the orbit at the same phase
(``ClosedLoop.period_errors``) is printed for both: at each period start and its largest value
within the period. The learned run is
recorded in Meshcat and written as a standalone HTML replay.

Run:  python examples/learned_policy_in_drake.py [--policy P.pt] [--periods 4] [--out learned_replay.html]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from fwuav_drake.orbit import default_orbit, shipped_orbit_name
from fwuav_drake.systems import build_closed_loop, simulate_diagram, simulate_with_replay
from fwuav_drake.tracking import perturb_states, sample_unit_blocks
from fwuav_drake.visualization import make_meshcat
from learn.algorithms import BC, COIL
from learn.demonstrations import Demonstrations
from learn.experts import lqr_expert
from learn.checkpoints import load_policy, load_policy_on_its_orbit, recommended_policy, save_policy


def train_stand_in_policy(orbit, algorithm: str, path: Path, seed: int) -> Path:
    """Clone the LQR period-map expert from 600 random perturbations plus 60 zero pairs."""
    rng = np.random.default_rng(seed)
    expert = lqr_expert(orbit)
    errors = sample_unit_blocks(rng, 600) * rng.choice([1.0, 0.3, 0.1], size=(600, 1))
    demos = Demonstrations(inputs=errors, targets=expert(errors),
                           metadata={"variant": orbit.variant, "orbit": orbit.fingerprint(),
                                     "scales": orbit.scales.tolist(), "source": "lqr-period-map"}).with_zero_pairs(60)
    learner = COIL(iterations=2) if algorithm == "coil" else BC()
    policy, history = learner.train(demos, rng=rng)
    print(f"trained {algorithm}: train MSE {history.final['train_mse']:.3g}, ||f(0)|| {history.final['f0_norm']:.2e}")
    return save_policy(policy, path)


def _members(policy) -> str:
    """" (mean of N networks)" for an ensemble checkpoint, "" for one network."""
    n = policy.ensemble_members
    return f" (mean of {n} networks)" if n > 1 else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=None, help="policy checkpoint (.pt); default: train a stand-in")
    parser.add_argument("--recommended", action="store_true",
                        help="fly the recommended committed policy of --variant and --algorithm (data/policies/recommended.json)")
    parser.add_argument("--algorithm", choices=("coil", "bc", "dagger", "dart"), default="coil",
                        help="the stand-in's learner (coil or bc), or the recommended policy's method")
    parser.add_argument("--variant", choices=("reference", "consistent"), default=None,
                        help="model variant (default: the checkpoint's; consistent for a stand-in)")
    parser.add_argument("--periods", type=int, default=4)
    parser.add_argument("--perturbation", type=float, default=0.5, help="initial error size (normalised units)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="learned_replay.html")
    args = parser.parse_args()

    try:
        if args.recommended:
            args.policy = str(recommended_policy(args.variant or "consistent", args.algorithm))
        if args.policy:  # flown on the shipped orbit it was trained on
            policy, orbit = load_policy_on_its_orbit(args.policy, variant=args.variant)
        elif args.algorithm not in ("coil", "bc"):
            raise ValueError(f"a stand-in policy is trained by coil or bc, not {args.algorithm}: give --recommended")
        else:
            orbit = default_orbit(args.variant or "consistent")
            path = train_stand_in_policy(orbit, args.algorithm, Path(tempfile.mkdtemp()) / "policy.pt", args.seed)
            policy = load_policy(path, orbit=orbit, variant=orbit.variant)
    except (ValueError, FileNotFoundError) as err:
        sys.exit(f"{parser.prog}: error: {err}")  # one line, no traceback
    print(f"loaded {policy!r} ({orbit.variant} model) on the shipped orbit {shipped_orbit_name(orbit.fingerprint())!r}: "
          f"{policy.network.n_parameters} parameters, ||f(0)|| = {policy.f0_norm():.2e} rad/s")

    rng = np.random.default_rng(args.seed + 1)
    X0 = perturb_states(orbit.X0, args.perturbation * sample_unit_blocks(rng, 1) * orbit.scales)[0]
    meshcat = make_meshcat()  # localhost only; watch live at meshcat.web_url()
    learned = build_closed_loop(orbit=orbit, policy=policy, meshcat=meshcat)
    traj, html = simulate_with_replay(learned, X0, periods=args.periods, out=args.out,
                                      title=f"{policy.algorithm} policy{_members(policy)}, {orbit.variant} model, initial error "
                                            f"{args.perturbation:g}, {args.periods} periods")
    zero = build_closed_loop(orbit=orbit, policy="zero")
    nominal = simulate_diagram(zero, X0, periods=args.periods)

    # the error against the orbit at the same phase, at every step (not only at period starts)
    start_learned, peak_learned = learned.period_errors(traj)
    start_zero, peak_zero = zero.period_errors(nominal)
    print("period   ||X - X_d||_W at the start (largest in the period)")
    print("         learned              nominal (zero policy)")
    for p in range(args.periods + 1):
        print(f"{p:6d}   {start_learned[p]:8.4f} ({peak_learned[p]:8.4f})   {start_zero[p]:8.4f} ({peak_zero[p]:8.4f})")
    print(f"wrote the Meshcat replay of the learned run to {html}")


if __name__ == "__main__":
    main()
