"""The shipped orbit families against speed: a PNG figure and a Markdown table (docs/orbits.md).

    python -m expert.orbit_family_plot --png docs/figures/orbit_families.png --table
"""
from __future__ import annotations

import argparse
import io
from pathlib import Path
from typing import Any

import numpy as np

from fwuav_drake.fileio import atomic_write_bytes
from fwuav_drake.orbit_families import FAMILY_DIRECTIONS, family_path, load_family

__all__ = ["family_rows", "plot_families", "family_table"]

STARTS = ("consistent", "reference-cg4")
_DEG = ("phi_m", "theta_m", "theta_0", "beta", "theta_B0")


def family_rows(start: str, family: str) -> list[dict[str, Any]]:
    """One row per member of a shipped family (hash-checked): speed, kinematics, pitch, power, Floquet."""
    rows = []
    for m in load_family(family_path(start, family))["members"]:
        rec, kin = m["record"], m["orbit"]["kinematics"]
        row = {"speed": rec["speed_m_s"], "f": kin["f"], **{k: float(np.degrees(kin[k])) for k in _DEG if k in kin},
               "theta_B0": rec["body_pitch_deg"], "power_mW": 1e3 * rec["mean_aerodynamic_power_W"],
               "rho": rec["floquet"]["spectral_radius"], "closure": rec["closure_weighted"], "cpu_s": rec["cpu_s"],
               "at_bounds": rec["at_bounds"] + rec["active_inequalities"]}
        rows.append(row)
    return rows


def plot_families(path: str | Path) -> Path:
    """The figure: f, stroke and pitch amplitudes, pitch offset and stroke-plane angle, body pitch,
    mean aerodynamic power and the largest Floquet modulus against speed, every family, both variants."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("f", "flapping frequency f [Hz]"), ("phi_m", "stroke amplitude phi_m [deg]"),
              ("theta_m", "pitch amplitude theta_m [deg]"), ("theta_0", "pitch offset theta_0 [deg]"),
              ("beta", "stroke-plane angle beta [deg]"), ("theta_B0", "body pitch theta_B0 at phase 0 [deg]"),
              ("power_mW", "mean aerodynamic power [mW]"), ("rho", "largest Floquet modulus (log scale; 1 = neutral)")]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7.5), constrained_layout=True)
    colours = {"forward": "tab:blue", "climb": "tab:green", "descent": "tab:red"}
    for start, style in zip(STARTS, ("-", "--")):
        for family in FAMILY_DIRECTIONS:
            rows = family_rows(start, family)
            s = [r["speed"] for r in rows]
            for ax, (key, label) in zip(axes.flat, panels):
                ax.plot(s, [r[key] for r in rows], style, marker=".", color=colours[family],
                        label=f"{start} {family}")
                ax.set_xlabel("speed [m/s] (forward, climb or descent)")
                ax.set_title(label, fontsize=10)
                ax.grid(alpha=0.3)
    axes.flat[-1].axhline(1.0, color="k", lw=0.8)
    axes.flat[-1].set_yscale("log")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("Shipped orbit families (solid: consistent, dashed: reference-cg4); open loop, still air")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()  # rendered in memory, then written atomically (never through a link)
    fig.savefig(buf, format=p.suffix.lstrip(".").lower() or "png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(p, buf.getvalue())
    return p


#: Members shown in the tables beside the multiples of 0.1 m/s: the speeds the envelope study flies
#: (the issue's Table 1 at 0.25 m/s), where a family has them.
TABLE_EXTRA_SPEEDS = (0.25,)


def family_table(start: str, family: str, *, every: float = 0.1, also: tuple[float, ...] = TABLE_EXTRA_SPEEDS) -> str:
    """Markdown table of a family's members at multiples of ``every`` m/s and at the speeds ``also``."""
    head = ("| speed [m/s] | f [Hz] | phi_m | theta_m | theta_0 | beta | theta_B0 [deg] | power [mW] | "
            "max Floquet modulus | closure | CPU [s] | at a bound |\n|" + "---|" * 12)
    lines = [head]
    for r in family_rows(start, family):
        if abs(r["speed"] / every - round(r["speed"] / every)) > 1e-6 and not np.isclose(also, r["speed"]).any():
            continue
        lines.append(f"| {r['speed']:.{_decimals(r['speed'])}f} | {r['f']:.3f} | {r['phi_m']:.1f} | {r['theta_m']:.1f} | {r['theta_0']:.1f} | "
                     f"{r['beta']:.1f} | {r['theta_B0']:.1f} | {r['power_mW']:.2f} | {r['rho']:.3f} | "
                     f"{r['closure']:.0e} | {r['cpu_s']:.2f} | {', '.join(r['at_bounds']) or '-'} |")
    return "\n".join(lines)


def _decimals(speed: float) -> int:
    """Digits after the point that show ``speed`` [m/s] (0.1 m/s steps: 1; 0.25: 2)."""
    return next(n for n in (1, 2, 3, 4) if abs(round(speed, n) - speed) < 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description="figure and tables of the shipped orbit families")
    ap.add_argument("--png", default=None)
    ap.add_argument("--table", action="store_true", help="print the Markdown tables")
    args = ap.parse_args()
    if args.png:
        print(plot_families(args.png))
    if args.table:
        for start in STARTS:
            for family in FAMILY_DIRECTIONS:
                print(f"\n**{start}, {family}**\n\n{family_table(start, family)}")


if __name__ == "__main__":
    main()
