"""Signatures of a run's inputs outside the run folder (real flights, weights, model folders).

A stage key must change when such an input changes, without hashing gigabytes: each file
enters as (relative path, size, mtime_ns) (:func:`tree_signature`); a stage declares them
through ``Stage.external``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from scenes.errors import DataFormatError


def tree_signature(path: str | Path) -> list[Any]:
    """(relative path, size, mtime_ns) of a file or of every file under a folder (symlinks
    followed), sorted; [] when the path does not exist. A cheap stand-in for hashing inputs
    of gigabytes (frames, weights): editing, replacing or touching a file changes it.

    A link to a folder that contains it (``frames/loop -> .``) would make the walk endless:
    each folder is known by the (device, inode) of what it resolves to, and a link back to a
    folder on the way down is refused in one line naming the link."""
    root = Path(path)
    if root.is_file():
        st = root.stat()
        return [[root.name, st.st_size, st.st_mtime_ns]]
    out: list[Any] = []
    try:
        st = root.stat()
    except OSError:
        return out
    # (folder, the (st_dev, st_ino) of it and of each folder above it up to root)
    todo: list[tuple[Path, tuple[tuple[int, int], ...]]] = [(root, ((st.st_dev, st.st_ino),))]
    while todo:
        folder, above = todo.pop()
        try:
            with os.scandir(folder) as it:
                entries = list(it)
        except OSError:
            continue  # unreadable: skipped, as os.walk does
        for e in entries:
            p = Path(folder) / e.name
            try:
                is_dir = e.is_dir()  # follows links
            except OSError:
                is_dir = False
            if not is_dir:
                try:
                    st = p.stat()
                except OSError:
                    continue
                out.append([str(p.relative_to(root)), st.st_size, st.st_mtime_ns])
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            key = (st.st_dev, st.st_ino)
            if key in above:
                target = os.readlink(p) if p.is_symlink() else "?"
                raise DataFormatError(
                    f"link to {target!r} leads back to a folder that contains it (a link cycle), "
                    "so the walk over it would never end.", path=p,
                    fix=f"remove the link or point it outside {root}")
            todo.append((p, (*above, key)))
    return sorted(out)


def flight_signatures(cfg: Any) -> list[Any]:
    """What the data stage reads outside the run folder: (path, size, mtime) of every file of
    each real flight, so editing a flight's labels or frames changes every stage's key."""
    return [[str(fl.path), tree_signature(fl.path)] for fl in cfg.flights if fl.path is not None]


def local_inputs(*paths: Any) -> list[Any]:
    """Signatures of the local files or folders among ``paths`` (a classes file, pretrained
    weights, a VLM or adapter folder); Hub ids and None enter the key through the config."""
    return [[str(p), tree_signature(p)] for p in paths if p and Path(str(p)).exists()]
