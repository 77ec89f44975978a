"""Segmentation trainer: loss falls, kill-and-resume == uninterrupted, smp family, b5 step, CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from baselines.segmentation.config import (
    AugmentConfig,
    DataConfig,
    FlightSpec,
    InferConfig,
    ModelConfig,
    SegmentationConfig,
    SplitSpec,
    TrainConfig,
    load_segmentation_config,
)
from baselines.segmentation.data import ArraySample, FrameSplit
from baselines.segmentation.train import Trainer
from scenes.errors import ConfigError
from tests.baselines.test_segmentation import CLASSES, TINY, frame_pair, make_flight


def tiny_split(n_train: int = 4, n_val: int = 1) -> FrameSplit:
    def s(i: int) -> ArraySample:
        img, mask, _ = frame_pair(i)
        return ArraySample(f"tiny/f{i:03d}", img, mask)

    return FrameSplit(tuple(s(i) for i in range(n_train)),
                      tuple(s(100 + i) for i in range(n_val)), ())


def tiny_config(**train) -> SegmentationConfig:
    t = dict(epochs=3, batch_size=4, crop_size=48, crops_per_frame=2, lr=3e-3,
             warmup_fraction=0.0, progress=False, seed=0)
    t.update(train)
    return SegmentationConfig(model=TINY, train=TrainConfig(**t),
                              augment=AugmentConfig(max_angle_deg=5),
                              infer=InferConfig(window=48, batch_size=4))


def test_tiny_config_trains_and_the_loss_falls(tmp_path):
    cfg = tiny_config(epochs=4, crops_per_frame=4, class_weights="inverse_frequency")
    result = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path).fit()
    losses = [r.train_loss for r in result.history]
    assert losses[-1] < 0.8 * losses[0], losses
    assert all(r.val_miou is not None for r in result.history)
    # outputs: per-epoch metrics, class weights, manifest with the random-init warning
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 5
    weights = json.loads((tmp_path / "class_weights.json").read_text())
    assert weights["weights"][2] > weights["weights"][0]  # tree is rarer than background
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert "RANDOM" in manifest["warnings"][0] and manifest["weights_init"]["status"] == "random"
    best = json.loads((tmp_path / "checkpoints" / "best.json").read_text())
    assert best["val_miou"] == pytest.approx(max(r.val_miou for r in result.history))


def test_val_from_validates_those_epochs_and_picks_the_best_among_them(tmp_path):
    cfg = tiny_config(epochs=3, val_from=2)
    result = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path).fit()
    validated = [r.epoch for r in result.history if r.val_miou is not None]
    assert validated == [2, 3]
    assert result.best_epoch in (2, 3)
    assert result.best_val_miou == pytest.approx(max(r.val_miou for r in result.history if r.val_miou is not None))
    with pytest.raises(ConfigError, match="val_from"):
        tiny_config(val_from=0)
    late = Trainer(tiny_config(epochs=2, val_from=5), tiny_split(), class_map=CLASSES, run_dir=tmp_path / "b").fit()
    assert [r.epoch for r in late.history if r.val_miou is not None] == [2]  # the last, always


def test_kill_and_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = tiny_config(epochs=2, grad_accum=2, batch_size=2, crops_per_frame=2)
    full = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path / "full").fit()
    first = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path / "killed")
    part = first.fit(stop_after_epoch=1)
    assert part.epochs_done == 1
    del first  # the "killed" process is gone; a new trainer picks up the checkpoint
    resumed = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path / "killed").fit()
    assert resumed.resumed_from == 1
    np.testing.assert_allclose([r.train_loss for r in resumed.history],
                               [r.train_loss for r in full.history], rtol=1e-6)
    a = load_file(full.last_checkpoint / "model.safetensors")
    b = load_file(resumed.last_checkpoint / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    # changing the config under an existing run is refused rather than silently mixed
    with pytest.raises(ConfigError, match="different configuration"):
        Trainer(tiny_config(epochs=2, lr=1e-2, grad_accum=2, batch_size=2), tiny_split(),
                class_map=CLASSES, run_dir=tmp_path / "killed").fit()


def test_smp_family_trains_through_the_same_trainer(tmp_path):
    cfg = replace(tiny_config(epochs=1, max_steps_per_epoch=2),
                  model=ModelConfig(family="smp", arch="DeepLabV3Plus", encoder_name="resnet18"))
    result = Trainer(cfg, tiny_split(), class_map=CLASSES, run_dir=tmp_path).fit()
    assert result.epochs_done == 1 and np.isfinite(result.history[0].train_loss)
    from baselines.segmentation.checkpoint import load_segmenter

    seg = load_segmenter(tmp_path)
    assert seg.model.spec.family == "smp" and seg.model(torch.rand(1, 3, 40, 40)).shape == (1, 3, 40, 40)


@pytest.mark.slow
def test_b5_config_builds_and_runs_one_training_step(tmp_path):
    from baselines.segmentation.config import example_config_path

    cfg = load_segmentation_config(example_config_path("segformer-b5"))
    assert cfg.model.variant == "b5"
    cfg = replace(cfg, model=replace(cfg.model, pretrained=None),
                  train=replace(cfg.train, epochs=1, batch_size=1, crop_size=64, crops_per_frame=1,
                                grad_accum=1, max_steps_per_epoch=1, progress=False),
                  infer=replace(cfg.infer, window=64, stride=64))
    split = FrameSplit(tiny_split(1, 0).train, (), ())
    trainer = Trainer(cfg, split, class_map=CLASSES, run_dir=tmp_path)
    n = trainer.model.n_parameters()
    assert 84e6 < n < 85e6  # SegFormer-b5: 84.6 M parameters
    before = trainer.model.net.decode_head.classifier.weight.detach().clone()
    loss, _ = trainer._train_epoch(1)  # one step; fit() would also write a 1 GB checkpoint
    assert trainer.step == 1 and np.isfinite(loss)
    assert not torch.equal(before, trainer.model.net.decode_head.classifier.weight)


def test_cli_train_eval_predict_on_a_flight_folder(tmp_path, capsys):
    from pipeline.cli import main

    flight = make_flight(tmp_path / "flight", n=6)
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(
        "name: t\nout_dir: run\n"
        "model: {variant: b0, hidden_sizes: [8, 16, 32, 64], depths: [1, 1, 1, 1],\n"
        "        num_attention_heads: [1, 1, 2, 4], decoder_hidden_size: 32}\n"
        "data:\n  flights: [{path: flight, n_test_frames: 2}]\n"
        "  split: {block_size: 1, val_fraction: 0.2}\n"
        "train: {epochs: 1, batch_size: 2, crop_size: 48, crops_per_frame: 1}\n"
        "infer: {window: 64}\n")
    # classes file so the 3 test classes are used
    (tmp_path / "classes.txt").write_text("background\nwater\ntree\n")
    args = ["segment", "train", "--config", str(cfg_path), "--no-progress",
            "--set", f"data.classes={tmp_path / 'classes.txt'}"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "test mIoU" in out and "RANDOM" in out
    run = tmp_path / "run"
    for name in ("metrics.json", "per_class_iou.csv", "confusion.csv", "confusion.png"):
        assert (run / "eval_test" / name).is_file()
    assert main(["segment", "eval", "--run", str(run), "--no-progress"]) == 0
    assert "background" in capsys.readouterr().out
    assert main(["segment", "predict", "--run", str(run), "--flight", str(flight), "--frames", "test",
                 "--out", str(tmp_path / "pred"), "--no-progress"]) == 0
    pred = json.loads((tmp_path / "pred" / "predictions.json").read_text())
    assert len(pred["frames"]) == 2
    assert (tmp_path / "pred" / pred["frames"][0]["probs"]).is_file()
    # a typo in the config names the key and suggests the fix
    cfg_path.write_text("trian: {epochs: 1}\n")
    assert main(["segment", "train", "--config", str(cfg_path)]) == 1
    assert "did you mean 'train'" in capsys.readouterr().err


def test_flight_split_via_collect_frames_uses_labelled_frames_only(tmp_path):
    from baselines.segmentation.data import collect_frames

    flight = make_flight(tmp_path / "f", n=5)
    (flight / "labels" / "f004.json").unlink()
    split = collect_frames(DataConfig(flights=(FlightSpec(flight, test_frames=("f000",)),),
                                      split=SplitSpec(val_fraction=0.0)), CLASSES)
    assert [s.name for s in split.test] == ["tiny/f000"]
    assert len(split.train) == 3
    with pytest.raises(ConfigError, match="f009"):
        collect_frames(DataConfig(flights=(FlightSpec(flight, test_frames=("f009",)),)), CLASSES)
