"""The paper's block-level train/val/test split.

Paper, Sec. "Dataset": consecutive UAV frames are very similar, so each sequence is
subsampled to visually distinct frames (:mod:`ingest.subsample`); the kept frames are
grouped into blocks of 10 consecutive frames and partitioned at block level, so all five PathGuides of a frame, and its
near-duplicate neighbours, share one partition (:func:`block_split`,
:func:`assign_query_splits`). D1: 99 frames -> 69 train / 30 test; D2: 94 -> 44 / 50.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from scenes.errors import DataFormatError
from scenes.frames import PlanningQuery

__all__ = ["assign_query_splits", "block_split", "make_blocks"]

# ------------------------------------------------------------------------ block split


def make_blocks(frame_ids: Sequence[str], block_size: int = 10) -> list[list[str]]:
    """Consecutive runs of ``block_size`` frame ids (in the given order); the last may be shorter."""
    if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
        raise DataFormatError(f"block_size must be a positive integer, got {block_size!r}.")
    ids = list(frame_ids)
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise DataFormatError(f"frame id {dup!r} appears twice; frame ids must be unique.")
    return [ids[i:i + block_size] for i in range(0, len(ids), block_size)]


def _pick_blocks(sizes: Sequence[int], candidates: Sequence[int], target: int,
                 rng: np.random.Generator) -> list[int]:
    """Indices (into ``sizes``) of a subset of ``candidates`` whose total is closest to ``target``.

    The candidates are full blocks of one size ``b`` plus at most one shorter block
    (:func:`make_blocks` yields nothing else), so every reachable total ``k * b`` or
    ``k * b + r`` has exactly one composition (k full blocks, with or without the short
    one). The composition closest to ``target`` wins (a tie prefers the larger total, so
    a small positive target never yields an empty partition) and its k full blocks are
    drawn uniformly with ``rng``, i.e. uniformly among all subsets reaching that total.
    """
    cand = list(candidates)
    if not cand:
        return []
    full_size = max(sizes[c] for c in cand)
    full = [c for c in cand if sizes[c] == full_size]
    short = [c for c in cand if sizes[c] != full_size]
    if len(short) > 1:  # not produced by make_blocks
        raise DataFormatError(f"blocks of more than two sizes: {sorted({sizes[c] for c in cand})}.")
    r = sizes[short[0]] if short else 0
    options = [(k * full_size + extra, k, extra > 0)
               for k in range(len(full) + 1) for extra in ({0, r} if short else {0})]
    _total, k, with_short = min(options, key=lambda o: (abs(o[0] - target), -o[0]))
    chosen = [full[i] for i in rng.choice(len(full), size=k, replace=False)] if k else []
    return sorted(chosen + (short if with_short else []))


def block_split(
    frame_ids: Sequence[str],
    *,
    n_test: int | None = None,
    test_fraction: float | None = None,
    block_size: int = 10,
    seed: int = 0,
    val_fraction: float = 0.0,
) -> dict[str, str]:
    """Block-level partition of frames into "train" / "val" / "test" (paper, Sec. "Dataset").

    Consecutive frames (in the order given, normally the flight order) are grouped into
    blocks of ``block_size`` (the last block may be shorter) and whole blocks are assigned
    to partitions, so temporally adjacent near-duplicates never straddle train and test.

    Test size: exactly one of ``n_test`` (frames) or ``test_fraction`` (of all frames,
    rounded to the nearest frame) sets the target. The test blocks are the subset of
    blocks whose frame total is closest to the target (ties: the larger total), drawn
    uniformly among all subsets reaching that total with ``numpy.random.default_rng(seed)``.
    With 10-frame blocks and one short last block this hits the target exactly whenever
    it is reachable: D1 (99 frames, n_test=30) -> 69 / 30, D2 (94 frames, n_test=50)
    -> 44 / 50. ``val_fraction`` (of all frames, default 0) then takes the validation
    blocks from the remaining ones by the same rule; the rest is "train".

    Returns:
        frame id -> "train" | "val" | "test", for every id in ``frame_ids``.
    """
    blocks = make_blocks(frame_ids, block_size)
    n = sum(len(b) for b in blocks)
    if (n_test is None) == (test_fraction is None):
        raise DataFormatError("give exactly one of n_test or test_fraction.")
    if test_fraction is not None:
        if not 0.0 <= test_fraction <= 1.0:
            raise DataFormatError(f"test_fraction must lie in [0, 1], got {test_fraction}.")
        n_test = int(round(test_fraction * n))
    assert n_test is not None
    if isinstance(n_test, bool) or int(n_test) != n_test or not 0 <= n_test <= n:
        raise DataFormatError(f"n_test must be an integer in 0..{n} (the number of frames), "
                              f"got {n_test!r}.")
    if not 0.0 <= val_fraction < 1.0:
        raise DataFormatError(f"val_fraction must lie in [0, 1), got {val_fraction}.")
    rng = np.random.default_rng(seed)
    sizes = [len(b) for b in blocks]
    test = set(_pick_blocks(sizes, range(len(blocks)), int(n_test), rng))
    rest = [i for i in range(len(blocks)) if i not in test]
    n_val = int(round(val_fraction * n))
    val = set(_pick_blocks(sizes, rest, n_val, rng)) if n_val > 0 and rest else set()
    out: dict[str, str] = {}
    for i, block in enumerate(blocks):
        part = "test" if i in test else "val" if i in val else "train"
        for fid in block:
            out[fid] = part
    return out


def assign_query_splits(queries: Iterable[PlanningQuery],
                        split_of_frame: Mapping[str, str]) -> list[PlanningQuery]:
    """Copies of ``queries`` with ``split`` set from their frame's partition.

    Every PathGuide of a frame gets that frame's split, so the five trajectories of one
    frame always share a partition. A query whose frame has no split raises.
    """
    out = []
    for q in queries:
        if q.frame_id not in split_of_frame:
            raise DataFormatError(f"query {q.query_id}: frame {q.frame_id!r} has no split.",
                                  fix="split the flight's frames (block_split) before its queries")
        out.append(dataclasses.replace(q, split=split_of_frame[q.frame_id]))
    return out
