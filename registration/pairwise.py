"""Pairwise registration of two UAV frames: ``register_pair``.

Pipeline (all steps OpenCV; steps 1-3 are :func:`registration.features.prepare`, done
once per frame in a sequence, see :func:`register_prepared`):

1. validate the inputs (shape, dtype, equal sizes) -- bad input is a ``failed`` result
   with a reason, never an exception and never an identity;
2. grey, resize to the working resolution (longest side ``working_max_side``, 800 px);
3. keep-masks: the user's masks (moving objects) and an image-border band;
4. texture check (grey standard deviation inside the mask);
5. features (SIFT by default; ORB; AKAZE where the OpenCV build has it), exact 2-NN
   matching + Lowe ratio test, first among the ``match_subset`` strongest keypoints of
   each frame and among all of them only when that gives no ok result; when a pair of
   low-contrast frames (bare fields, NIR; :func:`fine_contrast` below ``clahe_below``)
   fails, or any pair is only weak (``clahe_weak``), steps 5-9 are tried again on
   CLAHE-equalised frames and the better result is kept;
6. robust homography ``cv2.findHomography(..., cv2.USAC_MAGSAC)`` (or, with ``model:
   affine``, ``cv2.estimateAffine2D`` with the same estimator: see
   :mod:`registration.motion` for when that is the exact model), then guided matching
   (re-match within ``guided_radius_px`` of the first model's prediction) and a second
   estimate when it finds more inliers; with a prior ``H_init`` the search starts there;
   where the inliers cluster in less than ``affine_below_coverage`` of the frame, their
   least-squares affine replaces the homography unless an F-test bears out its perspective
   terms (``_affine_when_clustered``), and the refinement re-fits the affine; before that,
   a compact minority of the inliers that the homography of the others cannot explain (a
   close-up vehicle) is dropped and the homography re-fitted (``_drop_movers``);
7. back to full resolution by conjugating with the resize (``geometry.to_full_resolution``);
8. refinement (:mod:`registration.refine`): LK of the inliers at full resolution
   (default) or pyramid ECC, accepted only when it stays close to the feature estimate;
9. quality figures and the ok / weak / failed verdict (:mod:`registration.quality`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import scipy.stats
from numpy.typing import NDArray

from registration.config import MotionModel, RegistrationConfig
from registration.features import (
    FEATURES,
    FeatureCache,
    PreparedFrame,
    detect,
    fine_contrast,
    guided_match,
    knn2,
    match,
    n_features_for,
    prepare,
    working_scale_for,
)
from registration.fit import fit_model
from registration.geometry import compose, invert, to_full_resolution, to_working_resolution
from registration.quality import PairStatus, check_geometry, judge
from registration.refine import refine_ecc, refine_lk
from scenes.coords import apply_homography

__all__ = ["FEATURES", "NAN_H", "FeatureCache", "PreparedFrame", "RegistrationResult", "detect", "failed",
           "fine_contrast", "fit_model", "guided_match", "knn2", "match", "n_features_for", "prepare",
           "refine_ecc", "refine_lk", "register_pair", "register_prepared"]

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
    shapes = [np.shape(x) for x in (img_ref, img_cur) if isinstance(x, np.ndarray) and np.ndim(x) >= 2]
    s = working_scale_for(cfg, *shapes) if len(shapes) == 2 else 1.0
    ref = prepare(img_ref, mask_ref, cfg, name="img_ref", mask_name="mask_ref", scale=s, cache=FEATURES)
    cur = prepare(img_cur, mask_cur, cfg, name="img_cur", mask_name="mask_cur", scale=s, cache=FEATURES)
    for p in (ref, cur):
        if isinstance(p, str):
            return failed(f"bad input: {p}", cfg)
    assert not isinstance(ref, str) and not isinstance(cur, str)
    return register_prepared(ref, cur, cfg, H_init=H_init, t0=t0)


#: a pair matched around a motion guess is kept only with at least this inlier ratio and
#: this share of its LK points tracked: matches confined to a few pixels around a guess
#: reach ~15 % inliers by chance even between unrelated frames (random texture), true
#: consecutive video frames 60-95 %
GUESS_MIN_INLIER_RATIO = 0.5
GUESS_MIN_TRACKED = 0.5


def register_prepared(ref: PreparedFrame, cur: PreparedFrame, config: RegistrationConfig, *,
                      H_init: NDArray[np.float64] | None = None, H_guess: NDArray[np.float64] | None = None,
                      t0: float | None = None) -> RegistrationResult:
    """Steps 4-9 of :func:`register_pair` on frames prepared once by
    :func:`registration.features.prepare` (a sequence keeps each frame's features for
    all the links that touch it).

    ``H_guess`` is a guess of the motion (e.g. the previous pair's, for video): features
    are matched around it first (a k-d tree query instead of a global 2-NN), and that
    result is kept only when it is ok and clearly right (:data:`GUESS_MIN_INLIER_RATIO`,
    :data:`GUESS_MIN_TRACKED`); otherwise the pair is registered as without a guess.
    """
    if H_guess is not None and H_init is None:
        quick = register_prepared(ref, cur, config, H_init=H_guess, t0=t0)
        d = quick.details
        tracked = d.get("lk_tracked", 0) / max(d.get("lk_points", 1), 1) if config.refine == "lk" else 1.0
        if (quick.ok and d.get("prior") == "used" and quick.inlier_ratio >= GUESS_MIN_INLIER_RATIO
                and (config.refine != "lk" or (d.get("refine") == "accepted" and tracked >= GUESS_MIN_TRACKED))):
            return quick
        return register_prepared(ref, cur, config, t0=t0)
    cfg = config
    t0 = time.perf_counter() if t0 is None else t0
    g_ref, g_cur = ref.grey, cur.grey
    if cfg.require_same_size and g_ref.shape != g_cur.shape:
        return failed(f"bad input: frames of different sizes ({g_ref.shape[1]}x{g_ref.shape[0]} vs "
                      f"{g_cur.shape[1]}x{g_cur.shape[0]}); a sequence from one camera has one size "
                      "(set require_same_size: false to allow)", cfg)
    figures: dict[str, Any] = {"working_scale": ref.working_scale}
    for name, f in (("reference", ref), ("current", cur)):
        if not np.any(f.keep):
            return failed(f"the {name} mask leaves no usable pixels", cfg, **figures)
        std = f.texture_std
        if std < cfg.min_texture_std:
            return failed(f"textureless {name} frame (grey std {std:.2f} < {cfg.min_texture_std})", cfg, **figures)

    contrast = min(ref.contrast, cur.contrast)
    details = {"fine_contrast": round(contrast, 3)}
    first = _estimate_subset_first(ref, cur, cfg, H_init, cfg.clahe, details, t0)
    weak = first.status == PairStatus.WEAK and cfg.clahe_weak
    if cfg.clahe or first.status == PairStatus.OK or not (weak or contrast < cfg.clahe_below):
        return first
    # Low-contrast frames (bare fields, NIR), or a weak pair (a dark shadow over part of the
    # frame leaves few keypoints on the ground there, and the few inliers may lie on a large
    # moving vehicle instead): equalising local contrast (CLAHE) finds keypoints there, but
    # noisier ones, so it is the second attempt, not the first; the better of the two is kept.
    second = _estimate_subset_first(ref, cur, cfg, H_init, True, {**details, "first_attempt": first.reason}, t0)
    if second.status.rank > first.status.rank or (
            second.status == first.status != PairStatus.FAILED and second.n_inliers > first.n_inliers):
        return second
    if first.status == PairStatus.FAILED:
        return dataclasses.replace(first, reason=f"{first.reason} (also with CLAHE: {second.reason})")
    return first


def _estimate_subset_first(ref: PreparedFrame, cur: PreparedFrame, cfg: RegistrationConfig,
                           H_init: NDArray[np.float64] | None, use_clahe: bool, details: dict[str, Any],
                           t0: float) -> RegistrationResult:
    """The strongest ``match_subset`` keypoints first; all of them when that is not ok or
    has fewer than ``match_subset_min_inliers`` inliers (stills that overlap by 60 %, where
    the rest of the keypoints still add accuracy)."""
    n = cfg.match_subset
    full = n_features_for(cfg, ref.work.shape[1], ref.work.shape[0])
    if n and n < full:
        quick = _estimate(ref, cur, cfg, H_init, use_clahe, {**details, "keypoints_matched": n}, t0, n)
        if quick.ok and quick.n_inliers >= cfg.match_subset_min_inliers:
            return quick
        details = {**details, "subset_attempt": quick.reason or f"{quick.n_inliers} inliers < "
                   f"{cfg.match_subset_min_inliers} among the strongest {n} keypoints"}
    return _estimate(ref, cur, cfg, H_init, use_clahe, details, t0, None)


_MOVERS_MAX_SHARE = 0.3  # movers are a minority of the inliers: the ground is the dominant motion


def _residuals(H: NDArray[Any], src: NDArray[np.float32], dst: NDArray[np.float32]) -> NDArray[np.float64]:
    """(n,) distance of each ``H src`` from its ``dst`` (working px); ``H`` 3x3, or 2x3 affine."""
    M = np.vstack([H, [0.0, 0.0, 1.0]]) if H.shape == (2, 3) else H
    return np.linalg.norm(apply_homography(M, src.astype(np.float64)) - dst, axis=1)


def _drop_movers(src: NDArray[np.float32], dst: NDArray[np.float32], inliers: NDArray[np.bool_],
                 size: tuple[int, int], cfg: RegistrationConfig,
                 details: dict[str, Any]) -> tuple[NDArray[np.float64], NDArray[np.bool_]] | None:
    """The homography of the ground without a compact cluster of inliers that moves apart
    from it (a close-up vehicle), or None where there is none.

    A homography has two degrees of freedom more than the ground's motion between video
    frames needs. Where the inliers cover part of the frame (canopy shadow over the rest),
    the robust estimator can spend them on taking in a vehicle's keypoints beside the
    ground's: every point then lies within the inlier threshold, and the frame's far corners
    swing by tens of pixels (on a 150 px close-up, 22 pairs over 5 px and up to 29 px off,
    with 9-18 of ~100 inliers on the vehicle). An affine cannot bend that way, so the
    inliers that a robust (least-median) affine of them puts beyond the inlier threshold are
    the candidates; they are movers when they are a minority (at most 30 %), lie within
    ``mover_max_area`` of the frame, and the least-squares homography of the other inliers
    cannot explain them either (beyond the threshold): real perspective over the frame is
    explained by the others' homography, a moving object is not. (By hand: OpenCV's robust
    estimators give one consensus set, with no test of whether a part of it moves apart.)"""
    n = int(inliers.sum())
    if n < 20:
        return None
    s, d = src[inliers], dst[inliers]
    A, _ = cv2.estimateAffine2D(s, d, method=cv2.LMEDS)
    if A is None:
        return None
    thr = cfg.ransac_thresh_px
    cand = _residuals(A, s, d) > thr
    if not 4 <= int(cand.sum()) <= _MOVERS_MAX_SHARE * n:
        return None
    H_rest, _ = cv2.findHomography(s[~cand], d[~cand], 0)
    if H_rest is None:
        return None
    movers = np.zeros(n, bool)
    movers[cand] = _residuals(H_rest, s[cand], d[cand]) > thr
    k = int(movers.sum())
    if k < 4:
        return None
    area = float(cv2.contourArea(cv2.convexHull(s[movers].reshape(-1, 1, 2)))) / float(size[0] * size[1])
    if area > cfg.mover_max_area:
        return None
    if k < int(cand.sum()):
        H_rest, _ = cv2.findHomography(s[~movers], d[~movers], 0)
        if H_rest is None:
            return None
    res = _residuals(H_rest, s[movers], d[movers])
    details["movers"] = (f"{k} of {n} inliers, within {area:.3f} of the frame, move apart from the others "
                         f"(median {float(np.median(res)):.1f} working px off their homography): dropped, "
                         "homography re-fitted")
    keep = inliers.copy()
    keep[np.flatnonzero(inliers)[movers]] = False
    return compose(H_rest), keep


def _affine_when_clustered(src: NDArray[np.float32], dst: NDArray[np.float32], size: tuple[int, int],
                           cfg: RegistrationConfig,
                           details: dict[str, Any]) -> tuple[NDArray[np.float64], MotionModel] | None:
    """Where the inliers cluster: their least-squares affine, or their least-squares
    homography where its perspective terms are borne out by them (None where they do not
    cluster).

    A homography's two perspective terms are fixed by how the inliers' displacements change
    across the frame; where the inliers cover a small part of it (a dark shadow over the rest,
    water, a bare field), those terms fit the noise and the frame's far corners swing by
    pixels. Consecutive frames of a drone video differ by almost an affine map. So where the
    inliers' convex hull covers less than ``affine_below_coverage`` of the current frame, the
    least-squares affine and homography of the same inliers are compared by the F-test of
    nested models: the affine is kept unless the homography's two extra parameters lower the
    residual sum of squares significantly (``affine_significance``). Real perspective within
    the inliers is then kept, noise is not. Either way the model is the least-squares fit of
    the inliers, not the robust estimator's: MAGSAC's sigma-weighted model of clustered
    inliers can lie 10-17 px off at the corners where their least-squares homography is
    1.2-1.5 px off (150 px close-up, development seed 3). (By hand: OpenCV's ``estimateAffine2D`` would run a
    robust estimator again over points already inliers, and has no model-selection test.)"""
    wc, hc = size
    n = len(src)
    hull = cv2.convexHull(src.reshape(-1, 1, 2))
    coverage = float(cv2.contourArea(hull)) / float(wc * hc)
    if coverage >= cfg.affine_below_coverage or n < 10:
        return None
    s64, d64 = src.astype(np.float64), dst.astype(np.float64)
    rows = np.hstack([s64, np.ones((n, 1))])
    sol, *_ = np.linalg.lstsq(rows, d64, rcond=None)
    A = np.vstack([sol.T, [0.0, 0.0, 1.0]])
    H_ls, _ = cv2.findHomography(src, dst, 0)  # least squares over the inliers, refined by LM
    rss_a = float(np.sum((rows @ sol - d64) ** 2))
    rss_h = float(np.sum((apply_homography(H_ls, s64) - d64) ** 2)) if H_ls is not None else rss_a
    dof = 2 * n - 8
    f = ((rss_a - rss_h) / 2.0) / max(rss_h / dof, 1e-12)
    p = float(scipy.stats.f.sf(max(f, 0.0), 2, dof))
    keep = p >= cfg.affine_significance or H_ls is None
    details["clustered_inliers"] = (f"inliers cover {coverage:.2f} of the frame < {cfg.affine_below_coverage}: "
                                    f"the homography's perspective terms lower the residual by F = {f:.2f} "
                                    f"(p = {p:.3g}) -> " + ("affine" if keep else
                                                            "their least-squares homography (real perspective)"))
    return (A, "affine") if keep else (compose(H_ls), "homography")


def _estimate(ref: PreparedFrame, cur: PreparedFrame, cfg: RegistrationConfig, H_init: NDArray[np.float64] | None,
              use_clahe: bool, details_in: dict[str, Any], t0: float, limit: int | None) -> RegistrationResult:
    """Steps 5-9 of :func:`register_pair`, with or without CLAHE, on the strongest
    ``limit`` keypoints of each frame (all when None)."""
    w_cur = cur.work
    s_ref, s_cur, full_ref, full_cur = ref.scale, cur.scale, ref.full_size, cur.full_size
    figures: dict[str, Any] = {"working_scale": ref.working_scale}
    details = dict(details_in, clahe=use_clahe)
    p_ref, d_ref = ref.features(cfg, use_clahe, limit)
    p_cur, d_cur = cur.features(cfg, use_clahe, limit)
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

    if cfg.model == "homography" and cfg.mover_max_area > 0:
        dropped = _drop_movers(src, dst, inliers, (w_cur.shape[1], w_cur.shape[0]), cfg, details)
        if dropped is not None:
            H_work, inliers = dropped
            n_inliers = int(inliers.sum())
            figures.update(n_inliers=n_inliers, inlier_ratio=n_inliers / n_matches)
    rmse_work = inlier_rmse(H_work)
    # (not with estimator rho: OpenCV has no affine variant of it for the refinement's re-fit)
    if cfg.model == "homography" and cfg.affine_below_coverage > 0 and cfg.estimator != "rho":
        chosen = _affine_when_clustered(src[inliers], dst[inliers], (w_cur.shape[1], w_cur.shape[0]), cfg, details)
        if chosen is not None:
            H_work, model = chosen
            rmse_work = inlier_rmse(H_work)
            cfg = dataclasses.replace(cfg, model=model)  # the refinement re-fits the same model
    H_full = to_full_resolution(H_work, s_ref, s_cur)
    if cfg.refine == "ecc" and n_inliers >= q.min_inliers_failed:
        H_ecc, info = refine_ecc(ref.work, w_cur, H_work, ref.keep, cur.keep, cfg)
        details.update(info)
        if H_ecc is not None:
            # On a planar scene the dense optimum fits the feature inliers about as well as
            # their own least-squares fit; with parallax (trees) ECC locks onto another
            # plane and the inliers' RMSE grows: then the feature estimate is kept.
            rmse_ecc = inlier_rmse(H_ecc)
            if rmse_ecc <= rmse_work * (1.0 + cfg.ecc_max_rmse_increase) + 1e-9:
                H_work, rmse_work = H_ecc, rmse_ecc
                H_full = to_full_resolution(H_work, s_ref, s_cur)
            else:
                details["ecc"] = (f"rejected: inlier RMSE {rmse_ecc:.3f} > {rmse_work:.3f} working px "
                                  f"(+{100 * cfg.ecc_max_rmse_increase:.0f}% allowed; non-planar scene)")
    elif cfg.refine == "lk" and n_inliers >= q.min_inliers_failed:
        sx, sy = s_cur
        p_full = (src[inliers] / np.array([sx, sy], dtype=np.float32)).astype(np.float32)
        H_lk, info = refine_lk(ref, cur, H_full, p_full, cfg)
        details.update(info)
        if H_lk is not None:
            H_full = H_lk
            # the quality figures stay those of the features, under the refined model
            rmse_work = inlier_rmse(to_working_resolution(H_full, s_ref, s_cur))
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
