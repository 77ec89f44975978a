"""Frame subsampling and the paper's block-level train/val/test split.

Paper, Sec. "Dataset": consecutive UAV frames are very similar, so each sequence is
subsampled to visually distinct frames that still follow the UGV's progression
(:func:`subsample_frames`); the kept frames are grouped into blocks of 10 consecutive
frames and partitioned at block level, so all five PathGuides of a frame, and its
near-duplicate neighbours, share one partition (:func:`block_split`,
:func:`assign_query_splits`). D1: 99 frames -> 69 train / 30 test; D2: 94 -> 44 / 50.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from scenes.errors import DataFormatError
from scenes.frames import PlanningQuery

__all__ = [
    "DEFAULT_THRESHOLDS",
    "assign_query_splits",
    "block_split",
    "frame_similarity",
    "make_blocks",
    "subsample_frames",
]

# ------------------------------------------------------------------------ block split


def make_blocks(frame_ids: Sequence[str], block_size: int = 10) -> list[list[str]]:
    """Consecutive runs of ``block_size`` frame ids (in the given order); the last may be shorter."""
    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise DataFormatError(f"block_size must be a positive integer, got {block_size!r}.")
    ids = list(frame_ids)
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise DataFormatError(f"frame id {dup!r} appears twice; frame ids must be unique.")
    return [ids[i:i + block_size] for i in range(0, len(ids), block_size)]


def _pick_blocks(sizes: Sequence[int], candidates: Sequence[int], target: int,
                 rng: np.random.Generator) -> list[int]:
    """Indices (into ``sizes``) of a subset of ``candidates`` whose total is closest to ``target``.

    The candidates are full blocks of one size ``b`` plus at most one shorter block
    (:func:`make_blocks` yields nothing else), so every reachable total ``k * b`` or
    ``k * b + r`` has exactly one composition (k full blocks, with or without the short
    one). The composition closest to ``target`` wins (a tie prefers the larger total, so
    a small positive target never yields an empty partition) and its k full blocks are
    drawn uniformly with ``rng``, i.e. uniformly among all subsets reaching that total.
    """
    cand = list(candidates)
    if not cand:
        return []
    full_size = max(sizes[c] for c in cand)
    full = [c for c in cand if sizes[c] == full_size]
    short = [c for c in cand if sizes[c] != full_size]
    if len(short) > 1:  # not produced by make_blocks
        raise DataFormatError(f"blocks of more than two sizes: {sorted({sizes[c] for c in cand})}.")
    r = sizes[short[0]] if short else 0
    options = [(k * full_size + extra, k, extra > 0)
               for k in range(len(full) + 1) for extra in ({0, r} if short else {0})]
    _total, k, with_short = min(options, key=lambda o: (abs(o[0] - target), -o[0]))
    chosen = [full[i] for i in rng.choice(len(full), size=k, replace=False)] if k else []
    return sorted(chosen + (short if with_short else []))


def block_split(
    frame_ids: Sequence[str],
    *,
    n_test: int | None = None,
    test_fraction: float | None = None,
    block_size: int = 10,
    seed: int = 0,
    val_fraction: float = 0.0,
) -> dict[str, str]:
    """Block-level partition of frames into "train" / "val" / "test" (paper, Sec. "Dataset").

    Consecutive frames (in the order given, normally the flight order) are grouped into
    blocks of ``block_size`` (the last block may be shorter) and whole blocks are assigned
    to partitions, so temporally adjacent near-duplicates never straddle train and test.

    Test size: exactly one of ``n_test`` (frames) or ``test_fraction`` (of all frames,
    rounded to the nearest frame) sets the target. The test blocks are the subset of
    blocks whose frame total is closest to the target (ties: the larger total), drawn
    uniformly among all subsets reaching that total with ``numpy.random.default_rng(seed)``.
    With 10-frame blocks and one short last block this hits the target exactly whenever
    it is reachable: D1 (99 frames, n_test=30) -> 69 / 30, D2 (94 frames, n_test=50)
    -> 44 / 50. ``val_fraction`` (of all frames, default 0) then takes the validation
    blocks from the remaining ones by the same rule; the rest is "train".

    Returns:
        frame id -> "train" | "val" | "test", for every id in ``frame_ids``.
    """
    blocks = make_blocks(frame_ids, block_size)
    n = sum(len(b) for b in blocks)
    if (n_test is None) == (test_fraction is None):
        raise DataFormatError("give exactly one of n_test or test_fraction.")
    if test_fraction is not None:
        if not 0.0 <= test_fraction <= 1.0:
            raise DataFormatError(f"test_fraction must lie in [0, 1], got {test_fraction}.")
        n_test = int(round(test_fraction * n))
    assert n_test is not None
    if isinstance(n_test, bool) or int(n_test) != n_test or not 0 <= n_test <= n:
        raise DataFormatError(f"n_test must be an integer in 0..{n} (the number of frames), "
                              f"got {n_test!r}.")
    if not 0.0 <= val_fraction < 1.0:
        raise DataFormatError(f"val_fraction must lie in [0, 1), got {val_fraction}.")
    rng = np.random.default_rng(seed)
    sizes = [len(b) for b in blocks]
    test = set(_pick_blocks(sizes, range(len(blocks)), int(n_test), rng))
    rest = [i for i in range(len(blocks)) if i not in test]
    n_val = int(round(val_fraction * n))
    val = set(_pick_blocks(sizes, rest, n_val, rng)) if n_val > 0 and rest else set()
    out: dict[str, str] = {}
    for i, block in enumerate(blocks):
        part = "test" if i in test else "val" if i in val else "train"
        for fid in block:
            out[fid] = part
    return out


def assign_query_splits(queries: Iterable[PlanningQuery],
                        split_of_frame: Mapping[str, str]) -> list[PlanningQuery]:
    """Copies of ``queries`` with ``split`` set from their frame's partition.

    Every PathGuide of a frame gets that frame's split, so the five trajectories of one
    frame always share a partition. A query whose frame has no split raises.
    """
    out = []
    for q in queries:
        if q.frame_id not in split_of_frame:
            raise DataFormatError(f"query {q.query_id}: frame {q.frame_id!r} has no split.",
                                  fix="split the flight's frames (block_split) before its queries")
        out.append(dataclasses.replace(q, split=split_of_frame[q.frame_id]))
    return out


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
