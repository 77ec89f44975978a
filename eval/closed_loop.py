"""The closed-loop table: how each method's path did when the UGV drove it.

Reads the ``closed_loop`` stage's ``<flight>.jsonl`` records (one per query, method and
mode; written by :mod:`pipeline.closed_loop`) into a frame, and builds the table with one
row per dataset (each flight, then Combined), mode and method:

* **Success %** with its percentile-bootstrap 95 % interval over queries;
* **Interventions** and **Collisions** per query (safety-layer overrides at lethal cells;
  body overlaps that still happened), **Stops** per query;
* **Time to goal** (s) and **Length ratio** (driven over the straight line to the goal
  circle), over the successful executions only (their count is in the n line);
* **Min clearance** (m, mean over executions) and **Progress** (mean share of the start-target
  distance closed; 1 at the target).

Every execution counts: a method with no path, or a path leaving its frame, is a failure
(its status and reason are in the records). Below the table, per mode, the queries UDAV
reconsidered: the success of the classical medoid against classical UDAV on exactly those
queries, with an exact McNemar test (``scipy.stats.binomtest`` on the discordant pairs).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eval.stats import bootstrap_mean_ci
from eval.tables import Column, ScoreTable, TableContext, manifest_summary
from scenes.errors import DataFormatError, MissingFileError
from scenes.io import iter_jsonl, read_json
from scenes.methods import MethodKind, try_parse

METRICS = ("interventions", "collisions", "time_to_goal_s", "stops", "length_ratio", "min_clearance_m", "progress")
COMBINED = "Combined"


def executions_frame(records: Sequence[Mapping[str, Any]]) -> pd.DataFrame:
    """One row per execution: ids, method, mode, status, success and the metrics."""
    rows = []
    for r in records:
        m = r.get("metrics") or {}
        rows.append({"query_id": r["query_id"], "dataset": r["flight"], "frame_id": r["frame_id"],
                     "index": r["index"], "method": r["method"], "mode": r["mode"], "status": r["status"],
                     "reason": r.get("reason", ""), "success": r["status"] == "reached",
                     "reconsidered": r.get("reconsidered"),
                     **{k: (math.nan if m.get(k) is None else float(m[k])) for k in METRICS}})
    cols = ["query_id", "dataset", "frame_id", "index", "method", "mode", "status", "reason", "success",
            "reconsidered", *METRICS]
    return pd.DataFrame(rows, columns=cols)


def load_executions(paths: Sequence[str | Path]) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """(frame, manifests) from ``closed_loop`` folders (or their JSONL files); a folder's run
    manifest is the ``manifest.json`` of the run folder above it."""
    records: list[dict[str, Any]] = []
    manifests: list[dict[str, Any]] = []
    for p in map(Path, paths):
        files = sorted(p.glob("*.jsonl")) if p.is_dir() else [p]
        if not files or not all(f.is_file() for f in files):
            raise MissingFileError(p, "closed-loop executions (<run>/closed_loop/<flight>.jsonl)")
        for f in files:
            for line, obj in iter_jsonl(f, "closed-loop executions"):
                if not all(k in obj for k in ("query_id", "flight", "method", "mode", "status")):
                    raise DataFormatError("not a closed-loop execution record.", path=f, line=line,
                                          fix="pass <run>/closed_loop written by `udav run`")
                records.append(obj)
        folder = p if p.is_dir() else p.parent
        man = folder.parent / "manifest.json"
        if man.is_file():
            manifests.append(read_json(man, "run manifest"))
    return executions_frame(records), manifests


def _mcnemar(a: np.ndarray, b: np.ndarray) -> float:
    """Exact two-sided McNemar p of paired successes ``a`` against ``b``."""
    from scipy.stats import binomtest

    n01 = int(np.sum(~a & b))
    n10 = int(np.sum(a & ~b))
    return 1.0 if n01 + n10 == 0 else float(binomtest(n01, n01 + n10, 0.5).pvalue)


def udav_pairs(names: Sequence[str]) -> dict[str, str]:
    """UDAV method -> the medoid of its family (the smallest K), for the names present."""
    out = {}
    for udav in sorted(n for n in names if (m := try_parse(n)) is not None and m.kind is MethodKind.UDAV):
        fam = try_parse(udav).family  # type: ignore[union-attr]
        meds = sorted(n for n in names if (m := try_parse(n)) is not None and m.kind is MethodKind.MEDOID
                      and m.family == fam)
        if meds:
            out[udav] = meds[0]
    return out


def reconsidered_notes(df: pd.DataFrame, labels: Mapping[str, str], pairs: Mapping[str, str] | None = None
                       ) -> list[str]:
    """Per mode: on the queries UDAV reconsidered, the medoid's success against UDAV's
    (``pairs``: UDAV method -> medoid method; default :func:`udav_pairs`)."""
    notes = []
    for udav, med in (udav_pairs(list(set(df["method"]))) if pairs is None else pairs).items():
        for mode in dict.fromkeys(df["mode"]):
            u = df[(df["method"] == udav) & (df["mode"] == mode)].set_index("query_id")
            mm = df[(df["method"] == med) & (df["mode"] == mode)].set_index("query_id")
            recon = [q for q in u.index if u.at[q, "reconsidered"] is True and q in mm.index]
            if not recon:
                notes.append(f"{labels.get(udav, udav)}, {mode}: no query was reconsidered.")
                continue
            a = mm.loc[recon, "success"].to_numpy(bool)
            b = u.loc[recon, "success"].to_numpy(bool)
            notes.append(f"{labels.get(udav, udav)}, {mode}: on the {len(recon)} queries it reconsidered, "
                         f"success {100 * a.mean():.0f} % for {labels.get(med, med)} and {100 * b.mean():.0f} % "
                         f"with reconsideration (exact McNemar p = {_mcnemar(a, b):.3g}).")
    return notes


def closedloop_labels(methods: Sequence[str], labels: Mapping[str, str]) -> dict[str, str]:
    """Row labels: ``human`` is every PathGuide here (1-5), not PathGuide 1 alone."""
    return {m: ("Human PathGuide" if m == "human" else labels.get(m, m)) for m in methods}


def closedloop_table(df: pd.DataFrame, labels: Mapping[str, str], context: TableContext | None = None, *,
                     n_boot: int = 2_000, seed: int = 0, combined: bool = True,
                     pairs: Mapping[str, str] | None = None) -> ScoreTable:
    """The closed-loop table (module docstring); rows in ``labels``' order, per dataset and mode."""
    context = context or TableContext()
    if df.empty:
        raise DataFormatError("no closed-loop executions to tabulate.",
                              fix="run the closed_loop stage (`udav run`) on flights with ground truth")
    missing = [m for m in labels if m not in set(df["method"])]
    if missing:
        raise DataFormatError(f"methods {missing} have no executions; have {sorted(set(df['method']))}.")
    datasets = list(dict.fromkeys(df["dataset"]))
    if combined and len(datasets) > 1:
        datasets.append(COMBINED)
    cols = (Column("Dataset"), Column("Mode"), Column("Method"), Column("n", "{:d}"),
            Column("Success %", "{:.0f}", "max"), Column("95 % CI", "{}"), Column("Interv./query", "{:.2f}", "min"),
            Column("Collisions/query", "{:.2f}", "min"), Column("Time to goal (s)", "{:.1f}", "min"),
            Column("Stops/query", "{:.2f}", "min"), Column("Length ratio", "{:.2f}", "min"),
            Column("Min clearance (m)", "{:.2f}", "max"), Column("Progress", "{:.2f}", "max"))
    rows: list[tuple[Any, ...]] = []
    breaks = []
    for ds in datasets:
        sub_ds = df if ds == COMBINED else df[df["dataset"] == ds]
        for mode in dict.fromkeys(df["mode"]):
            breaks.append(len(rows))
            for method, label in labels.items():
                g = sub_ds[(sub_ds["method"] == method) & (sub_ds["mode"] == mode)]
                if g.empty:
                    continue
                s = g["success"].to_numpy(float)
                lo, hi = bootstrap_mean_ci(s, n_boot=n_boot, seed=seed)
                ok = g[g["success"]]
                rows.append((ds, mode, label, len(g), 100 * float(s.mean()), f"{100 * lo:.0f}-{100 * hi:.0f}",
                             float(g["interventions"].mean()), float(g["collisions"].mean()),
                             float(ok["time_to_goal_s"].mean()) if len(ok) else None,
                             float(g["stops"].mean()), float(ok["length_ratio"].mean()) if len(ok) else None,
                             float(np.nanmean(g["min_clearance_m"])) if g["min_clearance_m"].notna().any() else None,
                             float(g["progress"].mean())))
    status = df.groupby("status").size().to_dict()
    notes = [f"n = executions (one per test query, all PathGuides 1-5) of {df['query_id'].nunique()} queries; "
             f"statuses: {', '.join(f'{k} {v}' for k, v in sorted(status.items()))}. Only 'reached' is a success; "
             "a method without a path, or a path leaving its frame, is a failure.",
             "Time to goal and length ratio over the successful executions; 95 % CI: percentile bootstrap of "
             f"the success share over queries ({n_boot} resamples, seed {seed}).",
             *reconsidered_notes(df, labels, pairs), *context.run_lines]
    return ScoreTable("closedloop", "Closed loop: each method's path driven by the simulated UGV", cols,
                      tuple(rows), breaks=tuple(breaks), notes=tuple(notes))


def context_lines(manifests: Sequence[Mapping[str, Any]]) -> TableContext:
    """A table context carrying the run manifests' summary lines."""
    lines: list[str] = []
    for m in manifests:
        lines += [x for x in manifest_summary(m) if x not in lines]
    return TableContext(run_lines=tuple(lines or ["Run: no manifest recorded."]))
