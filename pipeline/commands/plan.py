"""`udav plan {astar,vlm,...}`: each planner registers itself from a ``_plan_<name>.py`` module."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import pipeline.commands as _commands


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plan", help="plan paths for queries with a planner (writes predictions JSONL)")
    planners = parser.add_subparsers(dest="planner", metavar="PLANNER")
    for mod in sorted(m.name for m in pkgutil.iter_modules(_commands.__path__)):
        if mod.startswith("_plan_"):
            importlib.import_module(f"pipeline.commands.{mod}").register(planners)
    parser.set_defaults(func=lambda args: parser.print_help() or 0)
