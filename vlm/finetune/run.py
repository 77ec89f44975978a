"""Sequential fine-tuning D1 -> D2 with evaluation after each stage (``udav finetune``).

:func:`run_finetune` checks the configuration, reads the flights, splits them
(block split of the annotated frames), builds each stage's chat samples from the
train-split PathGuides of its flights and prints their statistics, trains the stages
in order (each may continue from the previous adapter), and after each stage (and
zero-shot before the first) plans the held-out queries of every evaluation flight and
writes the comparison table (``finetune_table.json`` / ``.csv``) and ``manifest.json``.
Everything is resumable: finished stages are skipped by their key, a killed stage
resumes from its last checkpoint, finished evaluation queries are reused.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scenes.errors import ConfigError
from scenes.frames import PlanningQuery
from scenes.io import read_json, stable_hash, write_json
from scenes.manifest import build_manifest
from vlm.finetune.dataset import (
    ChatSample,
    build_samples,
    dataset_stats,
    flight_queries,
    load_flights,
)
from vlm.finetune.evaluate import EvalRow, ScoreFn, evaluate_condition, make_sampler, write_table
from vlm.finetune.recipe import (
    FinetuneConfig,
    check_config,
    flight_name,
    is_main_process,
    resolve_device,
    world_size,
)
from vlm.finetune.train import StageResult, finished_stage, train_stage

ZERO_SHOT = "zero-shot"


@dataclass(frozen=True)
class FinetuneResult:
    """What ``udav finetune`` produced."""

    stages: tuple[StageResult, ...]
    rows: tuple[EvalRow, ...]
    table_json: Path | None
    table_csv: Path | None
    manifest: Path


def prepare_data(cfg: FinetuneConfig) -> tuple[dict[str, list[PlanningQuery]], dict[str, list[ChatSample]]]:
    """(flight -> split queries, stage -> training samples) for a checked config."""
    flights = load_flights(cfg.data)
    queries = {flight_name(src): flight_queries(flights[flight_name(src)], src) for src in cfg.data.flights}
    samples: dict[str, list[ChatSample]] = {}
    for st in cfg.stages:
        train_q = [q for fl in st.train_flights for q in queries[fl] if q.split == "train"]
        samples[st.name] = build_samples(train_q, cfg.data, seed=cfg.seed)
    return queries, samples


def _quiet(_: str) -> None:
    pass


def cached_rows(path: Path, key: str) -> list[EvalRow] | None:
    """The rows of a finished evaluation with the same key (no model load on reruns), or None."""
    if not path.is_file():
        return None
    data = read_json(path, "evaluation rows")
    if data.get("key") != key:
        return None
    # JSON stores NaN as null.
    return [EvalRow(**{**r, "metrics": {k: math.nan if v is None else float(v)
                                        for k, v in r["metrics"].items()}}) for r in data["rows"]]


def heldout_queries(cfg: FinetuneConfig, queries: dict[str, list[PlanningQuery]]
                    ) -> dict[str, list[PlanningQuery]]:
    """Evaluation queries per flight, deterministically capped by ``max_queries_per_flight``."""
    names = list(cfg.eval.eval_flights or queries)
    out = {}
    for fl in names:
        qs = sorted((q for q in queries[fl] if q.split == cfg.eval.split and q.reference is not None),
                    key=lambda q: q.query_id)
        if cfg.eval.max_queries_per_flight is not None:
            qs = qs[: cfg.eval.max_queries_per_flight]
        out[fl] = qs
    return out


def _slug(label: str) -> str:
    """A folder name for a table condition ("D1 -> D2" -> "D1_D2")."""
    return re.sub(r"[^A-Za-z0-9.]+", "_", label).strip("_") or "row"


def run_finetune(cfg: FinetuneConfig, *, score_fn: ScoreFn | None = None, only_stage: str | None = None,
                 evaluate: bool = True, echo: Callable[[str], None] = print,
                 on_step: Callable[[int, float], None] | None = None, progress: bool = True,
                 config_path: Path | None = None) -> FinetuneResult:
    """Train every stage (or ``only_stage``) and evaluate after each (when ``score_fn`` is given)."""
    check_config(cfg, path=config_path)
    if not is_main_process():
        echo = _quiet
    device = resolve_device(cfg)
    queries, samples = prepare_data(cfg)
    from transformers import AutoProcessor

    processor = AutoProcessor.from_pretrained(cfg.model)
    stats = {}
    for st in cfg.stages:
        s = dataset_stats(samples[st.name], processor)
        stats[st.name] = dataclasses.asdict(s)
        echo(f"stage {st.name} ({st.row_label}): {s.describe()}")
    do_eval = evaluate and cfg.eval.enabled and score_fn is not None
    if do_eval and world_size() > 1:
        # One process plans the held-out queries; the others would block in DDP meanwhile.
        do_eval = False
        echo("several processes: evaluation skipped; rerun `udav finetune --config ...` in one "
             "process afterwards (finished stages are skipped, only the evaluation runs)")
    heldout = heldout_queries(cfg, queries) if do_eval else {}
    for fl, qs in heldout.items():
        echo(f"evaluation: {len(qs)} held-out {cfg.eval.split} queries of {fl}")
    rows: list[EvalRow] = []
    eval_dir = cfg.output_dir / "eval"

    def evaluate_with(label: str, adapter: Path | None, producer_key: str, compute: bool = True) -> None:
        cond_dir = eval_dir / _slug(label)
        key = stable_hash(producer_key, cfg.model, dataclasses.asdict(cfg.quant), dataclasses.asdict(cfg.eval),
                          dataclasses.asdict(cfg.data), sorted(q.query_id for qs in heldout.values() for q in qs))
        new = cached_rows(cond_dir / "rows.json", key)
        if new is None and not compute:
            return
        if new is None:
            sampler = make_sampler(cfg.model, adapter, data_cfg=cfg.data,
                                   load_in_4bit=cfg.quant.load_in_4bit,
                                   max_new_tokens=cfg.eval.max_new_tokens,
                                   cache_path=eval_dir / "response_cache.jsonl", device=device)
            new = evaluate_condition(label, sampler, heldout, score_fn, cond_dir,  # type: ignore[arg-type]
                                     seed=cfg.eval.seed, progress=progress)
            del sampler
            gc.collect()
            write_json(cond_dir / "rows.json", {"key": key, "rows": [dataclasses.asdict(r) for r in new]})
        rows.extend(new)
        for r in new:
            m = r.metrics
            echo(f"  {label:>12} on {r.dataset}: valid {r.valid_pct:.1f}% of {r.n_queries}"
                 + "".join(f", {k} {v:.1f}" for k, v in m.items() if k in ("ade", "mid_ade", "chamfer",
                                                                           "hausdorff")))

    if do_eval and cfg.eval.zero_shot:
        # With --stage, rows of other conditions come from earlier runs only (no model load).
        evaluate_with(ZERO_SHOT, None, ZERO_SHOT, compute=only_stage is None)
    results: list[StageResult] = []
    previous: StageResult | None = None
    for i, st in enumerate(cfg.stages):
        if only_stage is not None and st.name != only_stage:
            previous = finished_stage(cfg.output_dir / st.name)
            if do_eval and previous is not None:
                evaluate_with(st.row_label, previous.adapter_dir, previous.key, compute=False)
            continue
        init, init_key = None, None
        if st.init == "previous":
            prev_name = cfg.stages[i - 1].name
            if previous is None:
                raise ConfigError(f"stage {st.name!r} continues from {prev_name!r}, which has not "
                                  "finished.", key=f"stages.{st.name}.init",
                                  fix=f"run stage {prev_name} first (udav finetune --stage {prev_name})")
            init, init_key = previous.adapter_dir, previous.key
        res = train_stage(cfg, st, samples[st.name], processor=processor, init_adapter=init,
                          init_key=init_key, device=device, on_step=on_step, progress=progress)
        echo(f"stage {st.name}: {res.total_steps} steps, loss {res.first_loss:.4f} -> {res.final_loss:.4f}"
             + (f" (resumed at step {res.resumed_from_step})" if res.resumed_from_step else "")
             + f"; adapter {res.adapter_dir}")
        results.append(res)
        previous = res
        if do_eval:
            evaluate_with(st.row_label, res.adapter_dir, res.key)
    table_json = table_csv = None
    if rows:
        table_json, table_csv = write_table(rows, cfg.output_dir)
    manifest = cfg.output_dir / "manifest.json"
    if not is_main_process():
        return FinetuneResult(tuple(results), tuple(rows), table_json, table_csv, manifest)
    write_json(manifest, build_manifest(
        cfg, seeds={"train": cfg.seed, "eval": cfg.eval.seed},
        model_ids={"base": cfg.model, **{r.name: str(r.adapter_dir) for r in results}},
        extra={"dataset_stats": stats, "stages": [dataclasses.asdict(r) for r in results]}))
    return FinetuneResult(tuple(results), tuple(rows), table_json, table_csv, manifest)


def describe_data(cfg: FinetuneConfig, *, echo: Callable[[str], None] = print,
                  config_path: Path | None = None) -> dict[str, Any]:
    """Check the config, build every stage's samples and print their statistics (no training)."""
    check_config(cfg, path=config_path)
    from transformers import AutoProcessor

    queries, samples = prepare_data(cfg)
    processor = AutoProcessor.from_pretrained(cfg.model)
    out = {}
    for fl, qs in queries.items():
        counts = {s: sum(q.split == s for q in qs) for s in ("train", "val", "test")}
        echo(f"flight {fl}: {len(qs)} PathGuide queries " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    for st in cfg.stages:
        s = dataset_stats(samples[st.name], processor)
        out[st.name] = dataclasses.asdict(s)
        echo(f"stage {st.name} ({st.row_label}): {s.describe()}")
    return out
