"""Typed configuration of the segmentation baseline (`udav segment train --config cfg.yaml`).

One frozen dataclass per component; YAML/JSON is loaded through
:func:`scenes.config.from_dict`, so unknown keys are rejected with a did-you-mean and
wrong types name the key. Relative paths in a config file resolve against the file's
folder; paths given on the command line resolve against the working directory.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from scenes.config import from_dict, load_mapping
from scenes.errors import ConfigError

Variant = Literal["b0", "b1", "b2", "b3", "b4", "b5"]
Family = Literal["segformer", "smp"]


@dataclass(frozen=True)
class ModelConfig:
    """Which network to build.

    Attributes:
        family: ``segformer`` (transformers ``SegformerForSemanticSegmentation``) or ``smp``
            (segmentation_models_pytorch, e.g. Unet / DeepLabV3Plus / Segformer).
        variant: SegFormer size b0..b5 (published hidden sizes and depths, see ``models.py``).
        hidden_sizes, depths, num_attention_heads, decoder_hidden_size: optional overrides of
            the variant's sizes (tests use a b0 with reduced widths).
        pretrained: local folder or Hub id (e.g. ``nvidia/mit-b5``); ``None`` = random init.
        allow_download: let transformers fetch ``pretrained`` from the Hub when it is not in
            the local cache (``HF_HUB_OFFLINE=1`` forbids it whatever this says).
        require_weights: raise instead of falling back to random init when ``pretrained``
            cannot be loaded.
        arch, encoder_name, smp_kwargs: the smp architecture (``smp.create_model``), always
            with ``encoder_weights=None`` (offline).
    """

    family: Family = "segformer"
    variant: Variant = "b0"
    hidden_sizes: tuple[int, ...] | None = None
    depths: tuple[int, ...] | None = None
    num_attention_heads: tuple[int, ...] | None = None
    decoder_hidden_size: int | None = None
    drop_path_rate: float = 0.1
    classifier_dropout_prob: float = 0.1
    pretrained: str | None = None
    allow_download: bool = False
    require_weights: bool = False
    arch: str = "Unet"
    encoder_name: str = "resnet18"
    smp_kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightSpec:
    """One flight folder in the real-flight layout (docs/ARCHITECTURE.md, "A flight on disk") and how to split it.

    Attributes:
        path: the flight folder.
        n_test_frames / test_fraction: size of the held-out test split of the labelled
            frames (block split, see ``scenes.split.block_split``); ``n_test_frames`` wins.
        test_frames, val_frames: explicit frame ids instead of the block split (either one
            given: the rest is training).
    """

    path: Path
    n_test_frames: int | None = None
    test_fraction: float | None = 0.3
    test_frames: tuple[str, ...] | None = None
    val_frames: tuple[str, ...] | None = None


@dataclass(frozen=True)
class SplitSpec:
    """Block split of labelled frames (contiguous blocks, so near-duplicate neighbours stay together).

    ``val_fraction`` of all labelled frames (whole blocks, taken from the non-test ones) go
    to validation, which selects the best checkpoint; 0 = keep the last epoch.
    """

    block_size: int = 10
    seed: int = 0
    val_fraction: float = 0.15


@dataclass(frozen=True)
class DataConfig:
    """Where the labelled frames come from.

    Attributes:
        flights: flight folders (``labels/<frame_id>.json`` LabelMe files are the ground truth).
        classes: labels file for :meth:`scenes.ClassMap.from_file`; ``None`` = the paper's 9.
        unknown_labels: ``error`` (default) fails on a LabelMe label not in ``classes``
            naming the file; ``ignore`` paints it with the ignore index 255.
        label_mapping: LabelMe label -> class name (e.g. ``{"car": "vehicle"}``); ``null``
            drops the label's shapes. Default ``{"ugv": null}``: the UGV marker point of the
            real-flight layout is not a class.
    """

    flights: tuple[FlightSpec, ...] = ()
    classes: Path | None = None
    unknown_labels: Literal["error", "ignore"] = "error"
    label_mapping: dict[str, str | None] = field(default_factory=lambda: {"ugv": None})
    split: SplitSpec = field(default_factory=SplitSpec)


@dataclass(frozen=True)
class AugmentConfig:
    """Aerial-imagery augmentation of each training crop (all draws from a seeded Generator).

    One affine warp does random scale in ``[scale_min, scale_max]``, rotation by a small
    angle in ``[-max_angle_deg, max_angle_deg]`` and the crop; then flips, a random
    multiple of 90 degrees (nadir views have no canonical "up") and colour jitter.
    ``class_balanced``: probability that a crop is centred on a pixel of a uniformly drawn
    non-background class present in the frame (instead of a uniform centre), so rare
    small objects (people, animals, benches) are seen often enough.
    """

    scale_min: float = 0.75
    scale_max: float = 1.25
    max_angle_deg: float = 10.0
    hflip: bool = True
    vflip: bool = True
    rot90: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue_deg: float = 5.0
    class_balanced: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation.

    Attributes:
        crop_size: square training crop (pixels).
        crops_per_frame: random crops drawn from each training frame per epoch.
        batch_size: per process; effective batch = batch_size * grad_accum * processes.
        lr, weight_decay: AdamW.
        warmup_fraction: linear warm-up over this fraction of all optimizer steps.
        schedule: ``poly`` (power ``poly_power``) or ``cosine`` decay after the warm-up.
        class_weights: ``inverse_frequency`` weights the loss by 1/pixel frequency of the
            training masks (the most frequent class gets 1, clipped to ``class_weight_max``),
            saved to ``class_weights.json``.
        precision: ``auto`` = bf16 on a GPU that supports it, else fp16 on GPU, and always
            fp32 on CPU (autocast is GPU-only).
        max_steps_per_epoch: cap for smoke tests (``None`` = all crops).
        keep_last: how many epoch checkpoints to keep (the best one is kept separately).
        val_from: validate (and so choose the best checkpoint among) the epochs from this
            one on; the earlier ones train only (the last epoch is always validated). 1:
            every epoch. On 2 CPU cores the demo's validation of 8 frames costs 8 s an
            epoch, a third of its training, and under a decaying learning rate the best
            epoch is one of the last.
    """

    epochs: int = 20
    batch_size: int = 8
    crop_size: int = 256
    crops_per_frame: int = 4
    lr: float = 6e-5
    weight_decay: float = 0.01
    warmup_fraction: float = 0.05
    schedule: Literal["poly", "cosine"] = "poly"
    poly_power: float = 1.0
    grad_accum: int = 1
    class_weights: Literal["none", "inverse_frequency"] = "none"
    class_weight_max: float = 10.0
    precision: Literal["auto", "no", "bf16", "fp16"] = "auto"
    grad_clip: float | None = 1.0
    seed: int = 0
    num_workers: int = 0
    max_steps_per_epoch: int | None = None
    keep_last: int = 2
    progress: bool = True
    val_from: int = 1


@dataclass(frozen=True)
class InferConfig:
    """Full-frame inference for frames larger than the training crop.

    ``slide``: overlapping windows of ``window`` pixels (default: the training crop) with
    ``stride`` (default: 2/3 of the window), softmax probabilities averaged where windows
    overlap. ``resize``: the frame is resized so its long side is ``resize_long_side``, and
    the logits are resized back. ``whole``: one pass over the full frame.
    """

    mode: Literal["slide", "resize", "whole"] = "slide"
    window: int | None = None
    stride: int | None = None
    resize_long_side: int = 512
    batch_size: int = 4


@dataclass(frozen=True)
class SegmentationConfig:
    """Everything `udav segment train` needs."""

    name: str = "segformer"
    out_dir: Path = Path("runs/segmentation")
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    infer: InferConfig = field(default_factory=InferConfig)

    def __post_init__(self) -> None:
        t = self.train
        checks = [
            (t.epochs >= 1, "train.epochs", f"must be >= 1, got {t.epochs}"),
            (t.batch_size >= 1, "train.batch_size", f"must be >= 1, got {t.batch_size}"),
            (t.val_from >= 1, "train.val_from", f"must be >= 1 (1: every epoch), got {t.val_from}"),
            (t.crop_size >= 16, "train.crop_size", f"must be >= 16, got {t.crop_size}"),
            (t.grad_accum >= 1, "train.grad_accum", f"must be >= 1, got {t.grad_accum}"),
            (t.lr > 0, "train.lr", f"must be > 0, got {t.lr}"),
            (0 <= t.warmup_fraction < 1, "train.warmup_fraction", "must be in [0, 1)"),
            (0 < self.augment.scale_min <= self.augment.scale_max, "augment.scale_min",
             "need 0 < scale_min <= scale_max"),
            (0 <= self.data.split.val_fraction < 1, "data.split.val_fraction", "must be in [0, 1)"),
        ]
        for ok, key, msg in checks:
            if not ok:
                raise ConfigError(msg + ".", key=key)


def _resolve_path(p: Path | None, base: Path) -> Path | None:
    if p is None or p.is_absolute():
        return p
    return base / p


def resolve_paths(cfg: SegmentationConfig, base: Path, *, out_dir: bool = True) -> SegmentationConfig:
    """Resolve relative paths of ``cfg`` against ``base`` (the config file's folder).

    ``out_dir=False`` leaves ``out_dir`` alone (a file that does not set it gets the
    default ``runs/segmentation`` under the working directory, not under the file's folder).
    """
    flights = tuple(replace(f, path=base / f.path if not f.path.is_absolute() else f.path)
                    for f in cfg.data.flights)
    data = replace(cfg.data, flights=flights, classes=_resolve_path(cfg.data.classes, base))
    model = cfg.model
    if model.pretrained and not Path(model.pretrained).is_absolute():
        local = base / model.pretrained
        if local.exists():
            model = replace(model, pretrained=str(local))
    out = _resolve_path(cfg.out_dir, base) if out_dir else cfg.out_dir
    assert out is not None
    return replace(cfg, data=data, model=model, out_dir=out)


def config_from_mapping(data: dict[str, Any], *, path: Path | None = None,
                        base: Path | None = None, prefix: str = "") -> SegmentationConfig:
    """Build a config from a mapping; relative paths resolve against ``base`` when given;
    ``prefix`` is where the mapping sits in a containing config (for error messages)."""
    cfg = from_dict(SegmentationConfig, data, path=path, prefix=prefix)
    return resolve_paths(cfg, base, out_dir="out_dir" in data) if base is not None else cfg


def load_segmentation_config(path: str | Path, overrides: dict[str, Any] | None = None
                             ) -> SegmentationConfig:
    """Load a YAML/JSON config; ``overrides`` are ``{"train.epochs": 3, ...}`` dotted keys."""
    path = Path(path)
    data = load_mapping(path)
    for dotted, value in (overrides or {}).items():
        node = data
        keys = dotted.split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError("cannot override inside a non-mapping.", key=dotted, path=path)
        node[keys[-1]] = value
    return config_from_mapping(data, path=path, base=path.resolve().parent)


def example_config_path(name: str) -> Path:
    """Path of a shipped example config, e.g. ``segformer-small`` or ``segformer-b5``."""
    p = Path(__file__).parent / "configs" / f"{name.removesuffix('.yaml')}.yaml"
    if not p.is_file():
        shipped = sorted(q.stem for q in p.parent.glob("*.yaml"))
        raise ConfigError(f"no example config {name!r}.", fix=f"use one of {shipped}")
    return p
