"""`udav costmap`: LabelMe labels / class masks / class probabilities -> cost maps.

    udav costmap --flight runs/sample_flight --out runs/costmaps               # LabelMe labels
    udav costmap --masks runs/seg/probs --from probs --out runs/costmaps-seg --config costs.yaml
    udav costmap --masks runs/seg/masks --from masks --out runs/costmaps-hard --format npy tif png
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.guard import Output


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("costmap", help="build cost maps (class costs + clearance) per frame",
                       description="Turn LabelMe labels, class-id masks or class probabilities into "
                       "float32 cost maps (inf = lethal) with a nav2-style clearance margin. Writes "
                       "OUT/<frame_id>.npy (+ .json sidecar, optional .tif GeoTIFF / .png preview) "
                       "and OUT/manifest.json; finished frames are skipped on a rerun.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--flight", type=Path, metavar="DIR",
                     help="flight folder (labels/, or masks/ / probs/ with --from)")
    src.add_argument("--masks", type=Path, metavar="DIR",
                     help="folder of <frame_id>.png class-id masks, .npz probabilities or LabelMe .json")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    p.add_argument("--config", type=Path, default=None, metavar="costs.yaml",
                   help="class-cost table + clearance (YAML/JSON); default: the paper's table")
    p.add_argument("--from", dest="source", choices=("labels", "masks", "probs"), default=None,
                   help="input kind (default: labels with --flight, masks with --masks)")
    p.add_argument("--hard", action="store_true",
                   help="with --from probs: argmax class costs instead of the expected cost")
    p.add_argument("--gsd-m", type=float, default=None, help="metres per pixel (overrides flight.json)")
    p.add_argument("--format", nargs="+", choices=("npy", "tif", "png"), default=["npy"],
                   help="extra outputs besides .npy (tif = GeoTIFF, png = colour preview)")
    p.set_defaults(func=run, outputs=lambda a: [Output(a.out, "dir", "cost-map folder")])


def run(args: argparse.Namespace) -> int:
    from costmaps.batch import Source, build_costmaps
    from costmaps.config import load_cost_config

    config = load_cost_config(args.config)
    source: Source = args.source or ("labels" if args.flight is not None else "masks")
    built = build_costmaps(args.out, config, source=source, flight=args.flight, inputs=args.masks,
                           gsd_m=args.gsd_m, formats=args.format, soft=not args.hard)
    skipped = sum(b.skipped for b in built)
    print(f"cost maps: {len(built) - skipped} written, {skipped} up to date, in {args.out} "
          f"(class table {config.table_hash()})")
    return 0
