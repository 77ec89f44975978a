"""Benchmark: frame registration, ours vs plain OpenCV pipelines, in one run.

Sections (all figures are medians unless stated):

1. ``synthetic_pairs``: textures from ``skimage.data`` warped by known random homographies
   (seeded) at 1920x1080 and 3840x2160: time per pair and mean corner error (px) for
   ours (SIFT + exact torch 2-NN + ratio + USAC_MAGSAC + guided matching + ECC), the
   same with ORB, ours without ECC, plain ORB + USAC_MAGSAC and plain SIFT + USAC_MAGSAC
   (cv2.BFMatcher), all at the default working resolution (longest side 1920, so 4K
   runs at half resolution).
2. ``sample_flight``: a generated synthetic flight: median corner error of consecutive
   pairs against ground truth, and the executed-track ADE over a 30-frame chain
   (ugv.csv positions carried back into frame 0) with keyframes (ours) and with
   consecutive links only.
3. ``real``: the nadir photo sets in ``../shared/realdata`` at a 1000 px working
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
METHODS: dict[str, RegistrationConfig] = {
    "ours": OURS,
    "ours_orb": dataclasses.replace(OURS, detector="orb"),
    "ours_no_ecc": dataclasses.replace(OURS, ecc=False),
    "plain_orb_magsac": dataclasses.replace(OURS, detector="orb", ecc=False, guided_matching=False,
                                            clahe_below=0.0, matcher="opencv"),
    "plain_sift_magsac": dataclasses.replace(OURS, detector="sift", ecc=False, guided_matching=False,
                                             clahe_below=0.0, matcher="opencv"),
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
    from scenes.synthetic import SyntheticConfig, generate_flight, read_ground_truth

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
            "ours (keyframes)": SequenceConfig(cycle_checks=False),
            "ours (keyframes, feature cache off)": SequenceConfig(cycle_checks=False),
            "ours (consecutive only)": SequenceConfig(keyframes=False, cycle_checks=False),
            "ours_orb (keyframes)": SequenceConfig(pair=METHODS["ours_orb"], cycle_checks=False),
            "plain_sift_magsac (consecutive only)": SequenceConfig(pair=METHODS["plain_sift_magsac"],
                                                                    keyframes=False, cycle_checks=False),
        }
        size = FEATURES.size
        for name, scfg in variants.items():
            FEATURES.clear()  # within a variant each frame's features are reused, as in `udav register`
            FEATURES.size = 0 if "cache off" in name else size
            t0 = time.perf_counter()
            reg = register_sequence(ids, load, config=scfg)
            elapsed = time.perf_counter() - t0
            FEATURES.size = size
            errs = [corner_error_px(lk.result.H_ref_from_cur, gt.H_ref_from_cur[(lk.ref, lk.cur)], cfg.width,
                                    cfg.height) if lk.result.usable else np.inf for lk in reg.consecutive()]
            tr = executed_track(reg, ids[0], obs, config=TrackConfig(max_frames=chain))
            ade = None
            if tr.ok and tr.trajectory is not None:
                k = [ids.index(p["frame"]) for p in tr.trajectory.meta["provenance"]]
                ade = float(np.mean(np.linalg.norm(tr.trajectory.xy_px - truth[k], axis=1)))
            out[name] = {"median_pair_corner_px": float(np.median(errs)), "max_pair_corner_px": float(np.max(errs)),
                         "track_points": 0 if tr.trajectory is None else len(tr.trajectory),
                         "track_ade_px": ade, "registrations": len(reg.links), "elapsed_s": elapsed}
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
    sf = res["sample_flight"]
    lines += ["", f"## Synthetic flight ({sf['frames']} frames {sf['size'][0]}x{sf['size'][1]}, "
              f"executed track over {sf['chain_frames']} frames)", "",
              "| variant | median pair corner error (px) | max (px) | track points | track ADE (px) | time (s) |",
              "|---|---|---|---|---|---|"]
    for k, v in sf.items():
        if isinstance(v, dict):
            ade = "-" if v["track_ade_px"] is None else f"{v['track_ade_px']:.3f}"
            lines.append(f"| {k} | {v['median_pair_corner_px']:.3f} | {v['max_pair_corner_px']:.3f} | "
                         f"{v['track_points']} | {ade} | {v['elapsed_s']:.1f} |")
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
    ap.add_argument("--sections", default="synthetic,flight,real",
                    help="comma-separated subset of synthetic,flight,real; other sections are kept from the "
                    "previous results file")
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
