"""``fwuav evaluate proxy``: the fast proxy of the full evaluation (``learn.evaluation.proxy``).

Prints, per method, the diverged count and the bound ``b`` on the proxy subset (JSON on standard
output, a table on standard error).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable, Mapping

def register_proxy(esub: argparse._SubParsersAction, orbit_args: Callable[[argparse.ArgumentParser], None]) -> None:
    from fwuav_drake.validation import int_flag
    from learn.evaluation.proxy import ProxySettings

    d = ProxySettings()
    q = esub.add_parser("proxy", help="the fast proxy: diverged runs and bound per method on a fixed subset",
                        description="Evaluate policies on the proxy subset of the evaluation set: the N hardest "
                                    "kept initial conditions (largest initial W-error) plus M spread over the rest.")
    orbit_args(q)
    add_policy_args(q)
    q.add_argument("--n-hardest", type=int_flag(minimum=0), default=d.n_hardest, help=f"hardest conditions (default {d.n_hardest})")
    q.add_argument("--n-spread", type=int_flag(minimum=0), default=d.n_spread, help=f"conditions spread over the rest (default {d.n_spread})")
    q.add_argument("--periods", type=int_flag(minimum=1, maximum=100_000), default=d.periods, help=f"periods per run (default {d.periods})")
    q.add_argument("--workers", type=int_flag(minimum=1, maximum=1024), default=1, help="worker processes (default 1)")
    q.add_argument("--out", default=None, help="also write the JSON here")
    q.set_defaults(func=run_proxy_command)


def add_policy_args(q: argparse.ArgumentParser) -> None:
    """``--policy NAME=PATH`` (repeat) and ``--policies-dir``: the policies a multi-policy command
    (``proxy``, ``screen``) runs; read back by :func:`load_named_policies`."""
    q.add_argument("--policy", dest="policies", action="append", default=[], metavar="NAME=PATH.pt",
                   help="a policy checkpoint to evaluate (repeat)")
    q.add_argument("--policies-dir", default=None,
                   help="a pipeline's training folder (e.g. data/policies/consistent): evaluates every "
                        "train-<method>/policy.pt in it")


def load_named_policies(args: argparse.Namespace) -> tuple[dict[str, Path], Any, dict[str, Any]]:
    """``(paths, orbit, policies)`` of :func:`add_policy_args`' flags. With no ``--orbit``: the
    shipped orbit the checkpoints were trained on (one for all), not the variant's default."""
    from learn.checkpoints import load_policy

    from .evaluation_orbit import command_orbit

    paths = policy_paths(args)
    orbit = command_orbit(args, list(paths.values()))  # --velocity, --orbit, else the checkpoints' orbit
    return paths, orbit, {name: load_policy(p, orbit=orbit, variant=args.variant) for name, p in paths.items()}


def write_result(result: dict[str, Any], args: argparse.Namespace, orbit: Any, paths: Mapping[str, Path]) -> str:
    """``result`` with the variant and the policy paths, as strict JSON, also written to ``--out``."""
    from fwuav_drake.fileio import atomic_write_text, strict_json

    result["variant"] = orbit.variant
    result["policies"] = {name: str(p) for name, p in paths.items()}
    text = strict_json(result)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    return text


def policy_paths(args: argparse.Namespace) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    for item in args.policies:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--policy expects NAME=PATH, got {item!r}")
        if name in paths:  # never a silent drop of the first
            raise ValueError(f"--policy names {name!r} twice ({paths[name]} and {path}): give each policy its own name")
        paths[name] = Path(path)
    if args.policies_dir is not None:
        from learn.pipeline.pipeline_config import METHODS  # the pipeline's (report name, stage key) table

        root = Path(args.policies_dir)
        if not root.is_dir():
            raise FileNotFoundError(f"--policies-dir {root} is not a folder")
        for label, key in METHODS:
            p = root / f"train-{key}" / "policy.pt"
            if p.exists():
                paths.setdefault(label, p)
        if not paths:
            raise ValueError(f"--policies-dir {root} holds no train-<method>/policy.pt")
    if not paths:
        raise ValueError("give --policy NAME=PATH (repeat) or --policies-dir DIR")
    return paths


def run_proxy_command(args: argparse.Namespace) -> int:
    from learn.evaluation import evaluation_initial_conditions
    from learn.evaluation.proxy import ProxySettings, run_proxy

    settings = ProxySettings(n_hardest=args.n_hardest, n_spread=args.n_spread, periods=args.periods)
    paths, orbit, policies = load_named_policies(args)
    kept = evaluation_initial_conditions(orbit, n_base=args.n_base, seed=args.ic_seed).kept_only()
    result = run_proxy(policies, orbit, kept, settings=settings, workers=args.workers)
    text = write_result(result, args, orbit, paths)
    print(f"proxy: {result['n_runs']} runs x {result['periods']} periods ({orbit.variant})", file=sys.stderr)
    for name, m in result["methods"].items():
        b = "none" if m["bound"] is None else f"{m['bound']:.4g}"
        print(f"  {name:8s} diverged {m['diverged']:5d}   b {b:>8s}   rho(X_d) {m['spectral_radius_at_orbit']:.3f}"
              f"   ({m['wall_s']:.0f} s)", file=sys.stderr)
    print(text)
    return 0
