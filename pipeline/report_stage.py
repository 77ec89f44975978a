"""The ``report`` stage: the paper's tables and figures for this run, and the report.

Everything here is read from the run's own files (score folders, stage markers, the
manifest); the queries shown as overlays are chosen by a rule (best, median and worst
SegFormer + A* ADE against the executed track), not by hand.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.config import RunConfig
from pipeline.report import Section, Table, write_report
from scenes.io import read_json

VLLM_LINE = ("vllm serve Qwen/Qwen2.5-VL-7B-Instruct --limit-mm-per-prompt '{\"image\": 3}' "
             "--mm-processor-kwargs '{\"max_pixels\": 602112}'")
VLM_CONFIG_LINE = ("planners: {vlm: {backend: openai, config: {openai: {base_urls: "
                   "[http://127.0.0.1:8000/v1]}}}}")


def _stage_info(run_dir: Path, name: str) -> dict[str, Any] | None:
    marker = run_dir / name / "_stage.json"
    return read_json(marker) if marker.is_file() else None


def method_labels(cfg: RunConfig, methods: set[str]) -> dict[str, str]:
    """Display labels in row order for the methods present (any unknown method is kept)."""
    cu = cfg.planners.classical_udav
    labels: dict[str, str] = {"human": "Human (PathGuide 1)", "astar": "SegFormer + A*",
                              f"astar_medoid_k{cu.k}": f"Classical medoid (K={cu.k})"}
    for t in cu.taus:
        labels[f"astar_udav_tau{t:.2f}"] = f"Classical UDAV (τ={t:g})"
    labels.update({"qwen_det": "Qwen (deterministic)"})
    for m in sorted(methods):
        if m.startswith("qwen_medoid_k"):
            labels[m] = f"Qwen medoid (K={m.rsplit('k', 1)[1]})"
        elif m.startswith("udav_tau"):
            labels[m] = f"UDAV (τ={float(m[len('udav_tau'):]):g})"
    out = {m: lab for m, lab in labels.items() if m in methods}
    out.update({m: m for m in sorted(methods) if m not in out})
    return out


def _vlm_tau(cfg: RunConfig, methods: set[str]) -> float | None:
    taus = sorted(float(m[len("udav_tau"):]) for m in methods if m.startswith("udav_tau"))
    if not taus:
        return None
    if cfg.planners.vlm.tau is not None:
        return cfg.planners.vlm.tau
    return taus[len(taus) // 2]


def _table(tbl: Any) -> Table:
    return Table(tbl.title, tbl.to_frame(), " · ".join(tbl.notes), markdown=tbl.to_markdown(),
                 bold=frozenset(tbl.bold))


def stage_report(cfg: RunConfig, run_dir: Path, out: Path) -> dict[str, Any]:
    from eval.figures import plot_clearance_paths, plot_paths
    from eval.scoring import read_per_query
    from eval.tables import (
        context_from_manifests,
        physical_table,
        planner_table,
        traversability_table,
    )
    from scenes.frames import parse_query_id
    from scenes.records import read_predictions, read_references

    tables_dir = out / "tables"
    fig_dir = out / "figures"
    manifest = read_json(run_dir / "manifest.json")
    sections: list[Section] = []
    written: dict[str, list[str]] = {"tables": [], "figures": []}

    # ---------------------------------------------------------------- summary
    data_info = (_stage_info(run_dir, "data") or {}).get("summary", {})
    flights_txt = "; ".join(f"{n}: {d['frames']} frames, {d['annotated']} annotated, {d['test_frames']} test "
                            f"frames, {d['test_queries']} test queries" for n, d in data_info.items())
    stage_rows = []
    for name in ("data", "register", "tracks", "segment", "costmap", "plan_astar", "plan_cudav", "plan_vlm",
                 "score"):
        info = _stage_info(run_dir, name)
        if info is None:
            continue
        stage_rows.append({"stage": name, "status": info.get("status", "?"),
                           "seconds": round(float(info.get("seconds", 0.0)), 1),
                           "reason": info.get("reason", "")})
    summary = Section("Run summary", [f"Run '{cfg.name}' in {run_dir}.", flights_txt],
                      [Table("Stages of this run", pd.DataFrame(stage_rows))])
    sections.append(summary)

    vlm_info = _stage_info(run_dir, "plan_vlm")
    if cfg.planners.vlm.backend == "none":
        sections.append(Section("Qwen2.5-VL rows", [
            "The Qwen / UDAV rows need a VLM backend, and this run has none (planners.vlm.backend: none). "
            "Serve the model on a GPU and add one line to the run config, then rerun: only the VLM, "
            "score and report stages run again.",
        ], code=f"{VLLM_LINE}\n# in the run config:\n{VLM_CONFIG_LINE}", kind="note"))
    elif vlm_info is not None and vlm_info.get("status") == "failed":
        sections.append(Section("Qwen2.5-VL rows", [
            f"The VLM stage failed: {vlm_info.get('reason')}. The other planners' results below are "
            "complete; fix the backend and rerun to add the Qwen rows."], kind="fail"))

    pq_exec_path = run_dir / "score" / "executed" / "per_query.csv"
    pq_pg_path = run_dir / "score" / "pathguide" / "per_query.csv"
    pq_exec = read_per_query(pq_exec_path)
    pq_pg = read_per_query(pq_pg_path)
    ctx_exec = context_from_manifests([read_json(run_dir / "score" / "executed" / "manifest.json")])
    ctx_pg = context_from_manifests([read_json(run_dir / "score" / "pathguide" / "manifest.json")])
    trav_cols = [c for c in ("feasible", "collision_frac", "min_clearance_px") if c in pq_pg.columns]

    # ---------------------------------------------------------------- physical path table
    exec_methods = set(pq_exec["method"].unique())
    labels_exec = method_labels(cfg, exec_methods)
    cu = cfg.planners.classical_udav
    vtau = _vlm_tau(cfg, exec_methods)
    keep = ["human", "astar", f"astar_medoid_k{cu.k}", f"astar_udav_tau{cu.tau:.2f}", "qwen_det"]
    keep += [m for m in exec_methods if m.startswith("qwen_medoid_k")]
    if vtau is not None:
        keep.append(f"udav_tau{vtau:.2f}")
    sources = {m: labels_exec[m] for m in labels_exec if m in keep}
    phys = physical_table(pq_exec, sources, ctx_exec, pathguide=1,
                          extra=[c for c in trav_cols if c in pq_exec.columns])
    phys.write(tables_dir, "actual_ugv_comparison")
    written["tables"].append("actual_ugv_comparison")
    sections.append(Section("Comparison with the physically executed UGV trajectory", [
        "Each path source against the track the UGV drove, recovered by chaining the frame-to-frame "
        "homographies of the register stage (paper Table actual_ugv_comparison); PathGuide 1 queries of "
        "the test frames. Traversability columns use the test frames' LabelMe masks."], [_table(phys)]))

    # ---------------------------------------------------------------- planner comparison + sweep
    pg_methods = set(pq_pg["method"].unique())
    labels_pg = method_labels(cfg, pg_methods)
    taus = {m: float(m.rsplit("_tau", 1)[1]) for m in labels_pg if "udav_tau" in m}
    planner = planner_table(pq_pg, labels_pg, ctx_pg, taus=taus, extra=trav_cols)
    planner.write(tables_dir, "main_planner_comparison")
    written["tables"].append("main_planner_comparison")
    sec_pl = Section("Planner comparison against the PathGuides", [
        "All test queries (PathGuides 1-5) against the human PathGuide; classical UDAV rows at each "
        "threshold of the sweep (one pass: reconsidered once above the smallest τ, Eq. selective_replanning)."],
        [_table(planner)])
    nominal = f"astar_medoid_k{cu.k}"
    _uncertainty_figures(sec_pl, pq_pg, "classical", "Classical UDAV", nominal,
                         f"astar_udav_tau{min(cu.taus):.2f}", sorted(cu.taus), cu.tau, tables_dir, fig_dir)
    vnom = next((m for m in sorted(pg_methods) if m.startswith("qwen_medoid_k")), None)
    vt = _vlm_tau(cfg, pg_methods)
    vtaus = sorted(float(m[len("udav_tau"):]) for m in pg_methods if m.startswith("udav_tau"))
    if vnom and vtaus and vt is not None:
        _uncertainty_figures(sec_pl, pq_pg, "vlm", "Qwen UDAV", vnom, f"udav_tau{vtaus[0]:.2f}", vtaus, vt,
                             tables_dir, fig_dir)
    sections.append(sec_pl)
    if trav_cols:
        trav = traversability_table(pq_pg, ctx_pg, methods=labels_pg)
        trav.write(tables_dir, "traversability")
        written["tables"].append("traversability")
        sections.append(Section("Traversability and safety", [
            "Collision share of path length over lethal classes, clearance to the nearest lethal pixel, "
            "and feasibility (no collision, clearance above the robot's inscribed radius), on the test "
            "frames' LabelMe masks."], [_table(trav)]))

    # ---------------------------------------------------------------- segmentation
    seg_file = run_dir / "segment" / "segmentation_summary.json"
    if seg_file.is_file():
        seg = read_json(seg_file)
        tm = seg.get("test_metrics") or {}
        rows = [{"metric": "mIoU", "value": tm.get("miou")}, {"metric": "pixel accuracy",
                                                              "value": tm.get("pixel_accuracy")}]
        iou = tm.get("per_class_iou") or tm.get("iou") or {}
        if isinstance(iou, Mapping):
            rows += [{"metric": f"IoU {k}", "value": v} for k, v in iou.items()]
        sec = Section("Segmentation baseline", [
            f"SegFormer trained on the non-test frames ({seg.get('epochs')} epochs, best epoch "
            f"{seg.get('best_epoch')}); held-out test frames: {', '.join(tm.get('frames', [])[:12])}. "
            f"Weights: {json.dumps(seg.get('weights_init'))}."],
            [Table("Held-out segmentation metrics", pd.DataFrame(rows).fillna("--"))])
        conf = run_dir / "segment" / "model" / "eval_test" / "confusion.png"
        if conf.is_file():
            sec.images.append(("Confusion matrix on the test frames (row-normalised).", conf))
        sections.append(sec)

    # ---------------------------------------------------------------- registration
    reg = _stage_info(run_dir, "register")
    if reg is not None and reg.get("status") == "done":
        lines = []
        for name, s in reg.get("summary", {}).items():
            lines += [f"{name}: {ln}" for ln in s.get("lines", [])]
        trk = (_stage_info(run_dir, "tracks") or {}).get("summary", {})
        lines += [f"{name}: executed tracks for {s['test_tracks']} test queries, status {s['status']}"
                  for name, s in trk.items()]
        sections.append(Section("Registration quality", lines))

    # ---------------------------------------------------------------- overlays
    from pipeline.run import flights_of, prediction_files

    flights = flights_of(run_dir)
    preds: dict[str, dict[str, Any]] = {}
    for f in prediction_files(run_dir):
        for r in read_predictions(f):
            preds.setdefault(r.query_id, {})[r.method] = r
    executed = {r.query_id: r for r in read_references(run_dir / "tracks" / "references_executed.jsonl")}
    pick = pq_exec[(pq_exec["method"] == "astar") & pq_exec["scored"].astype(bool)].sort_values("ade")
    chosen: list[tuple[str, str]] = []
    if len(pick):
        idx = {"best": 0, "median": len(pick) // 2, "worst": len(pick) - 1}
        seen: set[str] = set()
        for rule, i in idx.items():
            qid = str(pick.iloc[i]["query_id"])
            if qid not in seen and len(chosen) < cfg.report_queries:
                chosen.append((rule, qid))
                seen.add(qid)
    sec_ov = Section("Example queries", [
        "Chosen by rule: best, median and worst SegFormer + A* ADE against the executed track. Thin orange "
        "lines are the classical UDAV samples with their 95% uncertainty ellipses."])
    for rule, qid in chosen:
        flight, fid, _ = parse_query_id(qid)
        fd = flights[flight]
        img = fd.sequence.frame(fid).load_rgb()
        q = next(x for x in fd.queries() if x.query_id == qid and x.frame_id == fid)
        recs = preds.get(qid, {})
        methods = {labels_exec.get(m, m): np.asarray(r.waypoints) for m, r in recs.items()
                   if r.ok and m in sources and m != "human"}
        med = recs.get(nominal)
        samples = None
        if med is not None and med.samples:
            ok = [s for s in med.samples if s is not None]
            if len(ok) >= 2 and len({len(s) for s in ok}) == 1:
                samples = np.stack(ok)
        p = plot_paths(fig_dir / f"overlay_{rule}.png", image=img, methods=methods,
                       reference=None if q.reference is None else q.reference.xy_px,
                       executed=executed[qid].waypoints if qid in executed else None, samples=samples,
                       title=f"{qid} ({rule})")
        sec_ov.images.append((f"{qid}: {rule} SegFormer + A* ADE vs executed track.", p))
        written["figures"].append(p.name)
    if chosen and trav_cols:
        from eval.traversability import load_fields

        rule, qid = chosen[-1]
        flight, fid, _ = parse_query_id(qid)
        fields, _ = load_fields([(flight, fid)], flights=[flights[flight].root])
        if (flight, fid) in fields:  # frames without a mask have no clearance field
            recs = preds.get(qid, {})
            methods = {labels_exec.get(m, m): np.asarray(r.waypoints) for m, r in recs.items()
                       if r.ok and m in sources}
            p = plot_clearance_paths(fig_dir / "clearance.png", fields[(flight, fid)], methods,
                                     image=flights[flight].sequence.frame(fid).load_rgb(),
                                     title=f"{qid}: paths coloured by clearance")
            sec_ov.images.append(("Paths coloured by clearance to the nearest lethal pixel; collisions "
                                  "marked.", p))
    sections.append(sec_ov)

    # ---------------------------------------------------------------- manifest
    man = {k: manifest.get(k) for k in ("created_utc", "config_hash", "git_sha", "seeds", "model_ids",
                                        "versions", "platform")}
    sections.append(Section("Manifest", ["Config, seeds, versions, git SHA and model ids of this run; the "
                                         "resolved config is in manifest.json."],
                            code=json.dumps(man, indent=2) + "\n\n# config\n"
                            + json.dumps(manifest.get("config"), indent=2)))
    md, html_path = write_report(run_dir, f"udav-toolkit report: {cfg.name}", sections)
    return {"report_md": str(md), "report_html": str(html_path), "tables": written["tables"],
            "figures": sorted(p.name for p in fig_dir.glob("*.png"))}



def _uncertainty_figures(sec: Section, pq: pd.DataFrame, stem: str, label: str, nominal: str, recon: str,
                         taus: list[float], tau: float, tables_dir: Path, fig_dir: Path) -> None:
    """Threshold sweep (table + figure), u_max distribution and dispersion-by-error-quintile
    figures of one UDAV family; ``tau`` comes from the run config."""
    from eval.figures import (
        plot_dispersion_by_error_quintile,
        plot_threshold_sweep,
        plot_umax_distribution,
    )
    from eval.stats import threshold_sweep

    methods = set(pq["method"].unique())
    if nominal not in methods or recon not in methods:
        return
    sweep = threshold_sweep(pq, nominal, recon, taus)
    tables_dir.mkdir(parents=True, exist_ok=True)
    sweep.to_csv(tables_dir / f"{stem}_threshold_sweep.csv", index=False)
    p = plot_threshold_sweep(sweep, fig_dir / f"{stem}_threshold_sweep.png", chosen_tau=tau)
    sec.images.append((f"{label} threshold sweep (configured τ = {tau:g}).", p))
    u = pq[pq["method"] == nominal]["u_max"].astype(float).to_numpy()
    if np.isfinite(u).any():
        p, cap = plot_umax_distribution({stem: u}, tau, fig_dir / f"{stem}_umax.png")
        sec.images.append((cap, p))
    scored = pq[(pq["method"] == nominal) & pq["scored"].astype(bool)]
    if len(scored) >= 5 and np.isfinite(scored["u_max"].astype(float)).sum() >= 5:
        p, cap = plot_dispersion_by_error_quintile(pq, fig_dir / f"{stem}_dispersion_quintiles.png",
                                                   method=nominal)
        sec.images.append((cap, p))
