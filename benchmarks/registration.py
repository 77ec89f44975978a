"""Benchmark: frame registration, ours vs plain OpenCV pipelines, in one run.

Sections (all figures are medians unless stated):

1. ``synthetic_pairs``: textures from ``skimage.data`` warped by known random homographies
   (seeded) at 1920x1080 and 3840x2160: time per pair and mean corner error (px) for
   ours (SIFT at 960 px + exact torch 2-NN + ratio + USAC_MAGSAC + guided matching +
   full-resolution LK refinement), the same with ORB, with ECC instead of LK, without
   refinement, the previous default (SIFT at 1920 px + ECC), and plain ORB / SIFT +
   USAC_MAGSAC (cv2.BFMatcher, at full 1080p resolution).
2. ``sample_flight``: a generated synthetic flight: median corner error of consecutive
   pairs against ground truth, the executed-track ADE over a 30-frame chain (ugv.csv
   positions carried back into frame 0), and whole-sequence frames per second, for
   ours with all checks, with every link (no skipping), without read-ahead, with
   consecutive links only, the previous default, and plain SIFT.
3. ``video``: whole-sequence throughput of ``udav register`` on a 210-frame 1080p video
   made from a real Brighton photo (camera motion, a driving vehicle, cloud shadow,
   motion blur, noise, JPEG), frames per second over every link, median of 3 runs,
   beside plain SIFT / ORB + USAC_MAGSAC in the same runs (:func:`video_throughput`).
4. ``real``: the nadir photo sets in ``../shared/realdata`` at a 1000 px working
   resolution: status of every consecutive pair (within a flight line / across a turn,
   from EXIF GPS), and the cycle-consistency error ``H_ab H_bc`` vs ``H_ac`` (mean over
   the overlap, full-resolution px of frame a) of every triple that each method can
   close with three independent registrations (no priors), plus the triples all
   methods close. ``ours`` chooses each pair's motion model from the photos' attitude
   metadata like ``udav register`` (affine for the DJI gimbal, homography for the
   senseFly fixed-wing); ``ours_homography`` always fits the homography.

Run: ``.venv/bin/python benchmarks/registration.py [--quick]``; writes
``benchmarks/results/registration.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from registration import RegistrationConfig, corner_error_px, register_pair  # noqa: E402
from registration.chain import register_sequence  # noqa: E402
from registration.config import SequenceConfig  # noqa: E402
from registration.flightlines import read_exif_latlon, split_flight_lines  # noqa: E402
from registration.geometry import cycle_error_overlap_px  # noqa: E402
from registration.localise import ugv_from_csv  # noqa: E402
from registration.motion import pair_model, read_attitude  # noqa: E402
from registration.pairwise import FEATURES  # noqa: E402
from registration.tracks import TrackConfig, executed_track  # noqa: E402
from scenes.coords import apply_homography  # noqa: E402
from scenes.images import read_rgb  # noqa: E402
from scenes.io import write_json  # noqa: E402

REAL = ROOT.parent / "shared" / "realdata"
OUT = ROOT / "benchmarks" / "results"

OURS = RegistrationConfig()
PEER = "plain_sift_magsac"
#: the plain peers: what one glues together from OpenCV, at full 1080p resolution
PLAIN = dict(refine="none", guided_matching=False, clahe_below=0.0, matcher="opencv", match_subset=0,
             working_max_side=1920)
METHODS: dict[str, RegistrationConfig] = {
    "ours": OURS,
    "ours_orb": dataclasses.replace(OURS, detector="orb"),
    "ours_ecc": dataclasses.replace(OURS, refine="ecc"),
    "ours_no_refine": dataclasses.replace(OURS, refine="none"),
    # the previous default: features at 1920 px, pyramid ECC, every keypoint matched
    "ours_1920_ecc": dataclasses.replace(OURS, working_max_side=1920, refine="ecc", match_subset=0),
    "plain_orb_magsac": dataclasses.replace(OURS, detector="orb", **PLAIN),  # type: ignore[arg-type]
    "plain_sift_magsac": dataclasses.replace(OURS, detector="sift", **PLAIN),  # type: ignore[arg-type]
}
#: real-data methods whose motion model is chosen per pair from the photos' attitude
#: metadata, as ``udav register`` does (registration.motion); the others use their own
AUTO_MODEL = {"ours", "ours_orb", "ours_no_clahe_retry"}


def texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A sharp RGB texture of real photographs (skimage.data), tiled with random flips."""
    from skimage import data

    tiles = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket(), data.immunohistochemistry(),
             np.dstack([data.gravel()] * 3), np.dstack([data.grass()] * 3), np.dstack([data.brick()] * 3)]
    tiles = [cv2.resize(t, (480, 360), interpolation=cv2.INTER_AREA) for t in tiles]
    rows = []
    for _ in range(height // 360 + 2):
        row = []
        for _ in range(width // 480 + 2):
            t = tiles[int(rng.integers(len(tiles)))]
            row.append(t[:, ::-1] if rng.random() < 0.5 else t)
        rows.append(np.hstack(row))
    return np.ascontiguousarray(np.vstack(rows))


def random_H(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """H_ref_from_cur like consecutive nadir frames: small rotation, scale, shift, perspective."""
    a = np.deg2rad(rng.uniform(-4, 4))
    s = rng.uniform(0.97, 1.03)
    shift = rng.uniform(-0.06, 0.06, 2) * (width, height)
    p = rng.uniform(-1, 1, 2) * 1e-5 * 1920 / width
    M = np.array([[s * np.cos(a), -s * np.sin(a), shift[0]], [s * np.sin(a), s * np.cos(a), shift[1]],
                  [p[0], p[1], 1.0]])
    C = np.array([[1, 0, width / 2], [0, 1, height / 2], [0, 0, 1.0]])
    H = C @ M @ np.linalg.inv(C)
    return H / H[2, 2]


def synthetic_pairs(n_pairs: int, rng: np.random.Generator) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for label, (w, h) in {"1080p": (1920, 1080), "4K": (3840, 2160)}.items():
        tex = texture(w + 400, h + 400, rng)
        res: dict[str, dict[str, list[float]]] = {m: {"time_s": [], "cpu_s": [], "corner_px": []} for m in METHODS}
        for _ in range(n_pairs):
            H = random_H(w, h, rng)
            T = np.array([[1, 0, 200.0], [0, 1, 200.0], [0, 0, 1]])
            ref = cv2.warpPerspective(tex, T, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
            cur = cv2.warpPerspective(tex, T @ H, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
            for m, cfg in METHODS.items():
                FEATURES.clear()  # each method detects its own features: no reuse across methods
                t0, c0 = time.perf_counter(), time.process_time()
                r = register_pair(ref, cur, config=cfg)
                res[m]["time_s"].append(time.perf_counter() - t0)
                res[m]["cpu_s"].append(time.process_time() - c0)
                res[m]["corner_px"].append(corner_error_px(r.H_ref_from_cur, H, w, h) if r.usable else np.inf)
        out[label] = {m: {"median_time_s": float(np.median(v["time_s"])), "median_cpu_s": float(np.median(v["cpu_s"])),
                          "median_corner_px": float(np.median(v["corner_px"])),
                          "max_corner_px": float(np.max(v["corner_px"])), "n": n_pairs} for m, v in res.items()}
    return out


def sample_flight(n_frames: int) -> dict[str, Any]:
    from scenes.flight import read_flight
    from synthetic import SyntheticConfig, generate_flight, read_ground_truth

    with tempfile.TemporaryDirectory() as tmp:
        cfg = dataclasses.replace(SyntheticConfig(seed=3), n_frames=n_frames)
        root = generate_flight(Path(tmp) / "flight", cfg)
        fl = read_flight(root)
        gt = read_ground_truth(root)
        frames = {f.frame_id: f for f in fl.sequence}
        images: dict[str, np.ndarray] = {}

        def load(fid: str) -> np.ndarray:
            if fid not in images:
                images[fid] = frames[fid].load_rgb()
            return images[fid]

        ids = fl.frame_ids
        obs = ugv_from_csv(root / "ugv.csv", ids)
        chain = min(30, n_frames - 1)
        truth = np.array([apply_homography(gt.H_between(ids[0], f), gt.ugv_xy[f][None])[0] for f in ids[:chain + 1]])
        out: dict[str, Any] = {"frames": n_frames, "size": [cfg.width, cfg.height], "chain_frames": chain}
        variants = {
            "ours (all checks)": SequenceConfig(),
            "ours (every link: no stride, every cycle check)": SequenceConfig(keyframe_stride=1, cycle_check_every=1),
            "ours (no read-ahead)": SequenceConfig(prefetch=0),
            "ours (consecutive only)": SequenceConfig(keyframes=False, cycle_checks=False),
            "ours_orb (all checks)": SequenceConfig(pair=METHODS["ours_orb"]),
            "ours_1920_ecc (previous default, every link)": SequenceConfig(
                pair=METHODS["ours_1920_ecc"], keyframe_stride=1, cycle_check_every=1, motion_prior=False,
                prefetch=0),
            "plain_sift_magsac (consecutive only)": SequenceConfig(pair=METHODS["plain_sift_magsac"],
                                                                    keyframes=False, cycle_checks=False),
        }
        for fid in ids:
            load(fid)  # decoded once up front: this section times registration, not PNG decoding
        for name, scfg in variants.items():
            FEATURES.clear()
            t0 = time.perf_counter()
            reg = register_sequence(ids, load, config=scfg)
            elapsed = time.perf_counter() - t0
            errs = [corner_error_px(lk.result.H_ref_from_cur, gt.H_ref_from_cur[(lk.ref, lk.cur)], cfg.width,
                                    cfg.height) if lk.result.usable else np.inf for lk in reg.consecutive()]
            tr = executed_track(reg, ids[0], obs, config=TrackConfig(max_frames=chain))
            ade = None
            if tr.ok and tr.trajectory is not None:
                k = [ids.index(p["frame"]) for p in tr.trajectory.meta["provenance"]]
                ade = float(np.mean(np.linalg.norm(tr.trajectory.xy_px - truth[k], axis=1)))
            out[name] = {"median_pair_corner_px": float(np.median(errs)), "max_pair_corner_px": float(np.max(errs)),
                         "track_points": 0 if tr.trajectory is None else len(tr.trajectory),
                         "track_ade_px": ade, "registrations": len(reg.links), "elapsed_s": elapsed,
                         "frames_per_s": (n_frames - 1) / elapsed, "skipped_links": sum(reg.skipped.values())}
    return out


def centre_shift_px(H: np.ndarray, size: tuple[int, int]) -> float:
    """How far (px) the homography moves the image centre: the camera's ground motion."""
    c = np.array([[(size[0] - 1) / 2, (size[1] - 1) / 2]])
    return float(np.linalg.norm(apply_homography(H, c) - c))


def real_dataset(folder: Path, methods: dict[str, RegistrationConfig], limit: int | None,
                 gsd_m: float | None = None) -> dict[str, Any]:
    """``gsd_m``: nominal metres per pixel, to compare each pair's centre shift with GPS.

    Methods in :data:`AUTO_MODEL` take each pair's motion model from the photos' attitude
    metadata (:func:`registration.motion.pair_model`, the ``udav register`` default).
    """
    paths = sorted(p for p in (folder / "images").iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))[:limit]
    ll = np.array([read_exif_latlon(p) for p in paths])
    lines = split_flight_lines(ll)
    line_of = {i: k for k, line in enumerate(lines) for i in line}
    from registration.flightlines import local_en_m

    en = local_en_m(ll)
    att = [read_attitude(p) for p in paths]
    tol = SequenceConfig().attitude_tolerance_deg
    imgs = [read_rgb(p) for p in paths]
    size = (imgs[0].shape[1], imgs[0].shape[0])
    out: dict[str, Any] = {"frames": [p.name for p in paths], "size": list(size),
                           "flight_lines": [[paths[i].name for i in line] for line in lines], "methods": {}}
    per: dict[str, dict[tuple[int, int], Any]] = {}
    for m, cfg in methods.items():
        R: dict[tuple[int, int], Any] = {}
        times = []
        models: dict[str, int] = {}
        for i in range(len(paths) - 1):
            for j in (i + 1, i + 2):
                if j < len(paths):
                    pcfg = cfg
                    if m in AUTO_MODEL:
                        pcfg = dataclasses.replace(cfg, model=pair_model(att[i], att[j], tol)[0])
                    models[pcfg.model] = models.get(pcfg.model, 0) + 1
                    FEATURES.clear()  # time each pair on its own (no features reused across pairs/methods)
                    t0 = time.perf_counter()
                    R[(i, j)] = register_pair(imgs[i], imgs[j], config=pcfg)
                    times.append(time.perf_counter() - t0)
        per[m] = R
        pairs = []
        for i in range(len(paths) - 1):
            r = R[(i, i + 1)]
            entry = {"ref": paths[i].name, "cur": paths[i + 1].name,
                     "where": "line" if line_of[i] == line_of[i + 1] else "turn",
                     "status": str(r.status), "reason": r.reason, "n_inliers": r.n_inliers,
                     "overlap": round(r.overlap, 3), "gps_step_m": round(float(np.linalg.norm(en[i + 1] - en[i])), 2)}
            if gsd_m and r.usable:
                entry["h_shift_m"] = round(centre_shift_px(r.H_ref_from_cur, size) * gsd_m, 2)
            pairs.append(entry)
        within = [p for p in pairs if p["where"] == "line"]
        cyc = {}
        for t in range(len(paths) - 2):
            ab, bc, ac = R[(t, t + 1)], R[(t + 1, t + 2)], R[(t, t + 2)]
            if ab.usable and bc.usable and ac.usable:
                cyc[t] = cycle_error_overlap_px(ab.H_ref_from_cur, bc.H_ref_from_cur, ac.H_ref_from_cur, size, size)
        out["methods"][m] = {
            "config": cfg.method, "median_time_s": float(np.median(times)),
            "motion_model": "per pair from metadata" if m in AUTO_MODEL else cfg.model, "pairs_by_model": models,
            "within_line_ok": sum(p["status"] == "ok" for p in within), "within_line_pairs": len(within),
            "within_line_weak": sum(p["status"] == "weak" for p in within),
            "turn_pairs": [p for p in pairs if p["where"] == "turn"], "pairs": pairs,
            "cycles_closed": len(cyc), "triples": len(paths) - 2,
            "cycle_median_px": float(np.median(list(cyc.values()))) if cyc else None,
            "cycle_px": {paths[t].name: round(v, 3) for t, v in cyc.items()}}
    # each method against the peer (plain SIFT + USAC_MAGSAC) on the triples both close:
    # all triples, and (the issue's criterion) triples inside one flight line, paired
    within = {paths[t].name for t in range(len(paths) - 2) if line_of[t] == line_of[t + 2]}
    peer = out["methods"].get(PEER, {}).get("cycle_px", {})
    for m in methods:
        mine = out["methods"][m]["cycle_px"]
        for tag, keys in (("", set(mine) & set(peer)), ("_within_line", set(mine) & set(peer) & within)):
            common = sorted(keys)
            mm = float(np.median([mine[k] for k in common])) if common else None
            pm = float(np.median([peer[k] for k in common])) if common else None
            out["methods"][m].update({f"common{tag}_with_peer": len(common), f"cycle_median_common{tag}_px": mm,
                                      f"peer_cycle_median_common{tag}_px": pm,
                                      f"cycle_ratio{tag}_to_peer": None if not (mm is not None and pm) else mm / pm})
            if tag:
                diff = [mine[k] - peer[k] for k in common]
                out["methods"][m].update({
                    "within_line_triples": len(within),
                    "within_line_closed": len(set(mine) & within),
                    "within_line_paired_median_diff_px": float(np.median(diff)) if diff else None,
                    "within_line_paired_wins": int(sum(d < 0 for d in diff)),
                    "within_line_paired_losses": int(sum(d > 0 for d in diff))})
    return out


# --------------------------------------------------------------------------- video throughput

VIDEO_PHOTO = REAL / "drone_dataset_brighton_beach" / "images" / "DJI_0020.JPG"


def _vehicle_sprite(length: int = 44, width: int = 22) -> tuple[np.ndarray, np.ndarray]:
    """A small UGV seen from above, RGB and alpha (drawn here: a dark body, a lighter deck,
    four wheels)."""
    h, w = width + 8, length + 4
    rgb = np.zeros((h, w, 3), np.uint8)
    alpha = np.zeros((h, w), np.float32)
    for x in (6, length - 10):
        for y in (0, h - 6):
            cv2.rectangle(rgb, (x, y), (x + 8, y + 5), (20, 20, 20), -1)
            cv2.rectangle(alpha, (x, y), (x + 8, y + 5), 1.0, -1)
    cv2.rectangle(rgb, (2, 4), (length + 1, h - 5), (40, 60, 45), -1)
    cv2.rectangle(rgb, (8, 7), (length - 6, h - 8), (150, 160, 140), -1)
    cv2.rectangle(alpha, (2, 4), (length + 1, h - 5), 1.0, -1)
    return rgb, alpha


def line_kernel(length: float, angle: float) -> np.ndarray:
    """A motion-blur kernel: a line of ``length`` px at ``angle`` (radians), centred exactly
    on the kernel's centre (bilinear splats of points along it), so blurring shifts nothing."""
    r = int(np.ceil(length / 2)) + 1
    ker = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    for t in np.linspace(-length / 2, length / 2, 4 * int(np.ceil(length)) + 1):
        x, y = r + t * np.cos(angle), r + t * np.sin(angle)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        ker[y0, x0] += (1 - fx) * (1 - fy)
        ker[y0, x0 + 1] += fx * (1 - fy)
        ker[y0 + 1, x0] += (1 - fx) * fy
        ker[y0 + 1, x0 + 1] += fx * fy
    return ker / ker.sum()


def make_video_flight(root: Path, n_frames: int = 210, size: tuple[int, int] = (1920, 1080),
                      seed: int = 7) -> dict[str, Any]:
    """A flight folder of ``n_frames`` 1080p JPEG frames made by flying a camera over a real
    Brighton photo (4000x2250) like a drone video at 10 fps following a ground vehicle.

    The camera drifts along a curve (3-9 px per frame), yaws up to 12 degrees, climbs and
    sinks (scale 0.92-1.08) and tilts slightly (perspective); a vehicle sprite drives over
    the ground; a soft cloud shadow drifts across; frames get motion blur along the camera's
    motion (up to 6 px), exposure changes, sensor noise and JPEG compression (quality 88).
    Returns the ground-truth ``H_ref_from_cur`` of every consecutive pair and the frame ids.
    """
    rng = np.random.default_rng(seed)
    photo = cv2.cvtColor(cv2.imread(str(VIDEO_PHOTO)), cv2.COLOR_BGR2RGB)
    ph, pw = photo.shape[:2]
    w, h = size
    (root / "frames").mkdir(parents=True, exist_ok=True)
    t = np.arange(n_frames)
    # camera centre in photo px: a smooth curve over the photo
    cx = 1300 + 1400 * (t / (n_frames - 1)) + 120 * np.sin(t / 23.0)
    cy = 1120 + 260 * np.sin(t / 41.0 + 0.5)
    yaw = np.deg2rad(12 * np.sin(t / 57.0))
    scale = 1.0 + 0.08 * np.sin(t / 33.0 + 1.0)  # photo px per frame px
    tilt = 2.5e-5 * np.sin(t / 19.0)
    sprite, alpha = _vehicle_sprite()
    veh = np.stack([cx + 60 * np.cos(t / 15.0), cy + 45 * np.sin(t / 11.0)], 1)  # drives around below
    heading = np.degrees(np.arctan2(np.gradient(veh[:, 1]), np.gradient(veh[:, 0])))
    P: list[np.ndarray] = []  # frame px -> photo px
    rows = ["frame_id,file,timestamp_s"]
    for k in range(n_frames):
        c, s_ = np.cos(yaw[k]) * scale[k], np.sin(yaw[k]) * scale[k]
        A = np.array([[c, -s_, cx[k]], [s_, c, cy[k]], [0, 0, 1.0]])
        C = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
        Pk = A @ np.array([[1, 0, 0], [0, 1, 0], [tilt[k], -0.6 * tilt[k], 1.0]]) @ C
        Pk = Pk / Pk[2, 2]
        P.append(Pk)
        # the vehicle, pasted on the ground (it moves against the terrain)
        M = cv2.getRotationMatrix2D((sprite.shape[1] / 2, sprite.shape[0] / 2), -heading[k], 1.0)
        M[:, 2] += veh[k] - np.array([sprite.shape[1] / 2, sprite.shape[0] / 2])
        spr = cv2.warpAffine(sprite, M, (pw, ph))
        al = cv2.warpAffine(alpha, M, (pw, ph))[..., None]
        frame = cv2.warpPerspective(photo, Pk, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
        fs = cv2.warpPerspective(spr, Pk, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)
        fa = cv2.warpPerspective(al, Pk, (w, h), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)[..., None]
        img = frame.astype(np.float32) * (1 - fa) + fs.astype(np.float32) * fa
        # a soft cloud shadow drifting over the ground (in frame px, slowly)
        yy, xx = np.mgrid[0:h:8, 0:w:8]
        sc = (np.array([w * (0.2 + 0.6 * k / n_frames), h * 0.5 + 200 * np.sin(k / 30.0)]))
        shade = 1 - 0.35 * np.exp(-(((xx - sc[0]) / 380) ** 2 + ((yy - sc[1]) / 260) ** 2))
        img *= cv2.resize(shade.astype(np.float32), (w, h))[..., None]
        # motion blur along the camera's motion, exposure, noise
        if k:
            v = np.array([cx[k] - cx[k - 1], cy[k] - cy[k - 1]]) / scale[k]
            L = min(6.0, float(np.linalg.norm(v)) * 0.6)
            if L >= 1.5:
                img = cv2.filter2D(img, -1, line_kernel(L, float(np.arctan2(v[1], v[0]))))
        img = img * (1.0 + 0.06 * np.sin(k / 17.0)) + rng.normal(0, 2.0, img.shape).astype(np.float32)
        bgr = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
        name = f"f{k:04d}.jpg"
        cv2.imwrite(str(root / "frames" / name), bgr, [cv2.IMWRITE_JPEG_QUALITY, 88])
        rows.append(f"f{k:04d},frames/{name},{k / 10:.1f}")
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    (root / "flight.json").write_text('{"name": "video"}\n')
    ids = [f"f{k:04d}" for k in range(n_frames)]
    truth = {(ids[k], ids[k + 1]): np.linalg.inv(P[k]) @ P[k + 1] for k in range(n_frames - 1)}
    return {"ids": ids, "truth": truth, "P": P, "size": size}


def plain_sequence(root: Path, ids: list[str], detector: str) -> dict[str, Any]:
    """The peer a user glues together: read each frame, detect at full resolution, match the
    previous frame's features (cv2.BFMatcher 2-NN + ratio 0.8), cv2.findHomography with
    USAC_MAGSAC; consecutive pairs only, features reused from the previous frame."""
    det = cv2.SIFT_create(nfeatures=5000) if detector == "sift" else cv2.ORB_create(nfeatures=5000)  # type: ignore[attr-defined]
    norm = cv2.NORM_L2 if detector == "sift" else cv2.NORM_HAMMING
    bf = cv2.BFMatcher(norm)
    Hs: dict[tuple[str, str], np.ndarray | None] = {}
    prev = None
    t0 = time.perf_counter()
    for k, fid in enumerate(ids):
        g = cv2.imread(str(root / "frames" / f"{fid}.jpg"), cv2.IMREAD_GRAYSCALE)
        kp, d = det.detectAndCompute(g, None)
        if prev is not None:
            kp0, d0 = prev
            good = [m for m, n2 in (p for p in bf.knnMatch(d, d0, k=2) if len(p) == 2) if m.distance < 0.8 * n2.distance]
            H = None
            if len(good) >= 8:
                src = np.float32([kp[m.queryIdx].pt for m in good])
                dst = np.float32([kp0[m.trainIdx].pt for m in good])
                H, _ = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0, maxIters=10000, confidence=0.9999)
            Hs[(ids[k - 1], fid)] = H
        prev = (kp, d)
    elapsed = time.perf_counter() - t0
    return {"elapsed_s": elapsed, "fps": (len(ids) - 1) / elapsed, "H": Hs, "links": len(ids) - 1}


def video_throughput(n_frames: int, runs: int) -> dict[str, Any]:
    """Whole-sequence registration of a 1080p video made from a real photo: frames per second
    of ``udav register`` (every link it registers: consecutive, bridges, keyframes, cycle
    checks; the link log; JPEG decoding), median of ``runs``, beside the plain SIFT/ORB +
    USAC_MAGSAC peers in the same runs; and the corner error of every consecutive pair."""
    from registration.stage import register_folder

    if not VIDEO_PHOTO.is_file():
        return {"skipped": f"{VIDEO_PHOTO} not present"}
    out: dict[str, Any] = {"frames": n_frames, "size": [1920, 1080], "source": VIDEO_PHOTO.name, "runs": runs}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "video"
        print(f"  building {n_frames} frames ...", flush=True)
        vid = make_video_flight(root, n_frames)
        ids, truth = vid["ids"], vid["truth"]
        fps: dict[str, list[float]] = {"ours": [], "plain_sift_magsac": [], "plain_orb_magsac": []}
        last: dict[str, Any] = {}
        for r in range(runs):
            for name in fps:
                t0 = time.perf_counter()
                if name == "ours":
                    reg_dir = Path(tmp) / f"reg{r}"
                    reg, _ = register_folder(root, reg_dir, SequenceConfig(), progress=False)
                    el = time.perf_counter() - t0
                    last[name] = reg
                else:
                    res = plain_sequence(root, ids, "sift" if "sift" in name else "orb")
                    el = res["elapsed_s"]
                    last[name] = res
                fps[name].append((n_frames - 1) / el)
                print(f"  run {r + 1}: {name} {(n_frames - 1) / el:.2f} frames/s", flush=True)
        w, h = vid["size"]
        reg = last["ours"]
        errs = [corner_error_px(lk.result.H_ref_from_cur, truth[(lk.ref, lk.cur)], w, h) if lk.result.usable
                else np.inf for lk in reg.consecutive()]
        kinds: dict[str, int] = {}
        for lk in reg.links:
            kinds[lk.kind] = kinds.get(lk.kind, 0) + 1
        # drift: frame 0 <- frame k through the chain, against the truth (corner error, px)
        chain = reg.homographies_from(ids[0])
        drift = {}
        for k in (50, 100, 150, n_frames - 1):
            if k < n_frames and ids[k] in chain:
                T = np.eye(3)
                for a in range(k):
                    T = T @ truth[(ids[a], ids[a + 1])]
                drift[ids[k]] = {"hops": chain[ids[k]].hops,
                                 "corner_px": corner_error_px(chain[ids[k]].H_ref_from_cur, T, w, h)}
        out["ours"] = {"pair_status": reg.to_json()["summary"]["pair_status"], "links_by_kind": kinds,
                       "links_per_frame": len(reg.links) / (n_frames - 1),
                       "skipped_links": dict(reg.skipped),
                       "median_pair_corner_px": float(np.median(errs)), "max_pair_corner_px": float(np.max(errs)),
                       "drift_from_first_frame": drift}
        for name in ("plain_sift_magsac", "plain_orb_magsac"):
            e = [corner_error_px(H, truth[k], w, h) if H is not None else np.inf for k, H in last[name]["H"].items()]
            out[name] = {"median_pair_corner_px": float(np.median(e)), "max_pair_corner_px": float(np.max(e)),
                         "links_per_frame": 1.0}
        for name, v in fps.items():
            out[name].update(fps_runs=[round(x, 3) for x in v], fps_median=float(np.median(v)))
        out["ratio_to_plain_sift"] = [round(a / b, 3) for a, b in zip(fps["ours"], fps["plain_sift_magsac"],
                                                                       strict=True)]
        out["ratio_to_plain_sift_median"] = float(np.median(out["ratio_to_plain_sift"]))
    return out


def markdown(res: dict[str, Any]) -> str:
    lines = ["# Registration benchmark", "", f"Machine: {res['machine']}; OpenCV {cv2.__version__}.", ""]
    lines += ["## Synthetic pairs (known homographies)", "",
              "Wall time is inflated when the machine is shared (see the load average); CPU time sums "
              "OpenCV's threads.", "",
              "| resolution | method | median wall time / pair (s) | median CPU time / pair (s) | "
              "median corner error (px) | max (px) |",
              "|---|---|---|---|---|---|"]
    for lab, by in res["synthetic_pairs"].items():
        for m, v in by.items():
            lines.append(f"| {lab} | {m} | {v['median_time_s']:.3f} | {v.get('median_cpu_s', float('nan')):.3f} | "
                         f"{v['median_corner_px']:.3f} | {v['max_corner_px']:.3f} |")
    for lab, by in res["synthetic_pairs"].items():
        for m in [x for x in ("ours", "ours_orb") if x in by]:
            r = by[m]["median_time_s"] / by["plain_sift_magsac"]["median_time_s"]
            e = by[m]["median_corner_px"] / max(by["plain_sift_magsac"]["median_corner_px"], 1e-12)
            lines.append(f"\n{lab}: {m} / plain SIFT time ratio {r:.2f}, corner-error ratio {e:.2f}.")
    vt = res.get("video")
    if vt and "skipped" not in vt:
        o = vt["ours"]
        lines += ["", f"## Whole-sequence throughput: {vt['frames']} frames 1920x1080 from a real photo "
                  f"({vt['source']}; camera motion, a driving vehicle, cloud shadow, motion blur, noise, JPEG)", "",
                  f"Frames per second over the whole sequence, every link counted, median of {vt['runs']} runs "
                  "(the peers in the same runs). `udav register` decodes the JPEGs, registers every link with all "
                  "checks on (keyframes, cycle checks, bridges), writes its link log and compacts it; the plain "
                  "peers read each frame, detect at full resolution and register consecutive pairs only.", "",
                  "| method | frames/s (median) | runs | links per frame | median pair corner error (px) | "
                  "max (px) |", "|---|---|---|---|---|---|"]
        for m in ("ours", "plain_sift_magsac", "plain_orb_magsac"):
            v = vt[m]
            lines.append(f"| {m} | {v['fps_median']:.2f} | {', '.join(f'{x:.2f}' for x in v['fps_runs'])} | "
                         f"{v['links_per_frame']:.2f} | {v['median_pair_corner_px']:.3f} | "
                         f"{v['max_pair_corner_px']:.3f} |")
        lines += ["", f"ours / plain SIFT + MAGSAC, per run: {vt['ratio_to_plain_sift']} (median "
                  f"{vt['ratio_to_plain_sift_median']:.2f}). Pair status of ours: {o['pair_status']}; links by "
                  f"kind: {o['links_by_kind']}; skipped: {o['skipped_links']}.",
                  "Drift from the first frame (corner error of the chained homography, px): "
                  + ", ".join(f"{k}: {v['corner_px']:.2f} ({v['hops']} hops)"
                              for k, v in o["drift_from_first_frame"].items()) + "."]
    sf = res["sample_flight"]
    lines += ["", f"## Synthetic flight ({sf['frames']} frames {sf['size'][0]}x{sf['size'][1]}, "
              f"executed track over {sf['chain_frames']} frames)", "",
              "| variant | median pair corner error (px) | max (px) | track points | track ADE (px) | time (s) | "
              "frames/s | links | skipped |", "|---|---|---|---|---|---|---|---|---|"]
    for k, v in sf.items():
        if isinstance(v, dict):
            ade = "-" if v["track_ade_px"] is None else f"{v['track_ade_px']:.3f}"
            lines.append(f"| {k} | {v['median_pair_corner_px']:.3f} | {v['max_pair_corner_px']:.3f} | "
                         f"{v['track_points']} | {ade} | {v['elapsed_s']:.1f} | {v.get('frames_per_s', float('nan')):.2f} | "
                         f"{v['registrations']} | {v.get('skipped_links', 0)} |")
    for name, d in res.get("real", {}).items():
        if "skipped" in d:
            lines += ["", f"## {name}: skipped ({d['skipped']})"]
            continue
        lines += ["", f"## Real: {name} ({len(d['frames'])} photos {d['size'][0]}x{d['size'][1]}, working "
                  f"side {res['real_working_side']} px; flight lines from GPS: "
                  f"{[len(x) for x in d['flight_lines']]})", "",
                  "Cycle error of a triple (a, b, c): mean distance over the a-c overlap between H_ab H_bc and "
                  "H_ac, three independent registrations, full-resolution px. 'Closed': all three usable.", "",
                  "| method | within-line pairs ok / weak / all | triples closed (all) | cycle median, all closed "
                  "(px) | shared with plain SIFT: method / plain (px) | within-line triples closed | within-line "
                  "shared: method / plain (px) | paired median difference (px) | wins / losses | median wall "
                  "time / pair (s) |", "|---|---|---|---|---|---|---|---|---|---|"]

        def px(v: float | None) -> str:
            return "-" if v is None else f"{v:.2f}"

        for m, v in d["methods"].items():
            lines.append(
                f"| {m} | {v['within_line_ok']} / {v['within_line_weak']} / {v['within_line_pairs']} | "
                f"{v['cycles_closed']} / {v['triples']} | {px(v['cycle_median_px'])} | "
                f"{px(v['cycle_median_common_px'])} / {px(v['peer_cycle_median_common_px'])} "
                f"({v['common_with_peer']}) | {v['within_line_closed']} / {v['within_line_triples']} | "
                f"{px(v['cycle_median_common_within_line_px'])} / "
                f"{px(v['peer_cycle_median_common_within_line_px'])} ({v['common_within_line_with_peer']}) | "
                f"{px(v['within_line_paired_median_diff_px'])} | {v['within_line_paired_wins']} / "
                f"{v['within_line_paired_losses']} | {v['median_time_s']:.2f} |")
        lines.append("\nWithin-line pairs that are not ok:")
        for m, v in d["methods"].items():
            bad = "; ".join(f"{p['ref']}->{p['cur']}: {p['status']} ({p['reason']}) [GPS step {p['gps_step_m']} m]"
                            for p in v["pairs"] if p["where"] == "line" and p["status"] != "ok")
            lines.append(f"- {m}: {bad or 'none'}")
        lines.append("\nPairs across turns:")
        for m, v in d["methods"].items():
            turns = "; ".join(f"{p['ref']}->{p['cur']}: {p['status']}" + (f" ({p['reason']})" if p["reason"] else "")
                              + (f" [centre shift {p['h_shift_m']} m vs GPS {p['gps_step_m']} m]"
                                 if "h_shift_m" in p else "") for p in v["turn_pairs"])
            lines.append(f"- {m}: {turns}")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer pairs and frames (smoke run)")
    ap.add_argument("--pairs", type=int, default=5, help="synthetic pairs per resolution")
    ap.add_argument("--real-working-side", type=int, default=1000)
    ap.add_argument("--sections", default="synthetic,flight,video,real",
                    help="comma-separated subset of synthetic,flight,video,real; other sections are kept from the "
                    "previous results file")
    ap.add_argument("--video-frames", type=int, default=210, help="frames of the 1080p video section")
    ap.add_argument("--runs", type=int, default=3, help="runs of the video section (the median is reported)")
    args = ap.parse_args()
    sections = set(args.sections.split(","))
    rng = np.random.default_rng(2026)
    import json
    import os
    import platform

    prev = OUT / "registration.json"
    res: dict[str, Any] = json.loads(prev.read_text()) if prev.is_file() and not args.quick else {}
    res.update({"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
                           f"average {os.getloadavg()[0]:.1f} at start",
                "seed": 2026, "real_working_side": args.real_working_side})
    if "synthetic" in sections:
        print("synthetic pairs ...", flush=True)
        res["synthetic_pairs"] = synthetic_pairs(2 if args.quick else args.pairs, rng)
    if "flight" in sections:
        print("sample flight ...", flush=True)
        res["sample_flight"] = sample_flight(24 if args.quick else 34)
    if "video" in sections:
        print("video throughput ...", flush=True)
        res["video"] = video_throughput(40 if args.quick else args.video_frames, 1 if args.quick else args.runs)
    side = args.real_working_side
    real_methods = {
        "ours": dataclasses.replace(OURS, working_max_side=side),
        "ours_homography": dataclasses.replace(OURS, working_max_side=side),
        "ours_orb": dataclasses.replace(OURS, detector="orb", working_max_side=side),
        "ours_no_clahe_retry": dataclasses.replace(OURS, working_max_side=side, clahe_below=0.0),
        "ours_always_clahe": dataclasses.replace(OURS, working_max_side=side, clahe=True),
        "plain_sift_magsac": dataclasses.replace(METHODS["plain_sift_magsac"], working_max_side=side),
    }
    res.setdefault("real", {})
    for name in ("drone_dataset_brighton_beach", "odm_data_seneca") if "real" in sections else ():
        folder = REAL / name
        if not (folder / "images").is_dir():
            res["real"][name] = {"skipped": f"{folder} not present"}
            continue
        print(f"real: {name} ...", flush=True)
        # Brighton: DJI FC300S (focal 3.61 mm, sensor 6.17 mm, 4000 px) at ~40 m: gsd = 40 / 2340 m/px
        gsd = 40.0 / (4000 * 3.61 / 6.17) if "brighton" in name else None
        res["real"][name] = real_dataset(folder, real_methods, 5 if args.quick else None, gsd)
    OUT.mkdir(parents=True, exist_ok=True)
    write_json(OUT / "registration.json", res)
    (OUT / "registration.md").write_text(markdown(res), encoding="utf-8")
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
