"""Confusion matrix, IoU, mIoU and pixel accuracy (pure numpy, no files).

Conventions (the same as the loss's):
- Pixels whose ground truth is the ignore index (255) are excluded everywhere; a
  prediction never takes the ignore index.
- ``confusion[g, p]`` counts pixels of ground-truth class ``g`` predicted as ``p``.
- ``IoU_c = TP_c / (TP_c + FP_c + FN_c)``. A class absent from both the ground truth and
  the prediction has a 0/0 IoU, reported as NaN and *excluded* from the mIoU (the mean
  over classes with a defined IoU). A class absent from the ground truth but predicted
  somewhere has IoU 0 and *counts* (it is a false positive). Unlike the transformers
  example's metric, class 0 (background) is an ordinary class, never dropped.
- Pixel accuracy = trace / total over non-ignored pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from scenes.classes import IGNORE_INDEX


def confusion_matrix(gt: NDArray[np.integer], pred: NDArray[np.integer], num_classes: int,
                     ignore_index: int = IGNORE_INDEX) -> NDArray[np.int64]:
    """(C, C) int64 counts, rows = ground truth, columns = prediction; ignore pixels dropped.

    Args:
        gt, pred: integer class-id arrays of the same shape.
    """
    gt = np.asarray(gt).ravel()
    pred = np.asarray(pred).ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"gt and pred differ in size: {gt.size} vs {pred.size}")
    keep = gt != ignore_index
    g = gt[keep].astype(np.int64)
    p = pred[keep].astype(np.int64)
    if g.size and (g.max() >= num_classes or g.min() < 0 or p.max() >= num_classes or p.min() < 0):
        raise ValueError(f"class ids outside 0..{num_classes - 1} (ignore {ignore_index})")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(
        num_classes, num_classes)


@dataclass(frozen=True)
class SegMetrics:
    """Metrics of one confusion matrix.

    Attributes:
        confusion: (C, C) int64, rows ground truth, columns prediction.
        iou: (C,) float64 per-class IoU, NaN where a class is absent from GT and prediction.
        miou: mean of the finite entries of ``iou`` (NaN when none is).
        pixel_accuracy: fraction of non-ignored pixels predicted correctly.
        class_names: names for the rows.
    """

    confusion: NDArray[np.int64]
    iou: NDArray[np.float64]
    miou: float
    pixel_accuracy: float
    class_names: tuple[str, ...]

    def to_dict(self) -> dict[str, object]:
        return {
            "miou": self.miou, "pixel_accuracy": self.pixel_accuracy,
            "per_class_iou": {n: (None if np.isnan(v) else float(v))
                              for n, v in zip(self.class_names, self.iou, strict=True)},
            "gt_pixels": {n: int(v) for n, v in zip(self.class_names, self.confusion.sum(1), strict=True)},
            "n_pixels": int(self.confusion.sum()),
            "confusion": self.confusion.tolist(),
            "class_names": list(self.class_names),
            "miou_definition": "mean IoU over classes present in ground truth or prediction; "
                               "classes absent from both are NaN and excluded; ignore pixels (255) "
                               "excluded",
        }


def metrics_from_confusion(conf: NDArray[np.integer], class_names: tuple[str, ...] | None = None
                           ) -> SegMetrics:
    """IoU per class, mIoU and pixel accuracy of a (C, C) confusion matrix (see module doc)."""
    conf = np.asarray(conf, dtype=np.int64)
    tp = np.diag(conf).astype(np.float64)
    denom = conf.sum(0) + conf.sum(1) - np.diag(conf)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)
    finite = iou[np.isfinite(iou)]
    miou = float(finite.mean()) if finite.size else float("nan")
    total = conf.sum()
    acc = float(tp.sum() / total) if total else float("nan")
    names = class_names or tuple(str(i) for i in range(conf.shape[0]))
    return SegMetrics(conf.astype(np.int64), iou, miou, acc, tuple(names))
