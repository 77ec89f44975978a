"""`udav run CONFIG`: the whole comparison on real flights, as resumable stages."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", metavar="STAGE", help="run just this stage (if its outputs are missing or stale)")
    p.add_argument("--from", dest="from_stage", metavar="STAGE", help="redo this stage and every later one")
    p.add_argument("--dry-run", action="store_true", help="print what would run and why, run nothing")
    p.add_argument("--executor", choices=("local", "ray"), default=None,
                   help="where per-flight stages run (overrides executor.kind; ray needs udav-toolkit[ray])")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster: HOST:PORT of the head, ray://HOST:10001, or auto (default: a "
                        "private local Ray instance)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run every stage on the flights of a run config (resumable)",
                       description="Stages: data, split, register, tracks, segment, costmap, one plan_<planner> per "
                       "enabled planner (plan_human, plan_astar, plan_cudav, plan_vlm), score, report. A rerun skips what is done; a changed config redoes only "
                       "what it touches; a killed run loses only the batch in flight.")
    p.add_argument("config", type=Path, help="run config YAML (see pipeline/configs/demo.yaml)")
    p.add_argument("--out", type=Path, default=None, help="output folder (overrides out_dir)")
    add_run_flags(p)
    p.set_defaults(func=_main)


def with_executor(cfg, args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """``cfg`` with ``--executor`` / ``--address`` applied (``--address`` alone means ray)."""
    import dataclasses

    kind, address = getattr(args, "executor", None), getattr(args, "address", None)
    if kind is None and address is None:
        return cfg
    ex = dataclasses.replace(cfg.executor, kind=kind or "ray",
                             address=address if address is not None else cfg.executor.address)
    return dataclasses.replace(cfg, executor=ex)


def execute(cfg, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    from pipeline.run import run

    cfg = with_executor(cfg, args)
    outcomes = run(cfg, only=args.only, from_stage=args.from_stage, dry_run=args.dry_run)
    if args.dry_run:
        return 0
    failed = [o for o in outcomes if o.status in ("failed", "not-run")]
    report = cfg.out_dir / "report.html"
    if report.is_file():
        print(f"report: {cfg.out_dir / 'report.md'} and {report}")
    for o in failed:
        print(f"stage {o.name} {o.status}: {o.reason}")
    return 1 if failed else 0


def _main(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_config

    return execute(load_run_config(args.config, out_dir=args.out), args)
