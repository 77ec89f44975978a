"""Prediction records of UDAV outcomes and resumable planning of many queries.

One JSONL line per query and method (DESIGN.md): ``<name>_det`` (deterministic),
``<name>_medoid_k<K>`` (K-sample medoid) and ``<prefix>_tau<tau>`` (UDAV at each swept
tau). Each record keeps all samples, u, u_max, the region, the decision, the
reconsidered samples, latencies and tokens; its producer hash covers only what
changes that method's result, so a rerun skips finished work and a changed
configuration is refused instead of mixed into an old file.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from scenes.errors import ConfigError, DataFormatError
from scenes.frames import PlanningQuery
from scenes.io import atomic_write_text, iter_jsonl, stable_hash
from scenes.records import PredictionRecord, Status, append_prediction
from scenes.sampling import SampleBatch, TrajectorySampler, UncertainRegion
from scenes.trajectory import resample_polyline
from vlm.udav import MODES, Consensus, Mode, UdavConfig, UdavOutcome, final_for_tau, run_udav_batch


def method_names(sampler_name: str, cfg: UdavConfig) -> dict[str, Any]:
    """Method strings of the prediction records, e.g. qwen_det, qwen_medoid_k5, udav_tau0.60."""
    return {"deterministic": f"{sampler_name}_det",
            "medoid": f"{sampler_name}_medoid_k{cfg.k}",
            "udav": {tau: f"{cfg.udav_prefix}_tau{tau:.2f}" for tau in cfg.taus}}


def _batch_json(c: Consensus) -> dict[str, Any]:
    atts = c.batch.attempts
    return {
        "samples": [None if not a.ok or a.xy_px is None else np.asarray(a.xy_px).tolist() for a in atts],
        "sample_status": [a.status for a in atts],
        "sample_reasons": [a.reason for a in atts],
        "decisions": [a.decision for a in atts],
        "raw": [a.raw for a in atts],
        "valid": list(c.valid),
        "medoid_index": c.medoid,
        "u": None if c.u is None else c.u.tolist(),
        "u_max": c.u_max,
        "notes": list(c.notes),
        "latency_s": c.batch.latency_s,
        "seed": c.batch.seed,
        "meta": c.batch.meta,
    }


def _region_json(r: UncertainRegion | None, tau: float | None) -> dict[str, Any] | None:
    if r is None:
        return None
    return {"first": r.first, "last": r.last, "peak": r.peak, "box_xyxy": list(r.box_xyxy),
            "u_peak": r.u_peak, "tau": tau}


def _producer(sampler: TrajectorySampler, cfg: UdavConfig, method: str,
              tau: float | None = None) -> dict[str, Any]:
    """Provenance of a record; the hash covers only what changes that method's result."""
    fp = getattr(sampler, "fingerprint", sampler.name)
    if method.endswith("_det"):
        fields: dict[str, Any] = {"n": cfg.n}
    elif tau is None:
        fields = {"k": cfg.k, "seed": cfg.seed, "n": cfg.n}
    else:
        fields = {"k": cfg.k, "k_ref": cfg.k_ref, "seed": cfg.seed, "n": cfg.n, "tau": tau,
                  "region_tau": min(cfg.taus)}
    return {"hash": stable_hash(fp, fields, method), "sampler": sampler.name,
            "sampler_fingerprint": fp, **fields}


def _tokens(batch: SampleBatch) -> dict[str, int]:
    tok = batch.meta.get("tokens") or {}
    return {k: int(v) for k, v in tok.items() if isinstance(v, (int, float))}


def medoid_record(out: UdavOutcome, sampler: TrajectorySampler, cfg: UdavConfig,
                  method: str) -> PredictionRecord:
    """The K-sample medoid baseline record (no reconsideration)."""
    ini = out.initial
    xy = ini.medoid_xy
    status, reason = (Status.OK, None) if xy is not None else (
        Status.INVALID, f"no_valid_samples ({ini.reason_summary()})")
    extra = {"initial": _batch_json(ini), "seeds": out.seeds, "k": cfg.k,
             "tokens": _tokens(ini.batch), "stage": "initial" if xy is not None else "none"}
    return PredictionRecord(out.query.query_id, method, status, reason, xy,
                            samples=[None if not a.ok else a.xy_px for a in ini.batch.attempts],
                            u_max=ini.u_max, latency_s=ini.batch.latency_s,
                            producer=_producer(sampler, cfg, method), extra=extra)


def udav_record(out: UdavOutcome, sampler: TrajectorySampler, cfg: UdavConfig, tau: float,
                method: str) -> PredictionRecord:
    """The UDAV record at one tau: final path, all samples, u, region, decision, latencies."""
    ini, ref = out.initial, out.reconsidered
    choice = final_for_tau(out, tau)
    latency = ini.batch.latency_s + (ref.batch.latency_s if choice.triggered and ref else 0.0)
    tokens = _tokens(ini.batch)
    if choice.triggered and ref is not None:
        for k, v in _tokens(ref.batch).items():
            tokens[k] = tokens.get(k, 0) + v
    extra: dict[str, Any] = {
        "tau": tau, "stage": choice.stage, "reconsidered": choice.triggered,
        "initial": _batch_json(ini), "u": None if ini.u is None else ini.u.tolist(),
        "region": _region_json(out.region, out.region_tau) if choice.triggered else None,
        "reconsideration": _batch_json(ref) if (choice.triggered and ref is not None) else None,
        "latencies_s": {"initial": ini.batch.latency_s,
                        "reconsider": ref.batch.latency_s if (choice.triggered and ref) else 0.0},
        "tokens": tokens, "seeds": out.seeds, "k": cfg.k, "k_ref": cfg.k_ref,
        "fallback": "all_reconsidered_invalid" if choice.stage == "fallback_initial" else None,
        "notes": list(ini.notes),
    }
    return PredictionRecord(out.query.query_id, method, choice.status, choice.reason, choice.xy,
                            samples=[None if not a.ok else a.xy_px for a in ini.batch.attempts],
                            u_max=ini.u_max, decision=choice.decision, latency_s=latency,
                            producer=_producer(sampler, cfg, method, tau), extra=extra)


def deterministic_record(query: PlanningQuery, batch: SampleBatch, sampler: TrajectorySampler,
                         cfg: UdavConfig, method: str) -> PredictionRecord:
    """The single greedy prediction baseline."""
    if not batch.attempts:
        raise ValueError("a deterministic batch needs one attempt")
    a = batch.attempts[0]
    xy = None
    if a.ok:
        xy = np.asarray(a.xy_px, dtype=np.float64)
        if len(xy) != cfg.n:
            xy = resample_polyline(xy, cfg.n)
    status, reason = (Status.OK, None) if xy is not None else (Status.INVALID, a.reason or a.status)
    extra = {"raw": a.raw, "parse": a.meta, "seed": batch.seed, "tokens": _tokens(batch)}
    return PredictionRecord(query.query_id, method, status, reason, xy, latency_s=batch.latency_s,
                            producer=_producer(sampler, cfg, method), extra=extra)


def records_for(mode: Mode, sampler: TrajectorySampler, cfg: UdavConfig,
                queries: Sequence[PlanningQuery]) -> list[list[PredictionRecord]]:
    """Prediction records per query for one mode (a batch of queries, one pass)."""
    names = method_names(sampler.name, cfg)
    if mode == "deterministic":
        greedy = getattr(sampler, "greedy", None)
        if not callable(greedy):
            raise ConfigError(f"sampler {sampler.name!r} has no deterministic (greedy) mode.",
                              key="mode", fix="use --mode medoid or udav")
        return [[deterministic_record(q, greedy(q), sampler, cfg, names["deterministic"])]
                for q in queries]
    outs = run_udav_batch(sampler, queries, cfg, reconsider=(mode == "udav"))
    result = []
    for out in outs:
        recs = [medoid_record(out, sampler, cfg, names["medoid"])]
        if mode == "udav":
            recs += [udav_record(out, sampler, cfg, tau, names["udav"][tau]) for tau in cfg.taus]
        result.append(recs)
    return result


def expected_methods(mode: Mode, sampler_name: str, cfg: UdavConfig) -> list[str]:
    names = method_names(sampler_name, cfg)
    if mode == "deterministic":
        return [names["deterministic"]]
    if mode == "medoid":
        return [names["medoid"]]
    return [names["medoid"], *names["udav"].values()]


def finished_pairs(path: Path) -> dict[tuple[str, str], str | None]:
    """(query_id, method) -> producer hash of the records already in a predictions file.

    A truncated last line (a run killed while writing) is dropped and the file rewritten
    atomically without it; a malformed line elsewhere is an error.
    """
    if not path.is_file():
        return {}
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        atomic_write_text(path, "".join(lines[:-1]))
    done: dict[tuple[str, str], str | None] = {}
    for _, obj in iter_jsonl(path, "predictions file"):
        if "query_id" not in obj or "method" not in obj:
            raise DataFormatError("line without query_id/method.", path=path)
        done[(str(obj["query_id"]), str(obj["method"]))] = (obj.get("producer") or {}).get("hash")
    return done


@dataclass(frozen=True)
class PlanSummary:
    """What :func:`plan_queries` did."""

    out_path: Path
    n_queries: int
    n_skipped: int
    n_records: int
    status_counts: dict[str, dict[str, int]]
    reconsidered: dict[str, int]


def plan_queries(sampler: TrajectorySampler, queries: Iterable[PlanningQuery], out_path: str | Path,
                 *, mode: Mode = "udav", cfg: UdavConfig | None = None, progress: bool = True,
                 on_batch: Callable[[int], None] | None = None) -> PlanSummary:
    """Plan every query and append its records to ``out_path`` (resumable).

    Queries whose records are all present are skipped; a killed run loses at most the
    batch in flight (and the response cache makes redoing it free of model calls).
    """
    if mode not in MODES:
        raise ConfigError(f"mode {mode!r} is not one of {list(MODES)}.", key="mode")
    cfg = cfg or UdavConfig()
    out_path = Path(out_path)
    want = expected_methods(mode, sampler.name, cfg)
    done = finished_pairs(out_path)
    names = method_names(sampler.name, cfg)
    expect = {names["deterministic"]: _producer(sampler, cfg, names["deterministic"])["hash"],
              names["medoid"]: _producer(sampler, cfg, names["medoid"])["hash"],
              **{m: _producer(sampler, cfg, m, t)["hash"] for t, m in names["udav"].items()}}
    stale = sorted(k for k, h in done.items() if k[1] in want and h != expect[k[1]])
    if stale:
        qid, m = stale[0]
        raise ConfigError(f"{out_path} already holds {len(stale)} record(s) made with another "
                          f"configuration (first: {m!r} for {qid}).", key="out",
                          fix="write to a new --out file, or delete the old one")
    qs = list(queries)
    todo = [q for q in qs if any((q.query_id, m) not in done for m in want)]
    counts: dict[str, Counter[str]] = {m: Counter() for m in want}
    recon: Counter[str] = Counter()
    n_rec = 0
    bar = tqdm(total=len(todo), desc=f"plan {sampler.name} ({mode})", unit="query", disable=not progress)
    for start in range(0, len(todo), cfg.batch_size):
        chunk = todo[start:start + cfg.batch_size]
        for recs in records_for(mode, sampler, cfg, chunk):
            for rec in recs:
                counts[rec.method][str(rec.status)] += 1
                if rec.extra.get("reconsidered"):
                    recon[rec.method] += 1
                key = (rec.query_id, rec.method)
                if key in done:
                    if done[key] != rec.producer["hash"]:
                        raise ConfigError(
                            f"{out_path} already holds {rec.method!r} for {rec.query_id} made with "
                            f"another configuration (producer {done[key]}, now {rec.producer['hash']}).",
                            key="out", fix="write to a new --out file, or delete the old one")
                    continue
                append_prediction(out_path, rec)
                n_rec += 1
        bar.update(len(chunk))
        if on_batch is not None:
            on_batch(start + len(chunk))
    bar.close()
    return PlanSummary(out_path, len(qs), len(qs) - len(todo), n_rec,
                       {m: dict(c) for m, c in counts.items()}, dict(recon))
