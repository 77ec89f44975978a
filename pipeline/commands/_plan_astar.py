"""`udav plan astar`: grid A* over the cost maps of a flight's queries -> predictions JSONL.

    udav plan astar --flight runs/sample_flight --costmaps runs/costmaps --out runs/astar.jsonl
    udav plan astar --flight F --costmap one_frame.npy --frames 000120 --out P.jsonl --weight 1.5
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.guard import Output


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("astar", help="grid A* on cost maps (one prediction per query)",
                       description="Plan every PathGuide query of a flight with grid A* on its frame's "
                       "cost map (from `udav costmap`). One PredictionRecord per query with status, "
                       "reason, latency and producer hash; rerunning keeps the records whose producer hash "
                       "(A* settings + cost-map file digest) is current and replans the rest.")
    p.add_argument("--flight", required=True, type=Path, metavar="DIR", help="flight folder")
    maps = p.add_mutually_exclusive_group(required=True)
    maps.add_argument("--costmaps", type=Path, metavar="DIR", help="folder of <frame_id>.npy/.tif")
    maps.add_argument("--costmap", type=Path, metavar="FILE", help="one cost map for every query")
    p.add_argument("--out", required=True, type=Path, metavar="P.jsonl", help="predictions file")
    p.add_argument("--frames", nargs="+", default=None, metavar="ID", help="only these frames")
    p.add_argument("--method", default="astar", help="method name in the records (default astar); "
                   "lower-case letters, digits, '.' and '-' (scenes/methods.py)")
    p.add_argument("--connectivity", type=int, choices=(4, 8), default=8)
    p.add_argument("--snap-radius", type=float, default=5.0, metavar="PX",
                   help="blocked endpoints snap to a traversable cell within this radius")
    p.add_argument("--weight", type=float, default=1.0, help="weighted A* (cost <= w * optimal)")
    p.add_argument("--coarse-factor", type=int, default=None, help="coarse-to-fine block size")
    p.add_argument("--shortcut", action="store_true", help="line-of-sight shortcutting")
    p.add_argument("--corner-cutting", action="store_true",
                   help="allow diagonal moves past lethal cells (as MCP_Geometric)")
    p.add_argument("--waypoints", type=int, default=16, help="resampled waypoints (default 16)")
    p.set_defaults(func=run, outputs=lambda a: [Output(a.out, "file", "predictions file")])


def run(args: argparse.Namespace) -> int:
    from baselines.astar_batch import PlanSettings, plan_flight
    from scenes.methods import check_family

    check_family(args.method, key="--method")

    settings = PlanSettings(connectivity=args.connectivity, snap_radius=args.snap_radius,
                            weight=args.weight, coarse_factor=args.coarse_factor,
                            shortcut=args.shortcut, corner_cutting=args.corner_cutting,
                            n_waypoints=args.waypoints)
    summary = plan_flight(args.flight, args.out, settings, costmap_dir=args.costmaps,
                          costmap_file=args.costmap, frames=args.frames, family=args.method)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary.status_counts.items()))
    stale = f", {summary.stale} stale record(s) replanned" if summary.stale else ""
    print(f"{args.method}: {summary.planned} planned, {summary.skipped} up to date{stale} ({counts}); "
          f"wrote {args.out}")
    return 0
