"""The one rule for names that become a file or folder name inside an output.

A flight's name (run config ``flights[i].name``, ``flight.json`` ``name``) becomes a folder
of the run (``data/<name>``, ``register/<name>``, ...); a table's ``--name`` becomes the
stem of its files. Such a name is a single path component, never a path: it must

* be a non-empty string with no leading or trailing white space;
* hold no path separator (``/`` or ``\\``) and no NUL or other unprintable character;
* not start with ``.`` (so not ``.`` or ``..``, and never a hidden file such as the
  ``.<name>.lock`` files beside outputs);
* be at most :data:`MAX_NAME_CHARS` characters (and :data:`MAX_NAME_BYTES` bytes of UTF-8),
  so that suffixes such as ``.cache.jsonl`` still fit a file system's name limit.

``D1``, ``S1``, ``demo-tiny``, ``flight_2024-05-01``, ``run.v2`` and ``zeroshot`` are names.
"""

from __future__ import annotations

from pathlib import Path

from scenes.errors import ConfigError, DataFormatError

__all__ = ["MAX_NAME_BYTES", "MAX_NAME_CHARS", "check_name", "name_problem"]

MAX_NAME_CHARS = 100
MAX_NAME_BYTES = 200

_FIX = ("use a plain name of letters, digits, '-', '_' and '.' (not first), e.g. 'D1'; it names a "
        "folder or file inside the output, never a path")


def name_problem(value: object) -> str | None:
    """Why ``value`` is not a safe name (module docstring), or None when it is one."""
    if value is None:
        return "it is missing"
    if not isinstance(value, str):
        return f"it is a {type(value).__name__}, not a string"
    if not value:
        return "it is empty"
    if value != value.strip():
        return "it starts or ends with white space"
    if "/" in value or "\\" in value:
        return "it holds a path separator ('/' or '\\')"
    if value in (".", ".."):
        return f"{value!r} is a folder step, not a name"
    if value.startswith("."):
        return "it starts with '.' (a hidden file)"
    if not value.isprintable():
        return "it holds an unprintable character"
    if len(value) > MAX_NAME_CHARS or len(value.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        return f"it is longer than {MAX_NAME_CHARS} characters"
    return None


def check_name(value: object, what: str, *, key: str | None = None,
               path: str | Path | None = None, fix: str | None = None) -> str:
    """``value`` when it is a safe name, else one line naming the key or file and the value.

    Args:
        value: the name to check.
        what: what it names, for the message ("flight name", "table name").
        key: the config key or CLI flag it came from: the error is then a
            :class:`ConfigError`; without it a :class:`DataFormatError` naming ``path``.
        path: the file it was read from.
        fix: what to do instead (default: the rule).
    """
    problem = name_problem(value)
    if problem is None:
        assert isinstance(value, str)
        return value
    shown = repr(value) if not isinstance(value, str) or len(value) <= 120 else repr(value[:120] + "...")
    message = f"{what} {shown} is not a safe name: {problem}."
    fix = fix or _FIX
    if key is not None:
        raise ConfigError(message, key=key, path=path, fix=fix)
    raise DataFormatError(message, path=path, fix=fix)
