"""Benchmark: scoring query pairs, eval.metrics.score_batch vs the per-pair scipy loop a user would glue.

Peer (same run, same data): for each pair, arc-length resample both paths with
np.interp, ADE/Mid-ADE/FDE with numpy, Chamfer with two scipy cKDTree queries,
Hausdorff with two scipy.spatial.distance.directed_hausdorff calls. The peer runs on
a subset (it is slow) and is reported per 1,000 pairs, like ours; both agree to
floating-point precision on that subset (checked, reported).

    .venv/bin/python benchmarks/scoring.py [--pairs 100000] [--peer-pairs 5000] [--repeats 5]

Second part (issue 10): traversability of 1,000 queries on 960x540 frames (50 frames x
20 paths), ours (distance field once per frame, all paths of a frame sampled at once)
vs a per-query loop that computes scipy's EDT for its frame and samples its densified
path point by point.

Writes benchmarks/results/scoring.{json,md}.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import directed_hausdorff

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from eval.metrics import score_batch  # noqa: E402
from eval.traversability import FrameField, score_on_field  # noqa: E402
from scenes.io import atomic_write_text, write_json  # noqa: E402
from scenes.manifest import package_versions  # noqa: E402
from scenes.trajectory import cumulative_arclength, resample_polyline  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def make_pairs(n: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """16-waypoint predictions and 20-60-point references on a 960x540 frame (random walks)."""
    rng = np.random.default_rng(seed)
    preds, refs = [], []
    for _ in range(n):
        start = rng.uniform([0, 0], [960, 540])
        ref = start + np.cumsum(rng.normal(0, 15, size=(int(rng.integers(20, 61)), 2)), axis=0)
        pred = ref[np.linspace(0, len(ref) - 1, 16).astype(int)] + rng.normal(0, 25, size=(16, 2))
        preds.append(pred)
        refs.append(ref)
    return preds, refs


def _resample(xy: np.ndarray, m: int) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    t = np.linspace(0.0, s[-1], m)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])


def peer_score(preds: list[np.ndarray], refs: list[np.ndarray], m: int = 16) -> np.ndarray:
    out = np.empty((len(preds), 5))
    for i, (p_raw, r_raw) in enumerate(zip(preds, refs, strict=True)):
        p, r = _resample(p_raw, m), _resample(r_raw, m)
        d = np.linalg.norm(p - r, axis=1)
        ab = cKDTree(r).query(p)[0]
        ba = cKDTree(p).query(r)[0]
        h = max(directed_hausdorff(p, r)[0], directed_hausdorff(r, p)[0])
        out[i] = (d.mean(), d[1:-1].mean(), 0.5 * (ab.mean() + ba.mean()), h, d[-1])
    return out


def make_frames(n_frames: int, per_frame: int, seed: int, h: int = 540, w: int = 960
                ) -> tuple[list[np.ndarray], list[list[np.ndarray]]]:
    """Class masks with random rocks (id 6) and trees (id 8), and random 16-point paths."""
    rng = np.random.default_rng(seed)
    masks, paths = [], []
    for _ in range(n_frames):
        m = np.zeros((h, w), np.uint8)
        for _ in range(40):
            y, x = rng.integers(0, h), rng.integers(0, w)
            r = int(rng.integers(4, 20))
            m[max(0, y - r):y + r, max(0, x - r):x + r] = rng.choice([6, 8])
        masks.append(m)
        frame_paths = []
        for _ in range(per_frame):
            a, b = rng.uniform([0, 0], [w - 1, h - 1], size=(2, 2))
            t = np.linspace(0, 1, 16)[:, None]
            frame_paths.append(np.clip(a + t * (b - a) + rng.normal(0, 10, (16, 2)), 0, [w - 1, h - 1]))
        paths.append(frame_paths)
    return masks, paths


def ours_traversability(masks: list[np.ndarray], paths: list[list[np.ndarray]]) -> list:
    out = []
    for m, ps in zip(masks, paths, strict=True):
        out.append(score_on_field(ps, FrameField.from_mask(m)))
    return out


def peer_traversability(masks: list[np.ndarray], paths: list[list[np.ndarray]]) -> list:
    from scipy.ndimage import distance_transform_edt

    lethal_ids = np.zeros(256, bool)
    lethal_ids[1:9] = True
    out = []
    for m, ps in zip(masks, paths, strict=True):
        for p in ps:
            lethal = lethal_ids[m]
            dist = distance_transform_edt(~lethal)
            n = max(2, int(np.ceil(cumulative_arclength(p)[-1])) + 1)
            dense = resample_polyline(p, n)
            hits, clear = 0, np.inf
            for x, y in dense:
                r, c = int(round(y)), int(round(x))
                hits += bool(lethal[r, c])
                clear = min(clear, float(dist[r, c]))
            out.append((hits / n, clear))
    return out


def _time(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=100_000)
    ap.add_argument("--peer-pairs", type=int, default=5_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--m", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    preds, refs = make_pairs(args.pairs, args.seed)
    ours_t = _time(lambda: score_batch(preds, refs, args.m), args.repeats)
    sp, sr = preds[:args.peer_pairs], refs[:args.peer_pairs]
    peer_t = _time(lambda: peer_score(sp, sr, args.m), max(3, args.repeats // 2))

    ours = score_batch(sp, sr, args.m)
    peer = peer_score(sp, sr, args.m)
    mine = np.column_stack([ours.ade, ours.mid_ade, ours.chamfer, ours.hausdorff, ours.fde])
    max_diff = float(np.abs(mine - peer).max())

    ours_per_1k = statistics.median(ours_t) / args.pairs * 1000
    peer_per_1k = statistics.median(peer_t) / args.peer_pairs * 1000
    result = {
        "benchmark": "scoring query pairs (ADE, Mid-ADE, Chamfer, Hausdorff, FDE; M resampling)",
        "m": args.m, "seed": args.seed,
        "ours": {"impl": "eval.metrics.score_batch (vectorised numpy)", "pairs": args.pairs,
                 "runs_s": ours_t, "median_s": statistics.median(ours_t),
                 "median_s_per_1000_pairs": ours_per_1k},
        "peer": {"impl": "per-pair loop: np.interp resampling + scipy cKDTree + directed_hausdorff",
                 "pairs": args.peer_pairs, "runs_s": peer_t, "median_s": statistics.median(peer_t),
                 "median_s_per_1000_pairs": peer_per_1k},
        "speedup_peer_over_ours": peer_per_1k / ours_per_1k,
        "max_abs_diff_px": max_diff,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "versions": package_versions()},
    }
    masks, tpaths = make_frames(50, 20, args.seed)
    trav_ours = _time(lambda: ours_traversability(masks, tpaths), 3)
    trav_peer = _time(lambda: peer_traversability(masks, tpaths), 1)
    result["traversability"] = {
        "queries": 1000, "frames": 50, "frame_size": [960, 540],
        "ours": {"impl": "eval.traversability (costmaps EDT once per frame, vectorised sampling)",
                 "runs_s": trav_ours, "median_s": statistics.median(trav_ours)},
        "peer": {"impl": "per-query loop: scipy EDT per query + per-point Python sampling",
                 "runs_s": trav_peer, "median_s": statistics.median(trav_peer)},
        "speedup_peer_over_ours": statistics.median(trav_peer) / statistics.median(trav_ours),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / "scoring.json", result)
    md = (
        "# Scoring benchmark\n\n"
        f"M = {args.m}; predictions 16 waypoints, references 20-60 points (seed {args.seed}).\n\n"
        "| implementation | pairs | median s | s per 1,000 pairs |\n| --- | ---: | ---: | ---: |\n"
        f"| `eval.metrics.score_batch` | {args.pairs:,} | {statistics.median(ours_t):.3f} | {ours_per_1k:.4f} |\n"
        f"| per-pair loop (scipy cKDTree + directed_hausdorff) | {args.peer_pairs:,} | "
        f"{statistics.median(peer_t):.3f} | {peer_per_1k:.4f} |\n\n"
        f"Ratio (peer / ours, per pair): **{peer_per_1k / ours_per_1k:.1f}x**. "
        f"Max |difference| on the shared {args.peer_pairs:,} pairs: {max_diff:.2e} px. "
        f"Medians of {len(ours_t)} (ours) and {len(peer_t)} (peer) runs on {platform.processor() or platform.machine()}.\n"
        "\n## Traversability (1,000 queries, 50 frames of 960x540)\n\n"
        "| implementation | median s |\n| --- | ---: |\n"
        f"| `eval.traversability.score_on_field` (EDT once per frame) | {statistics.median(trav_ours):.3f} |\n"
        f"| per-query loop (scipy EDT per query, per-point sampling) | {statistics.median(trav_peer):.3f} |\n\n"
        f"Ratio: **{result['traversability']['speedup_peer_over_ours']:.1f}x**.\n"
    )
    atomic_write_text(RESULTS / "scoring.md", md)
    print(md)


if __name__ == "__main__":
    main()
