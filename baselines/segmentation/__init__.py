"""The segmentation baseline: SegFormer (transformers) or smp models trained on LabelMe frames.

Stage "segment" (docs/ARCHITECTURE.md, "The run contract"): LabelMe frames -> trained SegFormer -> class probabilities per
test frame, which the cost-map stage turns into the A* cost map (paper, Sec. "A*
Planning": SegFormer-b5 fine-tuned on the non-test frames over nine classes).

Modules (one job each):
- ``config``: typed configs (``SegmentationConfig`` and parts), YAML loading, shipped examples.
- ``models``: ``build_model`` -> ``SegmentationModel`` (SegFormer b0..b5, smp), offline-safe weights.
- ``data``: LabelMe -> masks, block split of flights, seeded aerial augmentation, class weights.
- ``train``: ``Trainer`` / ``train_segmentation`` (AdamW, warm-up + poly/cosine, resume).
- ``checkpoint``: atomic checkpoints, ``load_segmenter``.
- ``metrics`` / ``evaluate``: confusion matrix, IoU, mIoU, pixel accuracy; reports.
- ``infer``: sliding-window / resized full-frame inference; masks, uint8 probabilities, overlays.

Names are imported lazily so ``import baselines.segmentation.config`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SegmentationConfig": "config", "ModelConfig": "config", "DataConfig": "config",
    "FlightSpec": "config", "SplitSpec": "config", "AugmentConfig": "config",
    "TrainConfig": "config", "InferConfig": "config",
    "load_segmentation_config": "config", "example_config_path": "config",
    "SegmentationModel": "models", "build_model": "models", "SEGFORMER_VARIANTS": "models",
    "ArraySample": "data", "LabelledFrame": "data", "FrameSplit": "data", "collect_frames": "data",
    "Trainer": "train", "TrainResult": "train", "train_segmentation": "train",
    "load_segmenter": "checkpoint", "LoadedSegmenter": "checkpoint",
    "SegMetrics": "metrics", "confusion_matrix": "metrics", "metrics_from_confusion": "metrics",
    "evaluate_samples": "evaluate", "write_eval_report": "evaluate",
    "predict_proba": "infer", "predict_images": "infer", "load_probabilities": "infer",
    "save_probabilities": "infer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"baselines.segmentation.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'baselines.segmentation' has no attribute {name!r}")
