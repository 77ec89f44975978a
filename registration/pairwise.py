"""Pairwise registration of two UAV frames: ``register_pair``.

Pipeline (all steps OpenCV):

1. validate the inputs (shape, dtype, equal sizes) -- bad input is a ``failed`` result
   with a reason, never an exception and never an identity;
2. grey, resize to the working resolution (longest side ``working_max_side``);
3. keep-masks: the user's masks (moving objects) and an image-border band;
4. texture check (grey standard deviation inside the mask);
5. features (SIFT by default; ORB; AKAZE where the OpenCV build has it), brute-force
   2-NN matching + Lowe ratio test; when a pair of low-contrast frames (bare fields,
   NIR; :func:`fine_contrast` below ``clahe_below``) fails, steps 5-9 are tried again
   on CLAHE-equalised frames;
6. robust homography ``cv2.findHomography(..., cv2.USAC_MAGSAC)`` (or, with ``model:
   affine``, ``cv2.estimateAffine2D`` with the same estimator: see
   :mod:`registration.motion` for when that is the exact model), then guided matching
   (re-match within ``guided_radius_px`` of the first model's prediction) and a second
   estimate when it finds more inliers; with a prior ``H_init`` the search starts there;
7. optional ECC refinement (``cv2.findTransformECCWithMask``, MOTION_HOMOGRAPHY/AFFINE) on a
   coarse-to-fine pyramid, accepted only when it stays close to the feature estimate,
   correlates well and does not worsen the feature inliers' fit (parallax guard);
8. back to full resolution by conjugating with the resize (``geometry.to_full_resolution``);
9. quality figures and the ok / weak / failed verdict (:mod:`registration.quality`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from registration.config import RegistrationConfig
from registration.geometry import (
    compose,
    corner_error_px,
    invert,
    scaling,
    to_full_resolution,
    to_working_resolution,
)
from registration.quality import PairStatus, check_geometry, judge
from scenes.coords import apply_homography

NAN_H = np.full((3, 3), np.nan)
NAN_H.setflags(write=False)


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of registering ``img_cur`` into ``img_ref``.

    Attributes:
        H_ref_from_cur: (3, 3) float64, read-only; maps full-resolution pixel
            coordinates (x, y) of the current image into the reference image. All NaN
            when ``status`` is failed, so a failure can never pass for a transform.
        status: ok / weak / failed (:class:`registration.quality.PairStatus`).
        reason: why it is not ok ("" when ok).
        n_matches: matches that passed the ratio test.
        n_inliers: inliers of the robust estimator.
        inlier_ratio: n_inliers / n_matches.
        rmse_px: RMS reprojection error of the inliers under the returned homography,
            full-resolution pixels of the reference image (NaN when not estimated).
        working_scale: resize factor from full to working resolution (<= 1).
        method: pipeline description, e.g. ``sift5000+ratio0.8+usac_magsac+guided+ecc``.
        overlap: fraction of the current frame inside the reference (0 when unknown).
        coverage: convex hull of the inliers / overlap area (0 when unknown).
        details: extra figures (keypoint counts, ECC outcome, timing, rejected estimate).
    """

    H_ref_from_cur: NDArray[np.float64]
    status: PairStatus
    reason: str
    n_matches: int = 0
    n_inliers: int = 0
    inlier_ratio: float = 0.0
    rmse_px: float = float("nan")
    working_scale: float = 1.0
    method: str = ""
    overlap: float = 0.0
    coverage: float = 0.0
    details: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        H = np.array(self.H_ref_from_cur, dtype=np.float64)
        if H.shape != (3, 3):
            raise ValueError(f"H_ref_from_cur must be 3x3, got {H.shape}")
        status = PairStatus(self.status)
        if status != PairStatus.FAILED and not np.all(np.isfinite(H)):
            raise ValueError("a non-failed registration needs a finite homography")
        if status != PairStatus.OK and not self.reason:
            raise ValueError(f"status {status} needs a reason")
        if status == PairStatus.FAILED:
            H = np.full((3, 3), np.nan)
        H.setflags(write=False)
        object.__setattr__(self, "H_ref_from_cur", H)
        object.__setattr__(self, "status", status)

    @property
    def ok(self) -> bool:
        return self.status == PairStatus.OK

    @property
    def usable(self) -> bool:
        """True for ok and weak (a finite homography was accepted)."""
        return self.status != PairStatus.FAILED

    @property
    def H_cur_from_ref(self) -> NDArray[np.float64]:
        return invert(self.H_ref_from_cur) if self.usable else np.full((3, 3), np.nan)

    def to_json(self) -> dict[str, Any]:
        """JSON form (``H_ref_from_cur`` null when failed)."""
        return {
            "H_ref_from_cur": self.H_ref_from_cur.tolist() if self.usable else None,
            "status": str(self.status), "reason": self.reason or None,
            "n_matches": self.n_matches, "n_inliers": self.n_inliers,
            "inlier_ratio": round(self.inlier_ratio, 6),
            "rmse_px": None if not np.isfinite(self.rmse_px) else round(self.rmse_px, 6),
            "working_scale": self.working_scale, "method": self.method,
            "overlap": round(self.overlap, 6), "coverage": round(self.coverage, 6),
            "details": self.details,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> RegistrationResult:
        H = obj.get("H_ref_from_cur")
        rmse = obj.get("rmse_px")
        return cls(np.full((3, 3), np.nan) if H is None else np.asarray(H, dtype=np.float64),
                   PairStatus(obj["status"]), obj.get("reason") or "",
                   int(obj.get("n_matches", 0)), int(obj.get("n_inliers", 0)),
                   float(obj.get("inlier_ratio", 0.0)), float("nan") if rmse is None else float(rmse),
                   float(obj.get("working_scale", 1.0)), str(obj.get("method", "")),
                   float(obj.get("overlap", 0.0)), float(obj.get("coverage", 0.0)),
                   dict(obj.get("details") or {}))


def failed(reason: str, config: RegistrationConfig | None = None, **figures: Any) -> RegistrationResult:
    """A failed result with a reason (H all NaN)."""
    return RegistrationResult(NAN_H, PairStatus.FAILED, reason,
                              method=config.method if config else "", **figures)


# --------------------------------------------------------------------------- inputs

def _as_grey(img: Any, name: str) -> NDArray[np.uint8] | str:
    """(H, W) uint8 grey, or a string saying what is wrong with the input."""
    if not isinstance(img, np.ndarray):
        return f"{name} is {type(img).__name__}, expected a numpy array (H, W) or (H, W, 3)"
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY) \
            if img.dtype == np.uint8 else img[..., :3].mean(axis=2)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim != 2:
        return f"{name} has shape {img.shape}, expected (H, W) or (H, W, 3)"
    if min(img.shape) < 32:
        return f"{name} is only {img.shape[1]}x{img.shape[0]} px, need at least 32x32"
    if img.dtype != np.uint8:
        arr = np.asarray(img, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            return f"{name} contains non-finite values"
        lo, hi = float(arr.min()), float(arr.max())
        img = np.zeros(arr.shape, np.uint8) if hi <= lo else np.rint((arr - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    return np.ascontiguousarray(img)


def _as_mask(mask: Any, shape: tuple[int, int], name: str) -> NDArray[np.uint8] | str:
    if mask is None:
        return np.full(shape, 255, np.uint8)
    m = np.asarray(mask)
    if m.shape != shape:
        return f"{name} has shape {m.shape}, expected {shape} like its image"
    return np.where(m != 0, 255, 0).astype(np.uint8)


def _resize(img: NDArray[np.uint8], s: float, interp: int) -> tuple[NDArray[np.uint8], tuple[float, float]]:
    """Resize by ``s``; returns the image and the exact (sx, sy) factors."""
    h, w = img.shape[:2]
    if s >= 1.0:
        return img, (1.0, 1.0)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    return np.asarray(cv2.resize(img, (nw, nh), interpolation=interp), dtype=np.uint8), (nw / w, nh / h)


def _border_band(mask: NDArray[np.uint8], frac: float) -> NDArray[np.uint8]:
    h, w = mask.shape
    bx, by = int(round(frac * w)), int(round(frac * h))
    out = mask.copy()
    if by:
        out[:by] = 0
        out[h - by:] = 0
    if bx:
        out[:, :bx] = 0
        out[:, w - bx:] = 0
    return out


# --------------------------------------------------------------------------- features

def _clahe(grey: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Local contrast equalisation (CLAHE, 8x8 tiles): low-contrast terrain (bare fields,
    NIR) then yields keypoints everywhere, not only at the few strong edges."""
    return np.asarray(cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(grey), dtype=np.uint8)


def fine_contrast(grey: NDArray[np.uint8], mask: NDArray[np.uint8] | None = None) -> float:
    """Fine-scale contrast: grey-level std of ``grey`` minus its Gaussian blur (sigma 4 px).

    Measures the small-scale texture that corner detectors respond to, independent of
    large-scale brightness changes: the real photo sets here give 14.6..26.7 for the
    Brighton DJI frames (forest, grass, gravel) and 7.2..10.6 for the Seneca NIR frames
    (bare fields), where CLAHE turns failed pairs into ok ones.
    """
    g = grey.astype(np.float32)
    hp = g - cv2.GaussianBlur(g, (0, 0), 4.0)
    return float(np.std(hp[mask > 0])) if mask is not None and np.any(mask) else float(np.std(hp))


def n_features_for(config: RegistrationConfig, width: int, height: int) -> int:
    """Keypoint budget for a working image: ``n_features`` from 0.5 MP up (e.g. 1000x562;
    fewer keypoints there lose the forest pairs of the real data), scaled with the area
    below that, never under ``min(1500, n_features)``, so small frames match fast."""
    scaled = round(config.n_features * (width * height) / 500_000)
    return int(np.clip(scaled, min(1500, config.n_features), config.n_features))


def _detector(config: RegistrationConfig, n_features: int | None = None) -> tuple[Any, int]:
    n = n_features or config.n_features
    if config.detector == "orb":
        orb = cv2.ORB_create(nfeatures=n, scaleFactor=1.2, nlevels=8, fastThreshold=10)  # type: ignore[attr-defined]
        return orb, cv2.NORM_HAMMING
    if config.detector == "sift":
        return cv2.SIFT_create(nfeatures=n), cv2.NORM_L2  # type: ignore[attr-defined]
    return cv2.AKAZE_create(threshold=5e-4), cv2.NORM_HAMMING  # type: ignore[attr-defined]


class FeatureCache:
    """Keypoints and descriptors of the last ``size`` working images (LRU).

    In a sequence every frame takes part in up to four registrations ((t-1, t),
    (t, t+1), the (t, t+2) cycle checks, keyframe links); SIFT detection is about a third
    of a pair's time, so each frame is detected once. The key is a BLAKE2 digest of the
    working image and its keep-mask plus the detector settings (~3 ms at 1080p), so a
    changed mask, contrast equalisation or setting is a miss, never a stale hit.
    """

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[tuple[Any, ...], tuple[NDArray[np.float32], NDArray[Any] | None]] = OrderedDict()

    def clear(self) -> None:
        self._items.clear()
        self.hits = self.misses = 0

    def get(self, grey: NDArray[np.uint8], mask: NDArray[np.uint8], settings: tuple[Any, ...],
            compute: Callable[[], tuple[NDArray[np.float32], NDArray[Any] | None]]
            ) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
        if self.size <= 0:
            return compute()
        digest = hashlib.blake2b(np.ascontiguousarray(grey).data, digest_size=16)
        digest.update(np.ascontiguousarray(mask).data)
        key = (*settings, grey.shape, digest.hexdigest())
        hit = self._items.get(key)
        if hit is not None:
            self.hits += 1
            self._items.move_to_end(key)
            return hit
        self.misses += 1
        out = compute()
        self._items[key] = out
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return out


#: the process-wide cache used by :func:`detect` (``FEATURES.size = 0`` turns it off)
FEATURES = FeatureCache()


def detect(grey: NDArray[np.uint8], mask: NDArray[np.uint8], config: RegistrationConfig
           ) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
    """Keypoint positions (N, 2) float32 (x, y working px) and descriptors (N, D).

    Results are memoised in :data:`FEATURES`; callers must not modify them in place.
    """
    n = n_features_for(config, grey.shape[1], grey.shape[0])

    def compute() -> tuple[NDArray[np.float32], NDArray[Any] | None]:
        det, _ = _detector(config, n)
        kps, desc = det.detectAndCompute(grey, mask)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        pts.setflags(write=False)
        if desc is not None:
            desc.setflags(write=False)
        return pts, desc

    return FEATURES.get(grey, mask, (config.detector, n), compute)


#: rows of current descriptors per distance block in :func:`knn2` (2048 x 5000 floats: 40 MB)
KNN_CHUNK = 2048


@functools.cache
def _have_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def knn2(desc_cur: NDArray[Any], desc_ref: NDArray[Any], config: RegistrationConfig
         ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Exact two nearest reference descriptors of every current one: distances and
    indices, both (N, 2); a missing second neighbour has distance inf.

    Binary descriptors (ORB, AKAZE): ``cv2.BFMatcher`` with the Hamming norm. Float
    descriptors (SIFT) with ``matcher: torch``: ``torch.cdist`` + ``topk`` in chunks of
    rows -- the same neighbours as ``cv2.BFMatcher(NORM_L2)``, about 3x faster on two
    cores, because the distances are one matrix product; ``matcher: opencv`` (or no
    torch) uses ``cv2.BFMatcher``.
    """
    n_cur, n_ref = len(desc_cur), len(desc_ref)
    dist = np.full((n_cur, 2), np.inf)
    idx = np.full((n_cur, 2), -1, dtype=np.int64)
    if n_cur == 0 or n_ref == 0:
        return dist, idx
    if desc_cur.dtype != np.uint8 and config.matcher == "torch" and _have_torch():
        import torch

        k = min(2, n_ref)
        # copies: cached descriptors are read-only, which torch.from_numpy warns about
        ref_t = torch.from_numpy(np.array(desc_ref, dtype=np.float32))
        cur_all = np.array(desc_cur, dtype=np.float32)
        with torch.no_grad():
            for lo in range(0, n_cur, KNN_CHUNK):  # <= KNN_CHUNK x n_ref distances at a time
                d_t, i_t = torch.topk(torch.cdist(torch.from_numpy(cur_all[lo:lo + KNN_CHUNK]), ref_t), k,
                                      dim=1, largest=False)
                dist[lo:lo + KNN_CHUNK, :k] = d_t.double().numpy()
                idx[lo:lo + KNN_CHUNK, :k] = i_t.numpy()
        return dist, idx
    _, norm = _detector(config)
    for q, pair in enumerate(cv2.BFMatcher(norm).knnMatch(desc_cur, desc_ref, k=2)):
        for c, m in enumerate(pair[:2]):
            dist[q, c], idx[q, c] = m.distance, m.trainIdx
    return dist, idx


def match(desc_ref: NDArray[Any], desc_cur: NDArray[Any], config: RegistrationConfig
          ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (M,) into ref and cur keypoints of matches passing the ratio test.

    Exact 2-NN from cur to ref (:func:`knn2`); a ref keypoint claimed by several cur
    keypoints keeps only its best match (one-to-one). Sorted by ref index.
    """
    dist, idx = knn2(desc_cur, desc_ref, config)
    q = np.flatnonzero(np.isfinite(dist[:, 1]) & (dist[:, 0] < config.ratio * dist[:, 1]))
    t, d = idx[q, 0], dist[q, 0]
    order = np.lexsort((q, d, t))  # by ref index, then distance, then the earlier cur keypoint
    t, q = t[order], q[order]
    first = np.r_[True, t[1:] != t[:-1]] if len(t) else np.zeros(0, bool)
    return t[first].astype(np.int64), q[first].astype(np.int64)


def guided_match(p_ref: NDArray[np.float32], d_ref: NDArray[Any], p_cur: NDArray[np.float32],
                 d_cur: NDArray[Any], H_ref_from_cur: NDArray[np.float64], config: RegistrationConfig,
                 radius_px: float | None = None) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Re-match with the first homography as a guide (working px).

    Each current keypoint may only match reference keypoints within ``radius_px``
    (default ``guided_radius_px``) of its predicted position ``H p``; the ratio test
    (``guided_ratio``) is applied among those neighbours only, so repetitive texture
    (foliage, grass) that fails the global ratio test can still match. OpenCV's
    matchers take a (n_cur, n_ref) permission mask, which is what this builds.
    """
    from scipy.spatial import cKDTree

    pred = apply_homography(H_ref_from_cur, p_cur)
    radius = config.guided_radius_px if radius_px is None else radius_px
    pairs = cKDTree(pred).query_ball_tree(cKDTree(p_ref), r=radius)
    counts = np.fromiter((len(nb) for nb in pairs), dtype=np.int64, count=len(pairs))
    if counts.sum() == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    qi = np.repeat(np.arange(len(pairs)), counts)
    ti = np.fromiter((j for nb in pairs for j in nb), dtype=np.int64, count=int(counts.sum()))
    if d_cur.dtype == np.uint8:  # binary descriptors: Hamming distance
        dist = np.unpackbits(np.bitwise_xor(d_cur[qi], d_ref[ti]), axis=1).sum(axis=1).astype(np.float64)
    else:
        dist = np.linalg.norm(d_cur[qi].astype(np.float64) - d_ref[ti].astype(np.float64), axis=1)
    order = np.lexsort((dist, qi))
    qi, ti, dist = qi[order], ti[order], dist[order]
    first = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    has_second = np.r_[first[1:], len(qi)] - first >= 2
    second = np.where(has_second, dist[np.minimum(first + 1, len(qi) - 1)], np.inf)
    keep = dist[first] < config.guided_ratio * second
    q_best, t_best, d_best = qi[first][keep], ti[first][keep], dist[first][keep]
    # one-to-one: a reference keypoint claimed twice keeps its closest match
    order = np.lexsort((d_best, t_best))
    q_best, t_best = q_best[order], t_best[order]
    uniq = np.r_[True, t_best[1:] != t_best[:-1]]
    return t_best[uniq].astype(np.int64), q_best[uniq].astype(np.int64)


_ESTIMATORS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC, "rho": cv2.RHO}


def fit_model(src: NDArray[np.float32], dst: NDArray[np.float32], config: RegistrationConfig
              ) -> tuple[NDArray[np.float64] | None, NDArray[np.bool_] | None]:
    """Robust ``dst ~ H src`` (working px) with the configured model and estimator.

    ``model: homography`` is ``cv2.findHomography``; ``model: affine`` is
    ``cv2.estimateAffine2D`` with the same estimator and threshold, returned as a 3x3
    matrix with last row (0, 0, 1) (see :class:`RegistrationConfig` for when the affine
    model is the right one). Returns (None, None) when no model is found.
    """
    if config.model == "affine":
        A, inl = cv2.estimateAffine2D(src, dst, method=_ESTIMATORS[config.estimator],
                                      ransacReprojThreshold=config.ransac_thresh_px, maxIters=config.max_iters,
                                      confidence=config.confidence)
        if A is None or inl is None:
            return None, None
        return np.vstack([np.asarray(A, dtype=np.float64), [0.0, 0.0, 1.0]]), inl.ravel().astype(bool)
    H, inl = cv2.findHomography(src, dst, _ESTIMATORS[config.estimator], config.ransac_thresh_px,
                                maxIters=config.max_iters, confidence=config.confidence)
    if H is None or inl is None:
        return None, None
    return compose(H), inl.ravel().astype(bool)


# --------------------------------------------------------------------------- ECC

def refine_ecc(grey_ref: NDArray[np.uint8], grey_cur: NDArray[np.uint8], H_ref_from_cur: NDArray[np.float64],
               mask_ref: NDArray[np.uint8], mask_cur: NDArray[np.uint8], config: RegistrationConfig
               ) -> tuple[NDArray[np.float64] | None, dict[str, Any]]:
    """ECC refinement of a working-resolution homography on a coarse-to-fine pyramid.

    ``cv2.findTransformECCWithMask(template, input, ...)`` estimates ``W`` with
    ``input(W x) ~ template(x)``, so with template = ref the warp is ``H_cur_from_ref``.
    Returns the refined ``H_ref_from_cur`` (working px) or None with the reason in the
    info dict.
    """
    h, w = grey_ref.shape
    top = min(1.0, config.ecc_max_side / max(h, w)) if config.ecc_max_side > 0 else 1.0
    W = invert(H_ref_from_cur)
    info: dict[str, Any] = {}
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, config.ecc_iters, config.ecc_eps)
    cc = float("nan")
    affine = config.model == "affine"
    motion = cv2.MOTION_AFFINE if affine else cv2.MOTION_HOMOGRAPHY
    for level in reversed(range(config.ecc_levels)):
        s = top / (2 ** level)
        r, sr = _resize(grey_ref, s, cv2.INTER_AREA)
        c, sc = _resize(grey_cur, s, cv2.INTER_AREA)
        if min(r.shape) < 48:
            continue
        mr, _ = _resize(mask_ref, s, cv2.INTER_NEAREST)
        mc, _ = _resize(mask_cur, s, cv2.INTER_NEAREST)
        W_l = compose(scaling(sc), W, np.linalg.inv(scaling(sr))).astype(np.float32)
        if affine:
            W_l = W_l[:2].copy()
        try:
            cc, W_found = cv2.findTransformECCWithMask(r, c, mr, mc, W_l, motion, criteria, 5)
        except cv2.error as err:
            info["ecc"] = f"not converged at level {level}: {str(err).strip().splitlines()[-1][:120]}"
            return None, info
        W_f = np.asarray(W_found, dtype=np.float64)
        if affine:
            W_f = np.vstack([W_f, [0.0, 0.0, 1.0]])
        W = compose(np.linalg.inv(scaling(sc)), W_f, scaling(sr))
    info["ecc_cc"] = round(float(cc), 6)
    if not np.isfinite(cc) or cc < config.ecc_min_cc:
        info["ecc"] = f"rejected: correlation {cc:.3f} < {config.ecc_min_cc}"
        return None, info
    H_new = invert(W)
    change = corner_error_px(H_new, H_ref_from_cur, w, h)
    info["ecc_change_px"] = round(change, 4)
    if change > config.ecc_max_change_px:
        info["ecc"] = f"rejected: moved corners {change:.2f} working px > {config.ecc_max_change_px}"
        return None, info
    info["ecc"] = "accepted"
    return H_new, info


# --------------------------------------------------------------------------- main

def register_pair(img_ref: Any, img_cur: Any, *, config: RegistrationConfig | None = None,
                  mask_ref: Any = None, mask_cur: Any = None,
                  H_init: NDArray[np.float64] | None = None) -> RegistrationResult:
    """Register ``img_cur`` into ``img_ref``; see the module docstring for the steps.

    Args:
        img_ref, img_cur: (H, W) or (H, W, 3) arrays (uint8 RGB/grey; other dtypes are
            rescaled to 0..255).
        config: :class:`RegistrationConfig` (defaults when None).
        mask_ref, mask_cur: optional (H, W) keep-masks at full resolution, nonzero =
            usable pixel (OpenCV's feature-mask convention). Build them from LabelMe
            moving-object shapes with :func:`registration.masks.keep_mask`.
        H_init: optional full-resolution prior ``H_ref_from_cur`` (e.g. a chained
            estimate): features are matched only around its prediction (guided
            matching), which lets low-overlap pairs register; the returned homography is
            still estimated from those matches alone.

    Returns:
        A :class:`RegistrationResult`; bad input, textureless frames and unrelated
        images give status ``failed`` with a reason, never an exception.
    """
    cfg = config or RegistrationConfig()
    t0 = time.perf_counter()
    g_ref = _as_grey(img_ref, "img_ref")
    g_cur = _as_grey(img_cur, "img_cur")
    for g in (g_ref, g_cur):
        if isinstance(g, str):
            return failed(f"bad input: {g}", cfg)
    assert not isinstance(g_ref, str) and not isinstance(g_cur, str)
    if cfg.require_same_size and g_ref.shape != g_cur.shape:
        return failed(f"bad input: frames of different sizes ({g_ref.shape[1]}x{g_ref.shape[0]} vs "
                      f"{g_cur.shape[1]}x{g_cur.shape[0]}); a sequence from one camera has one size "
                      "(set require_same_size: false to allow)", cfg)
    m_ref = _as_mask(mask_ref, g_ref.shape, "mask_ref")
    m_cur = _as_mask(mask_cur, g_cur.shape, "mask_cur")
    for m in (m_ref, m_cur):
        if isinstance(m, str):
            return failed(f"bad input: {m}", cfg)
    assert not isinstance(m_ref, str) and not isinstance(m_cur, str)

    full_ref = (g_ref.shape[1], g_ref.shape[0])
    full_cur = (g_cur.shape[1], g_cur.shape[0])
    side = max(*g_ref.shape, *g_cur.shape)
    s = min(1.0, cfg.working_max_side / side) if cfg.working_max_side > 0 else 1.0
    w_ref, s_ref = _resize(g_ref, s, cv2.INTER_AREA)
    w_cur, s_cur = _resize(g_cur, s, cv2.INTER_AREA)
    k_ref = _border_band(_resize(m_ref, s, cv2.INTER_NEAREST)[0], cfg.border_frac)
    k_cur = _border_band(_resize(m_cur, s, cv2.INTER_NEAREST)[0], cfg.border_frac)
    figures: dict[str, Any] = {"working_scale": s}

    for name, g, k in (("reference", w_ref, k_ref), ("current", w_cur, k_cur)):
        if not np.any(k):
            return failed(f"the {name} mask leaves no usable pixels", cfg, **figures)
        std = float(np.std(g[k > 0]))
        if std < cfg.min_texture_std:
            return failed(f"textureless {name} frame (grey std {std:.2f} < {cfg.min_texture_std})", cfg, **figures)

    contrast = min(fine_contrast(w_ref, k_ref), fine_contrast(w_cur, k_cur))
    prep = _Prepared(w_ref, w_cur, k_ref, k_cur, s_ref, s_cur, full_ref, full_cur, s, t0)
    first = _estimate(prep, cfg, H_init, cfg.clahe, {"fine_contrast": round(contrast, 3)})
    if first.status != PairStatus.FAILED or cfg.clahe or not contrast < cfg.clahe_below:
        return first
    # Low-contrast frames (bare fields, NIR): equalising local contrast (CLAHE) finds
    # keypoints there, but noisier ones, so it is the second attempt, not the first.
    second = _estimate(prep, cfg, H_init, True, {"fine_contrast": round(contrast, 3), "first_attempt": first.reason})
    if second.status != PairStatus.FAILED:
        return second
    return dataclasses.replace(first, reason=f"{first.reason} (also with CLAHE: {second.reason})")


@dataclass(frozen=True)
class _Prepared:
    """Steps 1-4 of :func:`register_pair`: grey working-resolution images, keep-masks,
    the exact resize factors, the full-resolution sizes and the start time."""

    w_ref: NDArray[np.uint8]
    w_cur: NDArray[np.uint8]
    k_ref: NDArray[np.uint8]
    k_cur: NDArray[np.uint8]
    s_ref: tuple[float, float]
    s_cur: tuple[float, float]
    full_ref: tuple[int, int]
    full_cur: tuple[int, int]
    working_scale: float
    t0: float


def _estimate(prep: _Prepared, cfg: RegistrationConfig, H_init: NDArray[np.float64] | None, use_clahe: bool,
              details_in: dict[str, Any]) -> RegistrationResult:
    """Steps 5-9 of :func:`register_pair` on the prepared images, with or without CLAHE."""
    w_ref, w_cur, k_ref, k_cur = prep.w_ref, prep.w_cur, prep.k_ref, prep.k_cur
    s_ref, s_cur, full_ref, full_cur, t0 = prep.s_ref, prep.s_cur, prep.full_ref, prep.full_cur, prep.t0
    figures: dict[str, Any] = {"working_scale": prep.working_scale}
    details = dict(details_in, clahe=use_clahe)
    f_ref, f_cur = (_clahe(w_ref), _clahe(w_cur)) if use_clahe else (w_ref, w_cur)
    p_ref, d_ref = detect(f_ref, k_ref, cfg)
    p_cur, d_cur = detect(f_cur, k_cur, cfg)
    details.update(keypoints_ref=len(p_ref), keypoints_cur=len(p_cur))
    if len(p_ref) < cfg.min_keypoints or len(p_cur) < cfg.min_keypoints or d_ref is None or d_cur is None:
        return failed(f"too few keypoints ({len(p_ref)} ref, {len(p_cur)} cur < {cfg.min_keypoints}): "
                      "textureless or masked-out frame", cfg, details=details, **figures)
    q = cfg.quality
    H_work: NDArray[np.float64] | None = None
    inliers = np.zeros(0, bool)
    n_matches = 0
    if H_init is not None:
        # a prior (e.g. the chained estimate) only narrows the search: the homography is
        # still estimated from the features matched around its prediction
        H_prior = to_working_resolution(np.asarray(H_init, dtype=np.float64), s_ref, s_cur)
        i_ref, i_cur = guided_match(p_ref, d_ref, p_cur, d_cur, H_prior, cfg, cfg.prior_radius_px)
        details["prior_guided_matches"] = len(i_ref)
        if len(i_ref) >= max(q.min_inliers_failed, 4):
            src, dst = p_cur[i_cur], p_ref[i_ref]
            H_est, inl = fit_model(src, dst, cfg)
            if H_est is not None and inl is not None and int(inl.sum()) >= q.min_inliers_failed:
                H_work, inliers, n_matches = H_est, inl, len(i_ref)
                details["prior"] = "used"
        if H_work is None:
            details["prior"] = "too few matches around the prior; matched globally"
    if H_work is None:
        i_ref, i_cur = match(d_ref, d_cur, cfg)
        n_matches = len(i_ref)
        if n_matches < max(q.min_inliers_failed, 4):
            return failed(f"only {n_matches} matches pass the ratio test (< {max(q.min_inliers_failed, 4)}): "
                          "the frames do not overlap or are textureless", cfg, details=details,
                          n_matches=n_matches, **figures)
        src, dst = p_cur[i_cur], p_ref[i_ref]
        H_est, inl = fit_model(src, dst, cfg)
        if H_est is None or inl is None:
            return failed(f"robust estimation found no {cfg.model} among {n_matches} matches", cfg,
                          details=details, n_matches=n_matches, **figures)
        H_work, inliers = H_est, inl
        if cfg.guided_matching and int(inliers.sum()) >= 8:
            gi_ref, gi_cur = guided_match(p_ref, d_ref, p_cur, d_cur, H_work, cfg)
            details["guided_matches"] = len(gi_ref)
            if len(gi_ref) > n_matches:
                H_g, inl_g = fit_model(p_cur[gi_cur], p_ref[gi_ref], cfg)
                if H_g is not None and inl_g is not None and int(inl_g.sum()) > int(inliers.sum()):
                    i_ref, i_cur, H_work, inliers = gi_ref, gi_cur, H_g, inl_g
                    n_matches = len(i_ref)
                    src, dst = p_cur[i_cur], p_ref[i_ref]
    figures["n_matches"] = n_matches
    n_inliers = int(inliers.sum())
    figures.update(n_inliers=n_inliers, inlier_ratio=n_inliers / n_matches)

    def inlier_rmse(H: NDArray[np.float64]) -> float:
        r = apply_homography(H, src[inliers]) - dst[inliers]
        return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) if n_inliers else float("inf")

    rmse_work = inlier_rmse(H_work)
    if cfg.ecc and n_inliers >= q.min_inliers_failed:
        H_ecc, info = refine_ecc(w_ref, w_cur, H_work, k_ref, k_cur, cfg)
        details.update(info)
        if H_ecc is not None:
            # On a planar scene the dense optimum fits the feature inliers about as well as
            # their own least-squares fit; with parallax (trees) ECC locks onto another
            # plane and the inliers' RMSE grows: then the feature estimate is kept.
            rmse_ecc = inlier_rmse(H_ecc)
            if rmse_ecc <= rmse_work * (1.0 + cfg.ecc_max_rmse_increase) + 1e-9:
                H_work, rmse_work = H_ecc, rmse_ecc
            else:
                details["ecc"] = (f"rejected: inlier RMSE {rmse_ecc:.3f} > {rmse_work:.3f} working px "
                                  f"(+{100 * cfg.ecc_max_rmse_increase:.0f}% allowed; non-planar scene)")
    H_full = to_full_resolution(H_work, s_ref, s_cur)
    geom = check_geometry(H_full, full_ref, full_cur, q)
    wh = (w_cur.shape[1], w_cur.shape[0])
    coverage = 0.0
    if n_inliers >= 3 and geom.overlap > 0:
        hull = cv2.convexHull(src[inliers].reshape(-1, 1, 2))
        coverage = float(cv2.contourArea(hull)) / (wh[0] * wh[1] * geom.overlap)
    status, reason = judge(n_inliers=n_inliers, n_matches=n_matches, rmse_work_px=rmse_work,
                           coverage=coverage, geometry=geom, thr=q)
    details.update(scale_min=round(geom.scale_min, 4), scale_max=round(geom.scale_max, 4),
                   anisotropy=round(geom.anisotropy, 4), rmse_work_px=round(rmse_work, 4),
                   elapsed_s=round(time.perf_counter() - t0, 4))
    if status == PairStatus.FAILED:
        details["rejected_H_ref_from_cur"] = H_full.tolist()
    rmse_full = rmse_work / float(np.mean(s_ref)) if np.isfinite(rmse_work) else float("nan")
    return RegistrationResult(H_full if status != PairStatus.FAILED else NAN_H, status, reason,
                              rmse_px=rmse_full, method=f"clahe+{cfg.method}" if use_clahe and not cfg.clahe else cfg.method,
                              overlap=geom.overlap,
                              coverage=min(coverage, 1.0), details=details, **figures)
