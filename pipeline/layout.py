"""The run folder's layout: the one place that knows where every stage's outputs are.

A run folder holds one sub-folder per stage (``RUN/<stage>/``, its ``_stage.json``
marker inside) plus the run's ``manifest.json`` and ``stages.json``, and the report
stage's ``report.md`` / ``report.html`` at the top. Each stage's outputs are a small
class below; a stage reaches another stage's outputs only through
:meth:`pipeline.stages.StageContext.read`, which checks that it declared the read.

The derived views every stage needs (the flights, the block split, the test queries,
the prediction files of the finished planning stages) live here too, so no module of
``pipeline/`` imports another to find them.
"""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scenes.io import read_json, safe_filename

if TYPE_CHECKING:
    from scenes.flight import FlightData
    from scenes.frames import PlanningQuery

MARKER = "_stage.json"


class StageStatus(StrEnum):
    """A stage's status: in its marker (``RUNNING``, ``DONE``, ``FAILED``) and in a run's
    outcomes (also ``SKIPPED``, ``NOT_RUN`` after a failed input, ``PLANNED`` by ``--dry-run``)."""

    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    SKIPPED = "skipped"
    NOT_RUN = "not-run"
    PLANNED = "planned"


class StageOutputs:
    """The folder of one stage and its marker."""

    def __init__(self, root: Path, name: str) -> None:
        self.name = name
        self.dir = root / name

    @property
    def marker(self) -> Path:
        return self.dir / MARKER

    def info(self) -> dict[str, Any] | None:
        """The stage's marker (status, key, summary), or None when it never started."""
        if not self.marker.is_file():
            return None
        try:
            data = read_json(self.marker)
        except Exception:  # noqa: BLE001 -- a corrupt marker only means "not finished"
            return None
        return data if isinstance(data, dict) else None

    @property
    def done(self) -> bool:
        info = self.info()
        return info is not None and info.get("status") == StageStatus.DONE

    def summary(self) -> dict[str, Any]:
        info = self.info() or {}
        return dict(info.get("summary") or {}) if info.get("status") == StageStatus.DONE else {}


class DataOutputs(StageOutputs):
    """``data``: the flights (generated when synthetic) and ``flights.json`` (name -> folder)."""

    @property
    def flights_json(self) -> Path:
        return self.dir / "flights.json"

    def synthetic_dir(self, flight: str) -> Path:
        return self.dir / "flights" / flight

    def flight_dirs(self) -> dict[str, Path]:
        data = read_json(self.flights_json, "run flights (data stage)")
        return {k: Path(v) for k, v in data["flights"].items()}

    def flights(self) -> dict[str, FlightData]:
        """name -> :class:`scenes.flight.FlightData` (read once per stage: pass it around)."""
        from scenes.flight import read_flight

        return {name: read_flight(root) for name, root in self.flight_dirs().items()}


class SplitOutputs(StageOutputs):
    """``split``: the block split per flight and the PathGuide references of the test queries."""

    @property
    def splits_json(self) -> Path:
        return self.dir / "splits.json"

    @property
    def references(self) -> Path:
        return self.dir / "references_pathguide.jsonl"

    def splits(self) -> dict[str, dict[str, str]]:
        data: dict[str, dict[str, str]] = read_json(self.splits_json, "run split (split stage)")
        return data

    def test_queries(self, flights: dict[str, FlightData]) -> list[PlanningQuery]:
        """The planning queries of every flight's test frames (all PathGuide indices)."""
        splits = self.splits()
        out: list[PlanningQuery] = []
        for name, fd in flights.items():
            out += [q for q in fd.queries(splits[name]) if q.split == "test"]
        return out


class RegisterOutputs(StageOutputs):
    """``register``: ``<flight>/homographies.json`` per flight."""

    def flight_dir(self, flight: str) -> Path:
        return self.dir / flight


class TracksOutputs(StageOutputs):
    """``tracks``: executed tracks per flight and the test queries' executed references."""

    def flight_file(self, flight: str) -> Path:
        return self.dir / f"{flight}.jsonl"

    @property
    def references(self) -> Path:
        return self.dir / "references_executed.jsonl"


class ClosedLoopOutputs(StageOutputs):
    """``closed_loop``: every method's path executed in the sample world (one JSONL per flight)."""

    def flight_file(self, flight: str) -> Path:
        return self.dir / f"{flight}.jsonl"

    def files(self) -> list[Path]:
        return sorted(self.dir.glob("*.jsonl"))


class SegmentOutputs(StageOutputs):
    """``segment``: the trained model, its summary, and predictions per test frame."""

    @property
    def model_dir(self) -> Path:
        return self.dir / "model"

    @property
    def summary_json(self) -> Path:
        return self.dir / "segmentation_summary.json"

    @property
    def confusion_png(self) -> Path:
        return self.model_dir / "eval_test" / "confusion.png"

    def pred_dir(self, flight: str) -> Path:
        return self.dir / "pred" / flight

    def probs_dir(self, flight: str) -> Path:
        return self.pred_dir(flight) / "probs"

    def probs_file(self, flight: str, frame_id: str) -> Path:
        return self.probs_dir(flight) / f"{safe_filename(frame_id)}.npz"


class CostmapOutputs(StageOutputs):
    """``costmap``: ``<flight>/<frame_id>.npy`` (+ PNG) per frame."""

    def flight_dir(self, flight: str) -> Path:
        return self.dir / flight


class PlanOutputs(StageOutputs):
    """A planning stage: prediction files, listed in its marker's summary under ``outputs``."""

    def file(self, stem: str) -> Path:
        return self.dir / f"{stem}.jsonl"

    def outputs(self) -> list[Path]:
        """The prediction files the finished stage wrote (none when it has not finished)."""
        return [self.dir / p for p in self.summary().get("outputs", [])]

    def relative(self, paths: Iterable[Path]) -> list[str]:
        return [str(Path(p).relative_to(self.dir)) for p in paths]

    def prune(self, keep: Iterable[Path]) -> list[str]:
        """Delete prediction files of this stage that the current config does not produce
        (caches and lock files stay); returns the names deleted."""
        wanted = {Path(p).name for p in keep}
        gone = []
        for p in sorted(self.dir.glob("*.jsonl")):
            if p.name not in wanted and not p.name.endswith(".cache.jsonl"):
                p.unlink()
                gone.append(p.name)
        return gone


class ScoreOutputs(StageOutputs):
    """``score``: one score folder per reference kind (``pathguide``, ``executed``)."""

    def kind_dir(self, kind: str) -> Path:
        return self.dir / kind

    def per_query(self, kind: str) -> Path:
        return self.kind_dir(kind) / "per_query.csv"

    def manifest(self, kind: str) -> Path:
        return self.kind_dir(kind) / "manifest.json"


class ReportOutputs(StageOutputs):
    """``report``: tables and figures under ``report/``, the documents at the run's top."""

    @property
    def tables(self) -> Path:
        return self.dir / "tables"

    @property
    def figures(self) -> Path:
        return self.dir / "figures"

    @property
    def markdown(self) -> Path:
        return self.dir.parent / "report.md"

    @property
    def html(self) -> Path:
        return self.dir.parent / "report.html"


def planning_stages() -> list[str]:
    """``plan_<name>`` of every registered planner (:mod:`pipeline.planners`), in order."""
    from pipeline.planners.registry import planning_stages as names

    return names()


class RunLayout:
    """Every path of a run folder (see the module docstring). The planning stages are those of
    the registered planners, each a :class:`PlanOutputs` reached as ``layout.plan_<name>`` or
    ``layout.stage("plan_<name>")``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        r = self.root
        self.data = DataOutputs(r, "data")
        self.split = SplitOutputs(r, "split")
        self.register = RegisterOutputs(r, "register")
        self.tracks = TracksOutputs(r, "tracks")
        self.segment = SegmentOutputs(r, "segment")
        self.costmap = CostmapOutputs(r, "costmap")
        self.plans = {name: PlanOutputs(r, name) for name in planning_stages()}
        self.closed_loop = ClosedLoopOutputs(r, "closed_loop")
        self.score = ScoreOutputs(r, "score")
        self.report = ReportOutputs(r, "report")

    def __getattr__(self, name: str) -> PlanOutputs:
        plans = self.__dict__.get("plans", {})
        if name in plans:
            return plans[name]  # type: ignore[no-any-return]
        raise AttributeError(name)

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"

    @property
    def stages_json(self) -> Path:
        return self.root / "stages.json"

    def stage(self, name: str) -> StageOutputs:
        out = self.plans.get(name) if name in self.plans else getattr(self, name, None)
        if not isinstance(out, StageOutputs):
            raise KeyError(f"no stage {name!r} in the run layout")
        return out

    def stage_names(self) -> list[str]:
        """Every stage folder name, in the run's order."""
        out = []
        for v in vars(self).values():
            if isinstance(v, StageOutputs):
                out.append(v.name)
            elif isinstance(v, dict):
                out += [p.name for p in v.values() if isinstance(p, StageOutputs)]
        return out

    def owner(self, path: str | Path) -> str | None:
        """The stage whose outputs ``path`` is (None: the run's own files or outside the run)."""
        try:
            rel = Path(path).resolve().relative_to(self.root.resolve())
        except ValueError:
            return None
        if not rel.parts:
            return None
        top = rel.parts[0]
        if top.startswith(".") and top.endswith(".tmp"):  # scenes.io's atomic-write temporary
            top = top[1:].rsplit(".", 2)[0]
        if top in (self.report.markdown.name, self.report.html.name):
            return "report"
        return top if top in self.stage_names() else None
