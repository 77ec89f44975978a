"""A few LoRA steps on the tiny offline Qwen2.5-VL, D1 -> D2, with the evaluation hook.

The whole recipe runs for real on CPU (no 4-bit here): chat samples from two synthetic
flights, the accelerate loop, checkpoints, the adapter reloaded by the planner's
transformers backend, greedy planning of held-out queries scored by
``eval.metrics.score_pair``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from eval.metrics import score_pair
from scenes.records import read_predictions
from tests.vlm_finetune.conftest import TEST_MAX_PIXELS, tiny_recipe
from vlm.finetune.dataset import collate, encode_sample
from vlm.finetune.run import prepare_data, run_finetune
from vlm.finetune.train import finished_stage, plan_stage
from vlm.parser import REASONS


@pytest.fixture(scope="module")
def trained(tiny_qwen_dir: Path, sample_flight: Path, second_flight: Path,
            tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    cfg = tiny_recipe(tiny_qwen_dir, tmp_path_factory.mktemp("ft"), sample_flight, second_flight)
    lines: list[str] = []
    result = run_finetune(cfg, score_fn=score_pair, echo=lines.append, progress=False)
    return cfg, result, lines


def _rows(stage_dir: Path) -> list[dict[str, float]]:
    with open(stage_dir / "loss_curve.csv") as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def _loss(model, processor, sample) -> float:  # type: ignore[no-untyped-def]
    import torch

    batch = collate([encode_sample(processor, sample)], processor.tokenizer.pad_token_id)
    with torch.no_grad():
        return float(model(**batch).loss)


def test_loss_is_finite_and_falls(trained) -> None:  # type: ignore[no-untyped-def]
    cfg, result, lines = trained
    d1 = result.stages[0]
    rows = _rows(d1.stage_dir)
    assert [int(r["step"]) for r in rows] == list(range(1, d1.total_steps + 1))
    assert d1.total_steps == 4  # 2 samples, batch 1, 2 epochs
    losses = np.array([r["loss"] for r in rows])
    assert np.all(np.isfinite(losses))
    # Same two samples every epoch: the last epoch's mean loss is well below the first's.
    assert losses[-2:].mean() < losses[:2].mean() - 0.1
    assert rows[0]["lr"] > rows[-1]["lr"]  # cosine decay
    assert (d1.stage_dir / "loss_curve.png").stat().st_size > 1000
    assert any("stage d1:" in ln and "loss" in ln for ln in lines)
    assert any("tokens per sample" in ln for ln in lines)


def test_adapter_and_checkpoints_on_disk(trained) -> None:  # type: ignore[no-untyped-def]
    cfg, result, _ = trained
    for st in result.stages:
        assert (st.adapter_dir / "adapter_config.json").is_file()
        assert (st.adapter_dir / "adapter_model.safetensors").is_file()
        ckpts = sorted(p.name for p in (st.stage_dir / "checkpoints").glob("step-*"))
        assert len(ckpts) <= cfg.keep_checkpoints
        assert (st.stage_dir / "checkpoints" / "latest").read_text().strip() == ckpts[-1]
        assert not list((st.stage_dir / "checkpoints").glob(".*tmp*"))
    manifest = json.loads(result.manifest.read_text())
    assert manifest["model_ids"]["d1"].endswith("d1/adapter")


def test_adapter_reloads_through_the_planner_backend(trained, tiny_qwen_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig
    from vlm.sampler import SamplerConfig, VlmSampler

    cfg, result, _ = trained
    _, samples = prepare_data(cfg)
    base = TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                                  max_pixels=TEST_MAX_PIXELS))
    tuned = TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                                   max_pixels=TEST_MAX_PIXELS,
                                                   adapter=str(result.stages[0].adapter_dir)))
    assert base.adapter_hash is None and tuned.adapter_hash is not None
    # The reloaded adapter is the trained one: it fits its training samples better than the base.
    for s in samples["d1"]:
        assert _loss(tuned.model, tuned.processor, s) < _loss(base.model, base.processor, s) - 0.2
    sampler = VlmSampler(tuned, SamplerConfig(max_pixels=TEST_MAX_PIXELS, max_tokens=24))
    batch = sampler.greedy(samples["d1"][0].query, seed=0)
    (attempt,) = batch.attempts
    assert attempt.ok or attempt.reason in REASONS
    assert batch.meta["tokens"]["completion"] > 0


def test_stage_two_continues_from_stage_one(trained, tiny_qwen_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from peft import PeftModel
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    cfg, result, _ = trained
    _, samples = prepare_data(cfg)
    d1, d2 = result.stages
    st2 = cfg.stages[1]
    plan = plan_stage(len(samples[st2.name]), cfg, st2, n_devices=1)
    first = samples[st2.name][plan.step_indices(0, cfg.seed, 0, 1)[0][0]]
    processor = AutoProcessor.from_pretrained(tiny_qwen_dir)
    model = PeftModel.from_pretrained(Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen_dir),
                                      str(d1.adapter_dir)).eval()
    # Stage 2's first logged loss is the D1 adapter's loss on its first batch.
    assert _rows(d2.stage_dir)[0]["loss"] == pytest.approx(_loss(model, processor, first), rel=1e-4)


def test_comparison_table(trained) -> None:  # type: ignore[no-untyped-def]
    cfg, result, _ = trained
    got = [(r.condition, r.dataset) for r in result.rows]
    assert got == [(c, d) for c in ("zero-shot", "D1", "D1 -> D2") for d in ("D1", "D2", "combined")]
    metric_names = set(score_pair(np.array([[0, 0], [1, 1.0]]), np.array([[0, 0], [1, 1.0]])).as_dict())
    for r in result.rows:
        assert r.n_queries == (2 if r.dataset == "combined" else 1)
        assert r.n_valid + sum(r.invalid_reasons.values()) == r.n_queries
        assert set(r.invalid_reasons) <= set(REASONS)
        assert set(r.metrics) == metric_names
        assert (r.n_valid == 0) == all(math.isnan(v) for v in r.metrics.values())
    table = json.loads(result.table_json.read_text())
    assert [(t["condition"], t["dataset"]) for t in table] == got
    with open(result.table_csv) as fh:
        header = next(csv.reader(fh))
    assert {"condition", "dataset", "valid_pct", "ade", "mid_ade", "chamfer", "hausdorff"} <= set(header)
    preds = read_predictions(cfg.output_dir / "eval" / "D1_D2" / "predictions.jsonl")
    assert len(preds) == 2 and all(p.method == "qwen_det" for p in preds)
    assert all(p.ok or p.reason in REASONS for p in preds)


def test_rerun_does_no_work(trained) -> None:  # type: ignore[no-untyped-def]
    cfg, result, _ = trained
    pred_files = sorted((cfg.output_dir / "eval").glob("*/predictions.jsonl"))
    before = {p: p.read_text() for p in pred_files}
    again = run_finetune(cfg, score_fn=score_pair, echo=lambda s: None, progress=False)
    assert [s.key for s in again.stages] == [s.key for s in result.stages]
    assert again.rows == result.rows
    assert {p: p.read_text() for p in pred_files} == before  # no query planned twice
    # --stage d1_d2: the other conditions' rows come from the earlier run, the table stays whole.
    only = run_finetune(cfg, score_fn=score_pair, only_stage="d1_d2", echo=lambda s: None, progress=False)
    assert [s.name for s in only.stages] == ["d1_d2"]
    assert only.rows == result.rows


def test_killed_stage_resumes_where_it_stopped(trained, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    cfg, result, _ = trained
    single = replace(cfg, output_dir=tmp_path / "ft", stages=cfg.stages[:1])

    class Killed(Exception):
        pass

    def kill_at_3(step: int, loss: float) -> None:
        if step == 3:
            raise Killed

    with pytest.raises(Killed):
        run_finetune(single, evaluate=False, on_step=kill_at_3, echo=lambda s: None, progress=False)
    stage_dir = tmp_path / "ft" / "d1"
    assert (stage_dir / "checkpoints" / "latest").read_text().strip() == "step-000002"
    assert finished_stage(stage_dir) is None
    resumed = run_finetune(single, evaluate=False, echo=lambda s: None, progress=False)
    (st,) = resumed.stages
    assert st.resumed_from_step == 2
    # The resumed run reproduces the uninterrupted run step for step.
    full = _rows(result.stages[0].stage_dir)
    again = _rows(stage_dir)
    assert [r["step"] for r in again] == [r["step"] for r in full]
    np.testing.assert_allclose([r["loss"] for r in again], [r["loss"] for r in full], rtol=1e-4)


def test_merged_model_equals_base_plus_adapter(trained, tiny_qwen_dir: Path, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import torch
    from peft import PeftModel
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    from vlm.finetune.train import merge_adapter

    cfg, result, _ = trained
    adapter = result.stages[0].adapter_dir
    merged_dir = merge_adapter(str(tiny_qwen_dir), adapter, tmp_path / "merged", cfg, "cpu")
    merged = Qwen2_5_VLForConditionalGeneration.from_pretrained(merged_dir).eval()
    peft_model = PeftModel.from_pretrained(Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen_dir),
                                           str(adapter)).eval()
    processor = AutoProcessor.from_pretrained(merged_dir)  # the processor is saved beside it
    _, samples = prepare_data(cfg)
    batch = collate([encode_sample(processor, samples["d1"][0])], processor.tokenizer.pad_token_id)
    with torch.no_grad():
        a = merged(**batch).logits
        b = peft_model(**batch).logits
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
