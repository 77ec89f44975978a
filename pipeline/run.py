"""`udav run`: the whole comparison on one or more flights, as resumable stages.

Stages (each writes ``RUN/<stage>/``; see :mod:`pipeline.stages` for skip/redo rules):

1. ``data``        flights (generated when synthetic), block split, test queries, PathGuide references
2. ``register``    consecutive-frame homographies per flight (`registration`)
3. ``tracks``      executed UGV tracks of the test queries' forward routes (kind "executed")
4. ``segment``     SegFormer training on the non-test frames, prediction on the test frames
5. ``costmap``     cost maps with clearance from the predicted class probabilities
6. ``plan_astar``  human PathGuides and SegFormer + A* (one record per query and method)
7. ``plan_cudav``  classical UDAV: stochastic A* samples -> medoid -> uncertainty -> reconsideration
8. ``plan_vlm``    Qwen2.5-VL deterministic / medoid / UDAV (only with a VLM backend)
9. ``score``       every prediction against PathGuides and against executed tracks
10. ``report``     tables (CSV/Markdown/LaTeX/JSON), figures, report.md / report.html
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import RunConfig
from pipeline.stages import Stage, StageOutcome, run_stages
from scenes.errors import ConfigError, DataFormatError
from scenes.frames import PlanningQuery
from scenes.io import read_json, to_jsonable, write_json
from scenes.manifest import build_manifest

HUMAN = "human"
ASTAR = "astar"
CUDAV_NAME = "astar"  # sampler name of the stochastic A* sampler: "astar_medoid_k5", ...
CUDAV_PREFIX = "astar_udav"


def _flight_dirs(run_dir: Path) -> dict[str, Path]:
    data = read_json(run_dir / "data" / "flights.json")
    return {k: Path(v) for k, v in data["flights"].items()}


def _splits(run_dir: Path) -> dict[str, dict[str, str]]:
    return read_json(run_dir / "data" / "splits.json")


def flights_of(run_dir: Path) -> dict[str, Any]:
    """name -> :class:`scenes.flight.FlightData` of the run's flights (read once per stage)."""
    from scenes.flight import read_flight

    return {name: read_flight(root) for name, root in _flight_dirs(run_dir).items()}


def test_queries(run_dir: Path, flights: dict[str, Any] | None = None) -> list[PlanningQuery]:
    """The planning queries of every flight's test split (all PathGuide indices)."""
    splits = _splits(run_dir)
    out: list[PlanningQuery] = []
    for name, fd in (flights if flights is not None else flights_of(run_dir)).items():
        out += [q for q in fd.queries(splits[name]) if q.split == "test"]
    return out


# ----------------------------------------------------------------------------- stages
def stage_data(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from scenes.flight import read_flight
    from scenes.records import write_references
    from scenes.split import block_split
    from scenes.synthetic import SyntheticConfig, generate_flight

    flights: dict[str, str] = {}
    splits: dict[str, dict[str, str]] = {}
    refs = []
    summary: dict[str, Any] = {}
    for fl in cfg.flights:
        assert fl.name is not None
        if fl.synthetic is not None:
            from scenes.config import from_dict

            base = (SyntheticConfig.tiny(seed=fl.synthetic.seed) if fl.synthetic.tiny
                    else SyntheticConfig(seed=fl.synthetic.seed))
            opts = {**dataclasses.asdict(base), **fl.synthetic.options, "name": fl.name}
            scfg = from_dict(SyntheticConfig, opts, prefix=f"flights.{fl.name}.synthetic.options.")
            root = generate_flight(out / "flights" / fl.name, scfg, progress=True)
        else:
            assert fl.path is not None
            root = fl.path
        fd = read_flight(root)
        if fd.name != fl.name:
            raise ConfigError(f"flight folder {root} is named {fd.name!r} in flight.json but "
                              f"{fl.name!r} in the run config.", key="flights.name",
                              fix=f"set name: {fd.name} (query ids use the flight.json name)")
        annotated = [f for f in fd.frame_ids if f in fd.pathguides]
        if len(annotated) < 2:
            raise DataFormatError(f"flight {fl.name!r} has {len(annotated)} frame(s) with PathGuides; "
                                  "at least 2 are needed for a train/test split.", path=root,
                                  fix="annotate more frames in pathguides.json")
        split = block_split(annotated, n_test=fl.n_test_frames,
                            test_fraction=None if fl.n_test_frames is not None else fl.test_fraction,
                            block_size=cfg.split.block_size, seed=cfg.seeds.split,
                            val_fraction=cfg.split.val_fraction)
        flights[fl.name] = str(root)
        splits[fl.name] = split
        qs = [q for q in fd.queries(split) if q.split == "test"]
        test_ids = {q.query_id for q in qs}
        refs += [r for r in fd.references() if r.query_id in test_ids]
        n_test = sum(1 for v in split.values() if v == "test")
        summary[fl.name] = {"frames": len(fd.frame_ids), "annotated": len(annotated),
                            "test_frames": n_test, "test_queries": len(qs)}
    write_json(out / "flights.json", {"flights": flights})
    write_json(out / "splits.json", splits)
    write_references(out / "references_pathguide.jsonl", refs)
    return summary


def stage_register(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from registration.config import SequenceConfig
    from registration.stage import describe, register_folder
    from scenes.config import from_dict

    scfg = from_dict(SequenceConfig, cfg.registration, prefix="registration.")
    summary: dict[str, Any] = {}
    for name, root in _flight_dirs(run_dir).items():
        reg, _ = register_folder(root, out / name, scfg, progress=True)
        summary[name] = {"lines": describe(reg), **to_jsonable(reg.to_json()["summary"])}
    return summary


def stage_tracks(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from registration.stage import tracks_for
    from scenes.records import read_references, write_references

    test_ids = {q.query_id for q in test_queries(run_dir) if q.index == 1}
    all_refs = []
    summary: dict[str, Any] = {}
    for name, root in _flight_dirs(run_dir).items():
        results, path = tracks_for(root, run_dir / "register" / name, root, out / f"{name}.jsonl", index=1)
        refs = [r for r in read_references(path) if r.query_id in test_ids]
        all_refs += refs
        statuses: dict[str, int] = {}
        for q, t in results:
            if q.query_id in test_ids:
                statuses[str(t.status)] = statuses.get(str(t.status), 0) + 1
        summary[name] = {"test_tracks": len(refs), "status": statuses}
    if not all_refs:
        raise DataFormatError("no executed track could be recovered for any test query.",
                              fix="check ugv.csv / the LabelMe 'ugv' shapes and the registration")
    write_references(out / "references_executed.jsonl", all_refs)
    return summary


def _segmentation_config(cfg: RunConfig, run_dir: Path, out: Path) -> Any:
    from baselines.segmentation.config import FlightSpec, config_from_mapping

    seg = config_from_mapping(dict(cfg.segmentation.config), path=None)
    splits = _splits(run_dir)
    specs = []
    for name, root in _flight_dirs(run_dir).items():
        test = tuple(f for f, s in splits[name].items() if s == "test")
        val = tuple(f for f, s in splits[name].items() if s == "val")
        specs.append(FlightSpec(path=root, test_frames=test, val_frames=val or None))
    classes = cfg.classes if cfg.classes is not None else seg.data.classes
    data = dataclasses.replace(seg.data, flights=tuple(specs), classes=classes)
    train = dataclasses.replace(seg.train, seed=cfg.seeds.segmentation)
    return dataclasses.replace(seg, out_dir=out / "model", data=data, train=train)


def stage_segment(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from baselines.segmentation.checkpoint import load_segmenter
    from baselines.segmentation.infer import predict_images
    from baselines.segmentation.train import train_segmentation

    seg_cfg = _segmentation_config(cfg, run_dir, out)
    result, test_metrics = train_segmentation(seg_cfg, resume=True)
    loaded = load_segmenter(result.run_dir, "best")
    flights = flights_of(run_dir)
    needed = sorted({(q.flight, q.frame_id) for q in test_queries(run_dir, flights)})
    for name, fd in flights.items():
        items = [(fid, fd.sequence.frame(fid).load_rgb()) for fl, fid in needed if fl == name]
        predict_images(loaded.model, items, out / "pred" / name, loaded.class_map, loaded.infer,
                       window=loaded.crop_size, producer={"checkpoint": str(loaded.path)}, progress=True)
    summary = {"test_metrics": test_metrics, "best_epoch": result.best_epoch,
               "best_val_miou": result.best_val_miou, "epochs": result.epochs_done,
               "weights_init": to_jsonable(getattr(result, "weights_init", None))}
    write_json(out / "segmentation_summary.json", summary)
    return {"test_miou": None if test_metrics is None else test_metrics.get("miou"),
            "best_epoch": result.best_epoch}


def _cost_config(cfg: RunConfig) -> Any:
    from costmaps.config import cost_config_from_dict

    return cost_config_from_dict(dict(cfg.costs))


def _costmap_source(cfg: RunConfig) -> str:
    return "probs" if cfg.segmentation.enabled and cfg.segmentation.source == "predicted" else "labels"


def stage_costmap(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from costmaps.batch import build_costmaps

    ccfg = _cost_config(cfg)
    summary: dict[str, Any] = {}
    source = _costmap_source(cfg)
    for name, fd in flights_of(run_dir).items():
        root = fd.root
        if source == "probs":
            built = build_costmaps(out / name, ccfg, source="probs",
                                   inputs=run_dir / "segment" / "pred" / name / "probs",
                                   gsd_m=fd.gsd_m, formats=("npy", "png"), progress=True)
        else:
            built = build_costmaps(out / name, ccfg, source="labels", flight=root,
                                   formats=("npy", "png"), progress=True)
        summary[name] = {"costmaps": len(built), "source": source}
    return summary


def stage_plan_astar(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from baselines.astar import PlanSettings, plan_flight
    from scenes.records import PredictionRecord, read_predictions, write_predictions

    queries = test_queries(run_dir)
    summary: dict[str, Any] = {}
    if cfg.planners.human:
        recs = [PredictionRecord(q.query_id, HUMAN, "ok", None, np.asarray(q.reference.xy_px),
                                 producer={"hash": "pathguide", "source": "pathguides.json"})
                for q in queries if q.reference is not None]
        write_predictions(out / "human.jsonl", recs)
        summary[HUMAN] = len(recs)
    if cfg.planners.astar:
        settings = PlanSettings(connectivity=cfg.planners.astar_connectivity)
        path = out / "astar.jsonl"
        frames_by_flight: dict[str, set[str]] = {}
        for q in queries:
            frames_by_flight.setdefault(q.flight, set()).add(q.frame_id)
        for name, root in _flight_dirs(run_dir).items():
            if name not in frames_by_flight:
                continue
            plan_flight(root, out / f"astar_{name}.jsonl", settings, costmap_dir=run_dir / "costmap" / name,
                        frames=sorted(frames_by_flight[name]), method=ASTAR, progress=True)
        wanted = {q.query_id for q in queries}
        recs = [r for name in frames_by_flight for r in read_predictions(out / f"astar_{name}.jsonl")
                if r.query_id in wanted]
        write_predictions(path, recs)
        counts: dict[str, int] = {}
        for r in recs:
            counts[r.status] = counts.get(r.status, 0) + 1
        summary[ASTAR] = counts
    return summary


def stage_plan_cudav(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from baselines.segmentation.infer import load_probabilities, safe_name
    from baselines.stochastic import StochasticAStarSampler, StochasticConfig
    from scenes.config import from_dict
    from vlm.runner import plan_queries
    from vlm.udav import UdavConfig

    cu = cfg.planners.classical_udav
    flights = flights_of(run_dir)
    queries = test_queries(run_dir, flights)
    ccfg = _cost_config(cfg)
    summary: dict[str, Any] = {}
    scfg = from_dict(StochasticConfig, dict(cu.sampler), prefix="planners.classical_udav.sampler.")
    ucfg = UdavConfig(k=cu.k, k_ref=cu.k_ref, taus=tuple(cu.taus), seed=cfg.seeds.sampling,
                      udav_prefix=CUDAV_PREFIX)
    for name, fd in flights.items():
        qs = [q for q in queries if q.flight == name]
        if not qs:
            continue
        pred_dir = run_dir / "segment" / "pred" / name / "probs"

        def probs_of(q: PlanningQuery, _d: Path = pred_dir) -> np.ndarray:
            p, _names = load_probabilities(_d / f"{safe_name(q.frame_id)}.npz")
            return p

        sampler = StochasticAStarSampler(probs_of, ccfg, scfg, gsd_m=fd.gsd_m)
        sampler.name = CUDAV_NAME
        res = plan_queries(sampler, qs, out / f"cudav_{name}.jsonl", mode="udav", cfg=ucfg, progress=True)
        summary[name] = {"records": res.n_records, "skipped_queries": res.n_skipped,
                         "reconsidered": res.reconsidered}
    return summary


def stage_plan_vlm(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from scenes.config import from_dict
    from vlm.plan import PlanVlmConfig, plan_vlm

    v = cfg.planners.vlm
    vcfg = from_dict(PlanVlmConfig, {**v.config, "backend": v.backend}, prefix="planners.vlm.config.")
    queries = test_queries(run_dir)
    summary: dict[str, Any] = {}
    for mode in v.modes:
        res = plan_vlm(vcfg, queries, out / f"vlm_{mode}.jsonl", mode=mode, progress=True)  # type: ignore[arg-type]
        summary[mode] = {"records": res.n_records, "status": res.status_counts}
    return summary


def prediction_files(run_dir: Path) -> list[Path]:
    files: list[Path] = []
    for stage, pattern in (("plan_astar", "human.jsonl"), ("plan_astar", "astar.jsonl"),
                           ("plan_cudav", "cudav_*.jsonl"), ("plan_vlm", "vlm_*.jsonl")):
        marker = run_dir / stage / "_stage.json"
        if not marker.is_file() or read_json(marker).get("status") != "done":
            continue
        files += sorted((run_dir / stage).glob(pattern))
    return files


def stage_score(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from eval.outputs import write_score_dir
    from eval.scoring import ScoreConfig, load_predictions, score_records
    from scenes.records import read_references

    preds = load_predictions(prediction_files(run_dir))
    manifest = read_json(run_dir / "manifest.json")
    summary: dict[str, Any] = {}
    for kind, ref_path in (("pathguide", run_dir / "data" / "references_pathguide.jsonl"),
                           ("executed", run_dir / "tracks" / "references_executed.jsonl")):
        refs = read_references(ref_path)
        ids = {r.query_id for r in refs}
        sub = [p for p in preds if p.record.query_id in ids
               and not (kind == "pathguide" and p.record.method == HUMAN)]
        run = score_records(sub, refs, ScoreConfig(m=cfg.m, kind=kind))
        run = _with_traversability(cfg, run_dir, run, refs if kind == "pathguide" else None)
        write_score_dir(run, out / kind, manifest)
        summary[kind] = {"rows": len(run.per_query), "methods": sorted(run.per_query["method"].unique())}
    return summary


def _with_traversability(cfg: RunConfig, run_dir: Path, run: Any, refs: Any) -> Any:
    """Add collision / clearance / feasibility columns from the test frames' LabelMe masks."""
    from eval.traversability import TraversabilityConfig, with_traversability

    return with_traversability(run, flights=list(_flight_dirs(run_dir).values()),
                               cost_config=_cost_config(cfg),
                               config=TraversabilityConfig(robot_radius_m=cfg.robot_radius_m),
                               route_refs=refs, route_tol_px=None if refs is None else 10.0)


# ----------------------------------------------------------------------------- assembly
def _stage_params(cfg: RunConfig) -> dict[str, Any]:
    c = to_jsonable(cfg)
    return {
        "data": {"flights": c["flights"], "split": c["split"], "seed": cfg.seeds.split},
        "register": c["registration"],
        "tracks": {"v": 1},
        "segment": {"seg": c["segmentation"], "classes": c["classes"], "seed": cfg.seeds.segmentation},
        "costmap": {"costs": c["costs"], "source": _costmap_source(cfg)},
        "plan_astar": {"human": cfg.planners.human, "astar": cfg.planners.astar,
                       "conn": cfg.planners.astar_connectivity},
        "plan_cudav": {"cudav": c["planners"]["classical_udav"], "seed": cfg.seeds.sampling},
        "plan_vlm": {"vlm": c["planners"]["vlm"]},
        "score": {"m": cfg.m, "robot_radius_m": cfg.robot_radius_m, "costs": c["costs"]},
        "report": {"n": cfg.report_queries, "taus": c["planners"]["classical_udav"]["taus"], "v": 2},
    }


def build_stages(cfg: RunConfig, run_dir: Path) -> list[Stage]:
    from pipeline.report_stage import stage_report

    p = _stage_params(cfg)

    def bind(fn: Any) -> Any:
        return lambda out: fn(cfg, run_dir, out)

    stages = [
        Stage("data", (), p["data"], bind(stage_data), "flights, split, test queries"),
        Stage("register", ("data",), p["register"], bind(stage_register), "frame-to-frame homographies"),
        Stage("tracks", ("register",), p["tracks"], bind(stage_tracks), "executed UGV tracks"),
    ]
    plan_inputs: tuple[str, ...] = ("data",)
    if cfg.segmentation.enabled and cfg.segmentation.source == "predicted":
        stages.append(Stage("segment", ("data",), p["segment"], bind(stage_segment),
                            "train SegFormer, predict test frames"))
        plan_inputs = ("costmap",)
        stages.append(Stage("costmap", ("segment",), p["costmap"], bind(stage_costmap),
                            "cost maps from predicted probabilities"))
    else:
        stages.append(Stage("costmap", ("data",), p["costmap"], bind(stage_costmap),
                            "cost maps from the LabelMe annotations"))
        plan_inputs = ("costmap",)
    stages.append(Stage("plan_astar", plan_inputs, p["plan_astar"], bind(stage_plan_astar),
                        "human PathGuides and SegFormer + A*"))
    soft: list[str] = []
    if cfg.planners.classical_udav.enabled:
        if not (cfg.segmentation.enabled and cfg.segmentation.source == "predicted"):
            raise ConfigError("classical UDAV samples cost maps from segmentation probabilities.",
                              key="planners.classical_udav.enabled",
                              fix="enable segmentation (source: predicted) or set enabled: false")
        stages.append(Stage("plan_cudav", ("segment",), p["plan_cudav"], bind(stage_plan_cudav),
                            "classical UDAV (stochastic A*)"))
        soft.append("plan_cudav")
    if cfg.planners.vlm.backend != "none":
        stages.append(Stage("plan_vlm", ("data",), p["plan_vlm"], bind(stage_plan_vlm),
                            f"Qwen2.5-VL via {cfg.planners.vlm.backend}"))
        soft.append("plan_vlm")
    stages.append(Stage("score", ("tracks", "plan_astar"), p["score"], bind(stage_score),
                        "score against PathGuides and executed tracks", soft_inputs=tuple(soft)))
    stages.append(Stage("report", ("score",), p["report"], bind(stage_report),
                        "tables, figures, report", soft_inputs=("register", "segment", *soft)))
    return stages


def run(cfg: RunConfig, *, only: str | None = None, from_stage: str | None = None,
        dry_run: bool = False, log: Any = print) -> list[StageOutcome]:
    """Run (or explain with ``dry_run``) the stages of ``cfg`` in ``cfg.out_dir``."""
    run_dir = cfg.out_dir
    stages = build_stages(cfg, run_dir)
    if not dry_run:
        run_dir.mkdir(parents=True, exist_ok=True)
        manifest = build_manifest(cfg, seeds=to_jsonable(cfg.seeds), model_ids=_model_ids(cfg),
                                  extra={"run_name": cfg.name})
        write_json(run_dir / "manifest.json", manifest)
    outcomes = run_stages(run_dir, stages, only=only, from_stage=from_stage, dry_run=dry_run, log=log)
    if not dry_run:
        write_json(run_dir / "stages.json", [dataclasses.asdict(o) for o in outcomes])
    return outcomes


def _model_ids(cfg: RunConfig) -> dict[str, str]:
    seg = cfg.segmentation.config.get("model", {}) if cfg.segmentation.enabled else {}
    ids = {"segmentation": f"{seg.get('family', 'segformer')}-{seg.get('variant', 'b0')}"
                           f"{'@' + str(seg['pretrained']) if seg.get('pretrained') else ' (random init)'}"}
    v = cfg.planners.vlm
    if v.backend != "none":
        sect = v.config.get(v.backend, {})
        ids["vlm"] = str(sect.get("model") or sect.get("model_path") or "Qwen/Qwen2.5-VL-7B-Instruct")
    return ids
