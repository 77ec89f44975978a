"""The planner registry: one :class:`PlannerSpec` per planner family, and everything the run
derives from the specs.

A spec says, once, what the run needs to know about a planner: its name (the stage
``plan_<name>`` and the config section ``planners.<section>``), the typed settings of that
section, the config keys and stages it reads, how it plans (:attr:`PlannerSpec.jobs`: the
planners and queries of each predictions file, each a :class:`planning.log.BatchPlanner`
whose ``expected`` carries the fingerprints), its method families and their labels, and
whether its UDAV rows are swept over tau. From the registered specs come the run config's
``planners`` section (:func:`planners_type`), the planning stages and their layout entries
(:mod:`pipeline.run`, :mod:`pipeline.layout`), the model ids of the manifest, and the
report's rows, labels, tau and notes (:mod:`pipeline.report_stage`). Adding a planner is a
module with its spec plus one line in :mod:`pipeline.planners` (or :func:`register`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eval.labels import FamilyLabels
from planning.log import BatchPlanner
from scenes.errors import ConfigError
from scenes.frames import PlanningQuery


@dataclass(frozen=True)
class RemotePlanner:
    """How a remote executor builds a job's planner on a pool of actors, each holding one model
    (which the driver then never loads), and what the driver keeps for it.

    Attributes:
        build: (actor index, response cache) -> the planner; runs on the actor (the index binds
            an actor to one server of a list).
        actors: pool size.
        gpus: GPUs each actor requests.
        cache: the response cache file the driver owns (None: no cache); each actor starts from
            a copy and its new answers are added by the driver.
        describe: planner -> the manifest to write beside the file (runs on an actor).
        record: writes that manifest (runs on the driver).
    """

    build: Callable[[int, Any], BatchPlanner]
    actors: int = 1
    gpus: float = 0.0
    cache: Path | None = None
    describe: Callable[[Any], dict[str, Any]] | None = None
    record: Callable[[dict[str, Any]], None] | None = None


@dataclass(frozen=True)
class PlanJob:
    """One predictions file of a planning stage: ``planner`` over ``queries`` into
    ``<stage>/<stem>.jsonl``; ``key`` names it in the stage's summary. ``planner`` may be a
    factory of the file's path (a VLM runner keeps its response cache and manifest beside
    its file, and loads its model only when its turn comes). ``remote`` (a factory of the
    file's path too): how a Ray executor plans it on a pool of actors instead of as tasks."""

    planner: BatchPlanner | Callable[[Path], BatchPlanner]
    queries: Sequence[PlanningQuery]
    stem: str
    key: str
    remote: Callable[[Path], RemotePlanner] | None = None


@dataclass(frozen=True)
class ReportNote:
    """A box in the report (e.g. how to add the rows of a planner that is switched off)."""

    title: str
    paragraphs: tuple[str, ...]
    code: str | None = None


@dataclass(frozen=True)
class DerivedTau:
    """The tau a planning stage derived from the run's data (``tau: auto``): the value the
    report uses, and a paragraph saying how it and the sweep's grid came about."""

    tau: float
    note: str = ""


@dataclass(frozen=True)
class PlannerSpec:
    """Everything the run needs to know about one planner family (see the module docstring).

    Attributes:
        name: ``[a-z][a-z0-9]*``; the stage is ``plan_<name>``.
        settings: frozen dataclass of the config section; ``enabled`` (or :attr:`enabled`)
            says whether the run plans with it. A bare ``true``/``false`` in the YAML sets
            ``enabled`` alone.
        jobs: builds the planners of the stage from its context (``ctx.settings`` is the
            section); returns every job before any record is written, so a bad input stops
            the stage before it writes.
        section: the config key under ``planners`` (default ``name``).
        description: one line for ``udav run``'s log and the report; a callable of the
            settings when it depends on them.
        config: other run-config keys the stage reads (``costs``, ``seeds.sampling``).
        reads: the stages it reads (a callable of the run config when it depends on it).
        external: signatures of local inputs outside the run folder (model folders).
        families: method family -> its labels (:mod:`eval.labels`).
        swept: its UDAV records are swept over tau (the report draws the sweep).
        tau: the tau the report shows, from the settings and the swept taus.
        derived_tau: (settings, the finished stage's outputs) -> :class:`DerivedTau` when the
            stage derives its thresholds from the data (classical UDAV's ``taus: auto``);
            None otherwise. It comes before :attr:`tau`.
        audit: a finished predictions file -> warning lines for the run log and the stage
            summary's ``warnings`` (the VLM answer-frame check, :func:`vlm.plan.frame_warnings`).
        required: score and report need it (a failure stops them); otherwise it is a soft
            input they use when it finished.
        enabled: whether the section plans (default: its ``enabled`` field).
        check: refuses an impossible run config when it is loaded (one line naming the full
            key); it receives the whole run config.
        model_ids: entries of the manifest's ``model_ids``.
        note: a report box shown when it is disabled.
        legacy: old top-level ``planners.<key>`` -> key inside the section (read with a note).
        version: bump when the stage's code changes what it writes.
    """

    name: str
    settings: type
    jobs: Callable[[Any], Iterable[PlanJob]]
    section: str = ""
    description: str | Callable[[Any], str] = ""
    config: tuple[str, ...] = ()
    reads: tuple[str, ...] | Callable[[Any], tuple[str, ...]] = ("data", "split")
    external: Callable[[Any], list[Any]] | None = None
    families: Mapping[str, FamilyLabels] = field(default_factory=dict)
    swept: bool = False
    tau: Callable[[Any, list[float]], float | None] | None = None
    derived_tau: Callable[[Any, Any], DerivedTau | None] | None = None
    required: bool = False
    audit: Callable[[Path], list[str]] | None = None
    enabled: Callable[[Any], bool] | None = None
    check: Callable[[Any], None] | None = None
    model_ids: Callable[[Any], dict[str, str]] | None = None
    note: Callable[[Any], ReportNote | None] | None = None
    legacy: Mapping[str, str] = field(default_factory=dict)
    version: int = 1

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or not self.name.islower() or "_" in self.name:
            raise ValueError(f"planner name {self.name!r}: use lower-case letters and digits")
        if not self.section:
            object.__setattr__(self, "section", self.name)
        if not (dataclasses.is_dataclass(self.settings) and isinstance(self.settings, type)):
            raise TypeError(f"planner {self.name!r}: settings must be a dataclass type")

    @property
    def stage(self) -> str:
        return f"plan_{self.name}"

    def settings_of(self, cfg: Any) -> Any:
        """This planner's section of a run config (or of a stage's config view)."""
        return getattr(cfg.planners, self.section)

    def is_enabled(self, cfg: Any) -> bool:
        s = self.settings_of(cfg)
        return bool(self.enabled(s) if self.enabled is not None else getattr(s, "enabled", True))

    def describe(self, cfg: Any) -> str:
        d = self.description
        return d(self.settings_of(cfg)) if callable(d) else d

    def reads_of(self, cfg: Any) -> tuple[str, ...]:
        return tuple(self.reads(cfg) if callable(self.reads) else self.reads)

    def config_keys(self) -> tuple[str, ...]:
        return (f"planners.{self.section}", *self.config)


_SPECS: dict[str, PlannerSpec] = {}


def register(spec: PlannerSpec, *, replace: bool = False) -> PlannerSpec:
    """Add ``spec`` to the registry (the run's planners, in registration order)."""
    clash = [s for s in _SPECS.values() if s.name != spec.name and s.section == spec.section]
    if clash or (spec.name in _SPECS and not replace):
        raise ValueError(f"planner {spec.name!r} (section {spec.section!r}) is already registered")
    _SPECS[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    _SPECS.pop(name, None)


def specs() -> list[PlannerSpec]:
    """The registered planner specs, in registration order (the order of stages and rows)."""
    from pipeline import planners  # noqa: F401 -- registers the shipped planners

    return list(_SPECS.values())


def planning_stages() -> list[str]:
    return [s.stage for s in specs()]


def family_labels() -> dict[str, FamilyLabels]:
    """Labels of every registered family (the later registration wins a clash)."""
    out: dict[str, FamilyLabels] = {}
    for s in specs():
        out.update(s.families)
    return out


def spec_of_family(family: str) -> PlannerSpec | None:
    return next((s for s in reversed(specs()) if family in s.families), None)


def derived_tau(cfg: Any, family: str, outputs: Any) -> DerivedTau | None:
    """What ``family``'s planning stage derived from the data (see :attr:`PlannerSpec.derived_tau`),
    given that stage's finished outputs (None: not run, or not read)."""
    s = spec_of_family(family)
    if s is None or s.derived_tau is None or outputs is None:
        return None
    return s.derived_tau(s.settings_of(cfg), outputs)


def chosen_tau(cfg: Any, family: str, taus: list[float], outputs: Any = None) -> float | None:
    """The tau the report shows for ``family``: the one its stage derived from the data when
    the config says ``tau: auto`` (``outputs``: that stage's finished outputs), else its spec's
    (from the config), else the middle of the sweep."""
    if not taus:
        return None
    s = spec_of_family(family)
    found = derived_tau(cfg, family, outputs)
    if found is not None and found.tau in taus:
        return float(found.tau)
    if s is not None and s.tau is not None:
        tau = s.tau(s.settings_of(cfg), taus)
        if tau is not None:
            return float(tau)
    return taus[len(taus) // 2]


# ----------------------------------------------------------------------------- the config section
_TYPES: dict[tuple[Any, ...], type] = {}


def planners_type() -> type:
    """The dataclass of the run config's ``planners`` section: one field per registered spec."""
    ss = specs()
    key = tuple((s.section, s.settings) for s in ss)
    if key not in _TYPES:
        fields = [(s.section, s.settings, field(default_factory=s.settings)) for s in ss]
        _TYPES[key] = dataclasses.make_dataclass("Planners", fields, frozen=True)
    return _TYPES[key]


def planners_from_mapping(data: Any, path: str | Path | None = None) -> Any:
    """Build the ``planners`` section from its YAML mapping (bare booleans enable a section;
    old flat keys such as ``astar_connectivity`` go into their section)."""
    from scenes.config import from_dict

    tp = planners_type()
    if isinstance(data, tp):
        return data
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping, got {data!r}.", key="planners", path=path)
    ss = specs()
    out: dict[str, Any] = {}
    legacy = {old: (s.section, new) for s in ss for old, new in s.legacy.items()}
    for k, v in data.items():
        if k in legacy:
            sect, new = legacy[k]
            out.setdefault(sect, {})
            if isinstance(out[sect], dict):
                out[sect][new] = v
            continue
        if isinstance(v, bool):
            v = {"enabled": v}
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            v = {**out[k], **v}
        out[k] = v
    return from_dict(tp, out, path=path, prefix="planners.")


def check_run_config(cfg: Any, path: str | Path | None = None) -> None:
    """Each enabled planner's own checks of a loaded run config (one line naming the key)."""
    for s in specs():
        if s.check is not None and s.is_enabled(cfg):
            try:
                s.check(cfg)
            except ConfigError as err:
                raise ConfigError(err.message, path=err.path or path, key=err.key, fix=err.fix) from None


def run_planner(spec: PlannerSpec, ctx: Any) -> dict[str, Any]:
    """The body of every planning stage: build the spec's jobs (all checks first), fill each
    predictions file through :class:`planning.log.LogFill` (serially, or its query batches as
    tasks of the run's executor, the records coming back to this process, the only writer),
    delete files of this stage the config no longer produces, and return the stage summary
    (``outputs`` lists the files)."""
    from contextlib import ExitStack
    from functools import partial

    from planning.log import LogFill, PredictionLog, plan_into_log

    jobs = list(spec.jobs(ctx))
    executor = ctx.executor
    summary: dict[str, Any] = {}
    outputs = [ctx.out.file(job.stem) for job in jobs]
    with ExitStack() as stack:
        fills = []
        for job, path in zip(jobs, outputs, strict=True):
            log = stack.enter_context(PredictionLog(path))
            if executor.kind != "local" and job.remote is not None:  # a model per actor, file by file
                summary[job.key] = executor.plan_on_pool(job.remote(path), job.queries, log,
                                                         desc=spec.stage).brief()
                continue
            planner = job.planner if isinstance(job.planner, BatchPlanner) else job.planner(path)
            if executor.kind == "local":
                summary[job.key] = plan_into_log(planner, job.queries, log, drop_unlisted=True,
                                                 progress=True).brief()
                continue
            fills.append((job, LogFill(planner, job.queries, log, drop_unlisted=True)))
        items = [(j, chunk) for j, (_, fill) in enumerate(fills) for chunk in fill.chunks()]
        batches = executor.map(partial(_plan_chunk, [f.planner for _, f in fills]), items,
                               labels=[chunk_label(c) for _, c in items], desc=spec.stage) if items else ()
        for i, records in batches:
            fills[items[i][0]][1].accept(records)
        for job, fill in fills:
            summary[job.key] = fill.finish().brief()
    if spec.audit is not None:
        for path in outputs:
            summary.setdefault("warnings", []).extend(spec.audit(path))
    summary["removed"] = ctx.out.prune(outputs)
    summary["outputs"] = ctx.out.relative(outputs)
    return summary


def chunk_label(chunk: Sequence[PlanningQuery]) -> str:
    """How a failed batch of queries is named in the one-line error."""
    return f"flight {chunk[0].flight} frame {chunk[0].frame_id}"


def _plan_chunk(planners: Sequence[BatchPlanner], item: tuple[int, list[PlanningQuery]]) -> list[Any]:
    """One batch of one file's queries (a task of a remote executor)."""
    j, chunk = item
    return planners[j].plan_batch(chunk)


def test_queries(ctx: Any) -> tuple[dict[str, Any], list[PlanningQuery]]:
    """(flights, the test queries of every flight) of a stage that reads ``data`` and ``split``."""
    flights = ctx.read("data").flights()
    return flights, ctx.read("split").test_queries(flights)


def by_flight(queries: Iterable[PlanningQuery]) -> dict[str, list[PlanningQuery]]:
    out: dict[str, list[PlanningQuery]] = {}
    for q in queries:
        out.setdefault(q.flight, []).append(q)
    return out


def model_ids(cfg: Any) -> dict[str, str]:
    out: dict[str, str] = {}
    for s in specs():
        if s.model_ids is not None and s.is_enabled(cfg):
            out.update(s.model_ids(s.settings_of(cfg)))
    return out


__all__ = ["DerivedTau", "PlanJob", "PlannerSpec", "RemotePlanner", "ReportNote", "by_flight", "check_run_config", "chosen_tau",
           "derived_tau",
           "family_labels", "model_ids", "run_planner",
           "planners_from_mapping", "planners_type", "planning_stages", "register", "specs",
           "test_queries", "unregister"]
