"""Load a learned policy and fly it in the closed-loop Drake Diagram, with a Meshcat replay.

With ``--policy PATH.pt`` the checkpoint is loaded (``learn.checkpoints.load_policy`` refuses one
made for another orbit or model variant). Without it, a policy is trained on the spot so the
script runs anywhere: demonstrations of the LQR period-map expert (``learn.experts.lqr_expert``,
a cheap stand-in for the MPC) at random perturbations, cloned by COIL (or ``--algorithm bc``),
saved, and loaded back. Then the same perturbed start is flown with the learned policy and with
the nominal kinematics (zero policy) through ``fwuav_drake.systems.build_closed_loop``, and the
weighted error ``||X - X_d||_W`` at each period start is printed for both. The learned run is
recorded in Meshcat and written as a standalone HTML replay.

Run:  python examples/learned_policy_in_drake.py [--policy P.pt] [--periods 4] [--out learned_replay.html]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from fwuav_drake.orbit import default_orbit
from fwuav_drake.systems import build_closed_loop, simulate
from fwuav_drake.tracking import perturb_states, sample_unit_blocks, weighted_error_norm
from fwuav_drake.visualization import make_meshcat, publish_recording, save_html
from learn.algorithms import BC, COIL
from learn.demonstrations import Demonstrations
from learn.experts import lqr_expert
from learn.checkpoints import load_policy, save_policy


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=None, help="policy checkpoint (.pt); default: train a stand-in")
    parser.add_argument("--algorithm", choices=("coil", "bc"), default="coil")
    parser.add_argument("--variant", choices=("reference", "consistent"), default="reference")
    parser.add_argument("--periods", type=int, default=4)
    parser.add_argument("--perturbation", type=float, default=0.5, help="initial error size (normalised units)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="learned_replay.html")
    args = parser.parse_args()

    orbit = default_orbit(args.variant)
    path = Path(args.policy) if args.policy else train_stand_in_policy(
        orbit, args.algorithm, Path(tempfile.mkdtemp()) / "policy.pt", args.seed)
    policy = load_policy(path, orbit=orbit, variant=orbit.variant)
    print(f"loaded {policy!r}: {policy.network.n_parameters} parameters, ||f(0)|| = {policy.f0_norm():.2e} rad/s")

    rng = np.random.default_rng(args.seed + 1)
    X0 = perturb_states(orbit.X0, args.perturbation * sample_unit_blocks(rng, 1) * orbit.scales)[0]
    K = orbit.steps_per_period
    meshcat = make_meshcat()  # localhost only; watch live at meshcat.web_url()
    learned = build_closed_loop(orbit=orbit, policy=policy, meshcat=meshcat)
    meshcat.StartRecording(frames_per_second=64.0, set_visualizations_while_recording=False)
    traj = simulate(learned, X0, periods=args.periods, record_every=K)
    publish_recording(meshcat, loop=True)
    html = save_html(meshcat, args.out)
    nominal = simulate(build_closed_loop(orbit=orbit, policy="zero"), X0, periods=args.periods, record_every=K)

    err_learned = weighted_error_norm(traj.X, orbit.X0, orbit.scales)
    err_zero = weighted_error_norm(nominal.X, orbit.X0, orbit.scales)
    print("period  ||X - X_d||_W learned   nominal (zero policy)")
    for p, (a, b) in enumerate(zip(err_learned, err_zero)):
        print(f"{p:6d}  {a:20.4f}   {b:10.4f}")
    print(f"wrote the Meshcat replay of the learned run to {html}")


if __name__ == "__main__":
    main()
