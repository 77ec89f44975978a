"""Block-level split and frame subsampling (paper, Sec. "Dataset")."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ingest.subsample import frame_similarity, subsample_frames
from scenes.errors import DataFormatError
from scenes.frames import PlanningQuery, make_query_id
from scenes.images import write_rgb
from scenes.split import assign_query_splits, block_split, make_blocks


def _ids(n: int) -> list[str]:
    return [f"f{i:04d}" for i in range(n)]


def _assert_blocks_intact(ids: list[str], split: dict[str, str], block_size: int) -> None:
    assert set(split) == set(ids)  # every frame in exactly one partition (dict keys)
    assert set(split.values()) <= {"train", "val", "test"}
    for block in make_blocks(ids, block_size):
        assert len({split[f] for f in block}) == 1, f"block {block[0]}.. split across partitions"


# ------------------------------------------------------------------ block split


@pytest.mark.parametrize(("n", "n_test", "n_train"), [(99, 30, 69), (94, 50, 44)])
def test_paper_counts(n: int, n_test: int, n_train: int) -> None:
    ids = _ids(n)
    for seed in range(5):
        split = block_split(ids, n_test=n_test, seed=seed)
        counts = Counter(split.values())
        assert counts["test"] == n_test and counts["train"] == n_train
        _assert_blocks_intact(ids, split, 10)


def test_deterministic_by_seed_and_seed_matters() -> None:
    ids = _ids(99)
    a = block_split(ids, n_test=30, seed=3)
    assert a == block_split(ids, n_test=30, seed=3)
    others = [block_split(ids, n_test=30, seed=s) for s in range(10)]
    assert len({tuple(sorted(o.items())) for o in others}) > 1


def test_test_fraction_and_validation() -> None:
    ids = _ids(200)
    split = block_split(ids, test_fraction=0.25, val_fraction=0.1, seed=1)
    counts = Counter(split.values())
    assert counts == {"test": 50, "val": 20, "train": 130}
    _assert_blocks_intact(ids, split, 10)


def test_closest_reachable_count() -> None:
    ids = _ids(40)  # 4 blocks of 10: 23 is not reachable, 20 is the closest
    assert Counter(block_split(ids, n_test=23).values())["test"] == 20
    # a tie (5 is as far from 0 as from 10) prefers the non-empty test set
    assert Counter(block_split(ids, n_test=5).values())["test"] == 10
    assert set(block_split(ids, n_test=0).values()) == {"train"}
    assert set(block_split(ids, n_test=40).values()) == {"test"}


def test_uniform_over_block_subsets() -> None:
    """Each of the C(5, 2) = 10 ways to pick 2 of 5 equal blocks appears, roughly equally."""
    ids = _ids(50)
    seen = Counter(
        tuple(sorted({i // 10 for i, f in enumerate(ids) if s[f] == "test"}))
        for s in (block_split(ids, n_test=20, seed=seed) for seed in range(400))
    )
    assert len(seen) == 10
    assert min(seen.values()) >= 20  # expectation 40 each


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 130), block_size=st.integers(1, 15), frac=st.floats(0, 1),
       val=st.floats(0, 0.5), seed=st.integers(0, 2**32 - 1))
def test_split_invariants(n: int, block_size: int, frac: float, val: float, seed: int) -> None:
    ids = _ids(n)
    split = block_split(ids, test_fraction=frac, block_size=block_size, seed=seed,
                        val_fraction=val)
    _assert_blocks_intact(ids, split, block_size)
    n_test = Counter(split.values())["test"]
    assert abs(n_test - round(frac * n)) <= block_size  # within one block of the target


@pytest.mark.parametrize(("kwargs", "match"), [
    ({}, "exactly one of n_test or test_fraction"),
    ({"n_test": 3, "test_fraction": 0.2}, "exactly one"),
    ({"n_test": 200}, "n_test must be an integer in 0..99"),
    ({"n_test": -1}, "n_test"),
    ({"test_fraction": 1.5}, "test_fraction"),
    ({"n_test": 30, "block_size": 0}, "block_size"),
    ({"n_test": 30, "val_fraction": 1.0}, "val_fraction"),
])
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(DataFormatError, match=match):
        block_split(_ids(99), **kwargs)


def test_duplicate_frame_ids_rejected() -> None:
    with pytest.raises(DataFormatError, match="'f0001' appears twice"):
        block_split(["f0000", "f0001", "f0001"], n_test=1)


def test_query_splits_follow_their_frame() -> None:
    ids = _ids(30)
    split = block_split(ids, n_test=10, seed=0)
    queries = [
        PlanningQuery(make_query_id("D1", f, k), "D1", f, k, np.array([1.0, 2.0]),
                      np.array([30.0, 40.0]))
        for f in ids for k in range(1, 6)
    ]
    out = assign_query_splits(queries, split)
    assert [q.query_id for q in out] == [q.query_id for q in queries]
    by_frame: dict[str, set[str]] = {}
    for q in out:
        by_frame.setdefault(q.frame_id, set()).add(q.split)
    assert all(len(s) == 1 and s == {split[f]} for f, s in by_frame.items())
    assert Counter(q.split for q in out)["test"] == 50  # 10 frames x 5 PathGuides
    with pytest.raises(DataFormatError, match="has no split"):
        assign_query_splits(queries, {ids[0]: "train"})


# ------------------------------------------------------------------ subsampling


def _flyover(n: int, step_px: float, seed: int = 0) -> list[np.ndarray]:
    """Frames of a camera sliding over a textured world by ``step_px`` per frame."""
    rng = np.random.default_rng(seed)
    world = cv2.GaussianBlur(rng.random((200, 200 + int(step_px * n) + 10)).astype(np.float32),
                             (0, 0), 3)
    world = (255 * (world - world.min()) / np.ptp(world)).astype(np.uint8)
    frames = []
    for i in range(n):
        x0 = int(round(i * step_px))
        grey = world[20:140, x0:x0 + 160]
        frames.append(np.repeat(grey[..., None], 3, axis=2))
    return frames


def test_identical_frames_keep_only_the_first_unless_max_gap() -> None:
    frame = _flyover(1, 0)[0]
    ids = _ids(12)
    assert subsample_frames([frame] * 12, ids) == [ids[0]]
    assert subsample_frames([frame] * 12, ids, max_gap=5) == [ids[0], ids[5], ids[10]]


@pytest.mark.parametrize("method", ["similarity", "overlap"])
def test_moving_camera_keeps_ordered_subsequence(method: str) -> None:
    frames = _flyover(40, 2.0)
    ids = _ids(40)
    kept = subsample_frames(frames, ids, method=method)
    assert kept[0] == ids[0]
    assert kept == [f for f in ids if f in set(kept)]  # temporal order preserved
    assert 2 <= len(kept) < 40                          # distinct frames only
    idx = [ids.index(f) for f in kept]
    # every kept frame is distinct from the previous kept one, and the frame before it was not
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        thr = 0.8 if method == "similarity" else 0.7
        assert frame_similarity(frames[a], frames[b], method=method) < thr
        if b - 1 > a:
            assert frame_similarity(frames[a], frames[b - 1], method=method) >= thr


def test_overlap_score_follows_the_shift() -> None:
    frames = _flyover(2, 40.0)  # 40 px shift of a 160 px wide frame -> 75 % overlap
    assert frame_similarity(frames[0], frames[1], method="overlap") == pytest.approx(0.75, abs=0.03)
    assert frame_similarity(frames[0], frames[0], method="overlap") == pytest.approx(1.0, abs=1e-6)
    assert frame_similarity(frames[0], frames[0]) == pytest.approx(1.0, abs=1e-6)


def test_min_gap_and_max_gap() -> None:
    frames = _flyover(30, 6.0)
    ids = _ids(30)
    idx = [ids.index(f) for f in subsample_frames(frames, ids, threshold=1.01, min_gap=3)]
    assert idx == list(range(0, 30, 3))  # threshold above 1: every eligible frame is kept
    idx = [ids.index(f) for f in subsample_frames(frames, ids, threshold=-1.0, max_gap=7)]
    assert idx == [0, 7, 14, 21, 28]     # threshold below -1: only max_gap keeps frames


def test_paths_mapping_and_loader_agree(tmp_path: Path) -> None:
    frames = _flyover(15, 3.0)
    ids = _ids(15)
    paths = [write_rgb(tmp_path / f"{f}.png", im) for f, im in zip(ids, frames, strict=True)]
    expected = subsample_frames(frames, ids)
    assert subsample_frames(paths, ids) == expected
    assert subsample_frames(dict(zip(ids, frames, strict=True)), ids) == expected
    assert subsample_frames(lambda f: frames[ids.index(f)], ids) == expected
    assert subsample_frames([], []) == []


def test_subsample_bad_input() -> None:
    frames = _flyover(3, 1.0)
    with pytest.raises(DataFormatError, match="3 images for 4 frame ids"):
        subsample_frames(frames, _ids(4))
    with pytest.raises(DataFormatError, match="method"):
        subsample_frames(frames, _ids(3), method="sift")  # type: ignore[arg-type]
    with pytest.raises(DataFormatError, match="no image for frame"):
        subsample_frames({"f0000": frames[0]}, _ids(3))
    with pytest.raises(DataFormatError, match="max_gap"):
        subsample_frames(frames, _ids(3), min_gap=3, max_gap=2)
