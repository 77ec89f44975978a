"""`udav score`: score prediction files against references; writes a score folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from eval.outputs import write_score_dir
from eval.scoring import INVALID_POLICIES, ScoreConfig, score_files
from pipeline.commands._args import float_range, int_range
from pipeline.guard import Output, refuse_empty
from scenes.io import read_json
from scenes.records import REFERENCE_KINDS

#: Most resampling points per path: the paper uses 16; memory grows with m times the queries.
MAX_M = 4096


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="score predictions against references (per_query.csv + summary tables)",
                       description="Score one or more prediction JSONL files against a references JSONL. "
                       "Writes OUT/per_query.csv, OUT/summary.{csv,md,tex,json} and OUT/manifest.json.")
    p.add_argument("--predictions", nargs="+", required=True, type=Path, metavar="P.jsonl",
                   help="prediction files (one line per query and method)")
    p.add_argument("--references", required=True, type=Path, metavar="R.jsonl", help="references file")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--m", type=int_range(3, MAX_M, "the paper uses --m 16"), default=16,
                   help=f"arc-length resampling points per path, 3..{MAX_M} (default 16)")
    p.add_argument("--kind", choices=REFERENCE_KINDS, default="pathguide",
                   help="which references to score against (default pathguide)")
    p.add_argument("--invalid", choices=INVALID_POLICIES, default="exclude",
                   help="invalid predictions: exclude from errors (default) or score the straight "
                   "start-target line")
    p.add_argument("--force", action="store_true",
                   help="score even when a predictions file is empty, and let empty results replace old ones")
    p.add_argument("--run-manifest", type=Path, default=None, metavar="manifest.json",
                   help="the producing run's manifest.json, summarised in every table's notes")
    t = p.add_argument_group("traversability (issue 10): on when --flight or --masks is given")
    t.add_argument("--flight", nargs="+", type=Path, default=[], metavar="FLIGHT",
                   help="flight folders: frames with LabelMe labels give the masks")
    t.add_argument("--masks", type=Path, default=None, metavar="DIR",
                   help="class-id masks DIR/[<flight>/]<frame_id>.{png,npy} for frames without labels")
    t.add_argument("--mask-source", default="segmentation",
                   help="what --masks holds, written to mask_source (default segmentation)")
    t.add_argument("--costs", type=Path, default=None, metavar="costs.yaml",
                   help="cost table (costmaps CostConfig); default: the paper's lethal classes")
    t.add_argument("--robot-radius-px", type=float_range(0, 1e5), default=0.0, help="inscribed radius, px (default 0)")
    t.add_argument("--robot-radius-m", type=float_range(0, 1e3), default=None, help="inscribed radius, m (needs a GSD)")
    t.add_argument("--start-exempt-px", type=float_range(0, 1e6), default=0.0,
                   help="arc length at the start ignored for collisions (the robot's own footprint)")
    t.add_argument("--step-px", type=float_range(0.01, 1e3, fix="e.g. --step-px 1"), default=1.0, help="sample spacing along paths (default 1)")
    t.add_argument("--gsd-m", type=float_range(0, 1e3, lo_open=True), default=None, help="metres per pixel (default: flight.json)")
    t.add_argument("--route-tol-px", type=float_range(0, 1e6), default=None,
                   help="route-set similarity: references of the frame ending within this of the target")
    p.set_defaults(func=run, outputs=lambda a: [Output(a.out, "dir", "score folder")])


def _n_lines(path: Path) -> int:
    if not path.is_file():
        return 0
    with path.open(encoding="utf-8", errors="replace") as fh:
        return sum(1 for ln in fh if ln.strip())


def run(args: argparse.Namespace) -> int:
    config = ScoreConfig(m=args.m, kind=args.kind, invalid=args.invalid)
    for f in args.predictions:
        if f.is_file():  # a missing file is reported by the reader
            refuse_empty(_n_lines(f), "predictions", source=f, force=args.force)
    scored = score_files(args.predictions, args.references, config)
    old = args.out / "per_query.csv"
    refuse_empty(len(scored.per_query), "scored rows (no prediction matches a reference query)",
                 source=args.predictions[0], existing=old, n_existing=max(_n_lines(old) - 1, 0),
                 force=args.force)
    if args.flight or args.masks:
        scored = _with_traversability(scored, args)
    run_manifest = read_json(args.run_manifest, "run manifest") if args.run_manifest else None
    paths = write_score_dir(scored, args.out, run_manifest)
    df = scored.per_query
    for method, g in df.groupby("method", sort=False):
        ade = g.loc[g["scored"], "ade"]
        print(f"{method}: {len(g)} queries, valid {100 * g['valid'].mean():.1f}%, "
              f"mean ADE {ade.mean():.2f} px, median {ade.median():.2f} px")
        if "feasible" in g.columns:
            print(f"  feasible {100 * g.loc[g['scored'], 'feasible'].mean():.1f}% of masked paths")
    for note in scored.notes[1:]:
        print(f"note: {note}")
    print(f"wrote {paths['per_query']} and {args.out / 'summary'}.{{csv,md,tex,json}}")
    return 0


def _with_traversability(scored, args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from costmaps.config import load_cost_config
    from eval.traversability import TraversabilityConfig, with_traversability
    from scenes.records import read_references

    config = TraversabilityConfig(robot_radius_px=args.robot_radius_px, robot_radius_m=args.robot_radius_m,
                                  step_px=args.step_px, start_exempt_px=args.start_exempt_px)
    refs = read_references(args.references, args.kind) if args.route_tol_px is not None else None
    return with_traversability(scored, flights=args.flight, masks_dir=args.masks,
                               mask_source=args.mask_source, cost_config=load_cost_config(args.costs),
                               gsd_m=args.gsd_m, config=config, route_refs=refs,
                               route_tol_px=args.route_tol_px)
