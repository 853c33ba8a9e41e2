"""One period of a hover orbit as a PNG: wing angles, abdomen angle and the body motion."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes
from fwuav_drake.orbit import HoverOrbit
from fwuav_drake.state import unpack_state

__all__ = ["plot_orbit"]


def plot_orbit(orbit: HoverOrbit, path: str | Path, *, steps_per_period: int = 100) -> Path:
    """Plot one period of ``orbit`` (CG4 at ``steps_per_period``) to the PNG ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fwuav_drake.integrators import simulate_model
    from fwuav_drake.kinematics import abdomen_motion

    model = orbit.model()
    traj = simulate_model(model, orbit.X0, periods=1, steps_per_period=steps_per_period)
    t = traj.t
    terms = model.terms(t, traj.X, validate=False)
    s = unpack_state(traj.X)
    pitch = np.degrees(np.arctan2(s.R[:, 0, 2], s.R[:, 0, 0]))
    theta_A = np.degrees(abdomen_motion(model.kinematics, t, fixed=model.abdomen == "fixed").theta) \
        if model.abdomen != "absent" else None
    tau = t / orbit.period
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    E = np.degrees(terms.euler_R)
    for i, name in enumerate(("flapping phi", "pitch theta", "deviation psi")):
        ax[0, 0].plot(tau, E[:, i], label=name)
    if theta_A is not None:
        ax[0, 0].plot(tau, theta_A, "--", label="abdomen theta_A")
    ax[0, 0].set_ylabel("right-wing angles [deg]")
    ax[0, 0].legend(fontsize=8)
    for i, c in enumerate("xyz"):
        ax[0, 1].plot(tau, 1e3 * s.x[:, i], label=c)
    ax[0, 1].set_ylabel("thorax position [mm] (e3 down)")
    ax[0, 1].legend(fontsize=8)
    for i, c in enumerate("xyz"):
        ax[1, 0].plot(tau, s.xdot[:, i], label=f"xdot_{c}")
    ax[1, 0].set_ylabel("velocity [m/s]")
    ax[1, 0].legend(fontsize=8)
    ax[1, 1].plot(tau, pitch, label="body pitch [deg]")
    ax[1, 1].plot(tau, np.degrees(s.Omega[:, 1]) / 10, label="Omega_y / 10 [deg/s]")
    ax[1, 1].legend(fontsize=8)
    for a in ax[1]:
        a.set_xlabel("t / T")
    fig.suptitle(f"{orbit.variant} hover orbit, f = {orbit.frequency:.4f} Hz, "
                 f"{steps_per_period} CG4 steps per period")  # fmt: skip
    fig.tight_layout()
    out = Path(path)
    buf = io.BytesIO()  # rendered in memory, then written atomically (never through a link)
    fig.savefig(buf, format=out.suffix.lstrip(".").lower() or "png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())
