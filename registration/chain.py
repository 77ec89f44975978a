"""Sequence registration: consecutive pairs, bridges, keyframe links, chains and drift.

A flight's frames are registered pairwise into a graph whose nodes are frames and
whose edges are accepted registrations (``ok``, and ``weak`` when
``SequenceConfig.accept_weak``):

* ``consecutive``: (t, t+1) for every t;
* ``bridge``: when (t, t+1) fails, (t, t+2), (t, t+3), ... up to ``max_bridge`` frames
  ahead, the first that registers (a corrupt or blurred frame is stepped over);
* ``keyframe``: drift control -- while a later frame still overlaps the current
  keyframe by ``keyframe_min_overlap`` (predicted through the chain), it is registered
  directly against the keyframe, with the chained estimate as the guide for matching;
  a direct estimate that disagrees with the chain by more than
  ``keyframe_max_disagreement_px`` is rejected as an outlier (and reported);
* ``skip2``: (t, t+2) registered *without* a prior, for an independent
  cycle-consistency check ``H_{t,t+1} H_{t+1,t+2}`` vs ``H_{t,t+2}`` (in px of frame t
  over the overlap), the per-chain drift estimate.

A *chain* is a connected component of the graph; where no edge crosses between two
frames the sequence is cut and the *gap* is reported with the failure reasons. The
homography between two frames of a chain composes the edges along the path with the
fewest hops (weak edges count as ``WEAK_EDGE_COST`` hops), so direct keyframe links
are preferred over long consecutive chains.

Convention: every matrix is ``H_ref_from_cur`` (:mod:`registration.geometry`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from registration.config import RegistrationConfig, SequenceConfig
from registration.features import PreparedFrame, prepare
from registration.geometry import (
    compose,
    corner_error_px,
    cycle_error_overlap_px,
    overlap_fraction,
)
from registration.motion import Attitude, pair_model
from registration.pairwise import RegistrationResult, failed, register_prepared
from registration.quality import PairStatus
from scenes.errors import ToolkitError

LINK_KINDS = ("consecutive", "bridge", "keyframe", "skip2")
WEAK_EDGE_COST = 4.0

ImageLoader = Callable[[str], NDArray[np.uint8]]
MaskLoader = Callable[[str], "NDArray[np.uint8] | None"]


@dataclass(frozen=True)
class Link:
    """One attempted registration ``cur -> ref`` of the sequence (usable or not)."""

    ref: str
    cur: str
    kind: str
    result: RegistrationResult
    config_hash: str = ""

    @property
    def key(self) -> str:
        return link_key(self.ref, self.cur, self.kind)

    def to_json(self) -> dict[str, Any]:
        return {"ref_frame": self.ref, "cur_frame": self.cur, "kind": self.kind,
                "config_hash": self.config_hash, **self.result.to_json()}

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> Link:
        return cls(str(obj["ref_frame"]), str(obj["cur_frame"]), str(obj.get("kind", "consecutive")),
                   RegistrationResult.from_json(obj), str(obj.get("config_hash", "")))


def link_key(ref: str, cur: str, kind: str) -> str:
    return f"{kind}:{ref}->{cur}"


@dataclass(frozen=True)
class Gap:
    """A cut: no accepted registration connects frame ``before`` to frame ``after``."""

    before: str
    after: str
    reason: str


@dataclass(frozen=True)
class ChainInfo:
    """One chain (connected run of frames) and its drift estimate.

    Attributes:
        frames: frame ids in sequence order.
        cycle_errors_px: per triple (t, t+1, t+2) with an independent (t, t+2)
            registration: the cycle-consistency error, px of frame t over the overlap.
        keyframe_disagreement_px: per accepted keyframe link: mean corner distance
            between the direct and the chained estimate (px of the keyframe).
    """

    index: int
    frames: tuple[str, ...]
    cycle_errors_px: tuple[float, ...] = ()
    keyframe_disagreement_px: tuple[float, ...] = ()

    @property
    def drift_px(self) -> float | None:
        """Median cycle-consistency error of the chain (None when none was measured)."""
        vals = [v for v in self.cycle_errors_px if np.isfinite(v)]
        return float(np.median(vals)) if vals else None

    def to_json(self) -> dict[str, Any]:
        cyc = [round(v, 4) for v in self.cycle_errors_px if np.isfinite(v)]
        kd = [round(v, 4) for v in self.keyframe_disagreement_px]
        return {"index": self.index, "frames": list(self.frames), "n_frames": len(self.frames),
                "drift_cycle_median_px": None if not cyc else float(np.median(cyc)),
                "drift_cycle_max_px": None if not cyc else float(np.max(cyc)),
                "cycle_errors_px": cyc, "keyframe_disagreement_px": kd}


@dataclass(frozen=True)
class Chained:
    """A homography between two frames of one chain, composed along a path.

    Attributes:
        H_ref_from_cur: (3, 3) float64, frame ``cur`` px -> frame ``ref`` px.
        path: frame ids visited from ``ref`` to ``cur``.
        kinds: the link kind of every hop.
        worst_status: ``ok`` if every hop is ok, else ``weak``.
        rmse_sum_px: sum of the hops' inlier RMSEs (a rough error budget, px).
    """

    ref: str
    cur: str
    H_ref_from_cur: NDArray[np.float64]
    path: tuple[str, ...]
    kinds: tuple[str, ...]
    worst_status: PairStatus
    rmse_sum_px: float

    @property
    def hops(self) -> int:
        return len(self.path) - 1


@dataclass(frozen=True)
class SequenceRegistration:
    """All registrations of a sequence, its chains and gaps.

    Attributes:
        frame_ids: the sequence order.
        frame_sizes: frame id -> (width, height) of the frames that could be read.
        links: every attempted registration (usable or not), in the order attempted.
        chains: connected runs of frames; ``chain_of`` maps a frame to its chain.
        gaps: where the sequence is cut, with the reasons.
        skipped: links not registered because the chain made them redundant, by reason.
    """

    frame_ids: tuple[str, ...]
    frame_sizes: dict[str, tuple[int, int]]
    links: tuple[Link, ...]
    chains: tuple[ChainInfo, ...]
    gaps: tuple[Gap, ...]
    config_hash: str = ""
    meta: dict[str, Any] = field(default_factory=dict, compare=False)
    skipped: dict[str, int] = field(default_factory=dict)

    def chain_of(self, frame_id: str) -> ChainInfo | None:
        for c in self.chains:
            if frame_id in c.frames:
                return c
        return None

    def consecutive(self) -> list[Link]:
        return [lk for lk in self.links if lk.kind == "consecutive"]

    def edges(self, accept_weak: bool = True) -> list[Link]:
        out = []
        for lk in self.links:
            st = lk.result.status
            if st == PairStatus.OK or (accept_weak and st == PairStatus.WEAK):
                if lk.kind == "keyframe" and lk.result.details.get("keyframe_rejected"):
                    continue
                out.append(lk)
        return out

    def homographies_from(self, ref: str, *, accept_weak: bool = True,
                          frames: Iterable[str] | None = None) -> dict[str, Chained]:
        """Homographies ``H_ref_from_cur`` from every frame of ``ref``'s chain into ``ref``.

        Dijkstra over the link graph (edge cost 1, weak ``WEAK_EDGE_COST``), composing
        the edges along the cheapest path. ``frames`` restricts the graph (e.g. to
        frames at or after ``ref``). ``ref`` itself maps with the identity (0 hops).
        """
        import heapq

        allowed = set(frames) if frames is not None else None
        adj: dict[str, list[tuple[str, float, NDArray[np.float64], Link]]] = {}
        for lk in self.edges(accept_weak):
            if allowed is not None and (lk.ref not in allowed or lk.cur not in allowed):
                continue
            cost = 1.0 if lk.result.status == PairStatus.OK else WEAK_EDGE_COST
            # from node a, reach b; store H_a_from_b
            adj.setdefault(lk.ref, []).append((lk.cur, cost, lk.result.H_ref_from_cur, lk))
            adj.setdefault(lk.cur, []).append((lk.ref, cost, lk.result.H_cur_from_ref, lk))
        out: dict[str, Chained] = {ref: Chained(ref, ref, np.eye(3), (ref,), (), PairStatus.OK, 0.0)}
        dist = {ref: 0.0}
        heap: list[tuple[float, int, str]] = [(0.0, 0, ref)]
        counter = 1
        while heap:
            d, _, node = heapq.heappop(heap)
            if d > dist.get(node, np.inf):
                continue
            base = out[node]
            for nxt, cost, H_node_from_nxt, lk in adj.get(node, []):
                nd = d + cost
                if nd < dist.get(nxt, np.inf) - 1e-12:
                    dist[nxt] = nd
                    worst = base.worst_status if lk.result.status == PairStatus.OK else PairStatus.WEAK
                    rmse = lk.result.rmse_px if np.isfinite(lk.result.rmse_px) else 0.0
                    out[nxt] = Chained(ref, nxt, compose(base.H_ref_from_cur, H_node_from_nxt),
                                       (*base.path, nxt), (*base.kinds, lk.kind), worst,
                                       base.rmse_sum_px + rmse)
                    heapq.heappush(heap, (nd, counter, nxt))
                    counter += 1
        return out

    def H_between(self, ref: str, cur: str, *, accept_weak: bool = True) -> Chained | None:
        """The chained ``H_ref_from_cur`` between two frames, or None when they are in different chains."""
        return self.homographies_from(ref, accept_weak=accept_weak).get(cur)

    def to_json(self) -> dict[str, Any]:
        """The ``homographies.json`` document (see :func:`registration.io.write_registration`)."""
        return {
            "version": 1,
            "convention": "H_ref_from_cur maps pixel (x, y) of frame cur_frame (the later frame) into "
                          "frame ref_frame (the earlier frame); column vectors [x, y, 1]; x right, y down, "
                          "centre of the top-left pixel at (0, 0). Failed pairs have H_ref_from_cur null.",
            "config_hash": self.config_hash,
            "frames": [{"frame_id": f, "size": list(self.frame_sizes[f]) if f in self.frame_sizes else None}
                       for f in self.frame_ids],
            "pairs": [lk.to_json() for lk in self.links if lk.kind == "consecutive"],
            "links": [lk.to_json() for lk in self.links if lk.kind != "consecutive"],
            "chains": [c.to_json() for c in self.chains],
            "gaps": [{"before": g.before, "after": g.after, "reason": g.reason} for g in self.gaps],
            "summary": summary(self),
            **({"meta": self.meta} if self.meta else {}),
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> SequenceRegistration:
        frames = obj["frames"]
        ids = tuple(str(f["frame_id"]) for f in frames)
        sizes = {str(f["frame_id"]): (int(f["size"][0]), int(f["size"][1])) for f in frames if f.get("size")}
        links = tuple(Link.from_json(o) for o in [*obj.get("pairs", []), *obj.get("links", [])])
        chains = tuple(ChainInfo(int(c["index"]), tuple(c["frames"]), tuple(c.get("cycle_errors_px", [])),
                                 tuple(c.get("keyframe_disagreement_px", []))) for c in obj.get("chains", []))
        gaps = tuple(Gap(g["before"], g["after"], g["reason"]) for g in obj.get("gaps", []))
        skipped = {str(k): int(v) for k, v in ((obj.get("summary") or {}).get("skipped_links") or {}).items()}
        return cls(ids, sizes, links, chains, gaps, str(obj.get("config_hash", "")), dict(obj.get("meta") or {}),
                   skipped)


def summary(reg: SequenceRegistration) -> dict[str, Any]:
    cons = reg.consecutive()
    counts = {str(s): sum(1 for lk in cons if lk.result.status == s) for s in PairStatus}
    drifts = [c.drift_px for c in reg.chains if c.drift_px is not None]
    return {"n_frames": len(reg.frame_ids), "n_pairs": len(cons), "pair_status": counts,
            "n_links": len(reg.links), "n_chains": len(reg.chains), "n_gaps": len(reg.gaps),
            "longest_chain": max((len(c.frames) for c in reg.chains), default=0),
            "drift_cycle_median_px": float(np.median(drifts)) if drifts else None,
            "skipped_links": dict(reg.skipped)}


# ------------------------------------------------------------------------- building

class _Frames:
    """The prepared frames of the sequence that links still need, with read-ahead.

    Worker threads decode, convert and feature-detect the next ``prefetch`` frames
    while the main thread matches the current pairs (OpenCV and torch release the GIL,
    so on two cores they overlap). A frame that cannot be read is remembered as its
    error; frames no link can touch any more are dropped (:meth:`release_before`).
    """

    def __init__(self, ids: tuple[str, ...], load: ImageLoader, mask: MaskLoader | None,
                 size: Callable[[str], tuple[int, int]] | None, pair: RegistrationConfig, prefetch: int,
                 workers: int = 1) -> None:
        self._ids, self._load, self._mask, self._size, self._pair = ids, load, mask, size, pair
        self._prefetch = prefetch
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="udav-frames") if prefetch > 0 else None
        self._items: dict[int, Future[PreparedFrame | str] | PreparedFrame | str] = {}
        self._floor = 0
        #: keypoints detected ahead per frame: the match subset while pairs register on it,
        #: the full budget once one needed more (the rest is then detected on demand)
        self.budget: int | None = pair.match_subset or None
        self.sizes: dict[str, tuple[int, int]] = {}
        self.loaded = 0

    def _prepare(self, i: int) -> PreparedFrame | str:
        fid = self._ids[i]
        try:
            img: Any = self._load(fid)
            self.sizes[fid] = (int(img.shape[1]), int(img.shape[0]))
            mask = self._mask(fid) if self._mask else None
        except (ToolkitError, OSError, ValueError) as err:
            return f"cannot read frame {fid}: {err}"
        self.loaded += 1
        prep = prepare(img, mask, self._pair, name=f"frame {fid}", mask_name=f"mask of frame {fid}")
        if isinstance(prep, PreparedFrame) and prep.texture_std >= self._pair.min_texture_std:
            prep.features(self._pair, limit=self.budget)  # detected here, in the worker,
            _ = prep.contrast  # and the contrast that every link of the frame reads
        return prep

    def get(self, i: int) -> PreparedFrame | str:
        if i not in self._items:
            self._items[i] = self._pool.submit(self._prepare, i) if self._pool else self._prepare(i)
        if self._pool is not None:
            for k in range(i + 1, min(i + 1 + self._prefetch, len(self._ids))):
                if k not in self._items and k >= self._floor:
                    self._items[k] = self._pool.submit(self._prepare, k)
        item = self._items[i]
        if isinstance(item, Future):
            item = item.result()
            self._items[i] = item
        return item

    def size(self, i: int) -> tuple[int, int] | None:
        fid = self._ids[i]
        if fid not in self.sizes:
            if self._size is not None:
                try:
                    self.sizes[fid] = self._size(fid)
                except (ToolkitError, OSError, ValueError):
                    return None
            else:
                self.get(i)
        return self.sizes.get(fid)

    def release_before(self, i: int) -> None:
        self._floor = max(self._floor, i)
        for k in [k for k in self._items if k < i]:
            item = self._items.pop(k)
            if isinstance(item, Future):
                item.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


class SequenceRegistrar:
    """The one-pass registration of a sequence (:func:`register_sequence`) as a small object.

    Drive it as ``step(1)``, ``step(2)``, ... ``step(n - 1)`` (frame ``j`` has arrived),
    then :meth:`flush`, :meth:`close` and :meth:`result`. ``step(j)`` runs four phases,
    each of which can be called on its own:

    1. :meth:`link_consecutive` registers (j-1, j) and :meth:`link_bridges` the bridges
       over earlier failed pairs that end at j;
    2. :meth:`link_keyframe` registers j directly against the keyframe (drift control);
    3. :meth:`check_cycle` makes the (j-2, j) cycle check now, or defers it until no
       keyframe link can span the triple any more (:meth:`resolve`);
    4. :meth:`release` drops the prepared frames that no later link can touch.

    Frames are addressed by their index in ``ids``; every matrix is ``H_ref_from_cur``
    (3, 3) float64 in full-resolution px, ``ref`` the earlier frame.

    Attributes:
        cfg: the :class:`SequenceConfig`; ``chash`` its hash, stored in every new link.
        ids: the frame ids in time order; ``pos`` maps an id back to its index.
        frames: the prepared frames with read-ahead (:class:`_Frames`).
        links: link key -> every :class:`Link` attempted so far, in the order attempted.
        into: later frame index -> its usable edges ``(earlier index, cost, H_earlier_from_later)``
            (cost 1, weak ``WEAK_EDGE_COST``; keyframe links rejected as outliers are removed).
        skipped: reason -> number of links not registered because the chain made them redundant.
        linked_to: frame index -> the later frame its consecutive or bridge link reaches.
        failed_at: indices i whose (i, i+1) failed and is not bridged yet.
        disagreements: keyframe id -> per accepted keyframe link, the mean corner distance
            between the direct and the chained estimate (px of the keyframe).
        spans: accepted keyframe links as ``(keyframe index, j)``.
        pending: triples t whose (t, t+2) check waits for a spanning keyframe link.
        key: index of the current keyframe.
        last_linked: the last frame linked directly to the keyframe (the keyframe's
            neighbour right after a new keyframe starts).
        consistent: whether that link agreed with the chain within ``keyframe_consistent_px``.
    """

    def __init__(self, frame_ids: Iterable[str], load: ImageLoader, *, config: SequenceConfig | None = None,
                 mask: MaskLoader | None = None, cache: Mapping[str, Link] | None = None,
                 on_link: Callable[[Link], None] | None = None,
                 attitude: Callable[[str], Attitude | None] | None = None,
                 size: Callable[[str], tuple[int, int]] | None = None) -> None:
        """The arguments are :func:`register_sequence`'s; starts the read-ahead workers."""
        self.cfg = config or SequenceConfig()
        self.chash = self.cfg.hash
        self.ids = tuple(frame_ids)
        self.n = len(self.ids)
        self.frames = _Frames(self.ids, load, mask, size, self.cfg.pair, self.cfg.prefetch, self.cfg.workers)
        self.cache: Mapping[str, Link] = cache or {}
        self.on_link = on_link
        self.attitude = attitude
        self.sizes_known = size is not None
        self.pos = {f: k for k, f in enumerate(self.ids)}
        self.links: dict[str, Link] = {}
        self.into: dict[int, list[tuple[int, float, NDArray[np.float64]]]] = {}
        self.skipped: dict[str, int] = {}
        self.linked_to: dict[int, int] = {}
        self.failed_at: set[int] = set()
        self.disagreements: dict[str, list[float]] = {}
        self.spans: list[tuple[int, int]] = []
        self.pending: list[int] = []
        self.key, self.last_linked, self.consistent = 0, 0, False

    # ------------------------------------------------------------ links and the graph

    def usable(self, r: RegistrationResult) -> bool:
        """Whether a result may be an edge of the graph (``ok``, or ``weak`` with ``accept_weak``)."""
        return r.status == PairStatus.OK or (self.cfg.accept_weak and r.status == PairStatus.WEAK)

    def pair_config(self, i: int, j: int) -> tuple[RegistrationConfig, str | None]:
        """The pair settings of (i, j): ``cfg.pair`` with the motion model chosen from the two
        frames' attitudes (``auto_motion_model``), and why that model (None: not chosen)."""
        if not self.cfg.auto_motion_model or self.attitude is None:
            return self.cfg.pair, None
        model, why = pair_model(self.attitude(self.ids[i]), self.attitude(self.ids[j]),
                                self.cfg.attitude_tolerance_deg)
        return dataclasses.replace(self.cfg.pair, model=model), why

    def keep(self, lk: Link) -> Link:
        """Record a link, and add it to ``into`` when it is usable and not a rejected keyframe link."""
        self.links[lk.key] = lk
        if self.usable(lk.result) and not lk.result.details.get("keyframe_rejected"):
            i, j = self.pos[lk.ref], self.pos[lk.cur]
            cost = 1.0 if lk.result.status == PairStatus.OK else WEAK_EDGE_COST
            self.into.setdefault(j, []).append((i, cost, lk.result.H_ref_from_cur))
        return lk

    def link(self, i: int, j: int, kind: str, H_init: NDArray[np.float64] | None = None,
             H_guess: NDArray[np.float64] | None = None) -> Link:
        """The ``kind`` link of frame j into frame i: the one already made, else the cached one
        of this config hash, else a new registration (passed to ``on_link``).

        ``H_init`` (3, 3) is a prior ``H_i_from_j`` that matching is guided by (the chained
        estimate of a keyframe link); ``H_guess`` a motion guess tried first (the previous
        pair's, see :func:`registration.pairwise.register_prepared`). A frame that cannot be
        read makes the link fail with that reason.
        """
        key = link_key(self.ids[i], self.ids[j], kind)
        if key in self.links:
            return self.links[key]
        hit = self.cache.get(key)
        if hit is not None and hit.config_hash == self.chash:
            return self.keep(hit)
        a, b = self.frames.get(i), self.frames.get(j)
        if isinstance(a, str) or isinstance(b, str):
            res = failed(a if isinstance(a, str) else str(b), self.cfg.pair)
        else:
            pcfg, why = self.pair_config(i, j)
            res = register_prepared(a, b, pcfg, H_init=H_init, H_guess=H_guess)
            if why is not None:
                res = _with_details(res, {**res.details, "motion_model": why})
        lk = self.keep(Link(self.ids[i], self.ids[j], kind, res, self.chash))
        if self.on_link is not None:
            self.on_link(lk)
        return lk

    def chained(self, i_ref: int, i_cur: int) -> NDArray[np.float64] | None:
        """(3, 3) ``H_{i_ref <- i_cur}`` along the cheapest path of usable edges inside
        [i_ref, i_cur] (None: no such path)."""
        best: dict[int, tuple[float, NDArray[np.float64]]] = {i_ref: (0.0, np.eye(3))}
        for f in range(i_ref + 1, i_cur + 1):
            for i, cost, H in self.into.get(f, []):
                if i in best and (f not in best or best[i][0] + cost < best[f][0] - 1e-12):
                    best[f] = (best[i][0] + cost, compose(best[i][1], H))
        hit = best.get(i_cur)
        return None if hit is None else hit[1]

    def reject(self, lk: Link, why: str) -> None:
        """Mark a keyframe link as an outlier (``details["keyframe_rejected"]``) and take it out of ``into``."""
        self.links[lk.key] = Link(lk.ref, lk.cur, lk.kind,
                                  _with_details(lk.result, {**lk.result.details, "keyframe_rejected": why}),
                                  lk.config_hash)
        i, j = self.pos[lk.ref], self.pos[lk.cur]
        self.into[j] = [e for e in self.into.get(j, []) if not (e[0] == i and e[2] is lk.result.H_ref_from_cur)]

    def skip(self, why: str) -> None:
        """Count a link not registered because the chain made it redundant."""
        self.skipped[why] = self.skipped.get(why, 0) + 1

    # ------------------------------------------------------------ the phases of a step

    def step(self, j: int) -> None:
        """Frame ``j`` (1 <= j < n) has arrived: link it, check a cycle, release old frames."""
        self.link_consecutive(j)
        self.link_bridges(j)
        self.link_keyframe(j)
        self.check_cycle(j)
        self.release(j)

    def link_consecutive(self, j: int) -> Link:
        """Phase 1a: the consecutive link (j-1, j), guided by the previous pair's motion
        (``motion_prior``: constant velocity). Its outcome sets how many keypoints are
        detected ahead, and whether (j-1) waits for a bridge (``failed_at``)."""
        cfg = self.cfg
        prev = self.links.get(link_key(self.ids[j - 2], self.ids[j - 1], "consecutive")) if j >= 2 else None
        prior = prev.result.H_ref_from_cur if cfg.motion_prior and prev and self.usable(prev.result) else None
        lk = self.link(j - 1, j, "consecutive", H_guess=prior)
        if cfg.pair.match_subset and "subset_attempt" in lk.result.details:
            self.frames.budget = None  # this pair needed every keypoint: detect them all ahead
        elif cfg.pair.match_subset and lk.result.details.get("keypoints_matched"):
            self.frames.budget = cfg.pair.match_subset
        if self.usable(lk.result):
            self.linked_to[j - 1] = j
        else:
            self.failed_at.add(j - 1)
        return lk

    def link_bridges(self, j: int) -> None:
        """Phase 1b: a bridge (i, j) over every failed (i, i+1) with 2 <= j - i <= max_bridge + 1;
        a failure older than that is given up (the sequence is cut there)."""
        for i in sorted(self.failed_at):
            if j - i < 2:
                continue
            if j - i > self.cfg.max_bridge + 1:
                self.failed_at.discard(i)
                continue
            if self.usable(self.link(i, j, "bridge").result):
                self.linked_to[i] = j
                self.failed_at.discard(i)

    def link_keyframe(self, j: int) -> None:
        """Phase 2: drift control. While j still overlaps the keyframe by ``keyframe_min_overlap``
        (predicted through the chain) and lies within ``keyframe_max_gap`` frames of it, j is
        registered directly against it (every ``keyframe_stride``-th frame while the chain
        agrees); otherwise the previous frame becomes the keyframe."""
        cfg = self.cfg
        if not (cfg.keyframes and j >= 2 and j - self.key >= 2):
            return
        pred = self.chained(self.key, j)
        size_k, size_j = self.frames.size(self.key), self.frames.size(j)
        if (pred is None or size_k is None or size_j is None or j - self.key > cfg.keyframe_max_gap
                or overlap_fraction(pred, size_k, size_j) < cfg.keyframe_min_overlap):
            self.key = self.last_linked = j - 1  # the previous frame becomes the keyframe; j is its neighbour
        elif self.consistent and j - self.last_linked < cfg.keyframe_stride:
            self.skip("keyframe: the chain agreed with the last keyframe link (stride)")
        else:
            self.link_to_keyframe(j, pred, size_j)

    def link_to_keyframe(self, j: int, pred: NDArray[np.float64], size_j: tuple[int, int]) -> None:
        """Register j against the keyframe with the chained (3, 3) ``pred`` as the prior; a
        failed link, or one more than ``keyframe_max_disagreement_px`` (mean corner distance
        over frame j's ``size_j`` = (w, h)) from ``pred``, starts a new keyframe at j-1."""
        cfg = self.cfg
        kl = self.link(self.key, j, "keyframe", H_init=pred)
        if not self.usable(kl.result):
            self.key = self.last_linked = j - 1
            self.consistent = False
            return
        d = corner_error_px(kl.result.H_ref_from_cur, pred, *size_j)
        if d > cfg.keyframe_max_disagreement_px:
            self.reject(kl, f"direct estimate {d:.1f} px from the chained one > {cfg.keyframe_max_disagreement_px}")
            self.key = self.last_linked = j - 1
            self.consistent = False
        else:
            self.disagreements.setdefault(self.ids[self.key], []).append(d)
            self.spans.append((self.key, j))
            self.last_linked, self.consistent = j, d <= cfg.keyframe_consistent_px

    def check_cycle(self, j: int) -> None:
        """Phase 3: the (j-2, j) cycle check. With keyframes, only every ``cycle_check_every``-th
        triple is checked at once; the others wait in ``pending`` for a spanning keyframe link."""
        cfg = self.cfg
        if not (cfg.cycle_checks and j >= 2):
            return
        t = j - 2
        if not cfg.keyframes or t % cfg.cycle_check_every == 0:
            self.check_triple(t)
        else:
            self.pending.append(t)
        self.resolve(j)

    def check_triple(self, t: int) -> None:
        """Register (t, t+2) without a prior, when (t, t+1) and (t+1, t+2) are usable and their
        composition predicts an overlap of at least ``min_overlap_ok``."""
        ab = self.links.get(link_key(self.ids[t], self.ids[t + 1], "consecutive"))
        bc = self.links.get(link_key(self.ids[t + 1], self.ids[t + 2], "consecutive"))
        if not (ab and bc and ab.result.usable and bc.result.usable):
            return
        s_a, s_c = self.frames.size(t), self.frames.size(t + 2)
        pred = compose(ab.result.H_ref_from_cur, bc.result.H_ref_from_cur)
        if s_a is None or s_c is None or overlap_fraction(pred, s_a, s_c) < self.cfg.pair.quality.min_overlap_ok:
            return
        self.link(t, t + 2, "skip2")

    def resolve(self, upto: int | None) -> None:
        """Decide the pending triples that no later keyframe link can span any more (frame
        ``upto`` has arrived; None: the sequence has ended). A triple that an accepted keyframe
        link spans is skipped: that link is a loop check over more frames."""
        keep_pending = []
        for t in self.pending:
            if any(k <= t and t + 2 <= j for k, j in self.spans):
                self.skip("skip2: spanned by an accepted keyframe link (a loop check over more frames)")
            elif upto is None or t < self.key or upto >= t + 1 + self.cfg.keyframe_stride:
                self.check_triple(t)
            else:
                keep_pending.append(t)
        self.pending = keep_pending

    def release(self, j: int) -> None:
        """Phase 4: drop the prepared frames before the keyframe, the oldest bridge start
        and the pending triples (no later link touches them)."""
        floor = min([self.key, j - self.cfg.max_bridge - 1, *self.pending, *(t + 2 for t in self.pending)])
        self.frames.release_before(max(floor, 0))

    # ------------------------------------------------------------ the end of the pass

    def flush(self) -> None:
        """After the last frame: decide every triple still pending."""
        self.resolve(None)

    def close(self) -> None:
        """Stop the read-ahead workers."""
        self.frames.close()

    def cycle_errors(self, chain_frames: tuple[str, ...]) -> list[float]:
        """Per triple (t, t+1, t+2) with t in the chain and all three links usable: the
        cycle-consistency error ``H_{t,t+1} H_{t+1,t+2}`` vs ``H_{t,t+2}`` (px of frame t over the overlap)."""
        ids, links = self.ids, self.links
        cyc: list[float] = []
        for t in range(self.n - 2):
            if ids[t] not in chain_frames:
                continue
            ab = links.get(link_key(ids[t], ids[t + 1], "consecutive"))
            bc = links.get(link_key(ids[t + 1], ids[t + 2], "consecutive"))
            ac = links.get(link_key(ids[t], ids[t + 2], "skip2"))
            if ab and bc and ac and ab.result.usable and bc.result.usable and ac.result.usable:
                cyc.append(cycle_error_overlap_px(ab.result.H_ref_from_cur, bc.result.H_ref_from_cur,
                                                  ac.result.H_ref_from_cur, self.frames.sizes[ids[t]],
                                                  self.frames.sizes[ids[t + 2]]))
        return cyc

    def result(self) -> SequenceRegistration:
        """The :class:`SequenceRegistration` of the links so far: chains, gaps and drift."""
        all_links = list(self.links.values())
        edges = [lk for lk in all_links if self.usable(lk.result) and not lk.result.details.get("keyframe_rejected")]
        if self.sizes_known:  # cheap: every frame's size, for overlap figures downstream
            for k in range(self.n):
                self.frames.size(k)
        reg = _assemble(self.ids, self.frames.sizes, edges, all_links, self.chash, self.cfg.accept_weak)
        chains = tuple(ChainInfo(c.index, c.frames, tuple(self.cycle_errors(c.frames)),
                                 tuple(d for f in c.frames for d in self.disagreements.get(f, [])))
                       for c in reg.chains)
        return SequenceRegistration(self.ids, dict(self.frames.sizes), tuple(all_links), chains, reg.gaps,
                                    self.chash, skipped=dict(self.skipped))


def register_sequence(frame_ids: Iterable[str], load: ImageLoader, *, config: SequenceConfig | None = None,
                      mask: MaskLoader | None = None, cache: Mapping[str, Link] | None = None,
                      on_link: Callable[[Link], None] | None = None,
                      attitude: Callable[[str], Attitude | None] | None = None,
                      size: Callable[[str], tuple[int, int]] | None = None,
                      progress: bool = False) -> SequenceRegistration:
    """Register a sequence (see the module docstring) in one pass over the frames.

    When frame ``j`` arrives it is linked to ``j-1`` (and bridges over earlier failed
    pairs end at it), to the keyframe, and the (j-2, j) cycle check is made unless an
    accepted keyframe link already spans that triple (then only every
    ``cycle_check_every``-th triple is checked, as a drift sample). Links that the
    chain's consistency makes redundant are skipped and counted in ``skipped``.
    The pass is a :class:`SequenceRegistrar` stepped once per frame.

    Args:
        frame_ids: the frames in time order.
        load: frame id -> (H, W[, 3]) uint8 image; may raise a ToolkitError (the pair
            then fails with that reason and is bridged).
        config: :class:`SequenceConfig`.
        mask: frame id -> (H, W) keep-mask or None (see ``register_pair``).
        cache: link key -> previously computed :class:`Link`; reused when its
            ``config_hash`` equals this config's (resumable runs).
        on_link: called after every newly computed link (e.g. to save progress).
        attitude: frame id -> camera attitude from the photo's metadata (see
            :mod:`registration.motion`); with ``config.auto_motion_model`` each pair's
            motion model is chosen from it (and recorded in the link's details).
        size: frame id -> (width, height) without decoding (e.g. from the file
            header), so that a resumed run need not load the frames of cached links.
        progress: show a tqdm bar.
    """
    from tqdm import tqdm

    reg = SequenceRegistrar(frame_ids, load, config=config, mask=mask, cache=cache, on_link=on_link,
                            attitude=attitude, size=size)
    bar = tqdm(total=max(reg.n - 1, 0), desc="register", unit="frame", disable=not progress)
    try:
        for j in range(1, reg.n):
            reg.step(j)
            bar.update(1)
        reg.flush()
    finally:
        bar.close()
        reg.close()
    return reg.result()


def _with_details(res: RegistrationResult, details: dict[str, Any]) -> RegistrationResult:
    return RegistrationResult(res.H_ref_from_cur, res.status, res.reason, res.n_matches, res.n_inliers,
                              res.inlier_ratio, res.rmse_px, res.working_scale, res.method, res.overlap,
                              res.coverage, details)


def _assemble(ids: tuple[str, ...], sizes: dict[str, tuple[int, int]], edges: list[Link],
              all_links: list[Link], chash: str, accept_weak: bool = True) -> SequenceRegistration:
    """Chains (connected components over usable edges) and gaps between consecutive chains."""
    parent = {f: f for f in ids}

    def root(f: str) -> str:
        while parent[f] != f:
            parent[f] = parent[parent[f]]
            f = parent[f]
        return f

    for lk in edges:
        ra, rb = root(lk.ref), root(lk.cur)
        if ra != rb:
            parent[rb] = ra
    groups: dict[str, list[str]] = {}
    for f in ids:
        groups.setdefault(root(f), []).append(f)
    ordered = sorted(groups.values(), key=lambda g: ids.index(g[0]))
    chains = tuple(ChainInfo(k, tuple(g)) for k, g in enumerate(ordered))
    pos = {f: k for k, f in enumerate(ids)}
    covered = np.zeros(max(len(ids) - 1, 0), bool)
    for lk in edges:
        i, j = sorted((pos[lk.ref], pos[lk.cur]))
        covered[i:j] = True
    by_pair = {(lk.ref, lk.cur): lk for lk in all_links if lk.kind == "consecutive"}
    gaps = []
    for t in np.flatnonzero(~covered):
        a, b = ids[t], ids[t + 1]
        pair_link = by_pair.get((a, b))
        why = pair_link.result.reason if pair_link else "not registered"
        gaps.append(Gap(a, b, f"{a} -> {b} failed ({why}) and no bridge over it registered"))
    return SequenceRegistration(ids, dict(sizes), tuple(all_links or edges), chains, tuple(gaps), chash)
