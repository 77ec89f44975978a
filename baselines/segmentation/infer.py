"""Full-frame inference: sliding window / resize / whole, and the files the cost-map stage reads.

Per predicted frame ``<frame_id>``, :func:`predict_samples` writes to ``out_dir``:
- ``masks/<frame_id>.png``: (H, W) uint8 class ids (argmax), full resolution;
- ``probs/<frame_id>.npz``: ``probs_u8`` (C, H, W) uint8 with p = probs_u8 / 255
  (quantisation error <= 1/510), ``class_names``; read back with :func:`load_probabilities`;
- ``overlays/<frame_id>.png``: the frame blended with ``ClassMap.colorize`` of the mask;
- ``predictions.json``: one entry per frame (paths, size, producer hash).
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from tqdm.auto import tqdm

from baselines.segmentation.config import InferConfig
from baselines.segmentation.data import to_tensor
from baselines.segmentation.models import SegmentationModel
from scenes.classes import ClassMap
from scenes.errors import DataFormatError, MissingFileError
from scenes.images import write_rgb
from scenes.io import atomic_write_bytes, safe_filename, write_json


def _starts(size: int, window: int, stride: int) -> list[int]:
    if size <= window:
        return [0]
    starts = list(range(0, size - window, stride))
    return [*starts, size - window]


@torch.no_grad()
def predict_proba(model: SegmentationModel, image: NDArray[np.uint8], cfg: InferConfig, *,
                  window: int, device: torch.device | str = "cpu",
                  autocast_dtype: torch.dtype | None = None) -> NDArray[np.float32]:
    """(C, H, W) float32 class probabilities of one (H, W, 3) uint8 RGB frame.

    ``slide``: windows of ``cfg.window or window`` px with ``cfg.stride`` (default 2/3
    of the window), the last window flush with the border, softmax averaged where windows
    overlap; frames smaller than a window run whole. ``resize``: the long side is resized
    to ``cfg.resize_long_side`` and the logits bilinearly back. ``whole``: one pass.
    """
    model.eval()
    h, w = image.shape[:2]
    dev = torch.device(device)
    x = to_tensor(image).unsqueeze(0).to(dev)
    amp = (torch.autocast(device_type=dev.type, dtype=autocast_dtype)
           if autocast_dtype is not None and dev.type == "cuda" else None)

    def run(batch: torch.Tensor) -> torch.Tensor:
        if amp is None:
            return model(batch).float()
        with amp:
            return model(batch).float()

    if cfg.mode == "whole" or (cfg.mode == "slide" and max(h, w) <= (cfg.window or window)
                               and min(h, w) <= (cfg.window or window)):
        probs = run(x).softmax(1)[0]
    elif cfg.mode == "resize":
        scale = cfg.resize_long_side / max(h, w)
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        small = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        logits = F.interpolate(run(small), size=(h, w), mode="bilinear", align_corners=False)
        probs = logits.softmax(1)[0]
    else:
        win = cfg.window or window
        stride = cfg.stride or max(1, (2 * win) // 3)
        ys, xs = _starts(h, win, stride), _starts(w, win, stride)
        boxes = [(y, xx) for y in ys for xx in xs]
        acc = torch.zeros((model.num_classes, h, w), device=dev)
        cnt = torch.zeros((1, h, w), device=dev)
        for i in range(0, len(boxes), cfg.batch_size):
            chunk = boxes[i: i + cfg.batch_size]
            batch = torch.cat([x[..., y: y + win, xx: xx + win] for y, xx in chunk])
            p = run(batch).softmax(1)
            for (y, xx), pi in zip(chunk, p, strict=True):
                acc[:, y: y + pi.shape[1], xx: xx + pi.shape[2]] += pi
                cnt[:, y: y + pi.shape[1], xx: xx + pi.shape[2]] += 1
        probs = acc / cnt
    return probs.float().cpu().numpy()


def quantize_probs(probs: NDArray[np.floating]) -> NDArray[np.uint8]:
    """(C, H, W) probabilities in [0, 1] -> uint8 (p * 255 rounded)."""
    return np.clip(np.rint(np.asarray(probs, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)


def save_probabilities(path: str | Path, probs: NDArray[np.floating], class_names: Iterable[str]
                       ) -> Path:
    """Write (C, H, W) probabilities as a compressed uint8 NPZ, atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, probs_u8=quantize_probs(probs),
                        class_names=np.asarray(list(class_names), dtype=np.str_))
    return atomic_write_bytes(path, buf.getvalue())


def load_probabilities(path: str | Path) -> tuple[NDArray[np.float32], tuple[str, ...]]:
    """((C, H, W) float32 probabilities, class names) from :func:`save_probabilities`' NPZ."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "class-probability NPZ", "run `udav segment predict` first")
    try:
        with np.load(path) as z:
            q = z["probs_u8"]
            names = tuple(str(n) for n in z["class_names"])
    except (KeyError, ValueError, OSError) as err:
        raise DataFormatError(f"not a probability NPZ written by udav segment predict ({err}).",
                              path=path) from None
    return q.astype(np.float32) / 255.0, names


def overlay(image: NDArray[np.uint8], mask: NDArray[np.integer], class_map: ClassMap,
            alpha: float = 0.5) -> NDArray[np.uint8]:
    """(H, W, 3) uint8: ``image`` blended with the colourised ``mask`` (weight ``alpha``)."""
    colour = class_map.colorize(mask)
    return np.asarray(cv2.addWeighted(image, 1.0 - alpha, colour, alpha, 0.0), dtype=np.uint8)


@dataclass(frozen=True)
class PredictedFrame:
    """Where one frame's prediction went (paths relative to the prediction folder)."""

    name: str
    mask: str
    probs: str
    overlay: str
    height: int
    width: int


def predict_images(model: SegmentationModel, items: Iterable[tuple[str, NDArray[np.uint8]]],
                   out_dir: str | Path, class_map: ClassMap, cfg: InferConfig, *, window: int,
                   device: torch.device | str = "cpu", producer: dict[str, object] | None = None,
                   progress: bool = True, save_overlays: bool = True) -> list[PredictedFrame]:
    """Predict ``(name, image)`` pairs and write masks, probabilities and overlays (module doc)."""
    out = Path(out_dir)
    items = list(items)
    done: list[PredictedFrame] = []
    for name, image in tqdm(items, desc="predict", unit="frame", disable=not progress):
        probs = predict_proba(model, image, cfg, window=window, device=device)
        mask = probs.argmax(0).astype(np.uint8)
        stem = safe_filename(name)
        write_rgb(out / "masks" / f"{stem}.png", mask)  # (H, W) class ids, written as grey PNG
        save_probabilities(out / "probs" / f"{stem}.npz", probs, class_map.names)
        if save_overlays:
            write_rgb(out / "overlays" / f"{stem}.png", overlay(image, mask, class_map))
        done.append(PredictedFrame(name, f"masks/{stem}.png", f"probs/{stem}.npz",
                                   f"overlays/{stem}.png" if save_overlays else "",
                                   int(image.shape[0]), int(image.shape[1])))
    write_json(out / "predictions.json", {"producer": producer or {}, "class_names": class_map.names,
                                          "probs_format": "uint8 p*255, key probs_u8 (C,H,W)",
                                          "frames": done})
    return done
