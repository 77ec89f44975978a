"""`udav demo`: the full run on the embedded synthetic sample flight (config shipped in the package)."""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

from pipeline.commands.run import add_run_flags, execute


def demo_config_path(name: str = "demo") -> Path:
    return Path(str(resources.files("pipeline.configs") / f"{name}.yaml"))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole comparison on the embedded synthetic sample flight",
                       description="Generates the synthetic flight, trains the small SegFormer, registers the "
                       "frames, plans with Human / SegFormer + A* / classical UDAV, scores and writes "
                       "report.md + report.html. Add the Qwen rows with a VLM backend in a run config.")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--config", default="demo", help="shipped config name (demo, demo-tiny) or a YAML path")
    add_run_flags(p)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_config

    path = Path(args.config) if str(args.config).endswith((".yaml", ".yml")) else demo_config_path(args.config)
    cfg = load_run_config(path, out_dir=args.out.resolve())
    return execute(cfg, args)
