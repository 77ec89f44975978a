"""PathGuide queries -> chat samples: the planner's exact views, the label mask, the answer."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from scenes.errors import ConfigError
from tests.vlm_finetune.conftest import TEST_MAX_PIXELS, flight_sources
from vlm import geometry as geo
from vlm.finetune.dataset import (
    IGNORE_INDEX,
    build_samples,
    chat_messages,
    collate,
    dataset_stats,
    encode_sample,
    flight_queries,
    load_flights,
    load_views,
    sample_token_counts,
)
from vlm.finetune.recipe import DataConfig
from vlm.parser import parse_waypoints


@pytest.fixture(scope="module")
def data_cfg(sample_flight: Path, second_flight: Path) -> DataConfig:
    return DataConfig(flights=flight_sources(sample_flight, second_flight), max_pixels=TEST_MAX_PIXELS)


@pytest.fixture(scope="module")
def d1_queries(data_cfg: DataConfig):  # type: ignore[no-untyped-def]
    flights = load_flights(data_cfg)
    return flight_queries(flights["D1"], data_cfg.flights[0])


@pytest.fixture(scope="module")
def processor(tiny_qwen_dir: Path):  # type: ignore[no-untyped-def]
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(tiny_qwen_dir)


def test_block_split_of_the_planning_frames(d1_queries) -> None:  # type: ignore[no-untyped-def]
    by_frame: dict[str, set[str]] = {}
    for q in d1_queries:
        by_frame.setdefault(q.frame_id, set()).add(q.split)
    # Every PathGuide of a frame shares its split; 1 of the 4 planning frames is test.
    assert all(len(s) == 1 for s in by_frame.values())
    assert sorted(next(iter(s)) for s in by_frame.values()) == ["test", "train", "train", "train"]


def test_order_is_deterministic_by_seed(d1_queries, data_cfg: DataConfig) -> None:  # type: ignore[no-untyped-def]
    train = [q for q in d1_queries if q.split == "train"]
    a = [s.query.query_id for s in build_samples(train, data_cfg, seed=0)]
    b = [s.query.query_id for s in build_samples(list(reversed(train)), data_cfg, seed=0)]
    c = [s.query.query_id for s in build_samples(train, data_cfg, seed=1)]
    assert a == b  # independent of the input order
    assert sorted(a) == sorted(c) == sorted(q.query_id for q in train)
    assert a != c
    assert len(a) == 15  # 3 train frames x 5 PathGuides


def test_answer_is_the_pathguide_in_the_model_convention(d1_queries, data_cfg: DataConfig) -> None:  # type: ignore[no-untyped-def]
    train = [q for q in d1_queries if q.split == "train"]
    for s in build_samples(train, data_cfg, seed=0):
        v1 = s.views.view1
        assert v1.height * v1.width <= TEST_MAX_PIXELS and v1.height % 28 == 0 and v1.width % 28 == 0
        w, h = geo.answer_bounds(v1, "input_px")
        parsed = parse_waypoints(s.answer_text, n=16, width=w, height=h)
        assert parsed.ok, parsed.detail
        back = geo.to_image1(parsed.xy, v1, "input_px")
        ref = s.query.reference.resampled(16).xy_px
        # Rounding to whole input pixels: at most half a view pixel per axis in Image 1 px.
        sx, sy = v1.scale_xy
        tol = 0.5 * np.hypot(1 / sx, 1 / sy) + 1.0  # + the 1 px endpoint tolerance of PathGuides
        assert np.max(np.linalg.norm(back - ref, axis=1)) <= tol


def test_views_and_prompt_equal_the_planners(d1_queries, data_cfg: DataConfig, tiny_qwen_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from vlm.backends.transformers_backend import TransformersBackend, TransformersConfig
    from vlm.prompts import render_initial
    from vlm.sampler import SamplerConfig, VlmSampler

    backend = TransformersBackend(TransformersConfig(model=str(tiny_qwen_dir), device="cpu",
                                                     max_pixels=TEST_MAX_PIXELS))
    sampler = VlmSampler(backend, SamplerConfig(max_pixels=TEST_MAX_PIXELS))
    samples = build_samples([q for q in d1_queries if q.split == "train"][:3], data_cfg, seed=0)
    for s in samples:
        scene, _ = sampler._scene(s.query)
        assert render_initial(scene.geom) == s.prompt_text
        i1, i2 = load_views(s)
        assert scene.i1.view == s.views.view1 and scene.i2.view == s.views.view2
        np.testing.assert_array_equal(scene.i1.rgb, i1)
        np.testing.assert_array_equal(scene.i2.rgb, i2)


def test_labels_cover_only_the_answer(d1_queries, data_cfg: DataConfig, processor) -> None:  # type: ignore[no-untyped-def]
    samples = build_samples([q for q in d1_queries if q.split == "train"], data_cfg, seed=0)[:3]
    tok = processor.tokenizer
    image_id = tok.convert_tokens_to_ids("<|image_pad|>")
    for s in samples:
        enc = encode_sample(processor, s)
        ids, labels = enc["input_ids"], enc["labels"]
        n_prompt = enc["n_prompt_tokens"]
        assert ids.shape == labels.shape == enc["attention_mask"].shape == enc["mm_token_type_ids"].shape
        # Prompt (text + both images) is masked, the answer and <|im_end|> are labelled as themselves.
        assert bool((labels[:n_prompt] == IGNORE_INDEX).all())
        assert bool((labels[n_prompt:] == ids[n_prompt:]).all())
        assert bool((labels[ids == image_id] == IGNORE_INDEX).all())
        assert tok.decode(labels[labels != IGNORE_INDEX]) == s.answer_text + "<|im_end|>"
        # The prompt part is exactly what the planner feeds at inference (generation prompt).
        prompt = processor.apply_chat_template(chat_messages(s), add_generation_prompt=True, tokenize=False)
        assert prompt.endswith("<|im_start|>assistant\n")
        n_visual = s.views.view1.visual_tokens + s.views.view2.visual_tokens
        assert int((ids == image_id).sum()) == n_visual
        # The statistics' token count (no pixels read) equals the encoded length.
        total, answer, visual = sample_token_counts(tok, s, prompt)
        assert (total, answer, visual) == (ids.numel(), ids.numel() - n_prompt, n_visual)
    batch = collate([encode_sample(processor, s) for s in samples], tok.pad_token_id)
    lengths = [int(encode_sample(processor, s)["input_ids"].numel()) for s in samples]
    assert batch["input_ids"].shape == (3, max(lengths))
    for row, n in enumerate(lengths):
        assert bool((batch["labels"][row, n:] == IGNORE_INDEX).all())
        assert bool((batch["attention_mask"][row, n:] == 0).all())
    assert batch["image_grid_thw"].shape == (6, 3)


def test_stats_describe_the_set(d1_queries, data_cfg: DataConfig, processor) -> None:  # type: ignore[no-untyped-def]
    samples = build_samples([q for q in d1_queries if q.split == "train"], data_cfg, seed=0)
    stats = dataset_stats(samples, processor)
    assert stats.n_samples == 15 and sum(stats.per_flight.values()) == 15
    assert stats.tokens_min <= stats.tokens_median <= stats.tokens_max
    assert stats.image1_sizes == {"480x270": 15}
    assert "15 samples" in stats.describe()
    with pytest.raises(ConfigError, match="empty"):
        dataset_stats([], processor)


def test_missing_images_are_one_clear_error(sample_flight: Path, tmp_path: Path, data_cfg: DataConfig) -> None:
    copy = tmp_path / "flight"
    shutil.copytree(sample_flight, copy)
    cfg = replace(data_cfg, flights=(replace(data_cfg.flights[0], path=copy),))
    queries = flight_queries(next(iter(load_flights(cfg).values())), cfg.flights[0])
    train = [q for q in queries if q.split == "train"]
    victim = Path(train[0].image_path)
    victim.unlink()
    n_missing = sum(Path(q.image_path) == victim for q in train)
    with pytest.raises(ConfigError, match=rf"{n_missing} of {len(train)} training images are missing; "
                       rf"first: {victim}"):
        build_samples(train, cfg, seed=0)
