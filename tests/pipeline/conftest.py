"""The shrunken demo, run once per session in a child process that audits every file access.

The child installs a :func:`sys.addaudithook` hook before importing the toolkit and
logs each ``open`` / ``os.scandir`` / ``os.listdir`` inside the run folder together with
the stage running at that moment (:data:`pipeline.stages.CURRENT_STAGE`). The run itself
is the base of the demo, run-contract and kill-and-resume tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]

AUDITED_RUN = textwrap.dedent("""
    import json, os, sys
    root = os.path.realpath(sys.argv[1])
    events = []
    stage_var = None

    def hook(event, args):
        if stage_var is None or event not in ("open", "os.scandir", "os.listdir"):
            return
        stage = stage_var.get()
        if stage is None or not args or args[0] is None or isinstance(args[0], int):
            return
        path = os.path.realpath(os.fsdecode(args[0]))
        if not (path == root or path.startswith(root + os.sep)):
            return
        write = False
        if event == "open":
            mode, flags = args[1], args[2]
            if isinstance(mode, str):
                write = any(c in mode for c in "wax+")
            else:
                write = bool(flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND))
        events.append([stage, event, path, write])

    sys.addaudithook(hook)
    import pipeline.stages
    stage_var = pipeline.stages.CURRENT_STAGE
    from pipeline.cli import main
    rc = main(["demo", "--config", "demo-tiny", "--out", sys.argv[1]])
    stage_var = None
    with open(sys.argv[2], "w") as fh:
        json.dump(events, fh)
    sys.exit(rc)
""")


@dataclass(frozen=True)
class AuditedRun:
    """The tiny demo's run folder and the file accesses of each stage."""

    path: Path
    events: list[tuple[str, str, str, bool]]


def audited_demo(out: Path, events_file: Path) -> AuditedRun:
    proc = subprocess.run([sys.executable, "-c", AUDITED_RUN, str(out), str(events_file)],
                          capture_output=True, text=True, timeout=900, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    events: list[Any] = json.loads(events_file.read_text())
    return AuditedRun(out, [tuple(e) for e in events])  # type: ignore[misc]


@pytest.fixture(scope="session")
def audited_tiny_run(tmp_path_factory: pytest.TempPathFactory) -> AuditedRun:
    base = tmp_path_factory.mktemp("demo")
    return audited_demo(base / "run", base / "events.json")


@pytest.fixture(scope="session")
def tiny_run(audited_tiny_run: AuditedRun) -> Path:
    """The finished tiny demo run folder (read-only by convention: copy it to change it)."""
    return audited_tiny_run.path
