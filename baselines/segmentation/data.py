"""Labelled frames -> (image, class mask) pairs, splits, and seeded aerial augmentation.

A frame's class mask comes from its LabelMe file through
:func:`scenes.labelme.rasterize` with the run's :class:`scenes.ClassMap` names, so the
ids are the ClassMap's positions and unlabelled pixels are class 0 (background). One
ignore index (255, ``ClassMap.ignore_index``) marks pixels that neither the loss nor
the metrics count (unknown labels with ``unknown_labels: ignore``, and the border that
rotation augmentation brings in).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol, cast

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from baselines.segmentation.config import AugmentConfig, DataConfig, FlightSpec
from scenes.classes import IGNORE_INDEX, ClassMap
from scenes.errors import ConfigError, DataFormatError, MissingFileError
from scenes.images import read_rgb


class SegSample(Protocol):
    """One labelled frame: ``load()`` -> ((H, W, 3) uint8 RGB, (H, W) uint8 class ids)."""

    @property
    def name(self) -> str: ...

    def load(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]: ...


def check_pair(image: NDArray[np.uint8], mask: NDArray[np.uint8], num_classes: int, *,
               where: str | Path | None = None, ignore_index: int = IGNORE_INDEX) -> None:
    """Raise :class:`DataFormatError` naming ``where`` unless mask and image agree.

    The mask must be (H, W) matching the image's (H, W, 3) and hold only ids
    ``0..num_classes-1`` or ``ignore_index``.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise DataFormatError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}.",
                              path=where)
    if mask.shape != image.shape[:2]:
        raise DataFormatError(
            f"class mask is {mask.shape[1]}x{mask.shape[0]} (WxH) but the image is "
            f"{image.shape[1]}x{image.shape[0]}.", path=where,
            fix="annotate the frame at its full resolution (LabelMe imageWidth/imageHeight "
                "must equal the image's size)")
    bad = np.setdiff1d(np.unique(mask), [*range(num_classes), ignore_index])
    if bad.size:
        raise DataFormatError(f"class mask holds ids {bad.tolist()} outside 0..{num_classes - 1} "
                              f"and ignore {ignore_index}.", path=where)


@dataclass(frozen=True)
class ArraySample:
    """An in-memory labelled frame (tests, generated data)."""

    name: str
    image: NDArray[np.uint8]
    mask: NDArray[np.uint8]

    def load(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        return self.image, self.mask


@dataclass(frozen=True)
class LabelledFrame:
    """A frame of a flight with its LabelMe annotation (rasterised on load)."""

    flight: str
    frame_id: str
    image_path: Path
    label_path: Path
    class_names: tuple[str, ...]
    unknown_labels: Literal["error", "ignore"] = "error"
    label_mapping: dict[str, str | None] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.flight}/{self.frame_id}"

    def load(self) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        from costmaps.rasterize import rasterize

        image = read_rgb(self.image_path)
        mask = rasterize(self.label_path, list(self.class_names), unknown=self.unknown_labels,
                         mapping=self.label_mapping or None)
        mask = np.asarray(mask)
        if mask.dtype != np.uint8:
            mask = mask.astype(np.uint8)
        check_pair(image, mask, len(self.class_names), where=self.label_path)
        return image, mask


@dataclass(frozen=True)
class FrameSplit:
    """Labelled frames per split (train / val / test), with the flight frame ids recorded."""

    train: tuple[SegSample, ...]
    val: tuple[SegSample, ...]
    test: tuple[SegSample, ...]

    def ids(self) -> dict[str, list[str]]:
        return {k: [s.name for s in getattr(self, k)] for k in ("train", "val", "test")}


def class_map_for(data: DataConfig) -> ClassMap:
    return ClassMap.from_file(data.classes) if data.classes else ClassMap.paper()


def _split_ids(ids: list[str], spec: FlightSpec, split_seed: int, block_size: int,
               val_fraction: float) -> dict[str, list[str]]:
    """Frame id lists per split: explicit lists win, else :func:`scenes.split.block_split`."""
    from scenes.split import block_split

    known = set(ids)
    for key, listed in (("test_frames", spec.test_frames), ("val_frames", spec.val_frames)):
        for fid in listed or ():
            if fid not in known:
                raise ConfigError(f"frame {fid!r} has no LabelMe file in {spec.path}/labels.",
                                  key=f"data.flights[].{key}", fix="list annotated frame ids only")
    if spec.test_frames is None and spec.val_frames is None:
        n_test = spec.n_test_frames
        frac = None if n_test is not None else (spec.test_fraction or 0.0)
        assign = block_split(ids, n_test=n_test, test_fraction=frac, block_size=block_size,
                             seed=split_seed, val_fraction=val_fraction)
    else:
        test = set(spec.test_frames or ())
        val = set(spec.val_frames or ())
        assign = {f: "test" if f in test else "val" if f in val else "train" for f in ids}
    return {k: [f for f in ids if assign[f] == k] for k in ("train", "val", "test")}


def collect_frames(data: DataConfig, class_map: ClassMap | None = None) -> FrameSplit:
    """Read every flight of ``data`` and split its LabelMe-annotated frames.

    Raises :class:`ConfigError` when no flight is configured and
    :class:`DataFormatError` / :class:`MissingFileError` naming the file for a bad flight.
    """
    from scenes.flight import read_flight

    if not data.flights:
        raise ConfigError("no flight folders configured.", key="data.flights",
                          fix="add '- path: FLIGHT_DIR' or pass --flight FLIGHT_DIR")
    cmap = class_map or class_map_for(data)
    out: dict[str, list[SegSample]] = {"train": [], "val": [], "test": []}
    for spec in data.flights:
        if not Path(spec.path).is_dir():
            raise MissingFileError(spec.path, "flight folder", "check data.flights[].path")
        flight = read_flight(spec.path)
        ids = [f for f in flight.frame_ids if flight.label_path(f) is not None]
        if not ids:
            raise DataFormatError("flight has no LabelMe annotations (labels/<frame_id>.json).",
                                  path=spec.path, fix="annotate frames with LabelMe first")
        parts = _split_ids(ids, spec, data.split.seed, data.split.block_size, data.split.val_fraction)
        for split, fids in parts.items():
            for fid in fids:
                label = flight.label_path(fid)
                assert label is not None
                out[split].append(LabelledFrame(flight.name, fid, flight.sequence.frame(fid).path,
                                                label, cmap.names, data.unknown_labels,
                                                dict(data.label_mapping)))
    if not out["train"]:
        raise ConfigError("the split leaves no training frames.", key="data.flights",
                          fix="lower test_fraction / val_fraction or annotate more frames")
    return FrameSplit(tuple(out["train"]), tuple(out["val"]), tuple(out["test"]))


# ---------------------------------------------------------------- augmentation


def _jitter_colour(img: NDArray[np.uint8], aug: AugmentConfig, rng: np.random.Generator
                   ) -> NDArray[np.uint8]:
    """Brightness/contrast (RGB) then saturation/hue (HSV) jitter; factors drawn from ``rng``."""
    b = 1.0 + rng.uniform(-aug.brightness, aug.brightness)
    c = 1.0 + rng.uniform(-aug.contrast, aug.contrast)
    s = 1.0 + rng.uniform(-aug.saturation, aug.saturation)
    h = rng.uniform(-aug.hue_deg, aug.hue_deg)
    x = img.astype(np.float32) * b
    x = (x - x.mean()) * c + x.mean()
    x = np.clip(x, 0, 255).astype(np.uint8)
    if aug.saturation or aug.hue_deg:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + h / 2.0) % 180.0  # OpenCV hue is degrees / 2
        hsv[..., 1] = np.clip(hsv[..., 1] * s, 0, 255)
        x = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)
    return x


def random_crop(image: NDArray[np.uint8], mask: NDArray[np.uint8], crop: int, aug: AugmentConfig,
                rng: np.random.Generator, ignore_index: int = IGNORE_INDEX
                ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """One augmented (crop, crop) training sample of a frame.

    A single affine warp maps the output crop into the source frame: random scale
    ``s`` (output px per source px), rotation by a small angle and a random centre
    whose window fits in the frame when it can (with probability ``aug.class_balanced``
    the centre is drawn near a pixel of a random non-background class). Image pixels outside the frame are
    reflected; mask pixels outside become ``ignore_index``. Then horizontal/vertical
    flips, a random multiple of 90 degrees and colour jitter.

    Args:
        image: (H, W, 3) uint8 RGB.  mask: (H, W) uint8 class ids.
    Returns:
        ((crop, crop, 3) uint8, (crop, crop) uint8).
    """
    h, w = mask.shape
    s = rng.uniform(aug.scale_min, aug.scale_max)
    ang = math.radians(rng.uniform(-aug.max_angle_deg, aug.max_angle_deg)) if aug.max_angle_deg else 0.0
    half_src = 0.5 * crop / s * (abs(math.cos(ang)) + abs(math.sin(ang)))
    cx = rng.uniform(half_src, w - half_src) if w > 2 * half_src else 0.5 * w
    cy = rng.uniform(half_src, h - half_src) if h > 2 * half_src else 0.5 * h
    if aug.class_balanced and rng.random() < aug.class_balanced:
        present = [c for c in np.unique(mask) if c not in (0, ignore_index)]
        if present:
            rows, cols = np.nonzero(mask == present[int(rng.integers(len(present)))])
            k = int(rng.integers(rows.size))
            jitter = rng.uniform(-0.25, 0.25, 2) * crop / s  # object not always dead centre
            cx = float(np.clip(cols[k] + 0.5 + jitter[0], min(half_src, 0.5 * w), max(w - half_src, 0.5 * w)))
            cy = float(np.clip(rows[k] + 0.5 + jitter[1], min(half_src, 0.5 * h), max(h - half_src, 0.5 * h)))
    # output (u, v) -> source: R(ang) / s about the crop centre, then to (cx, cy)
    cos_a, sin_a = math.cos(ang) / s, math.sin(ang) / s
    oc = 0.5 * (crop - 1)
    m = np.array([[cos_a, -sin_a, cx - 0.5 - (cos_a * oc - sin_a * oc)],
                  [sin_a, cos_a, cy - 0.5 - (sin_a * oc + cos_a * oc)]], dtype=np.float64)
    flags = cv2.WARP_INVERSE_MAP
    img = cv2.warpAffine(image, m, (crop, crop), flags=cv2.INTER_LINEAR | flags,
                         borderMode=cv2.BORDER_REFLECT_101)
    msk = cv2.warpAffine(mask, m, (crop, crop), flags=cv2.INTER_NEAREST | flags,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=ignore_index)
    if aug.hflip and rng.random() < 0.5:
        img, msk = img[:, ::-1], msk[:, ::-1]
    if aug.vflip and rng.random() < 0.5:
        img, msk = img[::-1], msk[::-1]
    if aug.rot90:
        k = int(rng.integers(0, 4))
        img, msk = np.rot90(img, k), np.rot90(msk, k)
    img = cast(NDArray[np.uint8], np.ascontiguousarray(img, dtype=np.uint8))
    if aug.brightness or aug.contrast or aug.saturation or aug.hue_deg:
        img = _jitter_colour(img, aug, rng)
    return np.ascontiguousarray(img), np.ascontiguousarray(msk)


def to_tensor(image: NDArray[np.uint8]) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class FrameCache:
    """Loads each sample once (images are re-used by every crop of every epoch)."""

    def __init__(self, samples: Sequence[SegSample], num_classes: int) -> None:
        self.samples = list(samples)
        self.num_classes = num_classes
        self._cache: dict[int, tuple[NDArray[np.uint8], NDArray[np.uint8]]] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def get(self, i: int) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        if i not in self._cache:
            s = self.samples[i]
            image, mask = s.load()
            check_pair(image, mask, self.num_classes,
                       where=getattr(s, "label_path", None) or s.name)
            self._cache[i] = (image, mask)
        return self._cache[i]


class CropDataset(torch.utils.data.Dataset):
    """``crops_per_frame`` augmented crops per frame per epoch, reproducible from the seed.

    Item ``i`` of epoch ``e`` is frame ``i % n_frames`` augmented with
    ``np.random.default_rng([seed, e, i])``: the draw does not depend on worker count,
    batch order or how many epochs ran in this process, which is what makes resume
    exact.
    """

    def __init__(self, cache: FrameCache, crop: int, crops_per_frame: int, aug: AugmentConfig,
                 seed: int) -> None:
        self.cache, self.crop, self.aug, self.seed = cache, crop, aug, seed
        self.crops_per_frame = crops_per_frame
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.cache) * self.crops_per_frame

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        image, mask = self.cache.get(i % len(self.cache))
        rng = np.random.default_rng([self.seed, self.epoch, i])
        img, msk = random_crop(image, mask, self.crop, self.aug, rng)
        return to_tensor(img), torch.from_numpy(msk.astype(np.int64))


def class_frequencies(cache: FrameCache, ignore_index: int = IGNORE_INDEX) -> NDArray[np.int64]:
    """(C,) int64 pixel counts per class over all frames of ``cache`` (ignore excluded)."""
    counts = np.zeros(cache.num_classes, dtype=np.int64)
    for i in range(len(cache)):
        _, mask = cache.get(i)
        m = mask[mask != ignore_index]
        counts += np.bincount(m.ravel(), minlength=cache.num_classes)[: cache.num_classes]
    return counts


def inverse_frequency_weights(counts: NDArray[np.int64], max_weight: float = 10.0
                              ) -> NDArray[np.float64]:
    """(C,) loss weights ``w_c = min(f_max / f_c, max_weight)`` from pixel counts ``f``.

    The most frequent class (normally background) gets weight 1 and a class ``k`` times
    rarer gets ``k``, up to ``max_weight``. (Normalising to mean 1 instead would let a
    handful of nearly absent classes push the background weight towards 0, and the model
    would paint objects everywhere.) Classes absent from the training masks get weight 1
    (they never appear as a target, so the value only matters if the data change).
    """
    c = np.asarray(counts, dtype=np.float64)
    present = c > 0
    w = np.ones_like(c)
    if present.any():
        w[present] = np.minimum(c[present].max() / c[present], max_weight)
    return w
