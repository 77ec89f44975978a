"""Evaluate a segmenter over held-out frames; write metrics JSON, CSVs and a confusion heat map.

Metric definitions are in :mod:`baselines.segmentation.metrics` (ignore pixels excluded;
classes absent from both ground truth and prediction are NaN and excluded from mIoU).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from baselines.segmentation.config import InferConfig
from baselines.segmentation.data import SegSample, check_pair
from baselines.segmentation.infer import predict_proba
from baselines.segmentation.metrics import SegMetrics, confusion_matrix, metrics_from_confusion
from baselines.segmentation.models import SegmentationModel
from scenes.classes import IGNORE_INDEX
from scenes.errors import DataFormatError
from scenes.io import atomic_write_bytes, atomic_write_text, write_json


def confusion_over(model: SegmentationModel, samples: Sequence[SegSample], infer: InferConfig, *,
                   window: int, device: torch.device | str = "cpu", progress: bool = False,
                   ignore_index: int = IGNORE_INDEX, desc: str = "eval") -> np.ndarray:
    """(C, C) int64 confusion matrix of ``model``'s full-frame argmax over ``samples``."""
    c = model.num_classes
    conf = np.zeros((c, c), dtype=np.int64)
    for s in tqdm(samples, desc=desc, unit="frame", disable=not progress, leave=False):
        image, mask = s.load()
        check_pair(image, mask, c, where=getattr(s, "label_path", None) or s.name,
                   ignore_index=ignore_index)
        pred = predict_proba(model, image, infer, window=window, device=device).argmax(0)
        conf += confusion_matrix(mask, pred, c, ignore_index)
    return conf


def evaluate_samples(model: SegmentationModel, samples: Sequence[SegSample],
                     class_names: tuple[str, ...], infer: InferConfig, *, window: int,
                     device: torch.device | str = "cpu", progress: bool = True) -> SegMetrics:
    """Metrics of ``model`` over ``samples`` (full resolution, ignore pixels excluded)."""
    if not samples:
        raise DataFormatError("no frames to evaluate.",
                              fix="give held-out frames (data.flights[].test_fraction > 0)")
    conf = confusion_over(model, samples, infer, window=window, device=device, progress=progress)
    return metrics_from_confusion(conf, class_names)


def confusion_png(metrics: SegMetrics, title: str = "confusion (row-normalised)") -> bytes:
    """PNG bytes of the row-normalised confusion matrix (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conf = metrics.confusion.astype(np.float64)
    rows = conf.sum(1, keepdims=True)
    norm = np.divide(conf, rows, out=np.zeros_like(conf), where=rows > 0)
    n = len(metrics.class_names)
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * n, 0.8 + 0.6 * n), dpi=100)
    im = ax.imshow(norm, vmin=0.0, vmax=1.0, cmap="Blues")
    ax.set_xticks(range(n), metrics.class_names, rotation=45, ha="right")
    ax.set_yticks(range(n), metrics.class_names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("ground truth")
    ax.set_title(f"{title}\nmIoU {metrics.miou:.3f}  pixel acc {metrics.pixel_accuracy:.3f}")
    for g in range(n):
        for p in range(n):
            if conf[g, p] > 0:
                ax.text(p, g, f"{norm[g, p]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if norm[g, p] > 0.5 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def write_eval_report(metrics: SegMetrics, out_dir: str | Path, extra: dict[str, object] | None = None
                      ) -> Path:
    """Write ``metrics.json``, ``per_class_iou.csv``, ``confusion.csv`` and ``confusion.png``."""
    out = Path(out_dir)
    write_json(out / "metrics.json", {**metrics.to_dict(), **(extra or {})})
    lines = ["class,iou,gt_pixels,pred_pixels"]
    gt, pr = metrics.confusion.sum(1), metrics.confusion.sum(0)
    for i, name in enumerate(metrics.class_names):
        v = "" if np.isnan(metrics.iou[i]) else f"{metrics.iou[i]:.6f}"
        lines.append(f"{name},{v},{gt[i]},{pr[i]}")
    atomic_write_text(out / "per_class_iou.csv", "\n".join(lines) + "\n")
    header = "gt\\pred," + ",".join(metrics.class_names)
    rows = [f"{n}," + ",".join(str(int(v)) for v in metrics.confusion[i])
            for i, n in enumerate(metrics.class_names)]
    atomic_write_text(out / "confusion.csv", "\n".join([header, *rows]) + "\n")
    atomic_write_bytes(out / "confusion.png", confusion_png(metrics))
    return out
