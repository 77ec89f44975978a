"""Where the UGV is in each frame: LabelMe, CSV, template tracking or GPS.

Every source yields :class:`UgvObservation` per frame id: a position in that frame's
pixels (x right, y down) with a status (``ok``, ``lost``, ``missing``), a confidence
in [0, 1] and a reason when not ok. A frame without a usable position is an
observation with a status, never a silent (0, 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from registration.flightlines import local_en_m
from registration.geometry import compose, invert
from scenes.coords import apply_homography, inside_image
from scenes.errors import ConfigError, DataFormatError


class UgvStatus(StrEnum):
    OK = "ok"
    LOST = "lost"        # a tracker lost it (low match confidence)
    MISSING = "missing"  # the source has nothing for this frame


@dataclass(frozen=True)
class UgvObservation:
    """The UGV's position in one frame.

    Attributes:
        frame_id: the frame.
        xy_px: (2,) float64 position in the frame's pixels, or None unless ok/lost
            (a lost tracker keeps its homography prediction here).
        status: ok / lost / missing.
        source: "labelme", "csv", "template", "gps", ...
        confidence: 1 for annotations; the normalised correlation for the tracker.
        reason: why it is not ok ("" when ok).
    """

    frame_id: str
    xy_px: NDArray[np.float64] | None
    status: UgvStatus
    source: str
    confidence: float = 1.0
    reason: str = ""
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", UgvStatus(self.status))
        if self.xy_px is not None:
            xy = np.array(self.xy_px, dtype=np.float64).reshape(2)
            if not np.all(np.isfinite(xy)):
                raise DataFormatError(f"frame {self.frame_id}: UGV position {xy.tolist()} is not finite.")
            xy.setflags(write=False)
            object.__setattr__(self, "xy_px", xy)
        if self.status == UgvStatus.OK and self.xy_px is None:
            raise ValueError("an ok observation needs a position")
        if self.status != UgvStatus.OK and not self.reason:
            raise ValueError(f"status {self.status} needs a reason")

    @property
    def ok(self) -> bool:
        return self.status == UgvStatus.OK


def missing(frame_id: str, source: str, reason: str) -> UgvObservation:
    return UgvObservation(frame_id, None, UgvStatus.MISSING, source, 0.0, reason)


# ------------------------------------------------------------------ annotations

def position_of_shape(shape: Any) -> NDArray[np.float64]:
    """(2,) centre of a LabelMe shape: a point itself, a rectangle's / polygon's centre,
    a circle's centre (its first point)."""
    pts = np.asarray(shape.points, dtype=np.float64).reshape(-1, 2)
    if shape.shape_type in ("point", "circle"):
        return pts[0].copy()
    if shape.shape_type == "rectangle":
        return pts[:2].mean(axis=0)
    return pts.mean(axis=0)


def ugv_from_labelme(labels: Mapping[str, str | Path | None], frame_ids: Iterable[str] | None = None,
                     *, label: str = "ugv") -> dict[str, UgvObservation]:
    """UGV positions from LabelMe files (a ``ugv`` point, rectangle, circle or polygon).

    Args:
        labels: frame id -> LabelMe JSON path (None: frame not annotated).
        frame_ids: frames to report (default: the keys of ``labels``); a frame without
            a file or without a ``ugv`` shape is ``missing`` with the reason.
        label: the shape label to look for.
    """
    from scenes.labelme import read_labelme, shapes_of_label

    out: dict[str, UgvObservation] = {}
    for fid in (frame_ids if frame_ids is not None else labels):
        path = labels.get(fid)
        if path is None:
            out[fid] = missing(fid, "labelme", f"frame {fid} has no LabelMe file")
            continue
        doc = read_labelme(path)
        shapes = shapes_of_label(doc, label)
        if not shapes:
            out[fid] = missing(fid, "labelme", f"{path}: no shape labelled {label!r} "
                               f"(labels present: {sorted(set(doc.labels)) or 'none'})")
        elif len(shapes) > 1:
            out[fid] = missing(fid, "labelme", f"{path}: {len(shapes)} shapes labelled {label!r}; expected one")
        else:
            out[fid] = UgvObservation(fid, position_of_shape(shapes[0]), UgvStatus.OK, "labelme",
                                      meta={"shape_type": shapes[0].shape_type})
    return out


def ugv_from_csv(path: str | Path, frame_ids: Iterable[str] | None = None) -> dict[str, UgvObservation]:
    """UGV positions from a CSV ``frame_id,x_px,y_px[,source]`` (the flight's ``ugv.csv``).

    Frames in ``frame_ids`` that the file does not list are ``missing``.
    """
    from scenes.flight import read_ugv_csv

    ids = list(frame_ids) if frame_ids is not None else None
    xy, src = read_ugv_csv(path, ids)
    out = {fid: UgvObservation(fid, p, UgvStatus.OK, "csv", meta={"csv_source": src.get(fid, "")})
           for fid, p in xy.items()}
    for fid in ids or []:
        if fid not in out:
            out[fid] = missing(fid, "csv", f"{path}: no row for frame {fid}")
    return out


# ------------------------------------------------------------------ GPS

@dataclass(frozen=True)
class PinholeCamera:
    """Nadir pinhole camera: focal lengths and principal point in pixels.

    Build one from the sensor with :meth:`from_sensor` (e.g. DJI FC300S: 4000x2250,
    focal 3.61 mm, sensor width 6.17 mm).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_sensor(cls, width_px: int, height_px: int, focal_mm: float, sensor_width_mm: float) -> PinholeCamera:
        f = focal_mm / sensor_width_mm * width_px
        return cls(f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)

    @classmethod
    def from_mapping(cls, cam: Mapping[str, Any], width_px: int, height_px: int) -> PinholeCamera:
        """From ``flight.json``'s camera block: ``fx_px``/``fy_px``[/``cx_px``/``cy_px``] or
        ``focal_mm`` + ``sensor_width_mm``."""
        if "fx_px" in cam:
            return cls(float(cam["fx_px"]), float(cam.get("fy_px", cam["fx_px"])),
                       float(cam.get("cx_px", (width_px - 1) / 2)), float(cam.get("cy_px", (height_px - 1) / 2)))
        if "focal_mm" in cam and "sensor_width_mm" in cam:
            return cls.from_sensor(width_px, height_px, float(cam["focal_mm"]), float(cam["sensor_width_mm"]))
        raise ConfigError("camera needs fx_px (and optionally fy_px, cx_px, cy_px) or focal_mm and "
                          f"sensor_width_mm; got keys {sorted(cam)}.", key="camera")


def ugv_xy_from_gps(ugv_lat: float, ugv_lon: float, uav_lat: float, uav_lon: float, uav_alt_m: float,
                    uav_heading_deg: float, camera: PinholeCamera) -> NDArray[np.float64]:
    """(2,) pixel position of a ground point seen by a nadir camera.

    Model: flat ground, camera ``uav_alt_m`` metres above it looking straight down,
    image "up" (-y) pointing along ``uav_heading_deg`` (clockwise from north), image +x
    to the right of the heading. The ground offset (east, north) in metres comes from a
    local tangent plane at the UAV; with ``forward = e sin h + n cos h`` and
    ``right = e cos h - n sin h``::

        x = cx + fx * right / alt,   y = cy - fy * forward / alt
    """
    if not uav_alt_m > 0:
        raise DataFormatError(f"UAV altitude {uav_alt_m} m must be > 0 above ground for the nadir model.")
    e, n = local_en_m(np.array([[ugv_lat, ugv_lon]]), origin=(uav_lat, uav_lon))[0]
    h = math.radians(uav_heading_deg)
    forward = e * math.sin(h) + n * math.cos(h)
    right = e * math.cos(h) - n * math.sin(h)
    return np.array([camera.cx_px + camera.fx_px * right / uav_alt_m,
                     camera.cy_px - camera.fy_px * forward / uav_alt_m])


def ugv_from_gps(ugv_latlon: Mapping[str, tuple[float, float]], frames: Iterable[Any], camera: PinholeCamera
                 ) -> dict[str, UgvObservation]:
    """UGV positions from its GPS fixes (frame id -> (lat, lon)) through each frame's UAV pose.

    ``frames`` are :class:`scenes.frames.Frame` objects (lat, lon, alt_m, heading_deg);
    a frame without a complete pose, or without a UGV fix, is ``missing``.
    """
    out: dict[str, UgvObservation] = {}
    for fr in frames:
        fid = fr.frame_id
        if fid not in ugv_latlon:
            out[fid] = missing(fid, "gps", f"no UGV GPS fix for frame {fid}")
            continue
        pose = (fr.lat, fr.lon, fr.alt_m, fr.heading_deg)
        if any(v is None for v in pose):
            out[fid] = missing(fid, "gps", f"frame {fid} lacks UAV lat/lon/alt_m/heading_deg in frames.csv")
            continue
        lat, lon = ugv_latlon[fid]
        xy = ugv_xy_from_gps(lat, lon, *pose, camera)  # type: ignore[arg-type]
        if fr.width and fr.height and not bool(inside_image(xy, fr.width, fr.height)):
            out[fid] = UgvObservation(fid, xy, UgvStatus.MISSING, "gps", 0.0,
                                      f"GPS puts the UGV at {np.round(xy, 1).tolist()}, outside frame {fid}")
            continue
        out[fid] = UgvObservation(fid, xy, UgvStatus.OK, "gps")
    return out


# ------------------------------------------------------------------ template tracker

@dataclass(frozen=True)
class TrackerConfig:
    """Template tracker settings (pixels are full-resolution frame pixels)."""

    template_px: int = 12
    """Side of the square template around the UGV: about the UGV's size in pixels (a
    template dominated by ground locks onto the ground, not the vehicle)."""
    search_px: int = 16
    """Search margin around the predicted position (covers the UGV's own motion per frame)."""
    min_confidence: float = 0.6
    """Normalised cross-correlation below which the UGV is declared lost."""
    update_confidence: float = 0.8
    """The template is refreshed from frames matched at least this well (limits drift)."""

    def __post_init__(self) -> None:
        if self.template_px < 8 or self.search_px < 1:
            raise ConfigError("template_px must be >= 8 and search_px >= 1.", key="template_px")


def _grey(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img, dtype=np.uint8)


def _patch_from(img: NDArray[np.uint8], H_img_from_cur: NDArray[np.float64], centre_cur: NDArray[np.float64],
                half: int) -> NDArray[np.uint8]:
    """Square patch of ``img`` resampled into the current frame's geometry around ``centre_cur``."""
    side = 2 * half + 1
    T = np.array([[1.0, 0.0, centre_cur[0] - half], [0.0, 1.0, centre_cur[1] - half], [0.0, 0.0, 1.0]])
    M = compose(H_img_from_cur, T)  # patch px -> img px
    return np.asarray(cv2.warpPerspective(img, M, (side, side), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                          borderMode=cv2.BORDER_REPLICATE), dtype=np.uint8)


def track_template(frame_ids: list[str], load: Callable[[str], NDArray[np.uint8]],
                   H_prev_from_next: Callable[[str, str], NDArray[np.float64] | None],
                   init_frame: str, init_xy: NDArray[np.float64], config: TrackerConfig | None = None
                   ) -> dict[str, UgvObservation]:
    """Track the UGV forward from one annotated frame with OpenCV template matching.

    For each next frame the position is predicted through the registration
    (``H_prev_from_next(prev, next)`` -> ``H_prev_from_next``; None when the chain is
    cut), the template (taken from the last confidently matched frame and resampled
    into the new frame's geometry through the homography) is matched with
    ``cv2.matchTemplate(TM_CCOEFF_NORMED)`` within ``search_px`` of the prediction,
    and the peak is refined to sub-pixel by a parabola fit. A peak below
    ``min_confidence`` marks the frame ``lost`` (position = prediction); tracking
    continues from the prediction and re-acquires when the score recovers. A cut
    chain ends the track (remaining frames ``missing``).
    """
    cfg = config or TrackerConfig()
    half = cfg.template_px // 2
    start = frame_ids.index(init_frame)
    out: dict[str, UgvObservation] = {}
    for fid in frame_ids[:start]:
        out[fid] = missing(fid, "template", f"before the tracker's initial frame {init_frame}")
    xy = np.asarray(init_xy, dtype=np.float64).reshape(2)
    out[init_frame] = UgvObservation(init_frame, xy, UgvStatus.OK, "template", 1.0, meta={"init": True})
    tmpl_img = _grey(load(init_frame))
    tmpl_xy = xy.copy()
    H_tmpl_from_prev = np.eye(3)
    prev = init_frame
    velocity = np.zeros(2)
    cut = ""
    for fid in frame_ids[start + 1:]:
        if cut:
            out[fid] = missing(fid, "template", cut)
            continue
        H = H_prev_from_next(prev, fid)
        if H is None or not np.all(np.isfinite(H)):
            cut = f"registration chain cut between {prev} and {fid}; track ends"
            out[fid] = missing(fid, "template", cut)
            continue
        # static prediction through the registration plus the last per-frame motion
        # (constant velocity), so a moving UGV stays centred in the search window
        pred = apply_homography(invert(H), xy[None])[0] + velocity
        img = _grey(load(fid))
        h, w = img.shape
        if not bool(inside_image(pred, w, h)):
            cut = f"predicted position {np.round(pred, 1).tolist()} left frame {fid}; track ends"
            out[fid] = missing(fid, "template", cut)
            continue
        H_tmpl_from_cur = compose(H_tmpl_from_prev, H)
        # the template is centred on the UGV where it was in the template frame, seen in
        # the current frame's geometry; the match then finds how far it drove since
        centre = apply_homography(invert(H_tmpl_from_cur), tmpl_xy[None])[0]
        tmpl = _patch_from(tmpl_img, H_tmpl_from_cur, centre, half)
        r = half + cfg.search_px
        x0, y0 = int(round(pred[0])) - r, int(round(pred[1])) - r
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + 2 * r + 1, w), min(y0 + 2 * r + 1, h)
        window = img[ya:yb, xa:xb]
        conf, found = 0.0, None
        if window.shape[0] > tmpl.shape[0] and window.shape[1] > tmpl.shape[1] and float(np.std(tmpl)) > 1.0:
            score = cv2.matchTemplate(window, tmpl, cv2.TM_CCOEFF_NORMED)
            _, conf, _, loc = cv2.minMaxLoc(score)
            px, py = float(loc[0]), float(loc[1])
            sx, sy = loc
            if 0 < sx < score.shape[1] - 1:
                lft, c, rgt = score[sy, sx - 1], score[sy, sx], score[sy, sx + 1]
                den = lft - 2 * c + rgt
                px += 0.5 * (lft - rgt) / den if den < 0 else 0.0
            if 0 < sy < score.shape[0] - 1:
                up, c, dn = score[sy - 1, sx], score[sy, sx], score[sy + 1, sx]
                den = up - 2 * c + dn
                py += 0.5 * (up - dn) / den if den < 0 else 0.0
            found = np.array([xa + px + half, ya + py + half])
        if found is None or conf < cfg.min_confidence:
            xy = pred
            out[fid] = UgvObservation(fid, pred, UgvStatus.LOST, "template", float(max(conf, 0.0)),
                                      f"template match {conf:.2f} < {cfg.min_confidence} (lost track; "
                                      "position is the homography prediction)")
        else:
            velocity = found - apply_homography(invert(H), xy[None])[0]
            xy = found
            out[fid] = UgvObservation(fid, found, UgvStatus.OK, "template", float(conf))
        if out[fid].ok and conf >= cfg.update_confidence:
            tmpl_img, tmpl_xy, H_tmpl_from_prev = img, xy.copy(), np.eye(3)
        else:
            H_tmpl_from_prev = H_tmpl_from_cur
        prev = fid
    return out
