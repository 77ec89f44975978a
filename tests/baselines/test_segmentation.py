"""Segmentation baseline: metrics, data (LabelMe -> masks, errors), augmentation, models, inference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from baselines.segmentation.config import (
    AugmentConfig,
    DataConfig,
    FlightSpec,
    InferConfig,
    ModelConfig,
    SplitSpec,
)
from baselines.segmentation.data import ArraySample, LabelledFrame, collect_frames, random_crop
from baselines.segmentation.infer import (
    load_probabilities,
    predict_images,
    predict_proba,
    save_probabilities,
)
from baselines.segmentation.metrics import confusion_matrix, metrics_from_confusion
from baselines.segmentation.models import SEGFORMER_VARIANTS, build_model
from scenes.classes import ClassMap
from scenes.errors import DataFormatError
from scenes.frames import Frame
from scenes.images import write_rgb

#: Three classes are enough to exercise everything; tiny images keep the tests fast.
CLASSES = ClassMap(("background", "water", "tree"))
TINY = ModelConfig(family="segformer", variant="b0", hidden_sizes=(8, 16, 32, 64),
                   depths=(1, 1, 1, 1), num_attention_heads=(1, 1, 2, 4), decoder_hidden_size=32)


def frame_pair(seed: int, h: int = 64, w: int = 96) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """A textured frame with a water rectangle and a tree disc, its mask and LabelMe shapes."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(120, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    x0, y0 = int(rng.integers(4, w // 2)), int(rng.integers(4, h // 2))
    x1, y1 = x0 + w // 3, y0 + h // 3
    mask[y0:y1, x0:x1] = 1
    cx, cy, r = int(rng.integers(10, w - 10)), int(rng.integers(10, h - 10)), 7
    yy, xx = np.mgrid[:h, :w]
    disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    mask[disc] = 2
    img[mask == 1] = (40, 80, 200)
    img[mask == 2] = (30, 140, 40)
    img = np.clip(img.astype(np.int16) + rng.integers(-10, 10, img.shape), 0, 255).astype(np.uint8)
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    shapes = [
        {"label": "water", "points": [[x0 - 0.5, y0 - 0.5], [x1 - 0.5, y0 - 0.5],
                                      [x1 - 0.5, y1 - 0.5], [x0 - 0.5, y1 - 0.5]]},
        {"label": "tree", "points": np.c_[cx + r * np.cos(ang), cy + r * np.sin(ang)].tolist()},
    ]
    return img, mask, shapes


def make_flight(root: Path, n: int = 6, h: int = 64, w: int = 96, bad: dict | None = None) -> Path:
    """A flight folder in the real-flight layout with LabelMe labels on every frame.

    ``bad``: {"unknown_label": frame index} or {"wrong_size": frame index} plants an error.
    """
    from ingest.writer import write_flight, write_labelme

    bad = bad or {}
    frames = []
    (root / "frames").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img, _, shapes = frame_pair(i, h, w)
        p = write_rgb(root / "frames" / f"f{i:03d}.png", img)
        frames.append(Frame(f"f{i:03d}", p, float(i)))
        if bad.get("unknown_label") == i:
            shapes.append({"label": "spaceship", "points": [[1, 1], [5, 1], [5, 5]]})
        lh, lw = (h + 8, w) if bad.get("wrong_size") == i else (h, w)
        image_ref = "missing.png" if bad.get("wrong_size") == i else f"../frames/f{i:03d}.png"
        write_labelme(root / "labels" / f"f{i:03d}.json", shapes, image_ref, lh, lw)
    write_flight(root, "tiny", frames)
    return root


# ------------------------------------------------------------------ metrics


def test_metrics_match_hand_computed_confusion_with_ignore_and_absent_class():
    # 4 classes; class 3 absent from GT *and* prediction, class 2 absent from GT but predicted.
    gt = np.array([[0, 0, 1, 1],
                   [0, 255, 1, 255],
                   [0, 0, 1, 1]])
    pr = np.array([[0, 1, 1, 1],
                   [2, 3, 1, 0],      # the 3 and the 0 fall on ignore pixels: not counted
                   [0, 0, 2, 1]])
    conf = confusion_matrix(gt, pr, 4)
    expected = np.array([[3, 1, 1, 0],   # gt 0: five pixels -> 0,1,2,0,0
                         [0, 4, 1, 0],   # gt 1: five pixels -> 1,1,1,2,1
                         [0, 0, 0, 0],
                         [0, 0, 0, 0]])
    np.testing.assert_array_equal(conf, expected)
    m = metrics_from_confusion(conf, ("a", "b", "c", "d"))
    # IoU_0 = 3 / (3 + 0 + 2) ; IoU_1 = 4 / (4 + 1 + 1) ; IoU_2 = 0 / (0 + 2 + 0) ; IoU_3 = 0/0
    np.testing.assert_allclose(m.iou[:3], [3 / 5, 4 / 6, 0.0])
    assert np.isnan(m.iou[3])
    assert m.miou == pytest.approx((3 / 5 + 4 / 6 + 0.0) / 3)
    assert m.pixel_accuracy == pytest.approx(7 / 10)
    d = m.to_dict()
    assert d["per_class_iou"]["d"] is None and d["n_pixels"] == 10


def test_perfect_prediction_scores_one_and_ignore_only_is_nan():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 3, (20, 20))
    m = metrics_from_confusion(confusion_matrix(gt, gt, 5))
    assert m.miou == pytest.approx(1.0) and m.pixel_accuracy == pytest.approx(1.0)
    assert np.isnan(m.iou[3:]).all()
    empty = metrics_from_confusion(confusion_matrix(np.full((4, 4), 255), np.zeros((4, 4)), 3))
    assert np.isnan(empty.miou)


# ------------------------------------------------------------------ data


def test_labelme_frames_rasterise_to_the_class_map_ids(tmp_path):
    root = make_flight(tmp_path / "f", n=2)
    img, mask, _ = frame_pair(0)
    s = LabelledFrame("tiny", "f000", root / "frames" / "f000.png", root / "labels" / "f000.json",
                      CLASSES.names)
    image, got = s.load()
    assert image.shape == (64, 96, 3) and got.shape == (64, 96) and got.dtype == np.uint8
    # polygon rasterisation may differ from the hand-made mask on boundary pixels only
    assert (got == mask).mean() > 0.97
    assert set(np.unique(got)) == {0, 1, 2}


def test_unknown_label_fails_naming_the_file(tmp_path):
    root = make_flight(tmp_path / "f", n=4, bad={"unknown_label": 2})
    split = collect_frames(DataConfig(flights=(FlightSpec(root, test_fraction=0.25),),
                                      split=SplitSpec(block_size=1, val_fraction=0.0)), CLASSES)
    target = next(s for s in split.train + split.test if s.name.endswith("f002"))
    with pytest.raises(DataFormatError, match=r"f002\.json.*spaceship"):
        target.load()
    ignoring = LabelledFrame(target.flight, target.frame_id, target.image_path, target.label_path,
                             CLASSES.names, unknown_labels="ignore")
    assert ignoring.load()[1].shape == (64, 96)


def test_mask_of_the_wrong_size_fails_naming_the_file(tmp_path):
    root = make_flight(tmp_path / "f", n=3, bad={"wrong_size": 1})
    s = LabelledFrame("tiny", "f001", root / "frames" / "f001.png", root / "labels" / "f001.json",
                      CLASSES.names)
    with pytest.raises(DataFormatError, match=r"f001\.json.*96x72.*96x64"):
        s.load()


def test_block_split_keeps_frames_disjoint(tmp_path):
    root = make_flight(tmp_path / "f", n=8)
    split = collect_frames(DataConfig(flights=(FlightSpec(root, n_test_frames=2),),
                                      split=SplitSpec(block_size=2, val_fraction=0.25)), CLASSES)
    ids = split.ids()
    assert len(ids["test"]) == 2 and len(ids["val"]) == 2 and len(ids["train"]) == 4
    assert len(set(ids["train"]) | set(ids["val"]) | set(ids["test"])) == 8


def test_random_crop_is_seeded_and_marks_outside_pixels_ignore():
    img, mask, _ = frame_pair(3)
    aug = AugmentConfig(scale_min=0.5, scale_max=0.5, max_angle_deg=20)
    a = random_crop(img, mask, 80, aug, np.random.default_rng(5))
    b = random_crop(img, mask, 80, aug, np.random.default_rng(5))
    c = random_crop(img, mask, 80, aug, np.random.default_rng(6))
    assert a[0].shape == (80, 80, 3) and a[1].shape == (80, 80)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    # at scale 0.5 an 80 px crop covers 160 source px: more than the 96x64 frame -> ignore border
    assert (a[1] == 255).any()
    assert set(np.unique(a[1])) <= {0, 1, 2, 255}


def test_identity_crop_reproduces_the_frame():
    img, mask, _ = frame_pair(1, 64, 64)
    none = AugmentConfig(scale_min=1, scale_max=1, max_angle_deg=0, hflip=False, vflip=False,
                         rot90=False, brightness=0, contrast=0, saturation=0, hue_deg=0)
    out_img, out_mask = random_crop(img, mask, 64, none, np.random.default_rng(0))
    np.testing.assert_array_equal(out_mask, mask)
    np.testing.assert_array_equal(out_img, img)


# ------------------------------------------------------------------ models


@pytest.mark.parametrize("spec", [
    TINY,
    ModelConfig(family="smp", arch="Unet", encoder_name="resnet18"),
], ids=["segformer-tiny", "smp-unet"])
def test_models_return_logits_at_input_size_and_step(spec):
    model = build_model(spec, 3, CLASSES.names, seed=0)
    x = torch.rand(2, 3, 50, 70)  # not a multiple of the stride: padded and cropped back
    out = model(x)
    assert out.shape == (2, 3, 50, 70)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    loss = torch.nn.functional.cross_entropy(out, torch.zeros(2, 50, 70, dtype=torch.long))
    loss.backward()
    opt.step()
    assert model.weights_report.status == "random" and model.weights_report.warning


def test_published_variant_sizes():
    from baselines.segmentation.models import segformer_config

    assert SEGFORMER_VARIANTS["b5"]["depths"] == (3, 6, 40, 3)
    cfg = segformer_config(ModelConfig(variant="b2"), 9)
    assert cfg.hidden_sizes == [64, 128, 320, 512] and cfg.depths == [3, 4, 6, 3]
    assert cfg.decoder_hidden_size == 768 and cfg.num_labels == 9


def test_same_seed_same_init_and_missing_weights_fall_back_with_warning(tmp_path):
    a = build_model(TINY, 3, seed=1)
    b = build_model(TINY, 3, seed=1)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    spec = ModelConfig(**{**TINY.__dict__, "pretrained": str(tmp_path / "no-such-weights")})
    m = build_model(spec, 3, seed=1)
    assert m.weights_report.status == "random"
    assert "no-such-weights" in m.weights_report.warning and "RANDOM" in m.weights_report.warning
    from scenes.errors import BackendError

    with pytest.raises(BackendError, match="no-such-weights"):
        build_model(ModelConfig(**{**spec.__dict__, "require_weights": True}), 3)


def test_pretrained_weights_load_from_a_local_folder(tmp_path):
    from transformers import SegformerForSemanticSegmentation

    from baselines.segmentation.models import segformer_config

    ref = SegformerForSemanticSegmentation(segformer_config(TINY, 5))
    ref.save_pretrained(tmp_path / "w")
    spec = ModelConfig(**{**TINY.__dict__, "pretrained": str(tmp_path / "w")})
    m = build_model(spec, 3, CLASSES.names)  # 5 -> 3 classes: the head is re-initialised
    assert m.weights_report.status == "pretrained" and m.weights_report.mismatched_keys > 0
    enc = next(k for k in ref.state_dict() if k.startswith("segformer.") and k.endswith("proj.weight"))
    assert torch.equal(m.net.state_dict()[enc], ref.state_dict()[enc])


# ------------------------------------------------------------------ inference


@pytest.mark.parametrize("mode", ["slide", "resize", "whole"])
def test_inference_returns_full_resolution_probabilities(mode):
    model = build_model(TINY, 3, seed=0)
    img, _, _ = frame_pair(0, 70, 150)
    probs = predict_proba(model, img, InferConfig(mode=mode, window=48, stride=32,
                                                  resize_long_side=64), window=48)
    assert probs.shape == (3, 70, 150) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)


def test_sliding_window_equals_whole_frame_for_a_pointwise_model():
    class Pointwise(torch.nn.Module):
        num_classes = 2

        def forward(self, x):
            return torch.cat([x[:, :1], 1 - x[:, :1]], 1) * 5

    img, _, _ = frame_pair(2, 70, 150)
    whole = predict_proba(Pointwise(), img, InferConfig(mode="whole"), window=48)
    slide = predict_proba(Pointwise(), img, InferConfig(mode="slide", window=48, stride=20),
                          window=48)
    np.testing.assert_allclose(slide, whole, atol=1e-6)


def test_probabilities_round_trip_and_prediction_files(tmp_path):
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(3), size=(20, 30)).transpose(2, 0, 1).astype(np.float32)
    save_probabilities(tmp_path / "p.npz", p, CLASSES.names)
    back, names = load_probabilities(tmp_path / "p.npz")
    assert names == CLASSES.names and back.shape == p.shape
    assert np.abs(back - p).max() <= 0.5 / 255 + 1e-6
    model = build_model(TINY, 3, seed=0)
    img, _, _ = frame_pair(0)
    done = predict_images(model, [("tiny/f000", img)], tmp_path / "pred", CLASSES,
                          InferConfig(window=48), window=48, progress=False)
    assert (tmp_path / "pred" / done[0].mask).is_file()
    assert (tmp_path / "pred" / done[0].overlay).is_file()
    probs, _ = load_probabilities(tmp_path / "pred" / done[0].probs)
    assert probs.shape == (3, 64, 96)


def test_array_sample_checks_shapes():
    from baselines.segmentation.data import FrameCache

    s = ArraySample("bad", np.zeros((8, 8, 3), np.uint8), np.zeros((8, 9), np.uint8))
    with pytest.raises(DataFormatError, match="bad.*9x8"):
        FrameCache([s], 3).get(0)


def test_pretrained_weights_of_another_variant_are_refused(tmp_path):
    from transformers import SegformerForSemanticSegmentation

    from baselines.segmentation.models import segformer_config
    from scenes.errors import ConfigError

    other = ModelConfig(**{**TINY.__dict__, "hidden_sizes": (16, 32, 32, 64)})
    SegformerForSemanticSegmentation(segformer_config(other, 3)).save_pretrained(tmp_path / "w")
    with pytest.raises(ConfigError, match="model.variant"):
        build_model(ModelConfig(**{**TINY.__dict__, "pretrained": str(tmp_path / "w")}), 3)
