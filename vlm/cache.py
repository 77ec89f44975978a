"""Append-only response cache shared by every backend.

Each model call's raw answer texts are stored as one JSONL line keyed by
:func:`cache_key` (model id, adapter hash, prompt text, image hashes, sampling
parameters, seed). A killed run resumes where it stopped and a rerun makes no model
calls. Lines are appended and fsync'd (:func:`scenes.io.append_jsonl`); a truncated
last line from a kill is dropped on load (the file is rewritten without it). Later lines for the same key win.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scenes.errors import DataFormatError
from scenes.io import append_jsonl, atomic_write_text, stable_hash

CACHE_FORMAT = 1


def cache_key(*, model_id: str, adapter_hash: str | None, prompt: Any, image_hashes: list[str],
              sampling: dict[str, Any], seed: int | None) -> str:
    """Stable key of one model call (prompt may be text or the message list)."""
    return stable_hash(CACHE_FORMAT, model_id, adapter_hash, prompt, image_hashes, sampling, seed,
                       length=32)


@dataclass(frozen=True)
class CachedResponse:
    """Stored raw texts of one call with its original latency and token counts."""

    key: str
    texts: tuple[str, ...]
    latency_s: float
    tokens: dict[str, int] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


class ResponseCache:
    """A JSONL file of model responses, loaded into memory, appended on every put.

    :meth:`detached` makes one with no file: a copy of another's entries for a remote worker,
    whose new answers are kept in :attr:`fresh` for the process that owns the file to add
    (``pipeline.executor``: the driver is the only writer).
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self._entries: dict[str, CachedResponse] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.fresh: list[CachedResponse] = []
        self._load()

    @classmethod
    def detached(cls, entries: list[CachedResponse] | tuple[CachedResponse, ...] = ()) -> ResponseCache:
        """An in-memory cache holding ``entries`` (no file; new answers go to :attr:`fresh`)."""
        cache = cls(None)
        cache._entries = {e.key: e for e in entries}
        return cache

    def entries(self) -> list[CachedResponse]:
        """Every entry (what a detached copy starts from)."""
        with self._lock:
            return list(self._entries.values())

    def take_fresh(self) -> list[CachedResponse]:
        """The entries put since the last call (a detached cache's new answers)."""
        with self._lock:
            out, self.fresh = self.fresh, []
        return out

    def _load(self) -> None:
        if self.path is None or not self.path.is_file():
            return
        text = self.path.read_text(encoding="utf-8")
        if text and not text.endswith("\n"):
            # the line a killed run was writing: drop it so the next append starts a fresh line
            text = text[:text.rfind("\n") + 1]
            atomic_write_text(self.path, text)
        for i, raw in enumerate(text.split("\n"), start=1):
            if not raw.strip():
                continue
            try:
                obj = json.loads(raw)
            except json.JSONDecodeError:
                raise DataFormatError("malformed cache line.", path=self.path, line=i,
                                      fix="delete the cache file (answers will be regenerated)") from None
            try:
                entry = CachedResponse(str(obj["key"]), tuple(str(t) for t in obj["texts"]),
                                       float(obj.get("latency_s", 0.0)),
                                       {k: int(v) for k, v in (obj.get("tokens") or {}).items()},
                                       dict(obj.get("meta") or {}))
            except (KeyError, TypeError, ValueError):
                raise DataFormatError("cache line lacks key/texts.", path=self.path, line=i,
                                      fix="delete the cache file (answers will be regenerated)") from None
            self._entries[entry.key] = entry

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: str) -> bool:
        return key in self._entries

    def get(self, key: str) -> CachedResponse | None:
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                self.misses += 1
            else:
                self.hits += 1
            return entry

    def put(self, key: str, texts: list[str] | tuple[str, ...], latency_s: float,
            tokens: dict[str, int] | None = None, meta: dict[str, Any] | None = None) -> CachedResponse:
        entry = CachedResponse(key, tuple(texts), float(latency_s), dict(tokens or {}), dict(meta or {}))
        with self._lock:
            if self.path is None:
                self.fresh.append(entry)
            else:
                append_jsonl(self.path, {"key": key, "texts": list(entry.texts), "latency_s": entry.latency_s,
                                         "tokens": entry.tokens, "meta": entry.meta})
            self._entries[key] = entry
        return entry
