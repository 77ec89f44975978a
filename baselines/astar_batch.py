"""Grid A* over many queries: a :class:`planning.protocol.Planner` and resumable batch planning.

:class:`GridAStarPlanner` plans a query on its frame's cost map (from a
:class:`CostmapSource`) and says, through ``fingerprint``, what its record depends on:
the A* settings and the digest of the cost-map file. :func:`plan_queries` writes the
records through the one planning loop (:func:`planning.log.plan_into_log`), so a rerun
keeps exactly the records whose fingerprint is current and redoes the rest.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.astar import N_WAYPOINTS, AStarResult, PreparedGrid, plan, prepare
from planning.log import PredictionLog, plan_into_log
from scenes.coords import xy_to_rc
from scenes.errors import DataFormatError, MissingFileError
from scenes.frames import PlanningQuery
from scenes.io import file_hash, stable_hash, to_jsonable
from scenes.methods import GRID_ASTAR, Method
from scenes.records import PredictionRecord, Status

COSTMAP_SUFFIXES = (".npy", ".tif", ".tiff")


@dataclass(frozen=True)
class PlanSettings:
    """A* settings of a batch run (all of them enter the fingerprint)."""

    connectivity: int = 8
    snap_radius: float = 5.0
    weight: float = 1.0
    coarse_factor: int | None = None
    shortcut: bool = False
    corner_cutting: bool = False
    n_waypoints: int = N_WAYPOINTS


@dataclass(frozen=True)
class PlanSummary:
    """What :func:`plan_queries` did: records planned now, kept from the file, and dropped
    as stale (made with another fingerprint, then replanned); statuses of all wanted records."""

    planned: int
    skipped: int
    status_counts: dict[str, int]
    stale: int = 0
    log: dict[str, Any] = field(default_factory=dict)


class CostmapSource:
    """The cost maps of one flight: ``folder/<frame_id>.{npy,tif,tiff}`` or one ``file`` for all.

    ``digest`` hashes the file a frame's plan reads (cached per file); ``grid`` loads and
    validates it once for all queries of the frame.
    """

    def __init__(self, folder: str | Path | None = None, file: str | Path | None = None) -> None:
        if (folder is None) == (file is None):
            raise ValueError("give exactly one of folder or file")
        self.folder = None if folder is None else Path(folder)
        self.file = None if file is None else Path(file)
        if self.file is not None and not self.file.is_file():
            raise MissingFileError(self.file, "cost map")
        if self.folder is not None and not self.folder.is_dir():
            raise MissingFileError(self.folder, "cost map folder", "run `udav costmap` first")
        self._digests: dict[Path, str] = {}
        self._grid: tuple[Path, PreparedGrid] | None = None

    def path(self, frame_id: str) -> Path | None:
        if self.file is not None:
            return self.file
        assert self.folder is not None
        for ext in COSTMAP_SUFFIXES:
            p = self.folder / f"{frame_id}{ext}"
            if p.is_file():
                return p
        return None

    def digest(self, frame_id: str) -> str:
        p = self.path(frame_id)
        if p is None:
            return "missing"
        if p not in self._digests:
            self._digests[p] = file_hash(p)
        return self._digests[p]

    def grid(self, frame_id: str) -> PreparedGrid | None:
        from costmaps.io import load_costmap

        p = self.path(frame_id)
        if p is None:
            return None
        if self._grid is None or self._grid[0] != p:
            self._grid = (p, prepare(load_costmap(p).cost))
        return self._grid[1]

    def where(self) -> str:
        return str(self.file if self.file is not None else self.folder)


def warmup(dtype: Any = np.float32, settings: PlanSettings | None = None) -> None:
    """Compile (or load from numba's cache) the kernels for ``dtype`` on a tiny grid."""
    s = settings or PlanSettings()
    tiny = np.ones((3, 3), dtype=dtype)
    plan(tiny, (0, 0), (2, 2), connectivity=s.connectivity, shortcut=s.shortcut,
         corner_cutting=s.corner_cutting)


def plan_query(grid: PreparedGrid, query: PlanningQuery, settings: PlanSettings) -> tuple[AStarResult, float]:
    """Plan one query on a prepared grid; (result, latency s)."""
    t0 = time.perf_counter()
    res = plan(grid, xy_to_rc(query.start_xy), xy_to_rc(query.target_xy),
               connectivity=settings.connectivity, snap_radius=settings.snap_radius,
               weight=settings.weight, corner_cutting=settings.corner_cutting,
               shortcut=settings.shortcut, coarse_factor=settings.coarse_factor,
               frame_id=query.frame_id)
    return res, time.perf_counter() - t0


class GridAStarPlanner:
    """Optimal grid A* as a :class:`planning.protocol.Planner` (one record per query).

    Args:
        costmaps: where each frame's cost map is.
        settings: A* settings.
        family: method family of the records (``astar``; see :mod:`scenes.methods`).
    """

    batch_size: int | None = None  # plan_into_log batches the queries of a frame: its cost map is read once

    def __init__(self, costmaps: CostmapSource, settings: PlanSettings | None = None,
                 family: str = GRID_ASTAR) -> None:
        self.costmaps = costmaps
        self.settings = settings or PlanSettings()
        self.method = str(Method.plan(family))
        self.name = family
        self._settings_hash = stable_hash("grid-astar", to_jsonable(self.settings))
        self._warm: set[Any] = set()

    def fingerprint(self, query: PlanningQuery) -> str:
        return stable_hash(self._settings_hash, self.costmaps.digest(query.frame_id))

    def expected(self, queries: Sequence[PlanningQuery]) -> dict[tuple[str, str], str]:
        return {(q.query_id, self.method): self.fingerprint(q) for q in queries}

    def plan_batch(self, queries: Sequence[PlanningQuery]) -> list[PredictionRecord]:
        return [self.plan(q) for q in queries]

    def producer(self, query: PlanningQuery) -> dict[str, Any]:
        return {"hash": self.fingerprint(query), "planner": "astar",
                "costmap_hash": self.costmaps.digest(query.frame_id),
                "settings": to_jsonable(self.settings)}

    def plan(self, query: PlanningQuery) -> PredictionRecord:
        producer = self.producer(query)
        grid = self.costmaps.grid(query.frame_id)
        if grid is None:
            return PredictionRecord(query.query_id, self.method, str(Status.FAILED),
                                    f"no cost map for frame {query.frame_id!r} in {self.costmaps.where()}",
                                    None, latency_s=0.0, producer=producer)
        if grid.cost.dtype not in self._warm:
            warmup(grid.cost.dtype, self.settings)  # keep JIT time out of latency_s
            self._warm.add(grid.cost.dtype)
        res, latency = plan_query(grid, query, self.settings)
        wp = res.waypoints(self.settings.n_waypoints)
        extra = {"cost": res.cost if res.ok else None, "expanded": res.expanded, "mode": res.mode,
                 "bound": res.bound, "bound_kind": res.bound_kind,
                 "start_snap_px": res.start_snap_px, "goal_snap_px": res.goal_snap_px}
        return PredictionRecord(query.query_id, self.method, str(res.status), res.reason,
                                None if wp is None else np.array(wp.xy_px), latency_s=latency,
                                producer=producer, extra=extra)


def frame_sizes(queries: Sequence[PlanningQuery]) -> dict[str, tuple[int, int]]:
    """frame id -> (height, width) of every query frame with an image (each file checked once)."""
    from ingest.validate import check_image_file

    firsts = {q.frame_id: q for q in queries if q.image_path is not None}
    return {fid: check_image_file(q.image_path) for fid, q in firsts.items() if q.image_path is not None}


def check_costmaps(planner: GridAStarPlanner, queries: Sequence[PlanningQuery],
                   frame_sizes: Mapping[str, tuple[int, int]] | None = None) -> None:
    """Before any record is written: every query frame's cost map loads and validates (no NaN,
    no negative cost) and, when the frames' sizes are known, has its frame's size (a 100x100
    map for a 480x270 frame would otherwise plan as "start_blocked"). Each map is read once
    more when planned; the second read comes from the page cache."""
    from costmaps.io import check_costmap_shape

    for fid in dict.fromkeys(q.frame_id for q in queries):
        grid = planner.costmaps.grid(fid)
        if grid is not None and frame_sizes is not None and fid in frame_sizes:
            path = planner.costmaps.path(fid)
            assert path is not None
            check_costmap_shape(path, grid.shape, frame_sizes[fid])


def plan_queries(planner: GridAStarPlanner, queries: Iterable[PlanningQuery], out: str | Path, *,
                 drop_unlisted: bool = False, progress: bool = True,
                 frame_sizes: Mapping[str, tuple[int, int]] | None = None) -> PlanSummary:
    """Plan every query into the predictions log ``out`` (resumable, see the module docstring).

    Records of ``out`` whose fingerprint is current are kept; stale ones are dropped and
    replanned. ``drop_unlisted`` also drops records of queries not given (a pipeline stage).
    Records are appended (and fsynced) once per frame. The cost maps are checked first
    (:func:`check_costmaps`), so a bad one stops the run before anything is written.
    """
    qs = list(queries)
    check_costmaps(planner, qs, frame_sizes)
    with PredictionLog(out) as log:
        res = plan_into_log(planner, qs, log, drop_unlisted=drop_unlisted, progress=progress)
    return PlanSummary(res.n_planned, res.n_skipped, res.status_counts.get(planner.method, {}),
                       res.n_stale, res.stats.as_dict())


def plan_flight(flight: Any, out: Any, settings: PlanSettings | None = None, *,
                costmap_dir: Any = None, costmap_file: Any = None, frames: Sequence[str] | None = None,
                family: str = GRID_ASTAR, queries: Sequence[PlanningQuery] | None = None,
                drop_unlisted: bool = False, progress: bool = True) -> PlanSummary:
    """Plan the queries of a flight (all, or those of ``frames``, or the given ``queries``) on
    their frames' cost maps; records go to the predictions log ``out``.

    Cost maps come from ``costmap_dir/<frame_id>.npy`` (or ``.tif``) or one ``costmap_file``
    for all queries. A query whose frame has no cost map gets a ``failed`` record saying so.
    """
    from scenes.flight import read_flight

    if queries is None:
        fd = read_flight(flight)
        queries = fd.queries()
        if frames is not None:
            wanted = set(frames)
            unknown = wanted - set(fd.frame_ids)
            if unknown:
                raise DataFormatError(f"frames {sorted(unknown)} are not in flight {fd.name!r}.",
                                      path=fd.root, fix="give frame ids listed in frames.csv")
            queries = [q for q in queries if q.frame_id in wanted]
    planner = GridAStarPlanner(CostmapSource(costmap_dir, costmap_file), settings, family)
    return plan_queries(planner, queries, out, drop_unlisted=drop_unlisted, progress=progress,
                        frame_sizes=frame_sizes(queries))
