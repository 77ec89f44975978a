"""`udav register`: frame-to-frame homographies of a sequence (resumable)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from pipeline.guard import Output
from registration.config import RegistrationConfig, SequenceConfig
from registration.stage import describe, register_folder
from scenes.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "register", help="register consecutive frames (homographies.json with quality per pair)",
        description="Register every consecutive pair of a flight (or a folder of images) and write "
        "OUT/homographies.json: per pair the frame ids, H_ref_from_cur (3x3, maps the later frame's "
        "pixels into the earlier frame), inliers, RMSE, status ok/weak/failed and reason; plus bridges "
        "over failed pairs, keyframe links, chains, gaps and a drift estimate. Pairs already in OUT "
        "with the same config hash are reused while both of their frame files are unchanged (path, size, "
        "mtime); a result with fewer pairs than OUT/homographies.json does not replace it without --force.")
    parser.add_argument("--sequence", required=True, type=Path, help="flight folder (frames.csv) or image folder")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--config", type=Path, default=None, help="YAML/JSON SequenceConfig (keys: pair, "
                        "max_bridge, keyframes, ...)")
    parser.add_argument("--detector", choices=["orb", "sift", "akaze"], default=None, help="feature detector")
    parser.add_argument("--model", choices=["auto", "homography", "affine"], default=None,
                        help="motion model per pair; auto (default): affine where both photos' XMP (DJI gimbal, "
                        "senseFly) reports a camera looking straight down, within attitude_tolerance_deg of nadir "
                        "and of each other, else homography")
    parser.add_argument("--working-max-side", type=int, default=None, help="longest side at working resolution")
    parser.add_argument("--refine", choices=["lk", "ecc", "none"], default=None,
                        help="refinement of each feature estimate: lk (default; full-resolution Lucas-Kanade of "
                        "the inliers), ecc (dense, on the working images; slower) or none")
    parser.add_argument("--no-keyframes", action="store_true", help="no direct keyframe links (drift control)")
    parser.add_argument("--no-cycle-checks", action="store_true", help="no (t, t+2) cycle-consistency checks")
    parser.add_argument("--no-masks", action="store_true", help="do not mask LabelMe moving objects")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing homographies.json even with fewer pairs (e.g. a shortened flight)")
    parser.set_defaults(func=run, outputs=lambda a: [Output(a.out, "dir", "registration folder")])


def build_config(args: argparse.Namespace) -> SequenceConfig:
    cfg = load_config(SequenceConfig, args.config) if args.config else SequenceConfig()
    pair: dict[str, Any] = {}
    if args.detector:
        pair["detector"] = args.detector
    if args.working_max_side is not None:
        pair["working_max_side"] = args.working_max_side
    if args.refine:
        pair["refine"] = args.refine
    seq: dict[str, Any] = {}
    if args.model == "auto":
        seq["auto_motion_model"] = True
    elif args.model:
        seq["auto_motion_model"] = False
        pair["model"] = args.model
    if args.no_keyframes:
        seq["keyframes"] = False
    if args.no_cycle_checks:
        seq["cycle_checks"] = False
    if pair:
        seq["pair"] = RegistrationConfig(**{**{f.name: getattr(cfg.pair, f.name)
                                              for f in dataclasses.fields(cfg.pair)}, **pair})
    return dataclasses.replace(cfg, **seq) if seq else cfg


def run(args: argparse.Namespace) -> int:
    cfg = build_config(args)
    reg, path = register_folder(args.sequence, args.out, cfg, use_masks=not args.no_masks,
                                progress=not args.quiet, replace_fewer=args.force)
    stale = reg.meta.get("stale_links", 0)
    print(f"wrote {path} (config {cfg.hash}; {reg.meta.get('reused_links', 0)} registrations reused"
          + (f", {stale} not: their frames changed or are gone" if stale else "") + ")")
    for line in describe(reg):
        print(line)
    return 0
