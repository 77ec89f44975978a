"""`udav run`: the whole comparison on one or more flights, as resumable stages.

Stages (each writes ``RUN/<stage>/``; :mod:`pipeline.layout` names every path, and
:mod:`pipeline.stages` the skip/redo rules). Each stage declares below, once, the config
keys and the stages it reads; its key chains theirs. The planning stages come from the
planner registry (:mod:`pipeline.planners`), one per enabled planner.

1. ``data``        flights (generated when synthetic), ``flights.json``
2. ``split``       block split, test queries, PathGuide references
3. ``register``    consecutive-frame homographies per flight (`registration`)
4. ``tracks``      executed UGV tracks of the test queries' forward routes (kind "executed")
5. ``segment``     SegFormer training on the non-test frames, prediction on the test frames
6. ``costmap``     cost maps with clearance from the predicted class probabilities (or labels)
7. ``plan_human`` the human PathGuides as records (one per query)
8. ``plan_astar``  SegFormer + A* (one record per query)
9. ``plan_cudav``  classical UDAV: stochastic A* samples -> medoid -> uncertainty -> reconsideration
10. ``plan_vlm``   Qwen2.5-VL deterministic / medoid / UDAV (only with a VLM backend)
11. ``closed_loop`` every method's path driven by the sample world's UGV (open and replanning)
12. ``score``      every prediction against PathGuides and against executed tracks
13. ``report``     tables (CSV/Markdown/LaTeX/JSON), figures, report.md / report.html
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path
from typing import Any

from pipeline.config import RunConfig
from pipeline.guard import check_output
from pipeline.inputs import flight_signatures, local_inputs
from pipeline.layout import RunLayout
from pipeline.planners.registry import PlannerSpec, run_planner, specs, test_queries
from pipeline.planners.registry import model_ids as planner_model_ids
from pipeline.report_stage import stage_report
from pipeline.stages import WHOLE, Stage, StageContext, StageOutcome, outcomes_json, run_stages
from scenes.errors import ConfigError, DataFormatError
from scenes.io import to_jsonable, write_json
from scenes.locks import output_lock
from scenes.manifest import build_manifest
from scenes.methods import Method


# ----------------------------------------------------------------------------- data, split
def _generate_one(scfg: Any, out_dir: Path, progress: bool) -> str:
    """One synthetic flight into ``out_dir`` (a task: the driver puts it in the data folder)."""
    from synthetic import generate_flight

    generate_flight(out_dir, scfg, progress=progress)
    return str(scfg.name)


def stage_data(ctx: StageContext) -> dict[str, Any]:
    from ingest.validate import validate_flight
    from scenes.config import from_dict
    from scenes.flight import read_flight
    from synthetic import SyntheticConfig

    made = []
    for fl in ctx.cfg.flights:
        assert fl.name is not None
        if fl.synthetic is not None:
            base = (SyntheticConfig.tiny(seed=fl.synthetic.seed) if fl.synthetic.tiny
                    else SyntheticConfig(seed=fl.synthetic.seed))
            opts = {**dataclasses.asdict(base), **fl.synthetic.options, "name": fl.name}
            made.append(from_dict(SyntheticConfig, opts, prefix=f"flights.{fl.name}.synthetic.options."))
    ctx.executor.map_folders(_generate_one, made, [ctx.out.synthetic_dir(c.name) for c in made],
                             labels=[f"flight {c.name}" for c in made], desc="data")
    flights: dict[str, str] = {}
    summary: dict[str, Any] = {}
    for fl in ctx.cfg.flights:
        assert fl.name is not None
        root = ctx.out.synthetic_dir(fl.name) if fl.synthetic is not None else fl.path
        assert root is not None
        fd = read_flight(root)
        validate_flight(fd)  # real flights were checked with the cost table before the run
        if fd.name != fl.name:
            raise ConfigError(f"flight folder {root} is named {fd.name!r} in flight.json but "
                              f"{fl.name!r} in the run config.", key="flights.name",
                              fix=f"set name: {fd.name} (query ids use the flight.json name)")
        flights[fl.name] = str(root)
        summary[fl.name] = {"frames": len(fd.frame_ids),
                            "annotated": sum(1 for f in fd.frame_ids if f in fd.pathguides)}
    write_json(ctx.out.flights_json, {"flights": flights})
    return summary


def stage_split(ctx: StageContext) -> dict[str, Any]:
    from scenes.records import write_references
    from scenes.split import block_split

    flights = ctx.read("data").flights()
    entries = {fl.name: fl for fl in ctx.cfg.flights}
    splits: dict[str, dict[str, str]] = {}
    refs = []
    summary: dict[str, Any] = {}
    for name, fd in flights.items():
        fl = entries[name]
        annotated = [f for f in fd.frame_ids if f in fd.pathguides]
        if len(annotated) < 2:
            raise DataFormatError(f"flight {name!r} has {len(annotated)} frame(s) with PathGuides; "
                                  "at least 2 are needed for a train/test split.", path=fd.root,
                                  fix="annotate more frames in pathguides.json")
        split = block_split(annotated, n_test=fl.n_test_frames,
                            test_fraction=None if fl.n_test_frames is not None else fl.test_fraction,
                            block_size=ctx.cfg.split.block_size, seed=ctx.cfg.seeds.split,
                            val_fraction=ctx.cfg.split.val_fraction)
        splits[name] = split
        qs = [q for q in fd.queries(split) if q.split == "test"]
        ids = {q.query_id for q in qs}
        refs += [r for r in fd.references() if r.query_id in ids]
        summary[name] = {"test_frames": sum(1 for v in split.values() if v == "test"),
                         "val_frames": sum(1 for v in split.values() if v == "val"),
                         "test_queries": len(qs)}
    write_json(ctx.out.splits_json, splits)
    write_references(ctx.out.references, refs)
    return summary


# ----------------------------------------------------------------------------- register, tracks
def _register_one(item: tuple[Path, Any], out_dir: Path, progress: bool) -> dict[str, Any]:
    from registration.stage import describe, register_folder

    root, scfg = item
    reg, _ = register_folder(root, out_dir, scfg, progress=progress)
    return {"lines": describe(reg), **to_jsonable(reg.to_json()["summary"])}


def stage_register(ctx: StageContext) -> dict[str, Any]:
    from registration.config import SequenceConfig
    from scenes.config import from_dict

    scfg = from_dict(SequenceConfig, ctx.cfg.registration, prefix="registration.")
    dirs = ctx.read("data").flight_dirs()
    names = list(dirs)
    done = ctx.executor.map_folders(_register_one, [(dirs[n], scfg) for n in names],
                                    [ctx.out.flight_dir(n) for n in names],
                                    labels=[f"flight {n}" for n in names], desc="register")
    return dict(zip(names, done, strict=True))


def _tracks_one(item: tuple[Any, ...], out_dir: Path, progress: bool) -> dict[str, Any]:
    """One flight's executed tracks into ``out_dir/<flight>.jsonl`` (+ its status file)."""
    from registration.stage import tracks_for

    name, root, reg_dir, test_ids, ugv, localiser, track_cfg = item
    results, _, status = tracks_for(root, reg_dir, root, out_dir / f"{name}.jsonl", index=1,
                                    ugv=ugv, ugv_tracker=localiser, config=track_cfg)
    statuses = Counter(str(t.status) for q, t in results if q.query_id in test_ids)
    return {"status": dict(statuses), "entries": [e for e in status if e["query_id"] in test_ids],
            "ugv_source": status[0]["ugv_source"] if status else ugv}


def stage_tracks(ctx: StageContext) -> dict[str, Any]:
    from registration.tracks import TrackConfig
    from registration.ugv_tracker import UgvTrackerConfig
    from scenes.config import from_dict
    from scenes.records import read_references, write_references

    data, reg = ctx.read("data"), ctx.read("register")
    _, queries = test_queries(ctx)
    test_ids = {q.query_id for q in queries if q.index == 1}
    tcfg = ctx.cfg.tracks
    localiser = from_dict(UgvTrackerConfig, dict(tcfg.localiser), prefix="tracks.localiser.")
    track_cfg = TrackConfig(min_ok_share=tcfg.min_ok_share, max_gap_frames=tcfg.max_gap_frames)
    dirs = data.flight_dirs()
    names = list(dirs)
    items = [(n, dirs[n], reg.flight_dir(n), test_ids, tcfg.ugv, localiser, track_cfg) for n in names]
    done = ctx.executor.map_folders(_tracks_one, items, [ctx.out.dir] * len(names),
                                    labels=[f"flight {n}" for n in names], desc="tracks",
                                    keep=[(lambda rel, _n=n: rel.startswith(f"{_n}.jsonl")) for n in names])
    all_refs = []
    summary: dict[str, Any] = {}
    test_status: list[dict[str, Any]] = []
    for name, got in zip(names, done, strict=True):
        refs = [r for r in read_references(ctx.out.flight_file(name)) if r.query_id in test_ids]
        all_refs += refs
        test_status += got["entries"]
        summary[name] = {"test_tracks": len(refs), "status": got["status"], "ugv_source": got["ugv_source"]}
    if not all_refs:
        raise DataFormatError(f"no executed track could be recovered for any test query (tracks.ugv: {tcfg.ugv}).",
                              fix="check ugv.csv / the LabelMe 'ugv' shapes and the registration; with the UGV "
                                  "annotated in one frame, tracks.ugv: auto or track follows it")
    out = write_references(ctx.out.references, all_refs)
    write_json(Path(f"{out}.status.json"), test_status)  # `udav score` notes what was left out and why
    return summary


# ----------------------------------------------------------------------------- segment, costmap
def _segmentation_config(ctx: StageContext) -> Any:
    from baselines.segmentation.config import FlightSpec, config_from_mapping

    cfg = ctx.cfg
    seg = config_from_mapping(dict(cfg.segmentation.config), path=None)
    splits = ctx.read("split").splits()
    specs = []
    for name, root in ctx.read("data").flight_dirs().items():
        test = tuple(f for f, s in splits[name].items() if s == "test")
        val = tuple(f for f, s in splits[name].items() if s == "val")
        specs.append(FlightSpec(path=root, test_frames=test, val_frames=val or None))
    classes = cfg.classes if cfg.classes is not None else seg.data.classes
    data = dataclasses.replace(seg.data, flights=tuple(specs), classes=classes)
    train = dataclasses.replace(seg.train, seed=cfg.seeds.segmentation)
    return dataclasses.replace(seg, out_dir=ctx.out.model_dir, data=data, train=train)


_LOADED: dict[tuple[str, str, float], Any] = {}
"""Checkpoint (path, device, mtime) -> the loaded segmenter, once per process (the driver, or a Ray worker)."""


def _segmenter(run_dir: Path, device: str) -> Any:
    from baselines.segmentation.checkpoint import load_segmenter, resolve_checkpoint

    ckpt = resolve_checkpoint(run_dir, "best")
    key = (str(ckpt), device, max(p.stat().st_mtime for p in ckpt.iterdir()))
    if key not in _LOADED:
        _LOADED[key] = load_segmenter(run_dir, "best", device=device)
    return _LOADED[key]


def _predict_one(item: tuple[Path, list[Any], str, bool, int], out_dir: Path, progress: bool) -> int:
    """One flight's test frames through the trained segmenter into ``out_dir`` (on the task's GPU
    when it asked for one). On the CPU it uses the driver's torch thread count: convolutions
    sum in another order with another count (probabilities differ by ~1e-7, enough to move
    an A* tie), and a 1-CPU Ray task would otherwise get one thread."""
    import torch

    from baselines.segmentation.infer import predict_images

    run_dir, frames, checkpoint, gpu, threads = item
    device = "cuda" if gpu and torch.cuda.is_available() else "cpu"
    loaded = _segmenter(run_dir, device)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        predict_images(loaded.model, ((f.frame_id, f.load_rgb()) for f in frames), out_dir, loaded.class_map,
                       loaded.infer, window=loaded.crop_size, device=device, producer={"checkpoint": checkpoint},
                       progress=progress)
    finally:
        torch.set_num_threads(before)
    return len(frames)


def _train_one(seg_cfg: Any, out_dir: Path, progress: bool) -> dict[str, Any]:
    """The segmentation training (resumed from the checkpoints already in ``out_dir``)."""
    from baselines.segmentation.train import train_segmentation

    result, test_metrics = train_segmentation(dataclasses.replace(seg_cfg, out_dir=out_dir), resume=True)
    return {"test_metrics": test_metrics, "best_epoch": result.best_epoch,
            "best_val_miou": result.best_val_miou, "epochs": result.epochs_done,
            "weights_init": to_jsonable(getattr(result, "weights_init", None)),
            "run_dir": Path(result.run_dir).relative_to(out_dir).as_posix()}


def stage_segment(ctx: StageContext) -> dict[str, Any]:
    from baselines.segmentation.checkpoint import resolve_checkpoint

    seg_cfg = _segmentation_config(ctx)
    ex = ctx.executor
    train_gpus = ex.config.train_gpus if ex.config.train_gpus is not None else float(ex.gpus > 0)
    if train_gpus > 0:  # one job on a GPU of the cluster
        trained, = ex.map_folders(_train_one, [seg_cfg], [ctx.out.model_dir], labels=["training"],
                                  desc="train", gpus=train_gpus)
    else:  # one job on the driver's CPUs: a 1-CPU task would train with other float sums
        trained = _train_one(seg_cfg, ctx.out.model_dir, True)
    run_dir = ctx.out.model_dir / trained.pop("run_dir")
    test_metrics = trained["test_metrics"]
    checkpoint = str(resolve_checkpoint(run_dir, "best").relative_to(ctx.dir))  # the tasks load the model
    flights, queries = test_queries(ctx)
    needed = sorted({(q.flight, q.frame_id) for q in queries})
    names = [n for n in flights if any(fl == n for fl, _ in needed)]
    gpus = ctx.executor.config.task_gpus
    import torch

    items = [(run_dir, [flights[n].sequence.frame(fid) for fl, fid in needed if fl == n],
              checkpoint, gpus > 0, torch.get_num_threads()) for n in names]
    # a CPU task asks for the CPUs its threads use (at most a node's): equal floats, no oversubscription
    cpus = None if gpus > 0 else min(float(torch.get_num_threads()), ctx.executor.node_cpus)
    ctx.executor.map_folders(_predict_one, items, [ctx.out.pred_dir(n) for n in names],
                             labels=[f"flight {n}" for n in names], desc="segment", gpus=gpus, cpus=cpus)
    write_json(ctx.out.summary_json, trained)
    return {"test_miou": None if test_metrics is None else test_metrics.get("miou"),
            "best_epoch": trained["best_epoch"]}


def _cost_config(costs: dict[str, Any]) -> Any:
    from costmaps.config import cost_config_from_dict

    return cost_config_from_dict(dict(costs))


def uses_predicted_classes(cfg: Any) -> bool:
    """Cost maps (and classical UDAV) from the segmentation model's probabilities."""
    return bool(cfg.segmentation.enabled and cfg.segmentation.source == "predicted")


def _costmap_one(item: tuple[Any, ...], out_dir: Path, progress: bool) -> dict[str, Any]:
    from costmaps.batch import build_costmaps

    ccfg, predicted, probs_dir, gsd_m, root = item
    if predicted:
        built = build_costmaps(out_dir, ccfg, source="probs", inputs=probs_dir, gsd_m=gsd_m,
                               formats=("npy", "png"), progress=progress)
    else:
        built = build_costmaps(out_dir, ccfg, source="labels", flight=root, formats=("npy", "png"),
                               progress=progress)
    return {"costmaps": len(built), "source": "probs" if predicted else "labels"}


def stage_costmap(ctx: StageContext) -> dict[str, Any]:
    ccfg = _cost_config(ctx.cfg.costs)
    predicted = uses_predicted_classes(ctx.cfg)
    flights = ctx.read("data").flights()
    names = list(flights)
    items = [(ccfg, predicted, ctx.read("segment").probs_dir(n) if predicted else None, flights[n].gsd_m,
              flights[n].root) for n in names]
    done = ctx.executor.map_folders(_costmap_one, items, [ctx.out.flight_dir(n) for n in names],
                                    labels=[f"flight {n}" for n in names], desc="costmap")
    return dict(zip(names, done, strict=True))


# ----------------------------------------------------------------------------- score
def _fields_one(item: tuple[list[tuple[str, str]], Path, Any]) -> dict[Any, Any]:
    """One flight's traversability fields of the scored frames (a task: per-frame work)."""
    from eval.traversability import build_fields

    frames, root, ccfg = item
    return build_fields(frames, flights=[root], cost_config=ccfg)


def stage_score(ctx: StageContext) -> dict[str, Any]:
    from eval.outputs import write_score_dir
    from eval.scoring import ScoreConfig, load_predictions, references_note, score_records
    from eval.traversability import TraversabilityConfig, with_traversability
    from scenes.records import read_references

    preds = load_predictions(ctx.prediction_files())
    manifest = ctx.run_manifest
    dirs = ctx.read("data").flight_dirs()
    ccfg = _cost_config(ctx.cfg.costs)
    kinds = (("pathguide", ctx.read("split").references), ("executed", ctx.read("tracks").references))
    refs = {kind: read_references(path) for kind, path in kinds}
    frames = list(dict.fromkeys((r.flight, r.frame_id) for rs in refs.values() for r in rs))
    names = [n for n in dirs if any(f == n for f, _ in frames)]
    built: dict[Any, Any] = {}  # the per-frame part (masks, clearance fields), flight by flight
    for _, part in ctx.executor.map(_fields_one, [([k for k in frames if k[0] == n], dirs[n], ccfg) for n in names],
                                    labels=[f"flight {n}" for n in names], desc="score"):
        built.update(part)
    summary: dict[str, Any] = {}
    human = str(Method.human())
    for kind, ref_path in kinds:
        ids = {r.query_id for r in refs[kind]}
        sub = [p for p in preds if p.record.query_id in ids
               and not (kind == "pathguide" and p.record.method == human)]
        run = score_records(sub, refs[kind], ScoreConfig(m=ctx.cfg.m, kind=kind))
        note = references_note(ref_path)  # the test queries the tracks stage left out, and why
        if note:
            run = dataclasses.replace(run, notes=(*run.notes, note))
        route_refs = refs[kind] if kind == "pathguide" else None
        run = with_traversability(run, cost_config=ccfg,
                                  config=TraversabilityConfig(robot_radius_m=ctx.cfg.robot_radius_m),
                                  route_refs=route_refs, route_tol_px=None if route_refs is None else 10.0,
                                  built=built)
        write_score_dir(run, ctx.out.kind_dir(kind), manifest)
        summary[kind] = {"rows": len(run.per_query), "methods": sorted(run.per_query["method"].unique())}
    return summary


# ----------------------------------------------------------------------------- assembly
def planning_stage(spec: PlannerSpec, cfg: RunConfig) -> Stage:
    """The stage ``plan_<name>`` of a registered planner (its declared keys, reads and inputs)."""
    return Stage(spec.stage, lambda ctx: run_planner(spec, ctx), config=spec.config_keys(),
                 reads=spec.reads_of(cfg), fresh_on_change=False, version=spec.version,
                 external=None if spec.external is None else (lambda: spec.external(cfg)),  # type: ignore[misc]
                 description=spec.describe(cfg), settings=f"planners.{spec.section}")


def has_closed_loop_world(cfg: RunConfig) -> bool:
    """Some flight of ``cfg`` has a world to drive in: a synthetic entry, or a flight folder with
    the sample world's ``ground_truth/`` (real flights have none: no closed_loop stage)."""
    from synthetic.truth import has_ground_truth

    return any(fl.synthetic is not None or (fl.path is not None and has_ground_truth(fl.path))
               for fl in cfg.flights)


def build_stages(cfg: RunConfig) -> list[Stage]:
    """The stages of ``cfg``, each with its declared config keys and reads; one planning stage
    per enabled planner of the registry (:mod:`pipeline.planners`)."""
    predicted = uses_predicted_classes(cfg)
    stages = [
        Stage("data", stage_data, config=("flights",), external=lambda: flight_signatures(cfg),
              description="flights"),
        Stage("split", stage_split, config=("flights", "split", "seeds.split"), reads=("data",),
              description="block split, test queries"),
        Stage("register", stage_register, config=("registration",), reads=("data",),
              description="frame-to-frame homographies"),
        Stage("tracks", stage_tracks, config=("tracks",), reads=("data", "split", "register"),
              description="executed UGV tracks"),
    ]
    if predicted:
        seg_model = cfg.segmentation.config.get("model") or {}
        stages.append(Stage("segment", stage_segment,
                            config=("segmentation", "classes", "seeds.segmentation"),
                            external=lambda: local_inputs(cfg.classes, seg_model.get("pretrained")),
                            reads=("data", "split"), description="train SegFormer, predict test frames"))
        stages.append(Stage("costmap", stage_costmap,
                            config=("costs", "segmentation.enabled", "segmentation.source"),
                            reads=("data", "segment"), description="cost maps from predicted probabilities"))
    else:
        stages.append(Stage("costmap", stage_costmap,
                            config=("costs", "segmentation.enabled", "segmentation.source"),
                            reads=("data",), description="cost maps from the LabelMe annotations"))
    planners = [s for s in specs() if s.is_enabled(cfg)]
    stages += [planning_stage(s, cfg) for s in planners]
    hard = tuple(s.stage for s in planners if s.required)
    soft = tuple(s.stage for s in planners if not s.required)
    if cfg.closed_loop.enabled and has_closed_loop_world(cfg):
        from pipeline.closed_loop import stage_closed_loop

        stages.append(Stage("closed_loop", stage_closed_loop,
                            config=("closed_loop", "costs", "planners.astar", "planners.classical_udav",
                                    "planners.vlm", "seeds.sampling", "segmentation.enabled",
                                    "segmentation.source"),
                            reads=("data", "split", *hard),
                            soft_reads=(*soft, *(("segment",) if predicted else ())),
                            description="every method's path driven by the sample world's UGV"))
    stages.append(Stage("score", stage_score, config=(WHOLE,),
                        reads=("data", "split", "tracks", *hard), soft_reads=soft,
                        description="score against PathGuides and executed tracks"))
    report_soft = ("register", *(("segment",) if predicted else ()), "costmap", *soft,
                   *(("closed_loop",) if any(s.name == "closed_loop" for s in stages) else ()))
    stages.append(Stage("report", stage_report, config=(WHOLE,),
                        reads=("data", "split", "tracks", *hard, "score"), soft_reads=report_soft,
                        description="tables, figures, report"))
    return stages


def run(cfg: RunConfig, *, only: str | None = None, from_stage: str | None = None,
        dry_run: bool = False, log: Any = print) -> list[StageOutcome]:
    """Run (or explain with ``dry_run``) the stages of ``cfg`` in ``cfg.out_dir``."""
    layout = RunLayout(cfg.out_dir)
    check_output(layout.root, "dir", what="run folder")
    stages = build_stages(cfg)
    validate_inputs(cfg, log=log)
    if dry_run:
        return run_stages(layout, stages, cfg, only=only, from_stage=from_stage, dry_run=True, log=log)
    from pipeline.executor import open_executor

    executor = open_executor(cfg.executor)  # a Ray cluster that does not answer stops here, in one line
    layout.root.mkdir(parents=True, exist_ok=True)
    with output_lock(layout.root):
        manifest = build_manifest(cfg, seeds=to_jsonable(cfg.seeds), model_ids=model_ids(cfg),
                                  extra={"run_name": cfg.name})
        write_json(layout.manifest, manifest)
        try:
            outcomes = run_stages(layout, stages, cfg, only=only, from_stage=from_stage, log=log,
                                  executor=executor)
        finally:
            executor.close()
        write_json(layout.stages_json, outcomes_json(outcomes))
    return outcomes


def validate_inputs(cfg: RunConfig, *, log: Any = print) -> None:
    """Check every real flight before any stage runs (``--dry-run`` too): frames decodable and
    of one size matching flight.json, PathGuides and LabelMe shapes inside the image, every
    label a class of the cost table. The run config itself was checked when it was loaded.
    Synthetic flights are checked by the data stage that writes them."""
    from ingest.validate import validate_flight
    from scenes.flight import read_flight

    costs = _cost_config(cfg.costs)
    for fl in cfg.flights:
        if fl.path is None:
            continue
        rep = validate_flight(read_flight(fl.path), class_names=costs.classes,
                              label_mapping=costs.label_mapping, unknown_labels=costs.unknown_labels,
                              progress=True)
        h, w = rep.frame_size
        log(f"[ok  ] inputs       {fl.name}: {rep.n_frames} frames {w}x{h}, {rep.n_labels} label files, "
            f"{rep.n_pathguides} PathGuides")


def model_ids(cfg: RunConfig) -> dict[str, str]:
    seg = cfg.segmentation.config.get("model", {}) if cfg.segmentation.enabled else {}
    ids = {"segmentation": f"{seg.get('family', 'segformer')}-{seg.get('variant', 'b0')}"
                           f"{'@' + str(seg['pretrained']) if seg.get('pretrained') else ' (random init)'}"}
    return {**ids, **planner_model_ids(cfg)}
