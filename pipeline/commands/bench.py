"""`udav bench closedloop`: the closed-loop table over N generated worlds of every terrain kind."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.commands._args import int_range
from pipeline.guard import Output


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks over generated worlds (closedloop)",
                       description="Benchmarks that generate their own data.")
    kinds = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    c = kinds.add_parser(
        "closedloop", help="every method's path driven in N worlds of six terrain kinds",
        description="Generates N sample worlds (meadow, rocky, forest, riverbed, farm, park in turn; seeds "
        "SEED..SEED+N-1), plans every PathGuide query with the human PathGuide, A*, the classical medoid and "
        "classical UDAV (perception: the true classes with blurred edges, no trained model), drives each path "
        "open loop and replanning with the world's UGV, and writes the closed-loop table (per terrain and "
        "Combined, with bootstrap intervals and the manifest). A rerun reuses what is written.")
    c.add_argument("--worlds", type=int_range(1, 600), default=12, help="number of worlds (default 12)")
    c.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="seed of the first world (default 0)")
    c.add_argument("--out", type=Path, default=Path("runs/bench-closedloop"), metavar="DIR",
                   help="output folder (default runs/bench-closedloop)")
    c.add_argument("--workers", type=int_range(1, 64), default=2, help="worlds run in parallel (default 2)")
    c.add_argument("--modes", default="open,replan", help="comma-separated: open, replan (default both)")
    c.add_argument("--frames", type=int_range(24, 400), default=32,
                   help="frames per world (default 32: three planning frames, 15 queries)")
    c.add_argument("--tiny", action="store_true", help="480x270 worlds at twice the gsd (a quick smoke run)")
    c.set_defaults(func=run_closedloop, outputs=lambda a: [Output(a.out, "dir", "benchmark folder")])


def run_closedloop(args: argparse.Namespace) -> int:
    from pipeline.closed_loop_bench import BenchSettings, run_bench
    from scenes.errors import ConfigError
    from synthetic.closed_loop import MODES

    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if not modes or any(m not in MODES for m in modes):
        raise ConfigError(f"{args.modes!r} must be a comma-separated list of {', '.join(MODES)}.", key="--modes")
    s = BenchSettings(worlds=args.worlds, seed=args.seed, workers=args.workers, modes=modes, n_frames=args.frames,
                      tiny=args.tiny)
    table, summaries = run_bench(args.out, s)
    print(table.to_markdown())
    print(f"wrote {args.out / 'closedloop.md'} (and .csv, .tex, .json), {args.out / 'manifest.json'}")
    return 0
