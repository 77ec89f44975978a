"""The toolkit's exceptions.

One root, :class:`ToolkitError`; every subclass also inherits the matching builtin so
callers can catch either. Messages name the file (and line) at fault, the bad value,
what was expected, and how to fix it. The CLI prints ``str(err)`` on one line and
exits 1; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class ToolkitError(Exception):
    """Root of all expected, user-facing errors."""


def _where(path: str | Path | None, line: int | None) -> str:
    if path is None:
        return ""
    return f"{path}:{line}: " if line is not None else f"{path}: "


class DataFormatError(ToolkitError, ValueError):
    """A file's content is malformed or violates its schema."""

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        line: int | None = None,
        fix: str | None = None,
    ) -> None:
        self.path = path
        self.line = line
        self.fix = fix
        text = _where(path, line) + message
        if fix:
            text += f" Fix: {fix}"
        super().__init__(text)


class MissingFileError(ToolkitError, FileNotFoundError):
    """A file or folder the run needs does not exist."""

    def __init__(self, path: str | Path, what: str, fix: str | None = None) -> None:
        self.path = path
        text = f"{path}: {what} not found."
        if fix:
            text += f" Fix: {fix}"
        super().__init__(text)

    def __str__(self) -> str:  # FileNotFoundError would otherwise format errno style
        return str(self.args[0])


class ConfigError(ToolkitError, ValueError):
    """A configuration key or value is invalid."""

    def __init__(self, message: str, *, path: str | Path | None = None, key: str | None = None,
                 fix: str | None = None) -> None:
        self.path = path
        self.key = key
        self.message = message
        self.fix = fix
        text = _where(path, None)
        if key:
            text += f"key '{key}': "
        text += message
        if fix:
            text += f" Fix: {fix}"
        super().__init__(text)


    def within(self, prefix: str, path: str | Path | None, fields: Iterable[str] = ()) -> ConfigError:
        """The same error seen from a containing config: its key placed under ``prefix`` and the
        file filled in. A key that starts with one of the class's ``fields`` is relative to it;
        one that repeats the end of the prefix (``clearance.units`` under ``costs.clearance.``)
        is merged rather than doubled."""
        if not self.key:
            key = prefix.rstrip(".") or None
        else:
            parts, head = [p for p in prefix.split(".") if p], self.key.split(".")
            if head[0] not in set(fields):
                for n in range(min(len(parts), len(head)), 0, -1):
                    if parts[-n:] == head[:n]:
                        parts = parts[:-n]
                        break
            key = ".".join([*parts, self.key])
        return ConfigError(self.message, path=self.path or path, key=key, fix=self.fix)


class BackendError(ToolkitError, RuntimeError):
    """A model backend (local or HTTP) cannot be used at all (not: a bad answer)."""


class OutputLockedError(ToolkitError, RuntimeError):
    """Another process holds the advisory lock of an output (a run folder or a JSONL file)."""

    def __init__(self, path: str | Path, holder: str | None) -> None:
        self.path = path
        who = f"process {holder}" if holder else "another process"
        super().__init__(f"{path}: is being written by {who} (advisory lock held). Fix: wait for "
                         "that run to finish, or write to another output.")
