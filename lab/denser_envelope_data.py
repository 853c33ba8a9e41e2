"""Envelope data sets at forward air speeds the ``envelope`` recipe does not name (for a denser envelope).

``python -m lab.denser_envelope_data VARIANT SPEED`` makes (or resumes) ``data/expert/<variant>-envelope-forward-<speed>``
with ``expert.mpc_dataset.generate_dataset`` and exactly the settings of the committed
``<variant>-envelope-forward-0.3`` set (its manifest's MPC settings, seed, n_ics, periods, target and zero
pairs) on ``shipped_orbit(variant, velocity=(speed, 0, 0))``. ``lab/NOTES.md``, "Denser envelope data sets".
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make(variant: str, speed: float, *, workers: int = 1) -> Path:
    from expert.mpc import MPCConfig
    from expert.mpc_dataset import generate_dataset
    from fwuav_drake.orbit import shipped_orbit

    m = json.loads((ROOT / "data" / "expert" / f"{variant}-envelope-forward-0.3" / "manifest.json").read_text())
    mpc = dict(m["mpc"])
    if mpc.get("weights") is not None:
        mpc["weights"] = tuple(mpc["weights"])
    return generate_dataset(orbit=shipped_orbit(variant, velocity=(speed, 0.0, 0.0)), n_ics=int(m["n_ics"]),
                            seed=int(m["seed"]), out=ROOT / "data" / "expert" / f"{variant}-envelope-forward-{speed:g}",
                            config=MPCConfig(**mpc), periods=int(m["periods"]), target_pairs=m["target_pairs"],
                            n_zero=int(m["n_zero_pairs"]), workers=workers, progress=True,
                            max_initial_error=m.get("max_initial_error"))


if __name__ == "__main__":  # the pool's workers are spawned: they import this module without running this
    t0 = time.time()
    out = make(sys.argv[1], float(sys.argv[2]))
    print(f"done {out} in {time.time() - t0:.0f} s wall", flush=True)
