"""Named recipes: frozen sets of departures from the paper's recipe (``docs/pipeline.md``, "Recipes").

The paper's recipe (``paper``) is the default everywhere and changes nothing. Any other recipe
names what it changes; the pipeline runs each (variant, recipe) on its own data set
(``data/expert/<variant>`` for ``paper``, ``data/expert/<variant>-<recipe>`` otherwise) and reports
its rows as ``"<method> (<recipe>)"`` next to the paper's ``"<method>"``.

* ``paper``: the paper's algorithms, budgets and MPC objective.
* ``smooth-expert``: the MPC with a slope-effort term, ``MPCConfig.slope_effort_weight = 1e-3``,
  for both the demonstration data set and the DAgger/DART interactive expert; nothing else
  changes (``docs/learning.md``, "Why the learners fail").
* ``smooth-ensemble``: ``smooth-expert``'s data set and expert, and every method flies the mean of 10
  networks of 60 hidden units (:mod:`learn.ensemble`; DAgger/DART: their run as in ``smooth-expert``,
  then 10 fits of 60 units on its aggregated data), made for the reference variant, where one fit's closed loop near the orbit
  contracts or not with the trainer's seed (``docs/learning.md``, "Ensembles").
* ``smooth-ensemble-edge``: ``smooth-ensemble`` with 20 members, and COIL trained on the DAgger run's
  aggregated data plus the expert pairs of the edge data set (the data set's draws kept inside the
  evaluation region), chosen on held-out draws of initial conditions (``docs/learning.md``, "The
  edge rises screened on held-out draws").
* ``envelope``: conditioned policies across the flight envelope (:data:`ENVELOPE`; trained by
  :mod:`learn.envelope_training`, not by the pipeline).
* ``lead-head``: ``smooth-ensemble-edge``'s COIL completed by a second 20-member COIL fitted to the
  slopes' component along the leading consequence direction of the orbit (:mod:`learn.lead_direction`);
  it builds on that recipe's trained COIL and trains and reports COIL only (``docs/learning.md``, "A
  dedicated network for the leading consequence direction").

A recipe is one definition: its settings are read by one builder, :meth:`Recipe.learner` and
:meth:`Recipe.training_set` (:mod:`learn.recipe_learner`), which the pipeline and ``fwuav train
--recipe`` both call, and :meth:`Recipe.stages` says which pipeline stages it runs. A new recipe is
a :class:`Recipe` given to :func:`register_recipe`; the unadopted ones are in ``lab/recipes.py``.

A recipe's MPC settings are checked against a data set's manifest (:func:`check_dataset_recipe`)
rather than trusted from the directory name.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

__all__ = ["Recipe", "RECIPES", "PAPER", "SMOOTH_EXPERT", "SMOOTH_ENSEMBLE", "SMOOTH_ENSEMBLE_EDGE", "LEAD_HEAD", "ENVELOPE",
           "register_recipe", "COIL_DATA_SOURCES", "COIL_DATA_STAGES", "EDGE_MAX_INITIAL_ERROR", "get_recipe", "parse_recipe_names", "governed_mpc_fields",
           "DATASET_SETTINGS", "check_dataset_recipe", "check_edge_dataset", "record_recipe"]


@dataclass(frozen=True)
class Recipe:
    """A named, frozen set of departures from the paper's recipe.

    Attributes:
        name: the recipe's name (``"paper"``, ``"smooth-expert"``); it names the report rows, the
            data-set directory and the pipeline's stage folders.
        summary: one line saying what the recipe changes (the report's "Pipeline" section).
        mpc: ``expert.mpc.MPCConfig`` fields replaced, as ``(field, value)`` pairs, for both the
            demonstration data set and the DAgger/DART expert (empty: the MPC's defaults).
        dataset: settings of the demonstration data set's generation that differ from the paper's
            (``expert.mpc_dataset.generate_dataset`` keywords named in :data:`DATASET_SETTINGS`),
            as ``(keyword, value)`` pairs (empty: the paper's 1287 expert + 300 zero pairs).
        ensemble: networks each method's policy averages (1: one, the paper's; :mod:`learn.ensemble`).
        hidden: hidden units of the networks every method's policy flies (None: each method's own
            default, the paper's 36 for BC/COIL/DART and 60 for DAgger); with an ensemble, DAgger's and
            DART's runs keep their own size (their labels are shared) and only the members take it.
        data_from: the recipe whose data set this one trains on (None: its own,
            ``data/expert/<variant>-<name>``); it must have the same MPC and data-set settings.
        coil_data: what COIL trains on besides or instead of the data set, names of
            :data:`COIL_DATA_SOURCES` (empty: the data set, the paper's): ``"dagger-aggregate"``, the
            recipe's DAgger run's aggregated data (the data set plus the expert's labels of the
            states DAgger's roll-outs visited) instead of the data set; ``"edge-draws"``, also the
            expert pairs of the recipe's edge data set (:meth:`edge_data_name`), made by the same
            expert from initial conditions drawn inside the evaluation region. Zero pairs follow
            the data set's ratio (300 per 1287 expert pairs).
        lead_head: COIL's fit is completed by a head for the leading consequence direction
            (:class:`learn.lead_direction.LeadDirectionHeadLearner`, the same learner and settings).
        builds_on: the recipe whose trained COIL is this one's main fit (None: its own); the recipe
            then trains and reports COIL only, on that recipe's COIL training set, and must have its
            settings but for ``lead_head`` (checked at import); the pipeline must run it first.
    """

    name: str
    summary: str
    mpc: tuple[tuple[str, Any], ...] = ()
    dataset: tuple[tuple[str, Any], ...] = ()
    ensemble: int = 1
    hidden: int | None = None
    data_from: str | None = None
    coil_data: tuple[str, ...] = ()
    lead_head: bool = False
    builds_on: str | None = None
    envelope: tuple[tuple[float, int], ...] = ()
    wind_max: float = 0.0

    def __post_init__(self) -> None:
        from expert.mpc import MPCConfig

        known = {f.name for f in fields(MPCConfig)}
        bad = [k for k, _ in self.mpc if k not in known]
        if bad:
            raise ValueError(f"recipe {self.name!r} sets unknown MPC settings {bad}")
        bad = [k for k, v in self.dataset if k not in DATASET_SETTINGS or isinstance(v, bool) or not isinstance(v, int) or v < 0]
        if bad:
            raise ValueError(f"recipe {self.name!r} sets unknown or invalid data-set settings {bad} "
                             f"(known: {', '.join(DATASET_SETTINGS)}, each a count >= 0)")
        if isinstance(self.ensemble, bool) or not isinstance(self.ensemble, int) or self.ensemble < 1:
            raise ValueError(f"recipe {self.name!r}: ensemble must be an integer >= 1, got {self.ensemble!r}")
        if self.hidden is not None and (isinstance(self.hidden, bool) or not isinstance(self.hidden, int) or self.hidden < 1):
            raise ValueError(f"recipe {self.name!r}: hidden must be a positive integer or None, got {self.hidden!r}")
        bad = [k for k in self.coil_data if k not in COIL_DATA_SOURCES]
        if bad or len(set(self.coil_data)) != len(self.coil_data):
            raise ValueError(f"recipe {self.name!r}: coil_data {list(self.coil_data)} must name distinct sources of "
                             f"{', '.join(COIL_DATA_SOURCES)}")
        if not isinstance(self.lead_head, bool):
            raise ValueError(f"recipe {self.name!r}: lead_head must be True or False, got {self.lead_head!r}")
        speeds = [a for a, _ in self.envelope]
        if self.envelope and (speeds != sorted(set(speeds)) or not all(a > 0 and isinstance(n, int) and n > 0
                                                                       for a, n in self.envelope)):
            raise ValueError(f"recipe {self.name!r}: envelope must be (air speed > 0 [m/s], expert pairs > 0) in "
                             f"increasing speed, got {self.envelope!r}")
        if not (self.wind_max >= 0) or (self.wind_max and not self.envelope):
            raise ValueError(f"recipe {self.name!r}: wind_max must be a non-negative speed of an envelope recipe")
        if self.builds_on is not None and not self.lead_head:
            raise ValueError(f"recipe {self.name!r} builds on {self.builds_on!r}'s COIL and must add what it changes "
                             f"(lead_head)")

    def trains(self, method: str) -> bool:
        """Whether the recipe trains (and reports) ``method`` (``"bc"``, ...): every method, or COIL
        alone for a recipe that builds on another's COIL."""
        return self.builds_on is None or method == "coil"

    @property
    def is_paper(self) -> bool:
        return self.name == "paper"

    def mpc_config(self, base: Any = None) -> Any:
        """``base`` (default :class:`expert.mpc.MPCConfig()`) with the recipe's MPC settings."""
        from expert.mpc import MPCConfig

        return replace(MPCConfig() if base is None else base, **dict(self.mpc))

    def key_settings(self) -> dict[str, Any]:
        """What the recipe adds to a stage key (the paper's adds nothing, so its keys are those of a
        pipeline without recipes)."""
        if self.is_paper:
            return {}
        own: dict[str, Any] = {"name": self.name, "mpc": dict(self.mpc)}
        if self.dataset:  # only when set, so the keys of the recipes made before it stay as they were
            own["dataset"] = dict(self.dataset)
        if self.ensemble > 1:
            own["ensemble"] = self.ensemble
        if self.hidden is not None:
            own["hidden"] = self.hidden
        if self.data_from is not None:
            own["data_from"] = self.data_from
        if self.coil_data:
            own["coil_data"] = list(self.coil_data)
        if self.lead_head:
            own["lead_head"] = True
        if self.builds_on is not None:
            own["builds_on"] = self.builds_on
        if self.envelope:
            own["envelope"] = [list(e) for e in self.envelope]
            own["wind_max"] = self.wind_max
        return {"recipe": own}

    def row(self, method_label: str) -> str:
        """The report row (``results.json`` key) of a method: ``"COIL"``, ``"COIL (smooth-expert)"``."""
        return method_label if self.is_paper else f"{method_label} ({self.name})"

    def stage(self, stage: str) -> str:
        """The pipeline stage name (and folder under ``<workdir>/<variant>/``): ``train-coil``,
        ``smooth-expert/train-coil``."""
        return stage if self.is_paper else f"{self.name}/{stage}"

    def data_name(self, variant: str) -> str:
        """The data-set directory name: ``<variant>`` or ``<variant>-<recipe>`` (of ``data_from``'s
        recipe when set)."""
        if self.data_from is not None:
            return get_recipe(self.data_from).data_name(variant)
        return variant if self.is_paper else f"{variant}-{self.name}"

    def envelope_data_name(self, variant: str, air_speed: float) -> str:
        """The data set of the still-air orbit at ``air_speed`` [m/s] of an envelope recipe: the
        hover's is the recipe's own data set (:meth:`data_name`), a forward orbit's
        ``<variant>-<recipe>-forward-<speed>`` (``consistent-envelope-forward-0.5``)."""
        if not self.envelope:
            raise ValueError(f"recipe {self.name!r} has no flight envelope")
        if air_speed == 0:
            return self.data_name(variant)
        if air_speed not in [a for a, _ in self.envelope]:
            raise ValueError(f"recipe {self.name!r} has no orbit at air speed {air_speed!r} m/s "
                             f"(its envelope: {[a for a, _ in self.envelope]})")
        return f"{variant}-{self.name}-forward-{air_speed:g}"

    @property
    def air_speeds(self) -> tuple[float, ...]:
        """The air speeds [m/s] of an envelope recipe's orbits, the hover (0) first."""
        return (0.0, *(a for a, _ in self.envelope)) if self.envelope else ()

    @property
    def uses_edge_data(self) -> bool:
        """COIL also trains on the edge data set (``"edge-draws"``): the pipeline runs an ``edge-data`` stage."""
        return "edge-draws" in self.coil_data

    @property
    def coil_input_stages(self) -> tuple[str, ...]:
        """The stages (within the recipe) whose outputs COIL's training set reads (:data:`COIL_DATA_STAGES`)."""
        return tuple(COIL_DATA_STAGES[k] for k in self.coil_data)

    def edge_data_name(self, variant: str) -> str:
        """The edge data set's directory name, ``<data set>-edge`` (``reference-smooth-expert-edge``):
        the recipe's data set's generation with ``--max-initial-error`` :data:`EDGE_MAX_INITIAL_ERROR`."""
        return f"{self.data_name(variant)}-edge"

    def dataset_flags(self) -> str:
        """The ``fwuav expert dataset`` flags that make this recipe's data set (``""`` for the paper)."""
        return "".join(f" --{k.replace('_', '-')} {v:g}" for k, v in self.mpc)

    def dataset_value(self, keyword: str, paper_value: Any) -> Any:
        """The recipe's value of a ``generate_dataset`` keyword of :data:`DATASET_SETTINGS`
        (``paper_value`` where the recipe keeps the paper's)."""
        return dict(self.dataset).get(keyword, paper_value)

    # ------------------------------------------------- what the recipe trains (one builder) ----
    def trained_on(self) -> "Recipe":
        """The recipe whose COIL training set (and its stages) this one's COIL reads: the one it
        builds on, else itself."""
        return self if self.builds_on is None else get_recipe(self.builds_on)

    def stages(self, methods: tuple[str, ...] | list[str]) -> tuple[str, ...]:
        """The recipe's pipeline stages in the order they run, for ``methods`` (in the pipeline's
        order): ``data``, ``edge-data`` (when COIL reads the edge draws), then ``train-``, ``eval-``
        and ``noise-`` of every method it trains."""
        own = ["data"] + (["edge-data"] if self.uses_edge_data else [])
        trained = [m for m in methods if self.trains(m)]
        own += [f"{kind}-{m}" for kind in ("train", "eval", "noise") for m in trained]
        return tuple(self.stage(s) for s in own)

    def check_methods(self, methods: tuple[str, ...] | list[str], before: tuple[str, ...] | list[str] = ()) -> None:
        """Refuse (one line) a run of ``methods`` in which this recipe cannot train: COIL on DAgger's
        data without DAgger, or a COIL built on another recipe's without COIL or without that recipe
        among the recipes run ``before`` it."""
        if self.envelope:
            raise ValueError(f"recipe {self.name!r} trains conditioned policies across its flight envelope: "
                             "learn.envelope_training makes them, not the pipeline")
        if self.builds_on is not None:
            if "coil" not in methods:
                raise ValueError(f"recipe {self.name!r} trains COIL only: --methods must include coil")
            if self.builds_on not in before:
                raise ValueError(f"recipe {self.name!r} builds on the COIL of {self.builds_on!r}: "
                                 f"--recipe must list {self.builds_on!r} before it")
        if "dagger-aggregate" in self.coil_data and "coil" in methods and "dagger" not in methods:
            raise ValueError(f"recipe {self.name!r} trains COIL on the DAgger run's aggregated data: "
                             f"--methods must include dagger")

    def learner(self, method: str, *, orbit: Any, main: Any = None, adapt: Any = None, **settings: Any) -> Any:
        """The learner of ``method`` under this recipe, the one both the pipeline and ``fwuav train``
        fly: ``learn.algorithms.ALGORITHMS[method](**settings)`` (the method's own settings: trainer,
        iterations, expert, ...) with the recipe's hidden size, passed through ``adapt`` (a wrapper of
        the plain learner, or None), averaged over the recipe's ensemble and completed by its
        lead-direction head at ``orbit``. ``main``: the trained policy of the recipe it builds on
        (then only the head is fitted, :meth:`learn.lead_direction.LeadDirectionHeadLearner.attach`)."""
        from learn.recipe_learner import recipe_learner

        return recipe_learner(self, method, orbit=orbit, main=main, adapt=adapt, settings=settings)

    def training_set(self, method: str, demonstrations: Any, *, sources: Mapping[str, Any],
                     manifest: Mapping[str, Any] | None = None) -> Any:
        """What ``method`` trains on under this recipe: ``demonstrations`` (the data set), or for COIL
        with :attr:`coil_data` the union its sources name (``sources``: source name ->
        path, :func:`learn.recipe_learner.coil_training_set`); a source not given is refused in one line.
        ``manifest``: the data set's manifest (its ratio of zero pairs)."""
        from learn.recipe_learner import coil_training_set

        if method != "coil" or not self.coil_data:
            return demonstrations
        missing = [k for k in self.coil_data if k not in sources]
        if missing:
            run = self.name if self.builds_on is None else f"{self.builds_on},{self.name}"
            raise ValueError(f"recipe {self.name!r}: COIL also trains on {'; '.join(COIL_DATA_SOURCES[k] for k in missing)}"
                             f": 'fwuav pipeline --recipe {run}' makes "
                             f"{'them' if len(missing) > 1 else 'it'}")
        return coil_training_set(self, demonstrations, sources=sources, manifest=manifest)


#: The data-set generation settings a recipe may set: ``generate_dataset`` keyword -> the manifest
#: key that records it. A data set is checked against the settings its recipe sets (only those: a
#: smaller set of the paper's draws, as the tests and quick runs make, is still the paper's kind).
DATASET_SETTINGS: dict[str, str] = {"target_pairs": "target_pairs", "n_zero": "n_zero_pairs"}

#: What COIL may train on besides or instead of the data set (:attr:`Recipe.coil_data`).
COIL_DATA_SOURCES: dict[str, str] = {
    "dagger-aggregate": "the recipe's DAgger run's aggregated data instead of the data set",
    "edge-draws": "the expert pairs of the recipe's edge data set (initial conditions inside the evaluation region)",
}
#: The pipeline stage each COIL data source is read from.
COIL_DATA_STAGES: dict[str, str] = {"dagger-aggregate": "train-dagger", "edge-draws": "edge-data"}
assert COIL_DATA_STAGES.keys() == COIL_DATA_SOURCES.keys()
#: The edge data set's rule: initial conditions drawn as the data set's, kept when ``||X0 - X_d||_W``
#: is below this (the evaluation set's own rule).
EDGE_MAX_INITIAL_ERROR = 1.0

PAPER = Recipe("paper", "the paper's recipe (algorithms, budgets, MPC objective)")

#: The smooth expert: the MPC objective with a slope-effort term, the base of every recipe after the paper's.
SMOOTH_EXPERT = Recipe("smooth-expert", "the MPC objective with a slope-effort term (slope_effort_weight = 0.001) "
                                        "for the data set and the DAgger/DART expert; everything else the paper's",
                       mpc=(("slope_effort_weight", 1e-3),))
SMOOTH_ENSEMBLE = replace(
    SMOOTH_EXPERT, name="smooth-ensemble", ensemble=10, hidden=60, data_from=SMOOTH_EXPERT.name,
    summary="the smooth-expert recipe (its data set and expert), every method flying the mean of 10 networks of 60 "
            "hidden units (DAgger/DART: their smooth-expert run, then 10 fits on its aggregated data)")
SMOOTH_ENSEMBLE_EDGE = replace(
    SMOOTH_ENSEMBLE, name="smooth-ensemble-edge", ensemble=20, coil_data=("dagger-aggregate", "edge-draws"),
    summary="the smooth-ensemble recipe with 20 members, and COIL trained on the DAgger run's aggregated data plus the "
            "expert pairs of 436 more draws inside the evaluation region (the edge data set)")
LEAD_HEAD = replace(
    SMOOTH_ENSEMBLE_EDGE, name="lead-head", lead_head=True, builds_on=SMOOTH_ENSEMBLE_EDGE.name,
    summary="the smooth-ensemble-edge recipe's COIL (its 20 networks, kept for every slope direction but one) "
            "completed by 20 more COIL networks of 60 units fitted, on the same data, to the slopes' component along "
            "the orbit's leading consequence direction, flown on that direction")

#: The flight envelope: the smooth expert's demonstrations on the hover (its data set) and on the forward
#: orbits of the consistent variant at 0.3, 0.5 and 1.0 m/s air speed, each copied into steady winds up to
#: 0.5 m/s (exact: a steady wind is a translation of the air); one conditioned network per method
#: (``learn.envelope_training``, ``docs/learning.md``, "Across the flight envelope").
ENVELOPE = replace(
    SMOOTH_EXPERT, name="envelope", data_from=SMOOTH_EXPERT.name, envelope=((0.3, 300), (0.5, 645), (1.0, 300)),
    wind_max=0.5,
    summary="the smooth expert's demonstrations on the hover and on forward orbits at 0.3, 0.5 and 1.0 m/s, copied "
            "into steady winds up to 0.5 m/s; a conditioned network (errors plus commanded velocity and wind estimate)")

#: Every recipe by name; ``paper`` is the default. Unadopted recipes live in ``lab/`` and join with
#: :func:`register_recipe`.
RECIPES: dict[str, Recipe] = {r.name: r for r in (PAPER, SMOOTH_EXPERT, SMOOTH_ENSEMBLE, SMOOTH_ENSEMBLE_EDGE, LEAD_HEAD,
                                                   ENVELOPE)}


def _check_relations(r: Recipe, known: Mapping[str, Recipe]) -> None:
    """``data_from`` names a recipe of ``known`` with the same MPC and data-set settings; ``builds_on``
    one with the same settings but ``lead_head``."""
    if r.data_from is not None:
        other = known.get(r.data_from)
        if other is None or other.mpc != r.mpc or other.dataset != r.dataset or other.data_from is not None:
            raise ValueError(f"recipe {r.name!r} takes its data from {r.data_from!r}, which is no recipe with its "
                             "MPC and data-set settings")
    if r.builds_on is not None:
        base = known.get(r.builds_on)
        if base is None or base.builds_on is not None or replace(r, name=base.name, summary=base.summary,
                                                                   lead_head=base.lead_head, builds_on=None) != base:
            raise ValueError(f"recipe {r.name!r} builds on {r.builds_on!r}, which is no recipe with its settings but "
                             f"lead_head")


for _r in RECIPES.values():  # import-time check of the shipped recipes
    _check_relations(_r, RECIPES)


def register_recipe(recipe: Recipe) -> Recipe:
    """Add ``recipe`` to :data:`RECIPES` (its ``data_from``/``builds_on`` checked against the recipes
    known), so that the pipeline and ``fwuav train --recipe`` take it by name; a name already taken
    by another recipe is refused. Returns the recipe."""
    if not isinstance(recipe, Recipe):
        raise TypeError(f"register_recipe takes a Recipe, got {type(recipe).__name__}")
    if RECIPES.get(recipe.name, recipe) != recipe:
        raise ValueError(f"recipe {recipe.name!r} is already another recipe")
    _check_relations(recipe, RECIPES)
    RECIPES[recipe.name] = recipe
    return recipe


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name``; an unknown name is refused in one line."""
    try:
        return RECIPES[name]
    except KeyError:
        raise ValueError(f"unknown recipe {name!r} (known: {', '.join(RECIPES)})") from None


def parse_recipe_names(values: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Recipe names from repeated and/or comma-separated flags, in order, each checked; a repeated
    name is refused."""
    names = [n.strip() for v in values for n in v.split(",") if n.strip()]
    for n in names:
        get_recipe(n)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"recipe {dup[0]!r} given twice")
    if not names:
        raise ValueError("no recipe given")
    return tuple(names)


def governed_mpc_fields() -> tuple[str, ...]:
    """The MPC settings some recipe sets: a data set must agree with its recipe on each of them."""
    return tuple(sorted({k for r in RECIPES.values() for k, _ in r.mpc}))


def check_dataset_recipe(manifest: Mapping[str, Any], recipe: Recipe, where: str | Path) -> None:
    """Refuse (one line) an expert data set whose manifest disagrees with ``recipe`` on a
    recipe-governed MPC setting (a setting the manifest does not record is the MPC's default, as for
    the sets made before it existed) or on a generation setting the recipe sets (its size)."""
    from expert.mpc import MPCConfig

    recorded = dict(manifest.get("mpc") or {})
    wanted, default = recipe.mpc_config(), MPCConfig()
    for k in governed_mpc_fields():
        have, want = recorded.get(k, getattr(default, k)), getattr(wanted, k)
        if have != want:
            raise ValueError(f"expert data set {where} does not belong to the recipe {recipe.name!r}: its MPC "
                             f"{k} is {have}, the recipe's is {want}")
    for k, want in recipe.dataset:
        have = manifest.get(DATASET_SETTINGS[k])
        if have != want:
            raise ValueError(f"expert data set {where} does not belong to the recipe {recipe.name!r}: its "
                             f"{DATASET_SETTINGS[k]} is {have}, the recipe's is {want}")


def check_edge_dataset(manifest: Mapping[str, Any], where: str | Path) -> None:
    """Refuse (one line) an edge data set (``"edge-draws"``) not drawn inside the evaluation region:
    its manifest's ``max_initial_error`` must be :data:`EDGE_MAX_INITIAL_ERROR`."""
    have = manifest.get("max_initial_error")
    if have != EDGE_MAX_INITIAL_ERROR:
        raise ValueError(f"expert data set {where} is no edge data set: its max_initial_error is {have}, "
                         f"the edge rule's is {EDGE_MAX_INITIAL_ERROR:g}")


def record_recipe(policy: Any, recipe: Recipe) -> None:
    """Write the recipe's name into a trained policy's hyperparameters (kept in its checkpoint);
    nothing for the paper's recipe, so its checkpoints are those of a run without recipes."""
    if not recipe.is_paper:
        policy.hyperparameters["recipe"] = recipe.name
