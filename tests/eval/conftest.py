"""Small deterministic prediction/reference files for the evaluator tests (made by code)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scenes.records import PredictionRecord, ReferenceRecord, write_predictions, write_references


def make_dataset(out: Path, *, n_frames: int = 12, seed: int = 0, kind: str = "pathguide"
                 ) -> tuple[Path, Path]:
    """Two flights x n_frames queries; methods 'good' (noise 5 px), 'bad' (noise 20 px,
    one invalid per flight, one query missing), 'udav' (u_max, latency, K=5 samples)."""
    rng = np.random.default_rng(seed)
    refs, preds = [], []
    for flight in ("D1", "D2"):
        for i in range(n_frames):
            qid = f"{flight}/f{i:03d}/1"
            start = rng.uniform(100, 400, size=2)
            wp = start + np.cumsum(np.abs(rng.normal(8, 3, size=(20, 2))), axis=0)
            refs.append(ReferenceRecord(qid, flight, f"f{i:03d}", kind, wp))
            preds.append(PredictionRecord(qid, "good", "ok", None, wp + rng.normal(0, 5, wp.shape),
                                          producer={"hash": "aaa"}))
            if i == 0:
                preds.append(PredictionRecord(qid, "bad", "invalid", "unparseable output", None))
            elif i != 1:
                preds.append(PredictionRecord(qid, "bad", "ok", None, wp + rng.normal(0, 20, wp.shape),
                                              producer={"hash": "bbb"}))
            spread = rng.uniform(2, 30)
            samples = [wp + rng.normal(0, spread, wp.shape) for _ in range(5)]
            preds.append(PredictionRecord(qid, "udav", "ok", None, samples[0], samples=samples,
                                          u_max=spread / 20, latency_s=10 + spread / 10,
                                          producer={"hash": "ccc"}))
    rpath, ppath = out / f"refs_{kind}.jsonl", out / f"preds_{kind}.jsonl"
    write_references(rpath, refs)
    write_predictions(ppath, preds)
    return rpath, ppath


@pytest.fixture()
def dataset(tmp_path: Path) -> tuple[Path, Path]:
    return make_dataset(tmp_path)
