"""Frame subsampling: keep visually distinct frames that still follow the UGV's progression.

Paper, Sec. "Dataset": consecutive UAV frames are very similar, so each sequence is
subsampled before annotation (:func:`subsample_frames`); :mod:`scenes.split` then splits
the kept frames at block level.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError

__all__ = ["DEFAULT_THRESHOLDS", "frame_similarity", "subsample_frames"]

# ------------------------------------------------------------------------ subsampling

Method = Literal["similarity", "overlap"]

#: Default keep thresholds: a frame is kept when its score against the last kept frame
#: drops below this. "similarity": zero-lag normalised cross-correlation of grey
#: thumbnails; "overlap": image-area fraction shared after the phase-correlation shift.
DEFAULT_THRESHOLDS: dict[str, float] = {"similarity": 0.8, "overlap": 0.7}

ImageLike = str | Path | NDArray[Any]


def _thumbnail(image: NDArray[Any], size: tuple[int, int]) -> NDArray[np.float32]:
    """Grey float32 thumbnail of (w, h) = ``size``, zero mean and unit L2 norm."""
    arr = np.asarray(image)
    if arr.ndim == 3:
        arr = arr[..., :3].astype(np.float32).mean(axis=2)
    elif arr.ndim != 2:
        raise DataFormatError(f"expected an (H, W) or (H, W, C) image, got shape {arr.shape}.")
    grey = np.asarray(cv2.resize(arr.astype(np.float32), size, interpolation=cv2.INTER_AREA),
                      dtype=np.float32)
    grey -= grey.mean()
    norm = float(np.linalg.norm(grey))
    return (grey / norm).astype(np.float32) if norm > 0 else grey


def _thumb_size(shape: tuple[int, ...], thumb_px: int) -> tuple[int, int]:
    h, w = shape[:2]
    scale = thumb_px / max(h, w)
    return max(int(round(w * scale)), 8), max(int(round(h * scale)), 8)


def _score(a: NDArray[np.float32], b: NDArray[np.float32], method: str) -> float:
    if method == "similarity":
        return float(np.sum(a * b))
    h, w = a.shape
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64),
                                     window.astype(np.float64))
    return max(0.0, 1.0 - abs(dx) / w) * max(0.0, 1.0 - abs(dy) / h)


def frame_similarity(a: NDArray[Any], b: NDArray[Any], *, method: Method = "similarity",
                     thumb_px: int = 64) -> float:
    """Score two frames the way :func:`subsample_frames` does (1 = identical view).

    "similarity": normalised cross-correlation (zero lag) of grey thumbnails whose long
    side is ``thumb_px``, in [-1, 1]. "overlap": the fraction of the thumbnail area the
    two frames share after the translation found by phase correlation, in [0, 1].
    """
    if method not in DEFAULT_THRESHOLDS:
        raise DataFormatError(f"method={method!r}; expected one of {sorted(DEFAULT_THRESHOLDS)}.")
    size = _thumb_size(np.asarray(a).shape, thumb_px)
    return _score(_thumbnail(a, size), _thumbnail(b, size), method)


def subsample_frames(
    images_or_loader: Sequence[ImageLike] | Mapping[str, ImageLike] | Callable[[str], Any],
    frame_ids: Sequence[str],
    *,
    method: Method = "similarity",
    threshold: float | None = None,
    min_gap: int = 1,
    max_gap: int | None = None,
    thumb_px: int = 64,
    progress: bool = False,
) -> list[str]:
    """Keep visually distinct frames, in temporal order (paper, Sec. "Dataset").

    Greedy rule, over ``frame_ids`` in order: the first frame is always kept; a later
    frame ``i`` (``k`` = index of the last kept frame) is kept when ``i - k >= min_gap``
    and either its score against frame ``k`` (:func:`frame_similarity` with ``method``)
    is below ``threshold`` or ``i - k >= max_gap``. Frames closer than ``min_gap`` to the
    last kept one are not even loaded. The result is a subsequence of ``frame_ids``, so
    the UGV's progression along the trail is preserved.

    Args:
        images_or_loader: per frame an image path or (H, W[, C]) array, as a sequence
            aligned with ``frame_ids`` or a mapping keyed by frame id; or a callable
            ``frame_id -> array``. Arrays may be uint8 or float, RGB or grey.
        frame_ids: frame ids in flight order.
        method: "similarity" (zero-lag NCC) or "overlap" (phase-correlation overlap).
        threshold: keep when the score drops below it; default
            :data:`DEFAULT_THRESHOLDS` [method] (0.8 similarity, 0.7 overlap).
        min_gap, max_gap: smallest / largest index step between kept frames
            (max_gap None: unbounded).
        thumb_px: long side of the comparison thumbnails.
        progress: show a tqdm bar.

    Returns:
        The kept frame ids, in order.
    """
    if method not in DEFAULT_THRESHOLDS:
        raise DataFormatError(f"method={method!r}; expected one of {sorted(DEFAULT_THRESHOLDS)}.")
    thr = DEFAULT_THRESHOLDS[method] if threshold is None else float(threshold)
    if isinstance(min_gap, bool) or not isinstance(min_gap, int) or min_gap < 1:
        raise DataFormatError(f"min_gap must be an integer >= 1, got {min_gap!r}.")
    if max_gap is not None and (not isinstance(max_gap, int) or max_gap < min_gap):
        raise DataFormatError(f"max_gap must be an integer >= min_gap ({min_gap}) or None, "
                              f"got {max_gap!r}.")
    ids = list(frame_ids)
    if len(set(ids)) != len(ids):
        raise DataFormatError("frame ids must be unique.")
    if not ids:
        return []
    load = _loader(images_or_loader, ids)

    from tqdm import tqdm

    kept = [ids[0]]
    first = load(0)
    size = _thumb_size(first.shape, thumb_px)
    last_thumb = _thumbnail(first, size)
    last_i = 0
    for i in tqdm(range(1, len(ids)), desc="subsample", disable=not progress):
        gap = i - last_i
        if gap < min_gap:
            continue
        thumb = _thumbnail(load(i), size)
        if (max_gap is not None and gap >= max_gap) or _score(last_thumb, thumb, method) < thr:
            kept.append(ids[i])
            last_thumb, last_i = thumb, i
    return kept


def _loader(source: Any, ids: list[str]) -> Callable[[int], NDArray[Any]]:
    """index -> image array, for a sequence, a mapping or a callable source."""
    from scenes.images import read_rgb

    def as_array(item: Any, fid: str) -> NDArray[Any]:
        if isinstance(item, (str, Path)):
            return read_rgb(item)
        arr = np.asarray(item)
        if arr.ndim not in (2, 3) or arr.size == 0:
            raise DataFormatError(f"frame {fid!r}: expected an image array, got shape {arr.shape}.")
        return arr

    if callable(source) and not isinstance(source, (Sequence, Mapping)):
        return lambda i: as_array(source(ids[i]), ids[i])
    if isinstance(source, Mapping):
        missing = [f for f in ids if f not in source]
        if missing:
            raise DataFormatError(f"no image for frame {missing[0]!r} "
                                  f"({len(missing)} frames missing).")
        return lambda i: as_array(source[ids[i]], ids[i])
    if isinstance(source, np.ndarray) and source.ndim in (3, 4):
        items: Sequence[Any] = list(source)
    else:
        items = source
    if len(items) != len(ids):
        raise DataFormatError(f"{len(items)} images for {len(ids)} frame ids; they must align.")
    return lambda i: as_array(items[i], ids[i])
