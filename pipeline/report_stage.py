"""The ``report`` stage: the paper's tables and figures for this run, and the report.

Everything here is read from the run's own files through the stage context (score
folders, prediction files, stage markers, the manifest); the queries shown as overlays
are chosen by a rule (best, median and worst SegFormer + A* ADE against the executed
track), not by hand. Method names come from :mod:`scenes.methods`, their labels from
:mod:`eval.labels` with the registered planners' family labels. The report
is one small function per section, each returning its :class:`pipeline.report.Section`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eval.labels import file_stem, udav_label
from eval.labels import labels as method_labels
from pipeline.planners.registry import chosen_tau, derived_tau, family_labels, spec_of_family, specs
from pipeline.report import Section, Table, write_report
from pipeline.stages import StageContext
from scenes.methods import (
    GRID_ASTAR,
    Method,
    MethodKind,
    families,
    medoids,
    ordered,
    try_parse,
    udav_sweep,
)

HUMAN = str(Method.human())
ASTAR = str(Method.plan(GRID_ASTAR))


@dataclass
class ReportData:
    """What the sections share: the scores, their table contexts and where figures go."""

    ctx: StageContext
    pq_exec: pd.DataFrame
    pq_pg: pd.DataFrame
    ctx_exec: Any
    ctx_pg: Any
    trav_cols: list[str]
    written: dict[str, list[str]] = field(default_factory=lambda: {"tables": [], "figures": []})

    @property
    def tables_dir(self) -> Path:
        return Path(self.ctx.out.tables)

    @property
    def fig_dir(self) -> Path:
        return Path(self.ctx.out.figures)


def labels(names: set[str] | list[str]) -> dict[str, str]:
    """Row labels of ``names``, with the registered planners' family labels."""
    return method_labels(names, family_labels())


def stage_outputs_of(ctx: StageContext, family: str) -> Any:
    """The finished outputs of ``family``'s planning stage when this stage reads it (else None):
    where a stage that derives its tau from the data (``tau: auto``) keeps it."""
    spec = spec_of_family(family)
    if spec is None:
        return None
    if spec.stage in ctx.stage.reads:
        return ctx.read(spec.stage)
    return ctx.soft(spec.stage) if spec.stage in ctx.stage.soft_reads else None


def family_tau(ctx: StageContext, family: str, taus: list[float]) -> float | None:
    """The tau the report shows for ``family`` (:func:`pipeline.planners.registry.chosen_tau`)."""
    return chosen_tau(ctx.cfg, family, taus, stage_outputs_of(ctx, family))


def headline_methods(cfg: Any, methods: set[str], ctx: StageContext | None = None) -> list[str]:
    """The rows of the physical-path table: human, every single planner (grid A* first), and
    per stochastic family its deterministic, medoid and UDAV-at-the-chosen-tau rows (with
    ``ctx``, a tau the planning stage derived from the data counts)."""
    keep = [HUMAN] if HUMAN in methods else []
    keep += [n for n in ordered(methods) if (m := try_parse(n)) is not None and m.kind is MethodKind.PLAN]
    for fam in families(methods, MethodKind.MEDOID) + [f for f in families(methods, MethodKind.DET)
                                                      if f not in families(methods, MethodKind.MEDOID)]:
        det = str(Method.det(fam))
        keep += [det] if det in methods else []
        keep += medoids(methods, fam)
        sweep = udav_sweep(methods, fam)
        tau = chosen_tau(cfg, fam, list(sweep), None if ctx is None else stage_outputs_of(ctx, fam))
        if tau is not None and tau in sweep:
            keep.append(sweep[tau])
    return keep


def _table(tbl: Any) -> Table:
    return Table(tbl.title, tbl.to_frame(), " · ".join(tbl.notes), markdown=tbl.to_markdown(),
                 bold=frozenset(tbl.bold))


def _emit(d: ReportData, tbl: Any, stem: str) -> Table:
    """Write a paper table into ``report/tables`` (CSV, Markdown, LaTeX, JSON), note it, and
    return it as a report table."""
    tbl.write(d.tables_dir, stem)
    d.written["tables"].append(stem)
    return _table(tbl)


# ----------------------------------------------------------------------------- sections
def summary_section(d: ReportData) -> Section:
    ctx = d.ctx
    data = ctx.read("data").summary()
    split = ctx.read("split").summary()
    flights_txt = "; ".join(f"{n}: {s['frames']} frames, {s['annotated']} annotated, "
                            f"{split.get(n, {}).get('test_frames', 0)} test frames, "
                            f"{split.get(n, {}).get('test_queries', 0)} test queries" for n, s in data.items())
    rows = [{"stage": name, "status": info.get("status", "?"),
             "seconds": round(float(info.get("seconds", 0.0)), 1), "key": info.get("key", ""),
             "reason": info.get("reason", "")} for name, info in ctx.markers().items()]
    return Section("Run summary", [f"Run '{ctx.cfg.name}' in {ctx.out.markdown.parent}.", flights_txt,
                                   "Each stage's key hashes the config keys it reads and the keys of the "
                                   "stages it reads, so every number below comes from this config."],
                   [Table("Stages of this run", pd.DataFrame(rows))])


def planner_notes_section(d: ReportData) -> list[Section]:
    """A note for each planner switched off that says how to add its rows, and a failure box
    for each soft planning stage that failed (the other planners' results are complete)."""
    cfg, markers = d.ctx.cfg, d.ctx.markers()
    out = []
    for s in specs():
        if not s.is_enabled(cfg):
            note = s.note(s.settings_of(cfg)) if s.note is not None else None
            if note is not None:
                out.append(Section(note.title, list(note.paragraphs), code=note.code, kind="note"))
            continue
        info = markers.get(s.stage)
        if info is not None and info.get("status") == "failed":
            out.append(Section(f"{s.describe(cfg)} rows", [
                f"The {s.stage} stage failed: {info.get('reason')}. The other planners' results below are "
                "complete; fix it and rerun to add these rows."], kind="fail"))
    return out


def physical_section(d: ReportData) -> Section:
    from eval.tables import physical_table

    methods = set(d.pq_exec["method"].unique())
    keep = headline_methods(d.ctx.cfg, methods, d.ctx)
    sources = {m: lab for m, lab in labels(methods).items() if m in keep}
    phys = physical_table(d.pq_exec, sources, d.ctx_exec, pathguide=1,
                          extra=[c for c in d.trav_cols if c in d.pq_exec.columns])
    return Section("Comparison with the physically executed UGV trajectory", [
        "Each path source against the track the UGV drove, recovered by chaining the frame-to-frame "
        "homographies of the register stage (paper Table actual_ugv_comparison); PathGuide 1 queries of "
        "the test frames. Traversability columns use the test frames' LabelMe masks."],
        [_emit(d, phys, "actual_ugv_comparison")])


def _frame_diagonal(fd: Any) -> float:
    from ingest.validate import check_image_file

    h, w = check_image_file(fd.sequence.frame(fd.frame_ids[0]).path)
    return float(np.hypot(w, h))


def calibration_section(d: ReportData) -> Section | None:
    """Human PathGuide 1 vs the executed track in px and as % of the frame diagonal, per flight
    and combined, with the sample world's parameters that produce them."""
    from scenes.io import read_json

    pq = d.pq_exec
    human = pq[(pq["method"] == HUMAN) & pq["scored"].astype(bool)]
    if "pathguide" in human.columns:
        human = human[human["pathguide"] == 1]
    if not len(human):
        return None
    flights = d.ctx.read("data").flights()
    diag = {name: _frame_diagonal(fd) for name, fd in flights.items()}
    rows = []
    groups = [(str(n), g) for n, g in human.groupby("dataset")]
    if len(groups) > 1:
        groups.append(("Combined", human))
    for name, g in groups:
        dg = float(np.mean([diag[str(x)] for x in g["dataset"]]))
        row: dict[str, Any] = {"Dataset": name, "n": len(g)}
        for col, label in (("ade", "ADE"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff")):
            v = g[col].astype(float)
            row[f"{label} (px)"] = f"{v.mean():.1f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.1f}"
            row[f"{label} (% diag)"] = f"{100 * v.mean() / dg:.1f}"
        rows.append(row)
    params = []
    for name, fd in flights.items():
        scene = fd.root / "ground_truth" / "scene.json"
        if scene.is_file():
            c = read_json(scene).get("config", {})
            styles = ", ".join(f"{a['name']} (w {a['weight']}, clicks {a['click_spacing_m']} m, tremor "
                               f"{a['tremor_m']} m, corner cut {a['corner_cut']}, trail pref. "
                               f"{a['trail_preference']}, slop {a['endpoint_slop_m']} m, other side "
                               f"{a['other_side_prob']})" for a in c.get("annotators", []))
            r = c.get("robot", {})
            params.append(f"{name}: annotators {styles}; operator trail pref. "
                          f"{c.get('operator', {}).get('trail_preference')}; UGV cruise {c.get('ugv_speed_mps')} m/s "
                          f"(max {r.get('max_speed_mps')} m/s, {r.get('max_turn_rate_dps')} deg/s, look-ahead "
                          f"{r.get('lookahead_m')} m, lag {r.get('lag_s')} s, slip {r.get('slip')}); trail "
                          f"{c.get('trail_width_m')} m wide, bends {c.get('trail_meander_m')} m, "
                          f"{c.get('trail_obstacles_per_100m')} rocks per 100 m, {c.get('crossers')} crossers; "
                          f"horizon {c.get('lookahead_s')} s.")
    return Section("Calibration: how far people's PathGuide 1 lies from the driven track", [
        "The human PathGuide 1 against the executed track (the physical-path table's Human rows), "
        "in pixels and as a percentage of the frame diagonal. In the paper the human PathGuide is "
        "124 ± 64 px ADE, 42 ± 19 px Chamfer and 130 ± 33 px Hausdorff from the executed track.",
        *params], [Table("Human PathGuide 1 vs executed track", pd.DataFrame(rows))])


def track_truth_section(d: ReportData) -> Section | None:
    """The recovered executed tracks (registration + localisation) against the true ones, for
    the flights that carry ground truth (the synthetic sample world)."""
    from scenes.records import read_references
    from synthetic.truth import executed_track_errors, has_ground_truth, read_ground_truth

    flights = d.ctx.read("data").flights()
    refs = read_references(d.ctx.read("tracks").references)
    rows = []
    for name, fd in flights.items():
        if not has_ground_truth(fd.root):
            continue
        truth = read_ground_truth(fd.root)
        errs = [executed_track_errors(truth, r.frame_id, r.waypoints, r.extra.get("provenance", []))
                for r in refs if r.flight == name]
        if not errs:
            continue
        allv = np.concatenate(errs)
        per = np.array([e.mean() for e in errs])
        rows.append({"Dataset": name, "tracks": len(errs), "points": len(allv),
                     "median (px)": round(float(np.median(allv)), 3), "P90 (px)": round(float(np.percentile(allv, 90)), 3),
                     "max (px)": round(float(allv.max()), 3), "worst track mean (px)": round(float(per.max()), 3)})
    if not rows:
        return None
    sources = sorted({str(p.get("ugv_source")) for r in refs for p in r.extra.get("provenance", [])
                      if p.get("ugv_source")})
    how = {"track": "the localiser (`tracks.ugv: track`), seeded only from the first annotated frame's LabelMe "
                    "`ugv` shape and verified per frame (its `lost` frames are left out of the track)",
           "csv": "the flight's ugv.csv", "labelme": "the LabelMe `ugv` shapes",
           "template": "the older template tracker"}
    said = "; ".join(how.get(x, x) for x in sources) or "the tracks stage"
    return Section("Recovered executed track against the true one", [
        "Each point of a recovered executed track (chained registration plus localisation of the UGV) "
        "against the UGV's true position in the same frame, mapped with the true homographies: the error "
        f"behind the physical-path table's reference. The UGV's positions come from {said}."],
        [Table("Executed-track error", pd.DataFrame(rows))])


def planner_section(d: ReportData) -> Section:
    from eval.tables import planner_table

    methods = set(d.pq_pg["method"].unique())
    lab = labels(methods)
    taus = {name: tau for fam in families(methods, MethodKind.UDAV) for tau, name in udav_sweep(methods, fam).items()}
    planner = planner_table(d.pq_pg, lab, d.ctx_pg, taus=taus, extra=d.trav_cols)
    sec = Section("Planner comparison against the PathGuides", [
        "All test queries (PathGuides 1-5) against the human PathGuide; UDAV rows at each threshold of "
        "the sweep (one pass: reconsidered once above the smallest τ, Eq. selective_replanning)."],
        [_emit(d, planner, "main_planner_comparison")])
    curves: dict[str, pd.DataFrame] = {}
    baselines: dict[str, float] = {}
    chosen: dict[str, float] = {}
    for fam in families(methods, MethodKind.UDAV):
        sweep = udav_sweep(methods, fam)
        nominal = medoids(methods, fam)
        tau = family_tau(d.ctx, fam, list(sweep))
        found = derived_tau(d.ctx.cfg, fam, stage_outputs_of(d.ctx, fam))
        if found is not None and found.note:
            sec.paragraphs.append(found.note)
        if nominal and tau is not None:
            fams = family_labels()
            stem, label = file_stem(fam, fams), udav_label(fam, fams)
            got = _uncertainty_figures(d, sec, stem, label, nominal[0], sweep[min(sweep)], sorted(sweep), tau)
            if got is not None:
                curves[label], baselines[label], chosen[label] = got[0], got[1], tau
    if curves:
        _error_vs_reconsideration(d, sec, curves, baselines, chosen)
    return sec


def _error_vs_reconsideration(d: ReportData, sec: Section, curves: Mapping[str, pd.DataFrame],
                              baselines: Mapping[str, float], chosen: Mapping[str, float]) -> None:
    """The figure of mean ADE against the reconsidered share, every UDAV sweep on one plot; a
    flat sweep is named in the section too."""
    from eval.figures import plot_error_vs_reconsideration
    from eval.stats import is_flat_sweep
    from eval.tables import manifest_summary

    man = {k: v for k, v in d.ctx.run_manifest.items() if k != "created_utc"}  # same bytes on a rerun
    footer = " ".join(manifest_summary(man)[:2])
    p, cap = plot_error_vs_reconsideration(curves, d.fig_dir / "error_vs_reconsideration.png",
                                           baselines=baselines, chosen=chosen, footer=footer)
    sec.images.append((cap, p))
    for label, sweep in curves.items():
        if is_flat_sweep(sweep):
            sec.paragraphs.append(
                f"{label}: flat sweep: every tau reconsiders the same queries "
                f"({float(sweep['reconsider_pct'].iloc[0]):.1f}% at τ = "
                + ", ".join(f"{t:g}" for t in sweep["tau"]) + ") with the same errors; the taus lie where "
                "the u_max distribution gives them nothing to tell apart (taus: auto takes them from it).")


def traversability_section(d: ReportData) -> Section | None:
    from eval.tables import traversability_table

    if not d.trav_cols:
        return None
    trav = traversability_table(d.pq_pg, d.ctx_pg, methods=labels(set(d.pq_pg["method"].unique())))
    return Section("Traversability and safety", [
        "Collision share of path length over lethal classes, clearance to the nearest lethal pixel, "
        "and feasibility (no collision, clearance above the robot's inscribed radius), on the test "
        "frames' LabelMe masks."], [_emit(d, trav, "traversability")])


def segmentation_section(d: ReportData) -> Section | None:
    from scenes.io import read_json

    if "segment" not in d.ctx.stage.soft_reads:
        return None
    seg_out = d.ctx.soft("segment")
    if seg_out is None or not seg_out.summary_json.is_file():
        return None
    seg = read_json(seg_out.summary_json)
    tm = seg.get("test_metrics") or {}
    rows = [{"metric": "mIoU", "value": tm.get("miou")},
            {"metric": "pixel accuracy", "value": tm.get("pixel_accuracy")}]
    iou = tm.get("per_class_iou") or tm.get("iou") or {}
    if isinstance(iou, Mapping):
        rows += [{"metric": f"IoU {k}", "value": v} for k, v in iou.items()]
    sec = Section("Segmentation baseline", [
        f"SegFormer trained on the non-test frames ({seg.get('epochs')} epochs, best epoch "
        f"{seg.get('best_epoch')}); held-out test frames: {', '.join(tm.get('frames', [])[:12])}. "
        f"Weights: {json.dumps(seg.get('weights_init'))}."],
        [Table("Held-out segmentation metrics", pd.DataFrame(rows).fillna("--"))])
    if seg_out.confusion_png.is_file():
        sec.images.append(("Confusion matrix on the test frames (row-normalised).", seg_out.confusion_png))
    return sec


def registration_section(d: ReportData) -> Section | None:
    reg = d.ctx.soft("register")
    if reg is None:
        return None
    lines = [f"{name}: {ln}" for name, s in reg.summary().items() for ln in s.get("lines", [])]
    lines += [f"{name}: executed tracks for {s['test_tracks']} test queries, status {s['status']}"
              for name, s in d.ctx.read("tracks").summary().items()]
    return Section("Registration quality", lines)


def _predictions(d: ReportData) -> dict[str, dict[str, Any]]:
    from scenes.records import read_predictions

    preds: dict[str, dict[str, Any]] = {}
    for f in d.ctx.prediction_files():
        for r in read_predictions(f):
            preds.setdefault(r.query_id, {})[r.method] = r
    return preds


def overlay_section(d: ReportData) -> Section:
    from eval.figures import plot_clearance_paths, plot_paths
    from scenes.frames import parse_query_id
    from scenes.records import read_references

    ctx = d.ctx
    flights = ctx.read("data").flights()
    preds = _predictions(d)
    executed = {r.query_id: r for r in read_references(ctx.read("tracks").references)}
    methods_all = set(d.pq_exec["method"].unique())
    keep = set(headline_methods(ctx.cfg, methods_all, ctx))
    lab = labels(methods_all)
    nominal = next(iter(medoids(methods_all, GRID_ASTAR)), None)
    pick = d.pq_exec[(d.pq_exec["method"] == ASTAR) & d.pq_exec["scored"].astype(bool)].sort_values(
        ["ade", "query_id"])
    chosen: list[tuple[str, str]] = []
    if len(pick):
        for rule, i in {"best": 0, "median": len(pick) // 2, "worst": len(pick) - 1}.items():
            qid = str(pick.iloc[i]["query_id"])
            if qid not in {c[1] for c in chosen} and len(chosen) < ctx.cfg.report_queries:
                chosen.append((rule, qid))
    sec = Section("Example queries", [
        "Chosen by rule: best, median and worst SegFormer + A* ADE against the executed track. Thin orange "
        "lines are the classical UDAV samples with their 95% uncertainty ellipses."])
    for rule, qid in chosen:
        flight, fid, _ = parse_query_id(qid)
        fd = flights[flight]
        q = next(x for x in fd.queries() if x.query_id == qid)
        recs = preds.get(qid, {})
        paths = {lab.get(m, m): np.asarray(r.waypoints) for m, r in recs.items()
                 if r.ok and m in keep and m != HUMAN}
        med = recs.get(nominal) if nominal else None
        samples = None
        if med is not None and med.samples:
            ok = [s for s in med.samples if s is not None]
            if len(ok) >= 2 and len({len(s) for s in ok}) == 1:
                samples = np.stack(ok)
        p = plot_paths(d.fig_dir / f"overlay_{rule}.png", image=fd.sequence.frame(fid).load_rgb(),
                       methods=paths, reference=None if q.reference is None else q.reference.xy_px,
                       executed=executed[qid].waypoints if qid in executed else None, samples=samples,
                       title=f"{qid} ({rule})")
        sec.images.append((f"{qid}: {rule} SegFormer + A* ADE vs executed track.", p))
        d.written["figures"].append(p.name)
    if chosen and d.trav_cols:
        from eval.traversability import load_fields

        rule, qid = chosen[-1]
        flight, fid, _ = parse_query_id(qid)
        fields, _ = load_fields([(flight, fid)], flights=[flights[flight].root])
        if (flight, fid) in fields:  # frames without a mask have no clearance field
            paths = {lab.get(m, m): np.asarray(r.waypoints) for m, r in preds.get(qid, {}).items()
                     if r.ok and m in keep}
            p = plot_clearance_paths(d.fig_dir / "clearance.png", fields[(flight, fid)], paths,
                                     image=flights[flight].sequence.frame(fid).load_rgb(),
                                     title=f"{qid}: paths coloured by clearance")
            sec.images.append(("Paths coloured by clearance to the nearest lethal pixel; collisions "
                               "marked.", p))
    return sec


def closed_loop_section(d: ReportData) -> Section | None:
    """The closed-loop table and the driven tracks of each method over one query's frame (the
    query whose methods' outcomes differ most; ties: the first)."""
    from eval.closed_loop import closedloop_labels, closedloop_table, context_lines, load_executions
    from eval.figures import plot_paths

    ctx = d.ctx
    out = ctx.soft("closed_loop") if "closed_loop" in ctx.stage.soft_reads else None
    if out is None or not out.files():
        return None
    df, _ = load_executions([out.dir])
    if df.empty:
        return None
    lab = closedloop_labels(list(dict.fromkeys(df["method"])), labels(set(df["method"])))
    tbl = closedloop_table(df, lab, context_lines([ctx.run_manifest]), seed=ctx.cfg.seeds.bootstrap)
    sec = Section("Closed loop: the paths driven", [
        "Each method's path for every test query (PathGuides 1-5), executed by the sample world's own UGV: "
        "the same pure-pursuit controller, dynamics, slip and safety layer that drove the flight, from the "
        "UGV's true pose at the planning frame, with the people and animals moving as they did. `open` drives "
        "the path planned once; `replan` plans again with the same method on the current view every "
        f"{ctx.cfg.closed_loop.replan_every_s:g} s. The paper could not run this: its "
        "reconsidered paths were never executed."], [_emit(d, tbl, "closedloop")])
    spread = df.groupby("query_id")["success"].agg(lambda s: min(s.mean(), 1 - s.mean()))
    qid = str(spread.sort_values(ascending=False, kind="stable").index[0])
    recs = df[df["query_id"] == qid]
    flight, fid = str(recs["dataset"].iloc[0]), str(recs["frame_id"].iloc[0])
    fd = ctx.read("data").flights()[flight]
    q = next(x for x in fd.queries() if x.query_id == qid)
    tracks = {}
    for r in _execution_tracks(out.flight_file(flight), qid):
        tracks[f"{lab.get(r['method'], r['method'])} ({r['mode']}: {r['status']})"] = np.asarray(r["track_px"])
    p = plot_paths(d.fig_dir / "closed_loop_tracks.png", image=fd.sequence.frame(fid).load_rgb(),
                   methods={k: v for k, v in tracks.items() if len(v) >= 2}, start=q.start_xy, target=q.target_xy,
                   title=f"{qid}: driven tracks (X: where the UGV stopped)", ends=True)
    sec.images.append((f"{qid}: the track the UGV drove for each method and mode (status in the legend).", p))
    d.written["figures"].append(p.name)
    return sec


def _execution_tracks(path: Path, query_id: str) -> list[dict[str, Any]]:
    from pipeline.closed_loop import read_executions

    return [r for r in read_executions(path) if r["query_id"] == query_id]


def manifest_section(d: ReportData) -> Section:
    manifest = d.ctx.run_manifest
    man = {k: manifest.get(k) for k in ("created_utc", "config_hash", "git_sha", "seeds", "model_ids",
                                        "versions", "platform")}
    keys = {name: info.get("key") for name, info in d.ctx.markers().items()}
    keys[d.ctx.stage.name] = (d.ctx.out.info() or {}).get("key")
    return Section("Manifest", ["Config, seeds, versions, git SHA, model ids and stage keys of this run; the "
                                "resolved config is in manifest.json."],
                   code=json.dumps(man, indent=2) + "\n\n# stage keys\n" + json.dumps(keys, indent=2)
                   + "\n\n# config\n" + json.dumps(manifest.get("config"), indent=2))


def stage_report(ctx: StageContext) -> dict[str, Any]:
    from eval.scoring import read_per_query
    from eval.tables import context_from_manifests
    from scenes.io import read_json

    score = ctx.read("score")
    for doc in (ctx.out.markdown, ctx.out.html):
        doc.unlink(missing_ok=True)  # a failed report must not leave the previous one in place
    pq_pg = read_per_query(score.per_query("pathguide"))
    d = ReportData(ctx, read_per_query(score.per_query("executed")), pq_pg,
                   context_from_manifests([read_json(score.manifest("executed"))]),
                   context_from_manifests([read_json(score.manifest("pathguide"))]),
                   [c for c in ("feasible", "collision_frac", "min_clearance_px") if c in pq_pg.columns])
    sections = [summary_section(d), *planner_notes_section(d)]
    builders = (physical_section, track_truth_section, closed_loop_section, calibration_section, planner_section,
                traversability_section, segmentation_section, registration_section, overlay_section,
                manifest_section)
    sections += [s for b in builders if (s := b(d)) is not None]
    md, html_path = write_report(ctx.out.markdown.parent, f"udav-toolkit report: {ctx.cfg.name}", sections)
    return {"report_md": str(md), "report_html": str(html_path), "tables": d.written["tables"],
            "figures": sorted(p.name for p in d.fig_dir.glob("*.png"))}


def _uncertainty_figures(d: ReportData, sec: Section, stem: str, label: str, nominal: str, recon: str,
                         taus: list[float], tau: float) -> tuple[pd.DataFrame, float] | None:
    """Threshold sweep (table + figure), u_max distribution and dispersion-by-error-quintile
    figures of one UDAV family; ``tau`` comes from the run config (or what its stage derived
    for ``tau: auto``). Returns (the sweep with a bootstrap CI of each mean, the nominal
    medoid's mean error), or None when the family lacks its nominal or reconsidered rows."""
    from eval.figures import (
        plot_dispersion_by_error_quintile,
        plot_threshold_sweep,
        plot_umax_distribution,
    )
    from eval.stats import threshold_sweep

    pq = d.pq_pg
    methods = set(pq["method"].unique())
    if nominal not in methods or recon not in methods:
        return None
    sweep = threshold_sweep(pq, nominal, recon, taus, n_boot=2000, seed=int(d.ctx.cfg.seeds.bootstrap))
    d.tables_dir.mkdir(parents=True, exist_ok=True)
    sweep.to_csv(d.tables_dir / f"{stem}_threshold_sweep.csv", index=False)
    p = plot_threshold_sweep(sweep, d.fig_dir / f"{stem}_threshold_sweep.png", chosen_tau=tau)
    sec.images.append((f"{label} threshold sweep (configured τ = {tau:g}).", p))
    u = pq[pq["method"] == nominal]["u_max"].astype(float).to_numpy()
    if np.isfinite(u).any():
        p, cap = plot_umax_distribution({stem: u}, tau, d.fig_dir / f"{stem}_umax.png")
        sec.images.append((cap, p))
    scored = pq[(pq["method"] == nominal) & pq["scored"].astype(bool)]
    finite = np.isfinite(scored["u_max"].astype(float)) & np.isfinite(scored["ade"].astype(float))
    per_flight = finite.groupby(scored["dataset"].astype(str)).sum()
    if len(per_flight) and int(per_flight.min()) >= 5:
        p, cap = plot_dispersion_by_error_quintile(pq, d.fig_dir / f"{stem}_dispersion_quintiles.png",
                                                   method=nominal)
        sec.images.append((cap, p))
    elif len(per_flight):
        sec.paragraphs.append(f"{label}: no dispersion-by-error-quintile figure, as a flight has fewer than 5 "
                              f"queries with a finite u_max (per flight: {dict(per_flight.astype(int))}); a "
                              "query with fewer than 2 valid samples has u_max = inf.")
    base = scored["ade"].astype(float)
    return sweep, float(base[np.isfinite(base)].mean()) if np.isfinite(base).any() else float("nan")
