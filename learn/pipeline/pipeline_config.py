"""The pipeline's settings: :class:`PipelineConfig` (everything that decides the results), the
presets of the three modes and the methods in the report's order."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping

from learn.recipes import PAPER, parse_recipe_names

__all__ = ["PipelineConfig", "PRESETS", "METHODS", "PIPELINE_FORMAT"]

#: Methods in the report's order: (report name, key of ``learn.algorithms.ALGORITHMS``).
METHODS: tuple[tuple[str, str], ...] = (("BC", "bc"), ("DAgger", "dagger"), ("DART", "dart"), ("COIL", "coil"))

#: Pipeline format (``stage.json``, ``pipeline.json``).
PIPELINE_FORMAT = "fwuav-pipeline"


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that decides the pipeline's results (JSON-ready; the stage keys hash parts of it).

    Attributes:
        variants: model variants to run, each with its own orbit, data and policies.
        mode: ``"full"``, ``"quick"`` or ``"tiny"`` (the preset the budgets came from; the budgets
            below are what counts).
        seed: seed of every random choice (training, roll-outs, noise, stand-in labels).
        workers: processes for the evaluation and for MPC labels (1: in-process).
        solve_orbit: re-solve the orbit (``expert.orbit_finder``, Newton, single shooting, from the
            shipped verbatim reference orbit ``reference-verbatim``) instead of using the variant's
            shipped default orbit (``fwuav_drake.orbit.DEFAULT_ORBITS``).
        orbit: the shipped orbit (a ``fwuav_drake.orbit.SHIPPED_ORBITS`` name, e.g. ``"reference-verbatim"``)
            that the one variant of the run flies instead of its default (None: the default); not with
            ``solve_orbit``.
        data_source: ``"auto"`` (the committed data set, see the module docstring) or ``"lqr"``
            (always the stand-in LQR-labelled set).
        data_dir: the expert data-set directory per variant; None: ``data/expert/<variant>``.
        allow_partial_data: use the finished part of an incomplete data set (quick); False
            resumes its generation instead (full).
        min_partial_pairs: fewest usable expert pairs of a partial set before the LQR stand-in is used.
        standin_ics, standin_periods: initial conditions (the data-set rule of
            :func:`expert.mpc_dataset.sample_initial_conditions`) and periods per run of the stand-in set.
        expert: the DAgger/DART expert: ``"mpc"`` (:class:`expert.expert_policy.ExpertPolicy`), ``"lqr"``
            (the stand-in) or ``"auto"``: the kind that labelled the training data (the stand-in
            when the data are stand-in labels, else the MPC), so one teacher labels all of a set.
        mpc_steps_per_period, mpc_iterations: reduced MPC settings (None: the MPC's defaults).
        epochs: trainer epochs per fit (trainbr).
        coil_iterations: COIL outer iterations.
        dagger_iterations, dart_iterations: DAgger/DART iterations (None: the class defaults).
        rollout_directions: DAgger/DART initial directions (None: class defaults 10 / 15).
        rollout_periods: DAgger/DART roll-out periods (None: class default 5).
        eval_ics: evaluation runs (None: all 12291 kept initial conditions), spread over the set.
        eval_periods: periods per evaluation run (200).
        noise_ics, noise_periods: the same for the measurement-noise test (radial, 1e-3).
        trajectory: draw the COIL closed-loop figure (20 periods of evaluation run 12000).
        orthogonality_periods: open-loop periods of the CG4-against-RK4 orthogonality figure (1000).
        methods: subset of ``("bc", "dagger", "dart", "coil")``.
        recipes: the recipes to run, in the report's order (:data:`learn.recipes.RECIPES`; default
            the paper's alone). Each (variant, recipe) has its own data set and stages.
    """

    variants: tuple[str, ...] = ("consistent",)
    mode: str = "full"
    seed: int = 0
    workers: int = 1
    solve_orbit: bool = False
    orbit: str | None = None
    data_source: str = "auto"
    data_dir: str | None = None
    allow_partial_data: bool = False
    min_partial_pairs: int = 10
    standin_ics: int = 560
    standin_periods: int = 3
    expert: str = "mpc"
    mpc_steps_per_period: int | None = None
    mpc_iterations: int | None = None
    epochs: int = 25
    coil_iterations: int = 5
    dagger_iterations: int | None = None
    dart_iterations: int | None = None
    rollout_directions: int | None = None
    rollout_periods: int | None = None
    eval_ics: int | None = None
    eval_periods: int = 200
    noise_ics: int | None = None
    noise_periods: int = 200
    trajectory: bool = True
    orthogonality_periods: int = 1000
    methods: tuple[str, ...] = ("bc", "dagger", "dart", "coil")
    recipes: tuple[str, ...] = (PAPER.name,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "variants", tuple(self.variants))
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "recipes", parse_recipe_names(tuple(self.recipes)))
        for v in self.variants:
            if v not in ("consistent", "reference"):
                raise ValueError(f"unknown variant {v!r} (expected 'consistent' or 'reference')")
        if not self.variants:
            raise ValueError("no variant to run")
        if self.orbit is not None:
            self._check_orbit()
        known = {k for _, k in METHODS}
        bad = [m for m in self.methods if m not in known]
        if bad or not self.methods:
            raise ValueError(f"unknown or missing methods {bad} (expected a subset of {sorted(known)})")
        if self.data_source not in ("auto", "lqr"):
            raise ValueError(f"data_source must be 'auto' or 'lqr', got {self.data_source!r}")
        if self.expert not in ("mpc", "lqr", "auto"):
            raise ValueError(f"expert must be 'mpc', 'lqr' or 'auto', got {self.expert!r}")
        for name in ("workers", "epochs", "coil_iterations", "eval_periods", "noise_periods", "standin_ics",
                     "standin_periods", "min_partial_pairs", "orthogonality_periods"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        for name in ("dagger_iterations", "dart_iterations", "rollout_directions", "rollout_periods", "eval_ics",
                     "noise_ics", "mpc_steps_per_period", "mpc_iterations"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise ValueError(f"{name} must be a positive integer or unset, got {v}")

    def _check_orbit(self) -> None:
        from fwuav_drake.orbit import SHIPPED_ORBITS, shipped_orbit

        if self.orbit not in SHIPPED_ORBITS:
            raise ValueError(f"no shipped orbit is named {self.orbit!r}; expected one of {', '.join(SHIPPED_ORBITS)}")
        if self.solve_orbit:
            raise ValueError("give either a shipped orbit or solve_orbit, not both")
        own = shipped_orbit(self.orbit).variant
        if self.variants != (own,):
            raise ValueError(f"the orbit {self.orbit!r} belongs to the {own} variant: run that variant alone with it, "
                             f"not {', '.join(self.variants)}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.orbit is None:
            del d["orbit"]  # the variant's default: the record of a run from before the option existed
        d["variants"], d["methods"] = list(self.variants), list(self.methods)
        if self.recipes == (PAPER.name,):
            del d["recipes"]  # the paper's alone: the record of a run from before recipes existed
        else:
            d["recipes"] = list(self.recipes)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PipelineConfig":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


#: Budgets of the three modes (CLI flags override single entries).
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's budgets: every class default, the committed data set (generation resumed), the MPC expert;
    # the noise test runs 40 periods (its box plot pools periods 10..40), a fifth of a full evaluation
    "full": dict(mode="full", allow_partial_data=False, expert="mpc", epochs=25, coil_iterations=5,
                 eval_ics=None, eval_periods=200, noise_ics=None, noise_periods=40),
    # a few minutes per variant: partial data, a reduced MPC for a handful of DAgger/DART labels,
    # a few hundred evaluation runs of 40 periods
    "quick": dict(mode="quick", allow_partial_data=True, expert="auto", mpc_steps_per_period=20, mpc_iterations=5,
                  epochs=25, coil_iterations=3, dagger_iterations=2, dart_iterations=1, rollout_directions=1,
                  rollout_periods=2, eval_ics=300, eval_periods=40, noise_ics=100, noise_periods=20,
                  standin_ics=60, orthogonality_periods=100),
    # the test's reduced end-to-end run: the stand-in expert everywhere, a few pairs, ICs and periods
    "tiny": dict(mode="tiny", allow_partial_data=True, data_source="lqr", expert="lqr", epochs=3, coil_iterations=1,
                 dagger_iterations=1, dart_iterations=1, rollout_directions=1, rollout_periods=1, eval_ics=6,
                 eval_periods=4, noise_ics=4, noise_periods=3, standin_ics=6, standin_periods=2, trajectory=False,
                 orthogonality_periods=2),
}
