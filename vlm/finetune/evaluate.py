"""Evaluation hook: plan held-out queries deterministically and build the comparison rows.

After each stage (and zero-shot before the first) the model, with the stage's adapter,
plans every held-out query of every evaluation flight with greedy decoding through the
real planner stack (:class:`vlm.backends.transformers_backend.TransformersBackend` +
:class:`vlm.sampler.VlmSampler`, Prompt 1 with I1 and I2). Each valid path is scored
against the query's PathGuide with a scoring callable passed in by the caller (the
pipeline passes ``eval.metrics.score_pair``; ``vlm`` does not import ``eval``). The
rows are those of the paper's Table "qwen_finetuning_comparison": per flight and
condition the mean of every metric over the valid paths, and the valid-path
percentage; a "combined" row pools all evaluation flights.

Predictions are appended to ``predictions.jsonl`` per condition as they come and
model answers go through the shared response cache, so a killed evaluation resumes
without repeating finished queries.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planning.log import PredictionLog
from scenes.frames import PlanningQuery
from scenes.io import atomic_write_text, write_json
from scenes.methods import Method
from scenes.records import PredictionRecord

ScoreFn = Callable[[NDArray[np.float64], NDArray[np.float64]], Any]
"""``score_fn(pred_xy (N, 2), ref_xy (M, 2))`` -> a mapping / dataclass of named floats (px)."""

COMBINED = "combined"


@dataclass(frozen=True)
class EvalRow:
    """One row of the fine-tuning comparison table.

    Attributes:
        condition: "zero-shot" or a stage label ("D1", "D1 -> D2" ...).
        dataset: the evaluation flight, or "combined".
        n_queries: held-out queries planned.
        n_valid: answers that parsed to a valid 16-waypoint path.
        valid_pct: 100 * n_valid / n_queries.
        metrics: mean of each score over the valid paths (NaN when none is valid).
        invalid_reasons: reason -> count for the invalid answers.
    """

    condition: str
    dataset: str
    n_queries: int
    n_valid: int
    valid_pct: float
    metrics: dict[str, float] = field(default_factory=dict)
    invalid_reasons: dict[str, int] = field(default_factory=dict)

    def flat(self) -> dict[str, Any]:
        return {"condition": self.condition, "dataset": self.dataset, "n_queries": self.n_queries,
                "n_valid": self.n_valid, "valid_pct": self.valid_pct, **self.metrics,
                "invalid_reasons": ";".join(f"{k}:{v}" for k, v in sorted(self.invalid_reasons.items()))}


def _scores_dict(score: Any) -> dict[str, float]:
    if hasattr(score, "as_dict"):
        d = score.as_dict()
    elif dataclasses.is_dataclass(score) and not isinstance(score, type):
        d = dataclasses.asdict(score)
    elif isinstance(score, Mapping):
        d = dict(score)
    else:
        raise TypeError(f"score_fn must return a mapping or dataclass of floats, got {type(score)}")
    return {str(k): float(v) for k, v in d.items()}


def summarize(condition: str, dataset: str, records: Sequence[PredictionRecord],
              queries: Mapping[str, PlanningQuery], score_fn: ScoreFn) -> EvalRow:
    """Mean scores over valid predictions, valid percentage and invalid reasons."""
    scores: list[dict[str, float]] = []
    reasons: dict[str, int] = {}
    for r in records:
        if r.ok and r.waypoints is not None:
            ref = queries[r.query_id].reference
            assert ref is not None
            scores.append(_scores_dict(score_fn(np.asarray(r.waypoints), np.asarray(ref.xy_px))))
        else:
            reasons[str(r.reason)] = reasons.get(str(r.reason), 0) + 1
    if scores:
        metrics = {k: float(np.mean([s[k] for s in scores])) for k in scores[0]}
    elif records:
        # No valid path: the metric columns are still reported, as NaN.
        ref = queries[records[0].query_id].reference
        assert ref is not None
        names = _scores_dict(score_fn(np.asarray(ref.xy_px), np.asarray(ref.xy_px)))
        metrics = dict.fromkeys(names, math.nan)
    else:
        metrics = {}
    n = len(records)
    return EvalRow(condition, dataset, n, len(scores), 100.0 * len(scores) / n if n else math.nan,
                   metrics, reasons)


def plan_deterministic(sampler: Any, queries: Sequence[PlanningQuery], predictions: Path, *,
                       seed: int = 0, progress: bool = True) -> list[PredictionRecord]:
    """Greedy Prompt 1 answer per query through the UDAV runner's predictions log.

    The records are the runner's ``<family>_det`` records (:mod:`scenes.methods`), so the
    evaluator resumes, refuses stale records and repairs a torn line exactly as
    ``udav plan vlm`` does; records of other queries in the file are kept.
    """
    from vlm.runner import plan_queries
    from vlm.udav import UdavConfig, VlmMode

    cfg = UdavConfig(seed=seed, n=sampler.config.n)
    plan_queries(sampler, queries, predictions, mode=VlmMode.DETERMINISTIC, cfg=cfg, progress=progress)
    method = str(Method.det(sampler.name))
    with PredictionLog(predictions) as log:
        found = [log.get((q.query_id, method)) for q in queries]
    return [r for r in found if r is not None]


def make_sampler(model: str, adapter: Path | None, *, data_cfg: Any, load_in_4bit: bool,
                 max_new_tokens: int, cache_path: Path | None, device: str = "auto") -> Any:
    """The planner stack used at inference, loaded with ``adapter`` (None: zero-shot)."""
    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig
    from vlm.cache import ResponseCache
    from vlm.sampler import SamplerConfig, VlmSampler

    backend = TransformersBackend(TransformersConfig(
        model=model, adapter=None if adapter is None else str(adapter), device=device,
        load_in_4bit=load_in_4bit, min_pixels=data_cfg.min_pixels, max_pixels=data_cfg.max_pixels,
        local_files_only=Path(model).is_dir()))
    scfg = SamplerConfig(convention=data_cfg.convention, n=data_cfg.n_waypoints,
                         max_pixels=data_cfg.max_pixels, min_pixels=data_cfg.min_pixels,
                         corridor_margin_frac=data_cfg.corridor_margin_frac,
                         corridor_min_px=data_cfg.corridor_min_side_px, max_tokens=max_new_tokens,
                         prompt_version=data_cfg.prompt_version, system_prompt=data_cfg.system_prompt)
    cache = None if cache_path is None else ResponseCache(cache_path)
    return VlmSampler(backend, scfg, cache)


def evaluate_condition(condition: str, sampler: Any, queries_by_flight: Mapping[str, Sequence[PlanningQuery]],
                       score_fn: ScoreFn, out_dir: Path, *, seed: int = 0,
                       progress: bool = True) -> list[EvalRow]:
    """Plan and score every flight's held-out queries: one row per flight plus "combined"."""
    out_dir.mkdir(parents=True, exist_ok=True)
    all_records: list[PredictionRecord] = []
    lookup: dict[str, PlanningQuery] = {}
    rows = []
    for flight, qs in queries_by_flight.items():
        qs = [q for q in qs if q.reference is not None]
        if not qs:
            continue
        lookup.update({q.query_id: q for q in qs})
        recs = plan_deterministic(sampler, qs, out_dir / "predictions.jsonl", seed=seed,
                                  progress=progress)
        all_records.extend(recs)
        rows.append(summarize(condition, flight, recs, lookup, score_fn))
    if len(rows) > 1:
        rows.append(summarize(condition, COMBINED, all_records, lookup, score_fn))
    return rows


def write_table(rows: Sequence[EvalRow], out_dir: Path, stem: str = "finetune_table") -> tuple[Path, Path]:
    """The comparison table as JSON (rows with metrics) and CSV (flat columns)."""
    jpath = write_json(out_dir / f"{stem}.json", [dataclasses.asdict(r) for r in rows])
    flat = [r.flat() for r in rows]
    cols: list[str] = []
    for f in flat:
        cols.extend(k for k in f if k not in cols)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for f in flat:
        w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in f.items()})
    cpath = atomic_write_text(out_dir / f"{stem}.csv", buf.getvalue())
    return jpath, cpath
