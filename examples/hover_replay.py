"""Write a standalone HTML replay (Meshcat) of a few hover periods.

The closed loop (zero policy: the nominal hover kinematics) is simulated through the Drake
diagram with the Meshcat visualiser in it, recorded, and exported with ``Meshcat.StaticHtml``.
Open the file in any browser (no server needed): the animation starts by itself and loops; the
playback is slowed down (default 50x) so that each 11.8 Hz wing beat takes about 4 s.
Meshcat's "Animations" panel (top right) has play/pause and a time slider.

Run:  python examples/hover_replay.py [--out hover_replay.html] [--periods 3] [--slowdown 50] [--variant consistent]
"""
from __future__ import annotations

import argparse

from fwuav_drake.orbit import default_orbit
from fwuav_drake.systems import build_closed_loop, simulate_with_replay
from fwuav_drake.visualization import make_meshcat


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="hover_replay.html")
    parser.add_argument("--periods", type=int, default=3)
    parser.add_argument("--steps-per-period", type=int, default=100)
    parser.add_argument("--slowdown", type=float, default=50.0)
    parser.add_argument("--variant", choices=("reference", "consistent"), default="consistent")
    args = parser.parse_args()

    orbit = default_orbit(args.variant)
    meshcat = make_meshcat()  # bound to localhost; you can also watch live at meshcat.web_url()
    closed_loop = build_closed_loop(
        orbit=orbit, policy="zero", steps_per_period=args.steps_per_period, meshcat=meshcat,
        visualizer_options={"playback_slowdown": args.slowdown})
    traj, path = simulate_with_replay(
        closed_loop, periods=args.periods, out=args.out,
        title=f"hover, zero policy (nominal kinematics), {orbit.variant} model, from the orbit's X0, {args.periods} periods")
    drift_mm = 1e3 * float(abs(traj.X[-1, 0:3] - orbit.X0[0:3]).max())
    error = closed_loop.weighted_errors(traj)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): {args.periods} periods, "
          f"{args.slowdown:g}x slower than real time; position drift {drift_mm:.2f} mm, "
          f"largest weighted error to the orbit {error.max():.3g}")


if __name__ == "__main__":
    main()
