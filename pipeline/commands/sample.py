"""`udav sample`: write the synthetic sample flight in the real-flight layout."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from pipeline.commands._args import int_range
from pipeline.guard import Output
from scenes.config import load_config
from scenes.errors import ConfigError
from scenes.flight import read_flight
from scenes.io import read_json
from synthetic import GT_DIR, SyntheticConfig, generate_flight

#: numpy refuses a negative seed (with a traceback); 32 bits of seed are plenty.
MAX_SEED = 2**32 - 1
#: Ranges of the sizes: the frames and the world image grow with them (3840x2160 is 4K UHD
#: video and peaks near 5 GB; the default 960x540 well under 1 GB).
BOUNDS = {"n_frames": (2, 2000), "width": (64, 3840), "height": (64, 2160), "seed": (0, MAX_SEED)}
_OPTION = {"n_frames": "--frames", "width": "--width", "height": "--height", "seed": "--seed"}


def _span(key: str) -> str:
    lo, hi = BOUNDS[key]
    return f"{lo}..{hi}"


def _check_bounds(cfg: SyntheticConfig, source: Path | None) -> None:
    """The same ranges for values that come from --config (or a combination of options)."""
    for key, (lo, hi) in BOUNDS.items():
        value = getattr(cfg, key)
        if not lo <= value <= hi:
            raise ConfigError(f"{value!r} is out of range: allowed {lo}..{hi}.", key=key, path=source,
                              fix=f"set {key} (or {_OPTION[key]}) within {lo}..{hi}")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "sample", help="generate the synthetic sample flight (frames, LabelMe, PathGuides, ground truth)",
        description="Write a deterministic synthetic off-road UAV flight in the real-flight layout "
        "(flight.json, frames.csv, frames/, labels/, pathguides.json, ugv.csv) plus ground_truth/.")
    parser.add_argument("--out", required=True, type=Path, help="output flight folder")
    parser.add_argument("--seed", type=int_range(0, MAX_SEED), default=None,
                        help=f"random seed, 0..{MAX_SEED} (default 0)")
    parser.add_argument("--frames", type=int_range(*BOUNDS["n_frames"]), default=None,
                        help=f"number of frames, {_span('n_frames')} (default 80)")
    parser.add_argument("--width", type=int_range(*BOUNDS["width"]), default=None,
                        help=f"frame width in px, {_span('width')} (default 960)")
    parser.add_argument("--height", type=int_range(*BOUNDS["height"]), default=None,
                        help=f"frame height in px, {_span('height')} (default 540)")
    parser.add_argument("--tiny", action="store_true",
                        help="the tests' tiny flight: 24 frames of 480x270 at 0.08 m/px")
    parser.add_argument("--terrain", default=None, metavar="KIND",
                        help="terrain preset: meadow (default), rocky, forest, riverbed, farm, park "
                        "(synthetic/terrains.py), applied before --frames/--width/--height")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML/JSON with SyntheticConfig keys (command-line options win)")
    parser.set_defaults(func=run, outputs=lambda a: [Output(a.out, "dir", "flight folder")])


def run(args: argparse.Namespace) -> int:
    args.seed_given = args.seed is not None
    args.seed = 0 if args.seed is None else args.seed
    if args.config is not None:
        cfg = load_config(SyntheticConfig, args.config)
        if args.seed_given:
            cfg = dataclasses.replace(cfg, seed=args.seed)
    else:
        cfg = SyntheticConfig.tiny(args.seed) if args.tiny else SyntheticConfig(seed=args.seed)
    if args.terrain is not None:
        from synthetic.terrains import terrain_config

        cfg = terrain_config(args.terrain, cfg)
    overrides = {k: v for k, v in (("n_frames", args.frames), ("width", args.width),
                                   ("height", args.height)) if v is not None}
    if "width" in overrides and not args.tiny and args.config is None:
        # keep the ground footprint of the default frame: scale gsd with the width
        overrides["gsd_m"] = cfg.gsd_m * cfg.width / overrides["width"]
    cfg = dataclasses.replace(cfg, **overrides)
    _check_bounds(cfg, args.config)
    root = generate_flight(args.out, cfg, progress=True)
    print(summarize(root))
    return 0


def summarize(root: Path) -> str:
    """A few lines describing a generated flight (read back through the flight reader)."""
    fd = read_flight(root)
    scene = read_json(root / GT_DIR / "scene.json", "scene summary")
    queries = fd.queries()
    counts = scene.get("object_counts", {})
    classes = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    first = fd.sequence.frames[0]
    return "\n".join([
        f"flight {fd.name} written to {root}",
        f"  frames:           {len(fd.sequence)} ({first.width}x{first.height} px, gsd "
        f"{fd.gsd_m} m/px, {fd.sequence.frames[-1].timestamp_s:.1f} s)",
        f"  annotated frames: {len(fd.annotated_frames)} (LabelMe in labels/, PathGuides in "
        f"pathguides.json)",
        f"  queries:          {len(queries)} ({len(fd.annotated_frames)} frames x up to 5 PathGuides)",
        f"  objects:          {classes}",
        f"  moving agents:    {scene.get('moving_agents', 0)} plus the UGV (ugv.csv)",
        f"  ground truth:     {root / GT_DIR} (homographies.json, ugv_gt.csv, masks/, world.png)",
    ])
