"""The output guard: what every command that writes does before it writes anything.

* :func:`scenes.io.check_output` (re-exported here): the output path is of the right kind (a folder where a folder is
  written, a file where a file is), nothing in its way is a file, and its folder is
  writable -- one line naming the path and the fix, before any work;
* :func:`guard_outputs`: those checks for all of a command's outputs, then the advisory
  lock of each (:func:`scenes.locks.output_lock`) for the duration of the command;
* :func:`refuse_empty`: results with nothing in them never replace results with something
  in them, unless the user says ``--force``.

The CLI applies :func:`guard_outputs` to the outputs each command declares
(``set_defaults(outputs=...)``), so no command can forget it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

from scenes.errors import DataFormatError
from scenes.io import Kind, check_output
from scenes.locks import output_lock


@dataclass(frozen=True)
class Output:
    """An output of a command: a folder or a file it writes."""

    path: Path
    kind: Kind
    what: str = "output"


@contextmanager
def guard_outputs(outputs: Iterable[Output]) -> Iterator[None]:
    """Check every output, then hold each one's advisory lock while the block runs."""
    outs = [o for o in outputs if o.path is not None]
    for o in outs:
        check_output(o.path, o.kind, what=o.what)
    with ExitStack() as stack:
        if int(os.environ.get("RANK", "0")) == 0:  # the other ranks of a DDP job share rank 0's locks
            for o in outs:
                stack.enter_context(output_lock(o.path))
        yield


def refuse_empty(n_new: int, what: str, *, source: str | Path, existing: Path | None = None,
                 n_existing: int = 0, force: bool = False) -> None:
    """Refuse results with nothing in them (``n_new == 0``) unless ``force``; the message says
    whether they would replace ``n_existing`` results in ``existing``."""
    if n_new or force:
        return
    replaces = (f" and would replace the {n_existing} in {existing}" if existing is not None and n_existing
                else "")
    raise DataFormatError(f"holds no {what}{replaces}.", path=source,
                          fix="check the input (an empty or wrong file?), or pass --force to write empty results")
