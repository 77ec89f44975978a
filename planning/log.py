"""The predictions log: the one writer of every prediction file (docs/ARCHITECTURE.md, "The
run contract"), and :func:`plan_into_log`, the one loop that fills it.

A predictions JSONL holds one line per (query_id, method). Every planner that resumes
(the human PathGuides, grid A*, the UDAV runner over any sampler, the fine-tuning
evaluator) writes through :class:`PredictionLog`, which guarantees:

* **locked**: one writer at a time (:func:`scenes.locks.output_lock`); a second gets
  one line naming the holder's PID;
* **append-only, fsync per batch**: a killed run loses at most the batch in flight;
* **torn last line repaired**: a line cut short by a kill or a full disk (no final
  newline, not a complete JSON object) is truncated away on open, never parsed; a
  complete last record that only lacks its newline keeps it;
* **no duplicate keys**: appending a key the file already holds is refused;
* **the stale policy**: :meth:`PredictionLog.reconcile` takes the producer hash every
  wanted (query, method) must carry now. A record with another hash is stale: it is
  dropped (and counted) so the caller redoes it; old and new are never mixed.
  Records of keys nobody asked for are kept (``drop_unlisted=False``, the CLI) or
  dropped (``True``, a pipeline stage whose file must hold exactly its config's records);
* **canonical order**: :meth:`PredictionLog.compact` rewrites the file in the caller's
  query/method order once the work is done, so a resumed file equals a fresh one.

:func:`plan_into_log` applies all of this for any :class:`BatchPlanner`: it reconciles the
log with the planner's current producer hashes, plans (in batches, one append each) only
the queries with a missing or stale record, counts the statuses of every wanted record
and compacts the file into the planner's order.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Protocol, runtime_checkable

from scenes.errors import DataFormatError, OutputLockedError
from scenes.frames import PlanningQuery
from scenes.io import (
    append_bytes,
    atomic_write_text,
    check_output,
    dumps,
    iter_jsonl,
    repair_torn_tail,
)
from scenes.locks import output_lock
from scenes.records import PredictionRecord

Key = tuple[str, str]
"""(query_id, method)"""
_OPEN: set[str] = set()


@dataclass(frozen=True)
class ReconcileStats:
    """What :meth:`PredictionLog.reconcile` found in the file.

    Attributes:
        kept: records whose producer hash is the current one (work not redone).
        stale: records made with another producer hash (dropped, to be redone).
        unlisted: records of keys not asked for, dropped (``drop_unlisted=True`` only).
        repaired: a torn last line was cut off when the file was opened.
    """

    kept: int
    stale: int
    unlisted: int
    repaired: bool

    def as_dict(self) -> dict[str, int | bool]:
        return {"kept": self.kept, "stale": self.stale, "unlisted": self.unlisted,
                "torn_line_repaired": self.repaired}


class PredictionLog:
    """A locked, append-only predictions JSONL (see the module docstring).

    Use as a context manager::

        with PredictionLog(path) as log:
            stats = log.reconcile(expected_hashes, drop_unlisted=True)
            for batch in work:
                log.append(batch)
            log.compact(order)
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._records: dict[Key, PredictionRecord] = {}
        self._stack: ExitStack | None = None
        self.repaired = False

    # ------------------------------------------------------------------ lifetime
    def __enter__(self) -> PredictionLog:
        check_output(self.path, "file", what="predictions file (JSONL)")
        real = os.path.realpath(self.path)
        if real in _OPEN:  # the file lock is re-entrant; two logs of one file in a process are not
            raise OutputLockedError(self.path, f"PID {os.getpid()} (this process)")
        stack = ExitStack()
        stack.enter_context(output_lock(self.path))
        _OPEN.add(real)
        stack.callback(_OPEN.discard, real)
        self._stack = stack
        try:
            self._load()
        except BaseException:
            stack.close()
            self._stack = None
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._stack is not None:
            self._stack.close()
            self._stack = None

    def _require_open(self) -> None:
        if self._stack is None:
            raise RuntimeError(f"PredictionLog({self.path}) is not open: use it in a with block")

    def _load(self) -> None:
        self._records = {}
        if not self.path.is_file():
            return
        self.repaired = repair_torn_tail(self.path) or self.repaired
        seen: dict[Key, int] = {}
        for line, obj in iter_jsonl(self.path, "predictions file"):
            rec = PredictionRecord.from_json(obj, path=self.path, line=line)
            key = (rec.query_id, rec.method)
            if key in seen:
                raise DataFormatError(f"query {rec.query_id!r} for method {rec.method!r} already given "
                                      f"on line {seen[key]}.", path=self.path, line=line,
                                      fix="keep one prediction per query and method (delete one line)")
            seen[key] = line
            self._records[key] = rec

    # ------------------------------------------------------------------ queries
    def __contains__(self, key: object) -> bool:
        return key in self._records

    def __len__(self) -> int:
        return len(self._records)

    def get(self, key: Key) -> PredictionRecord | None:
        return self._records.get(key)

    def records(self) -> list[PredictionRecord]:
        """All records in file order."""
        return list(self._records.values())

    # ------------------------------------------------------------------ changes
    def reconcile(self, expected: Mapping[Key, str], *, drop_unlisted: bool = False) -> ReconcileStats:
        """Apply the stale policy for the keys in ``expected`` (key -> current producer hash)."""
        self._require_open()
        stale = [k for k, r in self._records.items() if k in expected and r.producer.get("hash") != expected[k]]
        unlisted = [k for k in self._records if k not in expected] if drop_unlisted else []
        if stale or unlisted:
            for k in (*stale, *unlisted):
                del self._records[k]
            self._rewrite()
        kept = sum(1 for k in self._records if k in expected)
        return ReconcileStats(kept, len(stale), len(unlisted), self.repaired)

    def append(self, records: Iterable[PredictionRecord]) -> int:
        """Append a batch of new records in one write and one fsync; returns how many."""
        self._require_open()
        batch = list(records)
        keys: set[Key] = set()
        for r in batch:
            key = (r.query_id, r.method)
            if key in self._records or key in keys:
                raise DataFormatError(f"{r.query_id} ({r.method}) is already in the file.", path=self.path,
                                      fix="this is a bug in the caller: check `key in log` before planning")
            keys.add(key)
        if not batch:
            return 0
        text = "".join(dumps(r.to_json()) + "\n" for r in batch)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        append_bytes(self.path, text.encode("utf-8"))  # a failed append leaves the file as it was
        for r in batch:
            self._records[(r.query_id, r.method)] = r
        return len(batch)

    def compact(self, order: Sequence[Key] = ()) -> None:
        """Rewrite the file with the keys of ``order`` first, in that order, then the rest in file
        order; a missing file is created empty, so every finished log exists on disk."""
        self._require_open()
        rank = {k: i for i, k in enumerate(order)}
        keys = list(self._records)
        pos = {k: i for i, k in enumerate(keys)}
        new = sorted(keys, key=lambda k: (0, rank[k]) if k in rank else (1, pos[k]))
        if new != keys or not self.path.is_file():
            self._records = {k: self._records[k] for k in new}
            self._rewrite()

    def _rewrite(self) -> None:
        atomic_write_text(self.path, "".join(dumps(r.to_json()) + "\n" for r in self._records.values()))


# ----------------------------------------------------------------------------- the one planning loop
@runtime_checkable
class BatchPlanner(Protocol):
    """What :func:`plan_into_log` drives: a planner that says which records it owes and makes them.

    ``name`` labels the progress bar. ``expected`` maps every (query_id, method) the given
    queries need to the producer hash the record must carry now, in the file's order (a
    planner with one method per query gives one key per query; the UDAV runner gives the
    medoid and one UDAV key per tau). ``plan_batch`` returns the records of those queries,
    every method of each. ``batch_size`` is how many queries go to ``plan_batch`` at once;
    ``None`` batches the consecutive queries of one frame (a cost map or an image read once).
    """

    name: str
    batch_size: int | None

    def expected(self, queries: Sequence[PlanningQuery]) -> dict[Key, str]:
        ...

    def plan_batch(self, queries: Sequence[PlanningQuery]) -> list[PredictionRecord]:
        ...


@dataclass(frozen=True)
class LogSummary:
    """What :func:`plan_into_log` did.

    Attributes:
        n_queries: queries given.
        n_skipped: queries whose records were all present and current (not planned).
        n_planned: records appended now.
        status_counts: method -> status -> count, over every wanted record.
        reconsidered: method -> records whose ``extra["reconsidered"]`` is true (UDAV).
        stats: the log's reconciliation (kept / stale / unlisted / torn line repaired).
    """

    n_queries: int
    n_skipped: int
    n_planned: int
    status_counts: dict[str, dict[str, int]]
    reconsidered: dict[str, int]
    stats: ReconcileStats

    @property
    def n_stale(self) -> int:
        return self.stats.stale

    def brief(self) -> dict[str, object]:
        """The stage summary of one predictions file."""
        return {"records": sum(sum(c.values()) for c in self.status_counts.values()),
                "planned": self.n_planned, "stale": self.stats.stale,
                "status": {m: dict(c) for m, c in self.status_counts.items()},
                **({"reconsidered": dict(self.reconsidered)} if self.reconsidered else {})}


def _batches(queries: Sequence[PlanningQuery], size: int | None) -> Iterator[list[PlanningQuery]]:
    if size is not None:
        for i in range(0, len(queries), max(int(size), 1)):
            yield list(queries[i:i + max(int(size), 1)])
        return
    chunk: list[PlanningQuery] = []
    for q in queries:
        if chunk and (q.flight, q.frame_id) != (chunk[-1].flight, chunk[-1].frame_id):
            yield chunk
            chunk = []
        chunk.append(q)
    if chunk:
        yield chunk


class LogFill:
    """One predictions log being filled by one planner: what is owed, accepting batches of
    records as they come (from this process or from remote workers), and the summary.

    :func:`plan_into_log` is the serial loop over it; an executor that plans the
    :attr:`chunks` elsewhere hands each chunk's records to :meth:`accept` in the writing
    process (the only writer of the log) and calls :meth:`finish`.
    """

    def __init__(self, planner: BatchPlanner, queries: Iterable[PlanningQuery], log: PredictionLog, *,
                 drop_unlisted: bool = False, expected: Mapping[Key, str] | None = None) -> None:
        self.planner, self.log = planner, log
        self.queries = list(queries)
        self.expected = dict(planner.expected(self.queries) if expected is None else expected)
        self.stats = log.reconcile(self.expected, drop_unlisted=drop_unlisted)
        owed: dict[str, list[Key]] = {}
        for key in self.expected:
            owed.setdefault(key[0], []).append(key)
        self.todo = [q for q in self.queries if any(k not in log for k in owed.get(q.query_id, ()))]
        self.planned = 0

    def chunks(self) -> list[list[PlanningQuery]]:
        """The queries still owed, in the planner's batches (per frame unless it says)."""
        return list(_batches(self.todo, self.planner.batch_size))

    def accept(self, records: Iterable[PredictionRecord]) -> int:
        """Append one batch's records (one fsync); a record for a key the planner did not
        announce is a bug and is refused."""
        new = [r for r in records if (r.query_id, r.method) not in self.log]
        stray = [(r.query_id, r.method) for r in new if (r.query_id, r.method) not in self.expected]
        if stray:
            raise DataFormatError(f"planner {self.planner.name!r} returned {stray[0]}, which its "
                                  "expected() did not announce.", path=self.log.path,
                                  fix="this is a bug in the planner: announce every method")
        n = self.log.append(new)
        self.planned += n
        return n

    def finish(self) -> LogSummary:
        """Check that every announced record is there, order the file, summarise."""
        counts: dict[str, Counter[str]] = {}
        recon: Counter[str] = Counter()
        for key in self.expected:
            rec = self.log.get(key)
            if rec is None:
                raise DataFormatError(f"planner {self.planner.name!r} made no record for {key}.",
                                      path=self.log.path,
                                      fix="this is a bug in the planner: plan_batch must return every "
                                          "method it announces")
            counts.setdefault(rec.method, Counter())[str(rec.status)] += 1
            if rec.extra.get("reconsidered"):
                recon[rec.method] += 1
        self.log.compact(list(self.expected))
        n = len(self.queries)
        return LogSummary(n, n - len(self.todo), self.planned, {m: dict(c) for m, c in counts.items()},
                          dict(recon), self.stats)


def plan_into_log(planner: BatchPlanner, queries: Iterable[PlanningQuery], log: PredictionLog, *,
                  drop_unlisted: bool = False, progress: bool = True,
                  on_batch: Callable[[int], None] | None = None) -> LogSummary:
    """Reconcile ``log`` with ``planner``'s current hashes and plan what is missing or stale.

    Records whose producer hash is current are kept; stale ones are dropped and replanned;
    ``drop_unlisted`` also drops records of keys not expected (a pipeline stage, whose file
    must hold exactly its config's records). Each batch is appended with one fsync, so a
    killed run loses at most the batch in flight. ``on_batch(n_done)`` is called after each.
    A record the planner returns for a key it did not announce is a bug and is refused.
    """
    from tqdm import tqdm

    fill = LogFill(planner, queries, log, drop_unlisted=drop_unlisted)
    done = 0
    with tqdm(total=len(fill.todo), desc=planner.name, unit="query", disable=not progress) as bar:
        for chunk in fill.chunks():
            fill.accept(planner.plan_batch(chunk))
            done += len(chunk)
            bar.update(len(chunk))
            if on_batch is not None:
                on_batch(done)
    return fill.finish()
