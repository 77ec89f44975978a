"""The ``closed_loop`` stage: every method's path driven by the sample world's UGV.

For each flight with ground truth (the synthetic sample world; real flights have none and
are skipped with a line in the summary), every test query, every mode of
``closed_loop.modes`` and every method of ``closed_loop.methods`` (``auto``: the
physical-path table's rows: Human, SegFormer + A*, the classical medoid, classical UDAV at
its chosen tau, and each VLM family's rows when a backend made them), the method's
prediction is executed with :mod:`synthetic.closed_loop`.

**Replanning** uses the same method on the current view (:meth:`synthetic.closed_loop.
LoopWorld.view`):

* ``human``: a person redraws the route on the view, as the world's own operator does
  (the flight's ``operator`` style, its clearance; :func:`synthetic.annotator.draw_clear_guide`);
* ``astar``: grid A* (``planners.astar`` settings) on the view's cost map (``costs``);
* ``astar_medoid_k<K>`` / ``astar_udav_tau<t>``: the classical stochastic sampler with the
  medoid / UDAV at that tau (``planners.classical_udav`` settings) on the view's probabilities;
* a VLM family's ``_det`` / ``_medoid_k<K>`` / ``_udav_tau<t>``: the run's backend
  (``planners.vlm``, each sweep model) asked again on the view's picture (the world's colours
  with the agents, written to ``closed_loop/vlm/views/``; responses cached in
  ``closed_loop/vlm/``). With a backend the queries run in the driver (no forked workers).

The view's class probabilities (:class:`ViewPerception`): with ``segmentation.source:
predicted``, the segment stage's own predictions of the flight's test frames, mapped to the
ground through their true homographies and averaged where they overlap (no new inference;
ground none of them saw is unknown, uniform over the classes, which a planner avoids), with
the people and animals, who move, entered where they are at that moment as their class;
otherwise the true classes (what the LabelMe labels give a real run).

Outputs (``closed_loop/``): ``<flight>.jsonl``, one record per (query, method, mode):
status, reason, metrics, events, the driven track in the query frame's pixels (one point
per 0.5 s), whether UDAV reconsidered the query, a producer hash and the provenance. Records are appended
per query (fsync), so a killed stage resumes from the last finished query; the file is
rewritten in canonical order at the end.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from scenes.errors import ConfigError
from scenes.frames import PlanningQuery
from scenes.io import append_jsonl, iter_jsonl, repair_torn_tail, stable_hash, write_jsonl
from scenes.methods import Method, MethodKind, try_parse

VERSION = 1
TRACK_EVERY_S = 0.5


@dataclasses.dataclass(frozen=True)
class ClosedLoopStage:
    """``closed_loop``: execute every method's path with the sample world's UGV.

    ``modes``: ``open`` (the path planned once) and/or ``replan`` (the same method every
    ``replan_every_s`` s on the current view). ``methods``: ``auto`` or a list of method
    names. The other keys are :class:`synthetic.closed_loop.LoopConfig`'s.
    """

    enabled: bool = True
    modes: tuple[str, ...] = ("open", "replan")
    methods: Any = "auto"
    replan_every_s: float = 5.0
    goal_radius_m: float = 1.0
    timeout_factor: float = 3.0
    timeout_min_s: float = 20.0
    stuck_s: float = 6.0
    view_margin_m: float = 4.0
    safety: bool = True
    seed: int = 0
    workers: int = 2
    """Processes executing queries (results do not depend on it)."""
    max_queries: int | None = None
    """Drive only the first N test queries of each flight (a quick look); default all."""

    def __post_init__(self) -> None:
        from synthetic.closed_loop import MODES

        if not 1 <= self.workers <= 64:
            raise ConfigError(f"{self.workers!r} must be 1..64.", key="closed_loop.workers")
        if self.max_queries is not None and self.max_queries < 1:
            raise ConfigError(f"{self.max_queries!r} must be >= 1 (or null: every test query).",
                              key="closed_loop.max_queries")
        if not self.modes or any(m not in MODES for m in self.modes) or len(set(self.modes)) != len(self.modes):
            raise ConfigError(f"{list(self.modes)!r} must be distinct modes of {', '.join(MODES)}.",
                              key="closed_loop.modes", fix="modes: [open, replan]")
        if self.methods != "auto" and not (isinstance(self.methods, (list, tuple)) and self.methods
                                           and all(isinstance(m, str) for m in self.methods)):
            raise ConfigError(f"{self.methods!r} is not 'auto' or a list of method names.",
                              key="closed_loop.methods", fix="methods: auto, or e.g. [human, astar]")
        if not 0 <= self.seed <= 2**32 - 1:
            raise ConfigError(f"seed {self.seed} is out of range 0..{2**32 - 1}.", key="closed_loop.seed")
        try:
            self.loop("open")
        except ConfigError as err:
            raise ConfigError(err.message, key=f"closed_loop.{err.key}", fix=err.fix) from None

    def loop(self, mode: str) -> Any:
        """The :class:`synthetic.closed_loop.LoopConfig` of ``mode``: this section's fields of that name."""
        from synthetic.closed_loop import LoopConfig

        mine = {f.name for f in dataclasses.fields(self)}
        return LoopConfig(mode=mode, **{f.name: getattr(self, f.name) for f in dataclasses.fields(LoopConfig)
                                        if f.name in mine and f.name != "mode"})


# ----------------------------------------------------------------------------- perception
class ViewPerception:
    """(C, h, w) class probabilities of a view (module docstring).

    Args:
        world: the flight's world.
        n_classes: C, the cost table's classes (the world's class ids index them).
        world_probs: (C, H, W) the model's probabilities over the world mosaic, or None for
            the true classes.
    """

    def __init__(self, world: Any, n_classes: int, world_probs: NDArray[np.floating] | None = None) -> None:
        self.world, self.n, self.probs = world, n_classes, world_probs

    @property
    def source(self) -> str:
        return "true classes" if self.probs is None else "segmentation of the test frames, on the ground"

    def __call__(self, v: Any) -> NDArray[np.float64]:
        h, w = v.mask.shape
        eye = np.eye(self.n, dtype=np.float64)
        if self.probs is None:
            return np.ascontiguousarray(eye[v.mask].transpose(2, 0, 1))
        out = np.asarray(self.probs[:, v.y0:v.y0 + h, v.x0:v.x0 + w], dtype=np.float64)
        out = np.clip(out, 0.0, 1.0)  # float16 storage rounds a little past 1
        out /= np.maximum(out.sum(axis=0, keepdims=True), 1e-12)
        moved = v.mask != self.world.mask[v.y0:v.y0 + h, v.x0:v.x0 + w]  # people and animals now
        if moved.any():
            out = out.copy()
            out[:, moved] = eye[v.mask[moved]].T
        return out


def world_probabilities(segment: Any, world: Any, frame_ids: list[str]) -> NDArray[np.float16]:
    """The segment stage's predictions of the test frames ``frame_ids``, mapped to the ground
    through each frame's true homography and averaged where frames overlap: (C, H, W) float16
    over the world mosaic. Ground no test frame saw is unknown: uniform over the classes (so
    mostly lethal mass: a replanner plans on ground the model has seen). No new inference."""
    import cv2

    from baselines.segmentation.infer import load_probabilities

    h, w = world.mask.shape
    acc: NDArray[np.float32] | None = None
    seen = np.zeros((h, w), np.float32)
    for fid in frame_ids:
        probs, _ = load_probabilities(segment.probs_file(world.name, fid))
        H = world.truth.H_world_from_frame(fid)
        warp = [cv2.warpPerspective(np.ascontiguousarray(probs[c]), H, (w, h), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0) for c in range(len(probs))]
        ones = cv2.warpPerspective(np.ones(probs.shape[1:], np.float32), H, (w, h), flags=cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        if acc is None:
            acc = np.zeros((len(probs), h, w), np.float32)
        acc += np.stack(warp)
        seen += ones
    if acc is None:
        raise ValueError("no test frame to take the segmentation from")
    out = np.where(seen > 0, acc / np.maximum(seen, 1e-6), np.float32(1.0 / len(acc)))
    return out.astype(np.float16)


# ----------------------------------------------------------------------------- replanners
Replanner = Callable[[Any], tuple[NDArray[np.float64] | None, str]]


def _view_query(v: Any, query: PlanningQuery, tag: str) -> PlanningQuery:
    """The replanning problem on a view, as a planning query (its frame id names the view)."""
    return PlanningQuery(f"{query.query_id}~{tag}~{v.view_id}", query.flight,
                         f"{query.frame_id}~{tag}~{v.view_id}", query.index, v.start_xy, v.target_xy)


def human_replanner(world: Any, query: PlanningQuery, seed: int) -> Replanner:
    """The world's operator redraws the route on the view (their style and clearance)."""
    from synthetic.annotator import draw_clear_guide

    cfg = world.cfg
    clearance = max(cfg.guide_clearance_m, cfg.robot.body_radius_m + 0.35) / cfg.gsd_m

    def replan(v: Any) -> tuple[NDArray[np.float64] | None, str]:
        rng = np.random.default_rng(int(stable_hash("replan-human", seed, query.query_id, v.view_id)[:12], 16))
        guide = draw_clear_guide(v.mask, v.start_xy, v.target_xy, cfg.operator, rng, px_per_m=v.px_per_m,
                                 clearance_px=clearance)
        return np.asarray(guide, dtype=np.float64), ""
    return replan


def astar_replanner(perceive: ViewPerception, query: PlanningQuery, ccfg: Any, gsd_m: float | None,
                    connectivity: int) -> Replanner:
    """Grid A* on the view's cost map (the cost table and clearance of the run)."""
    from baselines.astar import prepare
    from baselines.astar_batch import PlanSettings, plan_query
    from costmaps.build import cost_from_probs

    settings = PlanSettings(connectivity=connectivity)

    def replan(v: Any) -> tuple[NDArray[np.float64] | None, str]:
        cost = cost_from_probs(perceive(v), ccfg, gsd_m=gsd_m).cost
        res, _ = plan_query(prepare(cost), _view_query(v, query, "astar"), settings)
        wp = res.waypoints()
        if wp is None:
            return None, f"{res.status}: {res.reason}"
        return np.asarray(wp.xy_px, dtype=np.float64), ""
    return replan


def udav_replanner(perceive: ViewPerception, query: PlanningQuery, method: str, ccfg: Any, scfg: Any,
                   ucfg: Any, gsd_m: float | None) -> Replanner:
    """The classical stochastic sampler on the view's probabilities, keeping ``method``'s
    record (the medoid, or UDAV at its tau)."""
    from baselines.stochastic import StochasticAStarSampler
    from vlm.runner import UdavPlanner
    from vlm.udav import VlmMode

    kind = Method.parse(method).kind
    mode = VlmMode.MEDOID if kind is MethodKind.MEDOID else VlmMode.UDAV

    def replan(v: Any) -> tuple[NDArray[np.float64] | None, str]:
        vq = _view_query(v, query, method)
        probs = perceive(v)
        sampler = StochasticAStarSampler(lambda _q: probs, ccfg, scfg, gsd_m=gsd_m,
                                         digest=lambda _q: vq.frame_id, name=Method.parse(method).family)
        return _route_of(UdavPlanner(sampler, mode, ucfg), vq, method)
    return replan


def _route_of(planner: Any, vq: PlanningQuery, method: str) -> tuple[NDArray[np.float64] | None, str]:
    """``method``'s route of a planner's records for the view query, or None and why."""
    rec = {r.method: r for r in planner.plan_batch([vq])}.get(method)
    if rec is None or rec.waypoints is None:
        return None, f"{rec.status}: {rec.reason}" if rec is not None else f"no {method} record"
    return np.asarray(rec.waypoints, dtype=np.float64), ""


def vlm_replanner(sampler: Any, ucfg: Any, query: PlanningQuery, method: str, views: Path) -> Replanner:
    """A VLM family's method (deterministic, medoid or UDAV at its tau) asked again on the
    view's picture, written to ``views/`` (the response cache keeps every answer)."""
    from scenes.images import write_rgb
    from scenes.io import safe_filename
    from vlm.runner import UdavPlanner
    from vlm.udav import VlmMode

    m = Method.parse(method)
    mode = {MethodKind.DET: VlmMode.DETERMINISTIC, MethodKind.MEDOID: VlmMode.MEDOID}.get(m.kind, VlmMode.UDAV)
    cfg = dataclasses.replace(ucfg, taus=(m.tau,)) if m.tau is not None else ucfg

    def replan(v: Any) -> tuple[NDArray[np.float64] | None, str]:
        path = views / f"{safe_filename(query.query_id)}_{method}_{v.view_id}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_rgb(path, np.clip(np.rint(v.rgb), 0, 255).astype(np.uint8))
        vq = dataclasses.replace(_view_query(v, query, method), image_path=path)
        return _route_of(UdavPlanner(sampler, mode, cfg), vq, method)
    return replan


def replannable(method: str, vlm_families: frozenset[str] = frozenset()) -> bool:
    """``method`` can plan on a view: human, the classical planners, and the VLM families whose
    backend this run has (``vlm_families``)."""
    m = try_parse(method)
    return m is not None and (m.kind is MethodKind.HUMAN or (
        m.family == "astar" and m.kind in (MethodKind.PLAN, MethodKind.MEDOID, MethodKind.UDAV))
        or (m.family in vlm_families and m.kind in (MethodKind.DET, MethodKind.MEDOID, MethodKind.UDAV)))


# ----------------------------------------------------------------------------- records
def execution_record(ex: Any, world: Any, query: PlanningQuery, method: str, mode: str, producer: str,
                     reconsidered: bool | None, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON record of one execution (module docstring): the track in the query frame's px."""
    from scenes.coords import apply_homography

    step = max(1, int(round(TRACK_EVERY_S / world.dt)))
    pts = ex.track[::step]
    if len(ex.track) and (len(ex.track) - 1) % step:
        pts = np.vstack([pts, ex.track[-1:]])
    H = world.truth.H_frame_from_world[query.frame_id]
    track = apply_homography(H, pts) if len(pts) else np.zeros((0, 2))
    return {"query_id": query.query_id, "flight": query.flight, "frame_id": query.frame_id,
            "index": query.index, "method": method, "mode": mode, "status": ex.status, "reason": ex.reason,
            "metrics": ex.metrics, "events": ex.events, "reconsidered": reconsidered,
            "track_px": np.round(track, 2).tolist(), "producer": {"hash": producer},
            "provenance": provenance or {}}


def read_executions(path: str | Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """The records of a flight's executions file; ``repair`` (the stage, its only writer) cuts
    a torn last line off first."""
    path = Path(path)
    if not path.is_file():
        return []
    if repair:
        repair_torn_tail(path)
    return [obj for _, obj in iter_jsonl(path, "closed-loop executions")]


# ----------------------------------------------------------------------------- one flight
@dataclasses.dataclass
class MethodInputs:
    """What a flight's executions need besides the world: per method the predictions by query,
    the run's cost and planner settings, and the view perception."""

    predictions: dict[str, dict[str, Any]]
    ccfg: Any
    scfg: Any
    ucfg_of: Callable[[str], Any]
    connectivity: int
    perceive: ViewPerception
    vlm: dict[str, tuple[Any, Any]] = dataclasses.field(default_factory=dict)
    """VLM family -> (sampler, its UdavConfig): the run's backend, for replanning."""
    views: Path | None = None
    """Where the VLM replanners write the views they are shown."""

    @property
    def vlm_families(self) -> frozenset[str]:
        return frozenset(self.vlm)


def replanner_for(method: str, world: Any, query: PlanningQuery, inputs: MethodInputs, seed: int) -> Replanner | None:
    m = Method.parse(method)
    gsd = world.cfg.gsd_m
    if m.kind is MethodKind.HUMAN:
        return human_replanner(world, query, seed)
    if m.family in inputs.vlm and inputs.views is not None:
        sampler, ucfg = inputs.vlm[m.family]
        return vlm_replanner(sampler, ucfg, query, method, inputs.views)
    if m.family != "astar":
        return None
    if m.kind is MethodKind.PLAN:
        return astar_replanner(inputs.perceive, query, inputs.ccfg, gsd, inputs.connectivity)
    if m.kind in (MethodKind.MEDOID, MethodKind.UDAV):
        return udav_replanner(inputs.perceive, query, method, inputs.ccfg, inputs.scfg, inputs.ucfg_of(method), gsd)
    return None


def execute_query(world: Any, query: PlanningQuery, frame_size: tuple[int, int], methods: list[str],
                  modes: tuple[str, ...], inputs: MethodInputs, st: ClosedLoopStage) -> list[dict[str, Any]]:
    """Every (method, mode) of one query, in that order, as records."""
    from synthetic.closed_loop import execute_path

    out = []
    for mode in modes:
        cfg = st.loop(mode)
        for method in methods:
            if mode == "replan" and not replannable(method, inputs.vlm_families):
                continue
            rec = inputs.predictions.get(method, {}).get(query.query_id)
            wp = None if rec is None or rec.waypoints is None else rec.waypoints
            why = "no prediction" if rec is None else f"the method gave no path ({rec.status}: {rec.reason})"
            replan = replanner_for(method, world, query, inputs, st.seed) if mode == "replan" else None
            ex = execute_path(world, query.frame_id, frame_size, wp, query.target_xy, cfg, key=query.query_id,
                              replan=replan, no_path_reason=why)
            producer = producer_of(world, cfg, method, rec)
            recon = None if rec is None else rec.extra.get("reconsidered")
            prov = {"prediction_producer": None if rec is None else rec.producer.get("hash"),
                    "world": world.name, "robot": dataclasses.asdict(world.robot),
                    "perception": inputs.perceive.source if mode == "replan" else None}
            out.append(execution_record(ex, world, query, method, mode, producer, recon, prov))
    return out


def producer_of(world: Any, cfg: Any, method: str, rec: Any) -> str:
    """What an execution depends on: the stage's code version, the loop settings, the world
    (its scene.json) and robot, the method and its prediction's producer hash."""
    return stable_hash("closed-loop", VERSION, dataclasses.asdict(cfg), dataclasses.asdict(world.robot),
                       world.signature, None if rec is None else rec.producer.get("hash"), method)


def loop_methods(st: ClosedLoopStage, present: set[str], headline: list[str]) -> list[str]:
    """``auto``: the headline rows present; a list: each must be present."""
    if st.methods == "auto":
        return [m for m in headline if m in present]
    missing = [m for m in st.methods if m not in present]
    if missing:
        raise ConfigError(f"method {missing[0]!r} has no predictions in this run.", key="closed_loop.methods",
                          fix=f"choose from {', '.join(sorted(present))}, or methods: auto")
    return list(st.methods)


@dataclasses.dataclass
class FlightJob:
    """One flight's executions: where they go, its world and inputs, its queries and methods."""

    path: Path
    world: Any
    queries: list[PlanningQuery]
    methods: list[str]
    inputs: MethodInputs
    frame_size: tuple[int, int]


_JOBS: dict[str, FlightJob] = {}
"""The jobs of a parallel run, set before the worker processes fork (they inherit them)."""


def _work(item: tuple[str, list[int]], st: ClosedLoopStage) -> list[tuple[int, list[dict[str, Any]]]]:
    """A worker: queries ``item[1]`` (indices) of flight ``item[0]``, returned to the driver."""
    job = _JOBS[item[0]]
    return [(i, execute_query(job.world, job.queries[i], job.frame_size, job.methods, st.modes, job.inputs, st))
            for i in item[1]]


def run_flights(jobs: dict[str, FlightJob], st: ClosedLoopStage, *, workers: int = 1,
                progress: Any = None) -> dict[str, list[dict[str, Any]]]:
    """Every flight's executions, each query's records appended to its flight's file as they
    come (a killed run resumes from the finished queries); the driver is the only writer.
    ``workers > 1`` executes queries in forked processes (each query's result does not depend
    on which process ran it: its noise is seeded by its id). Returns the records per flight,
    in query order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    done: dict[str, dict[int, list[dict[str, Any]]]] = {}
    pending: list[tuple[str, int]] = []
    for name, job in jobs.items():
        by_id: dict[str, list[dict[str, Any]]] = {}
        for r in read_executions(job.path, repair=True):
            by_id.setdefault(r["query_id"], []).append(r)
        pairs = [(m, mode) for mode in st.modes for m in job.methods
                 if mode == "open" or replannable(m, job.inputs.vlm_families)]
        done[name] = {}
        for i, q in enumerate(job.queries):
            recs = by_id.get(q.query_id)
            want = [(m, mode, producer_of(job.world, st.loop(mode), m, job.inputs.predictions.get(m, {}).get(q.query_id)))
                    for m, mode in pairs]
            if recs is not None and [(r["method"], r["mode"], r["producer"]["hash"]) for r in recs] == want:
                done[name][i] = recs
                if progress is not None:
                    progress.update(1)
            else:
                pending.append((name, i))

    def keep(name: str, i: int, recs: list[dict[str, Any]]) -> None:
        for r in recs:
            append_jsonl(jobs[name].path, r)
        done[name][i] = recs
        if progress is not None:
            progress.update(1)

    if any(job.inputs.vlm for job in jobs.values()):
        workers = 1  # a VLM backend (HTTP sessions, a model in memory) stays in the driver
    if workers <= 1 or len(pending) < 2:
        for name, i in pending:
            job = jobs[name]
            keep(name, i, execute_query(job.world, job.queries[i], job.frame_size, job.methods, st.modes,
                                        job.inputs, st))
    else:
        _JOBS.clear()
        _JOBS.update(jobs)
        size = max(1, len(pending) // (4 * workers))
        chunks: list[tuple[str, list[int]]] = []
        for name, i in pending:
            if chunks and chunks[-1][0] == name and len(chunks[-1][1]) < size:
                chunks[-1][1].append(i)
            else:
                chunks.append((name, [i]))
        try:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                for (name, _), res in zip(chunks, pool.map(_work, chunks, [st] * len(chunks)), strict=True):
                    for i, recs in res:
                        keep(name, i, recs)
        except BrokenProcessPool:
            raise RuntimeError("a closed-loop worker process died; the finished queries are kept, "
                               "rerun to resume (or set closed_loop.workers: 1)") from None
        finally:
            _JOBS.clear()
    return {name: [r for i in range(len(job.queries)) for r in done[name][i]] for name, job in jobs.items()}


def vlm_samplers(v: Any, out: Path) -> dict[str, tuple[Any, Any]]:
    """VLM family -> (sampler, UdavConfig) of the run's backend (``planners.vlm``; every model
    of a sweep), each with its own response cache in ``out/vlm/``; empty without a backend."""
    if v.backend == "none":
        return {}
    from pipeline.planners.vlm import _plan_config
    from vlm.plan import build_sampler, sweep_configs

    vcfg = _plan_config(v)
    runs = sweep_configs(vcfg, list(v.models)) if v.models else {None: vcfg}
    out_map: dict[str, tuple[Any, Any]] = {}
    for model, mcfg in runs.items():
        (out / "vlm").mkdir(parents=True, exist_ok=True)
        sampler = build_sampler(mcfg, out / "vlm" / f"{model or 'model'}.cache.jsonl")
        out_map[sampler.name] = (sampler, mcfg.udav)
    return out_map


def stage_closed_loop(ctx: Any) -> dict[str, Any]:
    """Execute every method's test predictions in each flight's world (module docstring)."""
    from baselines.stochastic import StochasticConfig
    from costmaps.config import cost_config_from_dict
    from eval.scoring import load_predictions
    from pipeline.planners.registry import test_queries
    from pipeline.report_stage import headline_methods
    from scenes.config import from_dict
    from synthetic.closed_loop import LoopWorld
    from synthetic.truth import has_ground_truth
    from vlm.udav import UdavConfig

    st: ClosedLoopStage = ctx.cfg.closed_loop
    flights, queries = test_queries(ctx)
    preds: dict[str, dict[str, Any]] = {}
    for p in load_predictions(ctx.prediction_files()):
        preds.setdefault(p.record.method, {})[p.record.query_id] = p.record
    methods = loop_methods(st, set(preds), headline_methods(ctx.cfg, set(preds), ctx))
    ccfg = cost_config_from_dict(dict(ctx.cfg.costs))
    cu = ctx.cfg.planners.classical_udav
    scfg = from_dict(StochasticConfig, dict(cu.sampler), prefix="planners.classical_udav.sampler.")

    def ucfg_of(method: str) -> Any:
        m = Method.parse(method)
        return UdavConfig(k=cu.k, k_ref=cu.k_ref, taus=(m.tau,) if m.tau is not None else (0.0,),
                          seed=ctx.cfg.seeds.sampling, n=scfg.n_waypoints)

    vlm = vlm_samplers(ctx.cfg.planners.vlm, ctx.out.dir) if "plan_vlm" in ctx.stage.soft_reads else {}
    segment = ctx.soft("segment") if "segment" in ctx.stage.soft_reads else None
    summary: dict[str, Any] = {"methods": methods, "modes": list(st.modes), "flights": {}}
    if st.max_queries is not None:
        summary["max_queries"] = st.max_queries
    skipped = [n for n, fd in flights.items() if not has_ground_truth(fd.root)]
    if skipped:
        summary["skipped"] = f"no ground truth (not a synthetic flight): {', '.join(skipped)}"
    if "replan" in st.modes and any(not replannable(m, frozenset(vlm)) for m in methods):
        summary["open_only"] = [m for m in methods if not replannable(m, frozenset(vlm))]
    todo = [q for q in queries if q.flight not in skipped]
    jobs: dict[str, FlightJob] = {}
    for name, fd in flights.items():
        qs = [q for q in todo if q.flight == name][:st.max_queries]
        if not qs:
            continue
        world = LoopWorld(fd.root)
        probs = (world_probabilities(segment, world, sorted({q.frame_id for q in qs}))
                 if segment is not None else None)
        perceive = ViewPerception(world, len(ccfg.classes), probs)
        inputs = MethodInputs(preds, ccfg, scfg, ucfg_of, ctx.cfg.planners.astar.connectivity, perceive,
                              vlm, ctx.out.dir / "vlm" / "views")
        frame = fd.sequence.frames[0]
        size = (frame.width, frame.height) if frame.width else (world.cfg.width, world.cfg.height)
        jobs[name] = FlightJob(ctx.out.flight_file(name), world, qs, methods, inputs, size)
    with tqdm(total=sum(len(j.queries) for j in jobs.values()), desc="closed loop", unit="query") as bar:
        results = run_flights(jobs, st, workers=st.workers, progress=bar)
    for name, recs in results.items():
        write_jsonl(jobs[name].path, recs)  # canonical order
        summary["flights"][name] = {"executions": len(recs), "perception": jobs[name].inputs.perceive.source,
                                    "reached": sum(1 for r in recs if r["status"] == "reached")}
    return summary


def success_share(recs: list[dict[str, Any]]) -> float:
    return float(np.mean([r["status"] == "reached" for r in recs])) if recs else math.nan
