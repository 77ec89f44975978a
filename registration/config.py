"""Typed, frozen configuration of pairwise and sequence registration.

Load from YAML/JSON with ``scenes.config.load_config(RegistrationConfig, path)``;
unknown keys are rejected. Each field's ``metadata["help"]`` documents it. All pixel
thresholds marked "working px" are in pixels of the working-resolution images (the
longest side is ``working_max_side``); reported figures (``rmse_px``, corner errors)
are in full-resolution pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2

from scenes.errors import ConfigError
from scenes.io import stable_hash, to_jsonable

Detector = Literal["orb", "sift", "akaze"]
Estimator = Literal["magsac", "ransac", "rho"]
Matcher = Literal["torch", "opencv"]
Refinement = Literal["lk", "ecc", "none"]
Device = Literal["auto", "cpu", "cuda"]
MotionModel = Literal["homography", "affine"]


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass(frozen=True)
class QualityThresholds:
    """When a pair is ``ok``, ``weak`` or ``failed`` (see :mod:`registration.quality`).

    ``failed`` means the homography must not be used; ``weak`` means it is probably right
    but poorly constrained (few inliers, small overlap, inliers bunched in a corner),
    and ``ok`` means every figure passed.
    """

    min_inliers_failed: int = field(default=15, metadata=_help("fewer inliers than this: failed"))
    min_inliers_ok: int = field(default=60, metadata=_help("fewer inliers than this: weak"))
    min_inlier_ratio_ok: float = field(default=0.15, metadata=_help("inliers / ratio-test matches below this: weak"))
    max_rmse_ok_px: float = field(default=2.5, metadata=_help("inlier reprojection RMSE above this (working px): weak"))
    max_rmse_failed_px: float = field(default=5.0, metadata=_help("inlier RMSE above this (working px): failed"))
    min_overlap_failed: float = field(default=0.05, metadata=_help("fraction of the current frame inside the reference below this: failed"))
    min_overlap_ok: float = field(default=0.25, metadata=_help("overlap fraction below this: weak"))
    min_coverage_ok: float = field(default=0.15, metadata=_help("inlier convex hull / overlap area below this: weak"))
    min_scale: float = field(default=0.5, metadata=_help("smallest plausible local scale factor between frames: failed below"))
    max_scale: float = field(default=2.0, metadata=_help("largest plausible local scale factor: failed above"))
    max_anisotropy: float = field(default=1.5, metadata=_help("largest ratio of local scale factors (shear/tilt): failed above"))
    max_corner_shift_frac: float = field(default=1.5, metadata=_help("largest corner displacement as a fraction of the image diagonal: failed above"))

    def __post_init__(self) -> None:
        if not 0 < self.min_inliers_failed <= self.min_inliers_ok:
            raise ConfigError("need 0 < min_inliers_failed <= min_inliers_ok.", key="quality.min_inliers_failed")
        if not 0 <= self.min_overlap_failed <= self.min_overlap_ok <= 1:
            raise ConfigError("need 0 <= min_overlap_failed <= min_overlap_ok <= 1.", key="quality.min_overlap_ok")
        if not 0 < self.min_scale < 1 < self.max_scale:
            raise ConfigError("need 0 < min_scale < 1 < max_scale.", key="quality.min_scale")
        if self.max_anisotropy < 1:
            raise ConfigError("max_anisotropy must be >= 1.", key="quality.max_anisotropy")
        if not 0 < self.max_rmse_ok_px <= self.max_rmse_failed_px:
            raise ConfigError("need 0 < max_rmse_ok_px <= max_rmse_failed_px.", key="quality.max_rmse_ok_px")


@dataclass(frozen=True)
class RegistrationConfig:
    """Pairwise registration: features -> ratio test -> robust homography -> ECC refinement."""

    detector: Detector = field(default="sift", metadata=_help("feature detector: sift, orb or akaze. SIFT is the default: on real survey stills over forest ORB's corners land on the tree canopy and its low-overlap (t, t+2) pairs fail, so it closes 7 of the 12 in-line Brighton triples that SIFT closes (benchmarks/registration.py); orb is ~3x faster per pair and as accurate on planar, well-textured scenes"))
    n_features: int = field(default=5000, metadata=_help("keypoints per image (orb, sift)"))
    matcher: Matcher = field(default="torch", metadata=_help("exact 2-NN of float descriptors (SIFT): torch (one matrix product + topk, several times faster than OpenCV on 2 cores, same neighbours) or opencv (cv2.BFMatcher); binary descriptors always use cv2.BFMatcher"))
    ratio: float = field(default=0.8, metadata=_help("Lowe ratio test threshold (best / second-best distance)"))
    device: Device = field(default="auto", metadata=_help("torch device of the 2-NN matcher: auto (a CUDA GPU when torch sees one, else the CPU), cpu or cuda; detection stays OpenCV's on the CPU"))
    match_subset: int = field(default=2000, metadata=_help("match the strongest this many keypoints of each frame first and all of them only when that gives no ok result (0: always all); video frames overlap by far more than stills, and 2000 SIFT keypoints of 5000 register them as well at a sixth of the matching cost"))
    match_subset_min_inliers: int = field(default=400, metadata=_help("the match_subset result is kept only with at least this many inliers (as many as LK refines: lk_points); below it every keypoint is matched. Consecutive video frames give ~1500 of 2000, survey stills over forest a few hundred, where the full set measures 25 % lower cycle errors (benchmarks/registration.py)"))
    working_max_side: int = field(default=800, metadata=_help("longest image side at which features are detected and matched (0: full resolution); the estimate is then refined at full resolution (refine: lk). SIFT is single-threaded and the largest cost per frame: at 1080p it takes ~0.6 s at full resolution, ~0.14 s at 960 px and ~0.11 s at 800 px, and the LK refinement brings the accuracy back (the same 0.01 px median corner error on the 1080p benchmark video at 800 and 960 px: benchmarks/registration.py)"))
    border_frac: float = field(default=0.02, metadata=_help("band at the image border excluded from features (fraction of each side)"))
    model: MotionModel = field(default="homography", metadata=_help("motion model: homography (8 DOF) or affine (6 DOF: exact for any ground plane, sloped or not, between nadir frames whose camera keeps its attitude and altitude, e.g. on a stabilised gimbal; see registration.motion)"))
    estimator: Estimator = field(default="magsac", metadata=_help("robust estimator: magsac (cv2.USAC_MAGSAC), ransac, rho"))
    ransac_thresh_px: float = field(default=3.0, metadata=_help("inlier threshold of the robust estimator (working px)"))
    max_iters: int = field(default=10000, metadata=_help("robust estimator iterations"))
    confidence: float = field(default=0.9999, metadata=_help("robust estimator confidence"))
    affine_below_coverage: float = field(default=0.5, metadata=_help("where the homography's inliers cover less than this share of the current frame (their convex hull), the affine of the same inliers is kept instead (not with estimator rho) unless the perspective terms are borne out by them (affine_significance): the perspective terms are then fixed by noise and the far corners swing by pixels (0: never)"))
    affine_significance: float = field(default=0.01, metadata=_help("the affine of clustered inliers is kept unless the homography's two perspective terms lower their residual with an F-test p-value below this"))
    mover_max_area: float = field(default=0.1, metadata=_help("a minority of the inliers (at least 4, at most 30 %) that the homography of the others cannot explain, within this share of the current frame (their convex hull), is an object moving over the ground (a close-up vehicle) and is dropped before the homography is re-fitted on the others: a homography can bend to take a compact cluster in beside the ground, where its inliers cover part of the frame, and its far corners then swing by tens of pixels (0: never)"))
    clahe: bool = field(default=False, metadata=_help("always equalise local contrast (CLAHE) before feature detection"))
    clahe_weak: bool = field(default=True, metadata=_help("a pair that is only weak is registered again on CLAHE-equalised frames and the better result kept: a dark shadow over part of a frame leaves few keypoints on the ground there, and the few inliers may then lie on a large moving vehicle (on a 150 px close-up in the canopy shadow, benchmarks/localiser.py development seed 1, the largest pair error fell from 35.9 to 4.6 px, with all 199 pairs ok)"))
    clahe_below: float = field(default=12.0, metadata=_help("CLAHE is applied to both frames of a pair when either one's fine-scale contrast (grey std of the image minus its Gaussian blur, sigma 4 working px) is below this; low-contrast terrain such as bare fields and NIR then yields keypoints. 0: never automatically"))
    guided_matching: bool = field(default=True, metadata=_help("re-match around the first homography's prediction, then re-estimate"))
    guided_radius_px: float = field(default=3.0, metadata=_help("search radius of guided matching (working px); like ransac_thresh_px, so that guided matches add support to the first model instead of pulling it onto another plane (parallax)"))
    prior_radius_px: float = field(default=8.0, metadata=_help("search radius around a given prior H_init, e.g. a chained estimate (working px)"))
    guided_ratio: float = field(default=0.9, metadata=_help("ratio test among the guided candidates"))
    refine: Refinement = field(default="lk", metadata=_help("refinement of the feature estimate: lk (pyramidal Lucas-Kanade of the feature inliers at full resolution, forward-backward checked, model re-fitted: registration.refine), ecc (cv2.findTransformECCWithMask, MOTION_HOMOGRAPHY or MOTION_AFFINE, on a pyramid of the working images) or none"))
    lk_points: int = field(default=400, metadata=_help("at most this many feature inliers, spread over the overlap, are refined by LK"))
    lk_window: int = field(default=21, metadata=_help("LK window side (full-resolution px)"))
    lk_levels: int = field(default=1, metadata=_help("LK pyramid levels above full resolution (the feature estimate is within a pixel or two, so one level suffices)"))
    lk_fb_max_px: float = field(default=0.5, metadata=_help("LK forward-backward error above which a point is dropped (full px)"))
    lk_thresh_px: float = field(default=1.0, metadata=_help("inlier threshold of the model re-fitted to the LK points (full px)"))
    ecc_levels: int = field(default=3, metadata=_help("pyramid levels for ECC (1: working resolution only)"))
    ecc_max_side: int = field(default=1024, metadata=_help("longest side of the finest ECC level (px)"))
    ecc_iters: int = field(default=40, metadata=_help("ECC iterations per level"))
    ecc_eps: float = field(default=1e-5, metadata=_help("ECC convergence threshold on the correlation increment"))
    ecc_max_change_px: float = field(default=3.0, metadata=_help("the refinement (LK or ECC) may move the feature estimate's corners by at most this (working px), else it is rejected"))
    ecc_max_rmse_increase: float = field(default=0.03, metadata=_help("ECC result rejected when it raises the feature inliers' RMSE by more than this fraction (parallax)"))
    ecc_min_cc: float = field(default=0.5, metadata=_help("ECC result rejected below this correlation coefficient"))
    min_texture_std: float = field(default=4.0, metadata=_help("grey-level standard deviation below which a frame is textureless"))
    min_keypoints: int = field(default=30, metadata=_help("fewer keypoints than this in either image: failed"))
    require_same_size: bool = field(default=True, metadata=_help("frames of different sizes fail (a sequence from one camera has one size)"))
    moving_labels: tuple[str, ...] = field(default=("ugv", "person", "vehicle", "animal"),
                                           metadata=_help("LabelMe labels of moving objects masked out of matching"))
    mask_dilate_px: int = field(default=15, metadata=_help("moving-object masks are grown by this many full-resolution pixels"))
    quality: QualityThresholds = field(default_factory=QualityThresholds)

    def __post_init__(self) -> None:
        if self.n_features < 10:
            raise ConfigError(f"n_features {self.n_features} is too small.", key="n_features", fix="use >= 500")
        if not 0 < self.ratio <= 1:
            raise ConfigError(f"ratio {self.ratio} not in (0, 1].", key="ratio")
        if self.working_max_side < 0 or 0 < self.working_max_side < 64:
            raise ConfigError(f"working_max_side {self.working_max_side} must be 0 or >= 64.", key="working_max_side")
        if not 0 <= self.border_frac < 0.4:
            raise ConfigError(f"border_frac {self.border_frac} not in [0, 0.4).", key="border_frac")
        if self.detector == "akaze" and not hasattr(cv2, "AKAZE_create"):
            raise ConfigError(f"detector 'akaze' is not in this OpenCV build ({cv2.__version__}; OpenCV 5 "
                              "moved it to opencv-contrib).", key="detector",
                              fix="use detector: orb or sift, or install opencv-contrib-python")
        if self.clahe_below < 0:
            raise ConfigError(f"clahe_below {self.clahe_below} must be >= 0.", key="clahe_below", fix="use 0 to disable")
        if self.model == "affine" and self.estimator == "rho":
            raise ConfigError("estimator 'rho' has no affine variant in OpenCV.", key="estimator",
                              fix="use estimator: magsac or ransac with model: affine")
        if not 0 <= self.affine_below_coverage <= 1:
            raise ConfigError(f"affine_below_coverage {self.affine_below_coverage} must lie in [0, 1].",
                              key="affine_below_coverage", fix="e.g. affine_below_coverage: 0.5 (0: never)")
        if not 0 <= self.mover_max_area <= 1:
            raise ConfigError(f"mover_max_area {self.mover_max_area} must lie in [0, 1].",
                              key="mover_max_area", fix="e.g. mover_max_area: 0.1 (0: never)")
        if not 0 < self.affine_significance < 1:
            raise ConfigError(f"affine_significance {self.affine_significance} must lie in (0, 1).",
                              key="affine_significance", fix="e.g. affine_significance: 0.01")
        if self.match_subset < 0:
            raise ConfigError(f"match_subset {self.match_subset} must be >= 0.", key="match_subset", fix="use 0 for all")
        if self.lk_points < 8 or self.lk_window < 5 or self.lk_levels < 0:
            raise ConfigError("need lk_points >= 8, lk_window >= 5 and lk_levels >= 0.", key="lk_points")
        if self.ecc_levels < 1:
            raise ConfigError("ecc_levels must be >= 1.", key="ecc_levels")
        if self.ransac_thresh_px <= 0:
            raise ConfigError("ransac_thresh_px must be > 0.", key="ransac_thresh_px")

    @property
    def hash(self) -> str:
        """Stable hash of every setting: a cached pair is reused only under the same hash."""
        return stable_hash("registration-config-v1", to_jsonable(self))

    @property
    def method(self) -> str:
        """Short description of the pipeline, e.g. ``sift5000+ratio0.8+usac_magsac+guided+ecc``."""
        est = {"magsac": "usac_magsac", "ransac": "ransac", "rho": "rho"}[self.estimator]
        parts = [f"{self.detector}{self.n_features if self.detector != 'akaze' else ''}",
                 f"ratio{self.ratio:g}", est]
        if self.clahe:
            parts.insert(0, "clahe")
        if self.model == "affine":
            parts.append("affine")
        if self.guided_matching:
            parts.append("guided")
        if self.refine != "none":
            parts.append(self.refine)
        return "+".join(parts)


@dataclass(frozen=True)
class SequenceConfig:
    """Sequence registration: consecutive pairs, bridges over failures, keyframe links."""

    pair: RegistrationConfig = field(default_factory=RegistrationConfig)
    motion_prior: bool = field(default=True, metadata=_help("match each consecutive pair (t, t+1) first around the previous pair's motion (constant velocity: features are matched near their predicted position, a k-d tree query instead of a global 2-NN), and globally when too few match there; the (t, t+2) cycle checks are always matched without a prior"))
    max_bridge: int = field(default=3, metadata=_help("a failed pair (t, t+1) is bridged by trying (t, t+2) ... (t, t+1+max_bridge-1)"))
    accept_weak: bool = field(default=True, metadata=_help("weak pairs are chained (and flagged in provenance); false: treated as failed"))
    keyframes: bool = field(default=True, metadata=_help("register frames directly against a keyframe while they overlap, to limit drift"))
    keyframe_min_overlap: float = field(default=0.5, metadata=_help("predicted overlap with the keyframe below which a new keyframe starts"))
    keyframe_max_gap: int = field(default=10, metadata=_help("at most this many frames between a keyframe and a directly registered frame"))
    keyframe_stride: int = field(default=2, metadata=_help("while the chain agrees with the direct keyframe links (the last within keyframe_consistent_px), only every this many frames is linked to the keyframe; the frames between reach it in two hops. 1: every frame"))
    keyframe_consistent_px: float = field(default=1.0, metadata=_help("a keyframe link that agrees with the chain within this (full px, corner mean) lets the next frames skip their keyframe link (keyframe_stride)"))
    keyframe_max_disagreement_px: float = field(default=25.0, metadata=_help("direct and chained estimates further apart than this (full px, corner mean): the direct one is rejected as an outlier"))
    cycle_checks: bool = field(default=True, metadata=_help("register (t, t+2) where they overlap and report cycle consistency per chain"))
    cycle_check_every: int = field(default=5, metadata=_help("a (t, t+2) check whose triple an accepted keyframe link already spans (that link is a loop check over more frames) is registered only for every this many triples, as a drift sample; the others are skipped and counted in the summary. 1: every triple"))
    prefetch: int = field(default=3, metadata=_help("frames decoded, converted and feature-detected ahead in worker threads while the current pairs are matched (0: no workers, everything in the calling thread)"))
    workers: int = field(default=2, metadata=_help("worker threads for prefetch; SIFT detection is single-threaded in OpenCV and the largest cost per frame, so two workers keep both cores busy on a 2-core machine"))
    auto_motion_model: bool = field(default=True, metadata=_help("choose pair.model per pair from the photos' attitude metadata (registration.motion): affine when both frames report a camera attitude (DJI gimbal, senseFly) within attitude_tolerance_deg of nadir and of each other, else homography; false: pair.model for every pair"))
    attitude_tolerance_deg: float = field(default=0.5, metadata=_help("largest pitch or roll (degrees) from nadir, and largest change between two frames, for which the affine model is used"))

    def __post_init__(self) -> None:
        if self.max_bridge < 0:
            raise ConfigError("max_bridge must be >= 0.", key="max_bridge")
        if not 0 < self.keyframe_min_overlap <= 1:
            raise ConfigError("keyframe_min_overlap must be in (0, 1].", key="keyframe_min_overlap")
        if self.keyframe_max_gap < 2:
            raise ConfigError("keyframe_max_gap must be >= 2.", key="keyframe_max_gap")
        if self.keyframe_stride < 1 or self.cycle_check_every < 1 or self.prefetch < 0 or self.workers < 1:
            raise ConfigError("need keyframe_stride >= 1, cycle_check_every >= 1, prefetch >= 0 and workers >= 1.",
                              key="keyframe_stride")
        if self.attitude_tolerance_deg < 0:
            raise ConfigError("attitude_tolerance_deg must be >= 0.", key="attitude_tolerance_deg")

    @property
    def hash(self) -> str:
        return stable_hash("sequence-config-v1", to_jsonable(self))
