"""The `udav` command line: a thin argparse layer over library functions.

Expected failures (:class:`scenes.ToolkitError`) print one line and exit 1; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

import pipeline.commands as _commands
from scenes import __version__
from scenes.errors import ToolkitError


def _command_modules() -> list[str]:
    found = [m.name for m in pkgutil.iter_modules(_commands.__path__) if not m.name.startswith("_")]
    order = {name: i for i, name in enumerate(_commands.ORDER)}
    return sorted(found, key=lambda n: (order.get(n, len(order)), n))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="udav",
        description="udav-toolkit: classical (SegFormer + A*) vs VLM (Qwen2.5-VL + UDAV) planners "
        "for UAV-guided UGV off-road navigation, scored against PathGuides and executed tracks.",
    )
    parser.add_argument("--version", action="version", version=f"udav-toolkit {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        module = importlib.import_module(f"pipeline.commands.{name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ToolkitError as err:
        print(f"udav {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"udav {args.command}: interrupted; finished work is kept, rerun to resume.",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
