"""`udav bench closedloop`: the closed-loop table over many generated worlds of every terrain.

``N`` worlds, the i-th of terrain kind ``KINDS[i % len(KINDS)]`` (:mod:`synthetic.terrains`)
and seed ``seed + i``, are generated into ``OUT/worlds/``. On each, every PathGuide of
every planning frame is a query, planned by

* **Human PathGuide**: the query's own PathGuide;
* **A\\***: grid A* on the frame's expected-cost map;
* **Classical medoid** (K = 5) and **Classical UDAV** (K_ref = 5): the stochastic A* sampler,
  with tau the median of the world's medoid u_max to two decimals (queries whose u_max lies
  above it are reconsidered: about half, more where the rounding or ties fall below);

and executed open loop and replanning (:mod:`pipeline.closed_loop`). There is no trained
segmentation model here (one per world would dominate the time): the planners see the true
classes softened at their edges, each class's indicator blurred with a Gaussian of
``edge_sigma_m`` (0.4 m) and renormalised, a stand-in for a model that is unsure at
boundaries and what gives the stochastic sampler something to disagree about. The rows are
therefore planners on near-perfect perception; `udav run` (the demo) has the SegFormer rows.

Worlds run in ``workers`` processes (one world each; a world's results do not depend on
which process ran it). Writes ``OUT/executions/<world>.jsonl`` (the stage's record format),
``OUT/closedloop.{csv,md,tex,json}`` (rows per terrain kind and Combined) and
``OUT/manifest.json``; a rerun reuses the worlds and executions already written.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scenes.io import write_json

KINDS = ("meadow", "rocky", "forest", "riverbed", "farm", "park")


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    worlds: int = 12
    seed: int = 0
    n_frames: int = 32
    annotate_every: int = 4
    lookahead_s: float = 10.0
    k: int = 5
    k_ref: int = 5
    edge_sigma_m: float = 0.4
    modes: tuple[str, ...] = ("open", "replan")
    workers: int = 2
    tiny: bool = False
    """480x270 worlds at twice the gsd (:meth:`SyntheticConfig.tiny`): a smoke test."""


def soft_probs(mask: NDArray[np.uint8], n_classes: int, sigma_px: float) -> NDArray[np.float32]:
    """(C, H, W) the true classes with their edges blurred (module docstring)."""
    import cv2

    out = np.empty((n_classes, *mask.shape), np.float32)
    for c in range(n_classes):
        out[c] = cv2.GaussianBlur((mask == c).astype(np.float32), (0, 0), sigma_px)
    out /= np.maximum(out.sum(axis=0, keepdims=True), 1e-6)
    return out


def world_config(i: int, s: BenchSettings) -> Any:
    from synthetic import SyntheticConfig
    from synthetic.terrains import terrain_config

    kind = KINDS[i % len(KINDS)]
    seed = s.seed + i
    if s.tiny:
        base = SyntheticConfig.tiny(seed=seed, n_frames=s.n_frames, annotate_every=s.annotate_every,
                                    name=f"{kind}-s{seed}")
    else:
        base = SyntheticConfig(seed=seed, n_frames=s.n_frames, annotate_every=s.annotate_every,
                               lookahead_s=s.lookahead_s, name=f"{kind}-s{seed}")
    return terrain_config(kind, base)


def _plans(fd: Any, truth_root: Path, s: BenchSettings, ccfg: Any, n: int) -> tuple[dict[str, dict[str, Any]], Any, Any]:
    """(method -> query id -> PredictionRecord, sampler settings, the UdavConfig of the chosen tau)."""
    import cv2

    from baselines.astar import prepare
    from baselines.astar_batch import PlanSettings, plan_query
    from baselines.stochastic import StochasticAStarSampler, StochasticConfig
    from costmaps.build import cost_from_probs
    from scenes.records import PredictionRecord, Status
    from vlm.runner import UdavPlanner
    from vlm.udav import UdavConfig

    queries = fd.queries({f: "test" for f in fd.pathguides})
    assert fd.gsd_m is not None  # a generated flight has its gsd
    sigma = s.edge_sigma_m / fd.gsd_m
    probs = {}
    for f in {q.frame_id for q in queries}:
        mask = cv2.imread(str(truth_root / "masks" / f"{f}.png"), cv2.IMREAD_UNCHANGED)
        probs[f] = soft_probs(np.asarray(mask, np.uint8), n, sigma)
    preds: dict[str, dict[str, Any]] = {"human": {}, "astar": {}}
    for q in queries:
        preds["human"][q.query_id] = PredictionRecord(q.query_id, "human", Status.OK, None, q.reference.xy_px,
                                                      producer={"hash": "pathguide"})
        res, _ = plan_query(prepare(cost_from_probs(probs[q.frame_id], ccfg, gsd_m=fd.gsd_m).cost), q, PlanSettings())
        wp = res.waypoints()
        preds["astar"][q.query_id] = PredictionRecord(
            q.query_id, "astar", Status.OK if wp is not None else res.status,
            None if wp is not None else res.reason, None if wp is None else wp.xy_px, producer={"hash": "astar"})
    scfg = StochasticConfig()
    sampler = StochasticAStarSampler(probs, ccfg, scfg, gsd_m=fd.gsd_m)
    med_cfg = UdavConfig(k=s.k, k_ref=s.k_ref, taus=(0.0,), seed=s.seed, n=scfg.n_waypoints)
    for r in UdavPlanner(sampler, "medoid", med_cfg).plan_batch(queries):
        preds.setdefault(r.method, {})[r.query_id] = r
    u = [r.u_max for r in preds[f"astar_medoid_k{s.k}"].values() if r.u_max is not None and np.isfinite(r.u_max)]
    tau = round(float(np.median(u)), 2) if u else 0.0
    ucfg = dataclasses.replace(med_cfg, taus=(tau,))
    for r in UdavPlanner(sampler, "udav", ucfg).plan_batch(queries):
        if r.method.startswith("astar_udav"):
            preds.setdefault(r.method, {})[r.query_id] = r
    return preds, scfg, ucfg


def _same_world(root: Path, cfg: Any) -> bool:
    """``root`` holds the world ``cfg`` makes (its scene.json records the same config)."""
    from scenes.io import read_json, to_jsonable
    from synthetic import GT_DIR

    path = root / GT_DIR / "scene.json"
    return path.is_file() and read_json(path, "synthetic scene").get("config") == to_jsonable(dataclasses.asdict(cfg))


def world_job(root: Path, s: BenchSettings, path: Path) -> Any:
    """The four methods planned on the world at ``root`` and what executing them needs: a
    :class:`pipeline.closed_loop.FlightJob` writing to ``path``."""
    from costmaps.config import CostConfig
    from pipeline.closed_loop import FlightJob, MethodInputs, ViewPerception
    from scenes.flight import read_flight
    from synthetic import GT_DIR
    from synthetic.closed_loop import LoopWorld

    fd = read_flight(root)
    ccfg = CostConfig()
    n = len(ccfg.classes)
    preds, scfg, ucfg = _plans(fd, root / GT_DIR, s, ccfg, n)
    world = LoopWorld(root)
    perceive = ViewPerception(world, n, soft_probs(world.mask, n, s.edge_sigma_m / world.cfg.gsd_m))
    methods = ["human", "astar", f"astar_medoid_k{s.k}", f"astar_udav_tau{ucfg.taus[0]:.2f}"]
    inputs = MethodInputs(preds, ccfg, scfg, lambda _m: ucfg, 8, perceive)
    queries = fd.queries({f: "test" for f in fd.pathguides})
    return FlightJob(path, world, queries, methods, inputs, (world.cfg.width, world.cfg.height))


def run_world(i: int, s: BenchSettings, out: str) -> dict[str, Any]:
    """Generate world ``i`` (unless written), plan and execute its queries; returns its summary."""
    from pipeline.closed_loop import ClosedLoopStage, run_flights
    from scenes.io import write_jsonl
    from scenes.methods import Method
    from synthetic import generate_flight

    t0 = time.perf_counter()
    cfg = world_config(i, s)
    root = Path(out) / "worlds" / cfg.flight_name
    if not _same_world(root, cfg):
        generate_flight(root, cfg)  # new, or made with other settings: (re)generated
    st = ClosedLoopStage(modes=s.modes, seed=s.seed, workers=1)
    job = world_job(root, s, Path(out) / "executions" / f"{cfg.flight_name}.jsonl")
    recs = run_flights({cfg.flight_name: job}, st)[cfg.flight_name]
    for r in recs:
        r["terrain"] = cfg.terrain
    write_jsonl(job.path, recs)
    return {"world": cfg.flight_name, "terrain": cfg.terrain, "queries": len(job.queries),
            "tau": Method.parse(job.methods[-1]).tau,
            "executions": len(recs), "seconds": round(time.perf_counter() - t0, 1)}


def run_bench(out: str | Path, s: BenchSettings, *, progress: bool = True) -> tuple[Any, list[dict[str, Any]]]:
    """Every world (``workers`` processes), then the table over all; returns (table, summaries)."""
    from tqdm import tqdm

    from eval.closed_loop import closedloop_table, context_lines, load_executions
    from scenes.manifest import build_manifest

    out = Path(out)
    (out / "executions").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    summaries: list[dict[str, Any]] = []
    bar = tqdm(total=s.worlds, desc="closed-loop worlds", unit="world", disable=not progress)
    if s.workers <= 1:
        for i in range(s.worlds):
            summaries.append(run_world(i, s, str(out)))
            bar.update(1)
    else:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ProcessPoolExecutor(max_workers=s.workers) as pool:
            futs = [pool.submit(run_world, i, s, str(out)) for i in range(s.worlds)]
            for f in futs:
                summaries.append(f.result())
                bar.update(1)
    bar.close()
    seconds = round(time.perf_counter() - t0, 1)
    manifest = build_manifest(dataclasses.asdict(s), seeds={"bench": s.seed},
                              model_ids={"perception": f"true classes, edges blurred {s.edge_sigma_m} m"},
                              extra={"command": "udav bench closedloop", "seconds": seconds, "worlds": summaries})
    write_json(out / "manifest.json", manifest)
    df, _ = load_executions([out / "executions"])
    terrain = {sm["world"]: sm["terrain"] for sm in summaries}
    df["dataset"] = df["dataset"].map(terrain)
    labels = {"human": "Human PathGuide", "astar": "A*", f"astar_medoid_k{s.k}": f"Classical medoid (K={s.k})"}
    for m in dict.fromkeys(df["method"]):
        if m.startswith("astar_udav"):
            labels[m] = "Classical UDAV (τ: median u_max)"
    df["method"] = df["method"].map(lambda m: "astar_udav" if m.startswith("astar_udav") else m)
    labels = {("astar_udav" if k.startswith("astar_udav") else k): v for k, v in labels.items()}
    table = closedloop_table(df, labels, context_lines([manifest]), seed=s.seed,
                             pairs={"astar_udav": f"astar_medoid_k{s.k}"})
    table = dataclasses.replace(table, notes=(f"{s.worlds} worlds of {', '.join(KINDS)} (seeds {s.seed}.."
                                              f"{s.seed + s.worlds - 1}), {len(df['query_id'].unique())} queries; "
                                              f"perception: the true classes with edges blurred {s.edge_sigma_m} m; "
                                              f"{seconds:.0f} s on {s.workers} worker(s).", *table.notes))
    table.write(out, "closedloop")
    return table, summaries
