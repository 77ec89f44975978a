"""PathGuide queries -> supervised chat samples for Qwen2.5-VL (paper Sec. "Fine-Tuning Setup").

One sample per PathGuide of a training frame: the user turn holds Image 1 (full
frame), Image 2 (start-target corridor crop) and Prompt 1; the assistant turn is the
JSON answer ``{"waypoints": [[x, y], ... 16 points]}`` in the model's coordinate
convention (:mod:`vlm.geometry`), the PathGuide resampled by arc length to N points
with its first / last point set to the query's start / target. Images are resized on
the client to the pixel budget exactly as the planner does at inference.

Encoding tokenises the prompt (with the processor, which expands the image
placeholders) and the answer separately and concatenates them, so the label mask is
exact: ``labels`` is -100 on every prompt and image token and equals ``input_ids`` on
the answer tokens and the closing ``<|im_end|>``.
"""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scenes.errors import BackendError, ConfigError, DataFormatError
from scenes.frames import PlanningQuery
from vlm import geometry as geo
from vlm.finetune.recipe import DataConfig
from vlm.finetune.views import InitialViews, initial_views
from vlm.prompts import build_messages

IGNORE_INDEX = -100
END_OF_TURN = "<|im_end|>"


@dataclass(frozen=True)
class ChatSample:
    """One training example, described without pixels.

    Attributes:
        query: the PathGuide query (its ``reference`` is the label).
        image1_size: (H1, W1) of the frame.
        views: I1 / I2 views and Prompt 1 geometry.
        answer_xy_model: (N, 2) float64 waypoints in the answer convention, as written.
        answer_text: the assistant's JSON answer.
        max_pixels, min_pixels: the pixel budget the views were sized with.
        system_prompt: the system turn (None: the chat template's default), as the planner sends it.
    """

    query: PlanningQuery
    image1_size: tuple[int, int]
    views: InitialViews
    answer_xy_model: NDArray[np.float64]
    answer_text: str
    max_pixels: int = geo.DEFAULT_MAX_PIXELS
    min_pixels: int = geo.DEFAULT_MIN_PIXELS
    system_prompt: str | None = None

    @property
    def prompt_text(self) -> str:
        return self.views.prompt_text


def image_size(path: Path) -> tuple[int, int]:
    """(H, W) of an image file from its header (no full decode)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise
    except Exception as err:  # PIL raises several types for unreadable files
        raise DataFormatError(f"cannot read image header: {err}.", path=path) from None
    return int(h), int(w)


def check_images(queries: Sequence[PlanningQuery], *, key: str = "data.flights") -> None:
    """Every query's frame image must exist; one ConfigError naming the first missing one."""
    missing = [q for q in queries if q.image_path is None or not Path(q.image_path).is_file()]
    if missing:
        q = missing[0]
        raise ConfigError(
            f"{len(missing)} of {len(queries)} training images are missing; first: {q.image_path} "
            f"(query {q.query_id}).", key=key,
            fix="restore the frames/ folder or fix the file column of frames.csv")


def format_answer(xy_model: NDArray[np.float64], decimals: int = 0) -> str:
    """The assistant's answer: ``{"waypoints": [[x, y], ...]}`` (integers when decimals=0)."""
    def num(v: float) -> str:
        return str(int(round(v))) if decimals == 0 else f"{v:.{decimals}f}"

    pts = ", ".join(f"[{num(x)}, {num(y)}]" for x, y in np.asarray(xy_model, dtype=np.float64))
    return '{"waypoints": [' + pts + "]}"


def answer_waypoints(query: PlanningQuery, views: InitialViews, n: int, decimals: int = 0
                     ) -> NDArray[np.float64]:
    """The label: the PathGuide resampled to ``n`` points, in the answer convention.

    The first / last point are the query's start / target (PathGuide endpoints agree
    with them within 1 px); the points are rounded to ``decimals`` and clipped into the
    answer bounds, so the parser accepts the label as a valid answer.
    """
    if query.reference is None:
        raise DataFormatError(f"query {query.query_id} has no PathGuide to learn from.")
    xy = np.array(query.reference.resampled(n).xy_px, dtype=np.float64)
    xy[0], xy[-1] = query.start_xy, query.target_xy
    model = np.round(views.answer_to_model(xy), decimals)
    bw, bh = geo.answer_bounds(views.view1, views.convention)
    model[:, 0] = np.clip(model[:, 0], 0.0, bw)
    model[:, 1] = np.clip(model[:, 1], 0.0, bh)
    return model


def make_sample(query: PlanningQuery, cfg: DataConfig, *, image1_size: tuple[int, int] | None = None,
                decimals: int = 0) -> ChatSample:
    """Describe one query as a chat sample (reads only the image header)."""
    if query.image_path is None:
        raise DataFormatError(f"query {query.query_id} has no image path.")
    size = image1_size or image_size(Path(query.image_path))
    views = initial_views(query.start_xy, query.target_xy, size, max_pixels=cfg.max_pixels,
                          min_pixels=cfg.min_pixels, convention=cfg.convention,
                          margin_frac=cfg.corridor_margin_frac, min_side_px=cfg.corridor_min_side_px,
                          n=cfg.n_waypoints, prompt_version=cfg.prompt_version)
    xy = answer_waypoints(query, views, cfg.n_waypoints, decimals)
    return ChatSample(query, size, views, xy, format_answer(xy, decimals), cfg.max_pixels,
                      cfg.min_pixels, cfg.system_prompt)


def build_samples(queries: Iterable[PlanningQuery], cfg: DataConfig, *, seed: int) -> list[ChatSample]:
    """Chat samples of the queries that carry a PathGuide, in a seeded deterministic order.

    The order is a permutation (``numpy.random.default_rng(seed)``) of the samples sorted
    by query id, so it depends on the seed and the query set, never on reading order.
    ``cfg.pathguide_indices`` keeps only those PathGuide indices; ``cfg.max_samples_per_stage``
    keeps the first samples of the permuted order.
    """
    qs = [q for q in queries if q.reference is not None]
    if cfg.pathguide_indices is not None:
        keep = set(cfg.pathguide_indices)
        qs = [q for q in qs if q.index in keep]
    check_images(qs)
    qs.sort(key=lambda q: q.query_id)
    sizes: dict[Path, tuple[int, int]] = {}
    samples = []
    for q in qs:
        p = Path(q.image_path)  # type: ignore[arg-type]
        if p not in sizes:
            sizes[p] = image_size(p)
        samples.append(make_sample(q, cfg, image1_size=sizes[p]))
    order = np.random.default_rng(seed).permutation(len(samples))
    out = [samples[i] for i in order]
    if cfg.max_samples_per_stage is not None:
        out = out[: cfg.max_samples_per_stage]
    return out


# ---------------------------------------------------------------- encoding


def chat_messages(sample: ChatSample) -> list[dict[str, Any]]:
    """The user turn (I1, I2, Prompt 1) in the layout of :func:`vlm.prompts.build_messages`."""
    return build_messages(sample.prompt_text, 2, sample.system_prompt)


def load_views(sample: ChatSample, loader: Callable[[Path], NDArray[np.uint8]] | None = None
               ) -> list[NDArray[np.uint8]]:
    """Read the frame and return [I1, I2] as (h, w, 3) uint8 arrays of the views' sizes."""
    from scenes.images import read_rgb

    rgb = (loader or read_rgb)(Path(sample.query.image_path))  # type: ignore[arg-type]
    if rgb.shape[:2] != sample.image1_size:
        raise DataFormatError(f"image is {rgb.shape[1]}x{rgb.shape[0]}, its header said "
                              f"{sample.image1_size[1]}x{sample.image1_size[0]}.",
                              path=sample.query.image_path)
    out = []
    for view in (sample.views.view1, sample.views.view2):
        prep = geo.prepare_view(rgb, max_pixels=sample.max_pixels, crop_box=view.crop_box,
                                min_pixels=sample.min_pixels)
        if prep.view != view:
            raise BackendError(f"view mismatch for {sample.query.query_id}: {prep.view} != {view}.")
        out.append(prep.rgb)
    return out


def processor_size(max_pixels: int, min_pixels: int = geo.DEFAULT_MIN_PIXELS) -> dict[str, int]:
    """The processor ``size`` that leaves client-resized views untouched."""
    return {"shortest_edge": min(min_pixels, 4 * geo.QWEN_FACTOR**2), "longest_edge": max_pixels}


def encode_sample(processor: Any, sample: ChatSample, *,
                  loader: Callable[[Path], NDArray[np.uint8]] | None = None) -> dict[str, Any]:
    """Tokenise one sample into model inputs with answer-only labels.

    Returns 1-D torch tensors ``input_ids``, ``attention_mask``, ``mm_token_type_ids``,
    ``labels`` (length L) and the vision inputs ``pixel_values`` (P, C*T*14*14) and
    ``image_grid_thw`` (2, 3) of I1 and I2.
    """
    import torch
    from PIL import Image

    images = [Image.fromarray(a) for a in load_views(sample, loader)]
    prompt = processor.apply_chat_template(chat_messages(sample), add_generation_prompt=True,
                                           tokenize=False)
    budget = max(v.height * v.width for v in (sample.views.view1, sample.views.view2))
    enc = processor(text=[prompt], images=images, return_tensors="pt", size=processor_size(budget))
    grid = enc["image_grid_thw"]
    for g, view in zip(grid.tolist(), (sample.views.view1, sample.views.view2), strict=True):
        patch = view.factor // 2
        if g[1:] != [view.height // patch, view.width // patch]:
            raise BackendError(f"the processor resized a {view.width}x{view.height} view to grid {g}; "
                               "the answer coordinates would no longer match what the model sees.")
    tok = processor.tokenizer
    answer_ids = tok(sample.answer_text + END_OF_TURN, add_special_tokens=False,
                     return_tensors="pt")["input_ids"][0]
    prompt_ids = enc["input_ids"][0]
    input_ids = torch.cat([prompt_ids, answer_ids])
    labels = torch.cat([torch.full_like(prompt_ids, IGNORE_INDEX), answer_ids])
    out: dict[str, Any] = {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "labels": labels,
        "pixel_values": enc["pixel_values"],
        "image_grid_thw": grid,
        "n_prompt_tokens": int(prompt_ids.numel()),
    }
    if "mm_token_type_ids" in enc:
        out["mm_token_type_ids"] = torch.cat([enc["mm_token_type_ids"][0],
                                              torch.zeros_like(answer_ids)])
    return out


def collate(batch: Sequence[Mapping[str, Any]], pad_token_id: int) -> dict[str, Any]:
    """Right-pad a list of encoded samples into one batch (labels padded with -100)."""
    import torch

    length = max(int(b["input_ids"].numel()) for b in batch)

    def pad(key: str, value: int) -> Any:
        rows = []
        for b in batch:
            t = b[key]
            rows.append(torch.cat([t, torch.full((length - t.numel(),), value, dtype=t.dtype)]))
        return torch.stack(rows)

    out: dict[str, Any] = {
        "input_ids": pad("input_ids", pad_token_id),
        "attention_mask": pad("attention_mask", 0),
        "labels": pad("labels", IGNORE_INDEX),
        "pixel_values": torch.cat([b["pixel_values"] for b in batch]),
        "image_grid_thw": torch.cat([b["image_grid_thw"] for b in batch]),
    }
    if all("mm_token_type_ids" in b for b in batch):
        out["mm_token_type_ids"] = pad("mm_token_type_ids", 0)
    return out


class ChatDataset:
    """A map-style dataset (``torch.utils.data.Dataset`` protocol) encoding samples on access."""

    def __init__(self, samples: Sequence[ChatSample], processor: Any) -> None:
        self.samples = list(samples)
        self.processor = processor

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return encode_sample(self.processor, self.samples[i])


# ---------------------------------------------------------------- statistics


@dataclass(frozen=True)
class DatasetStats:
    """Summary of a built sample set (tokens counted with the processor's tokenizer)."""

    n_samples: int
    per_flight: dict[str, int]
    tokens_min: int
    tokens_median: float
    tokens_max: int
    answer_tokens_median: float
    visual_tokens_median: float
    image1_sizes: dict[str, int]
    view_sizes: dict[str, int]

    def describe(self) -> str:
        flights = ", ".join(f"{k}: {v}" for k, v in sorted(self.per_flight.items()))
        views = ", ".join(f"{k} x{v}" for k, v in sorted(self.view_sizes.items(), key=lambda kv: -kv[1])[:4])
        frames = ", ".join(f"{k} x{v}" for k, v in sorted(self.image1_sizes.items()))
        return (f"{self.n_samples} samples ({flights}); tokens per sample min/median/max "
                f"{self.tokens_min}/{self.tokens_median:.0f}/{self.tokens_max} "
                f"(answer {self.answer_tokens_median:.0f}, visual {self.visual_tokens_median:.0f}); "
                f"frames {frames}; views (w x h) {views}")


def sample_token_counts(tokenizer: Any, sample: ChatSample, prompt_template: str) -> tuple[int, int, int]:
    """(total, answer, visual) token counts of a sample without encoding its pixels.

    ``prompt_template`` is the rendered chat prompt (one ``<|image_pad|>`` per image);
    each image placeholder expands to the view's visual tokens (merged 28x28 cells).
    """
    visual = sample.views.view1.visual_tokens + sample.views.view2.visual_tokens
    prompt = len(tokenizer(prompt_template, add_special_tokens=False)["input_ids"]) - 2 + visual
    answer = len(tokenizer(sample.answer_text + END_OF_TURN, add_special_tokens=False)["input_ids"])
    return prompt + answer, answer, visual


def dataset_stats(samples: Sequence[ChatSample], processor: Any) -> DatasetStats:
    """Counts, tokens per sample, frame and view sizes of a sample set."""
    if not samples:
        raise ConfigError("the sample set is empty.", key="stages.train_flights",
                          fix="check that the training flights have PathGuides in the train split")
    totals, answers, visuals = [], [], []
    for s in samples:
        prompt = processor.apply_chat_template(chat_messages(s), add_generation_prompt=True,
                                               tokenize=False)
        t, a, v = sample_token_counts(processor.tokenizer, s, prompt)
        totals.append(t)
        answers.append(a)
        visuals.append(v)
    views = Counter(f"{v.width}x{v.height}" for s in samples for v in (s.views.view1, s.views.view2))
    frames = Counter(f"{s.image1_size[1]}x{s.image1_size[0]}" for s in samples)
    flights = Counter(s.query.flight for s in samples)
    return DatasetStats(len(samples), dict(flights), min(totals), float(statistics.median(totals)),
                        max(totals), float(statistics.median(answers)),
                        float(statistics.median(visuals)), dict(frames), dict(views))


# ---------------------------------------------------------------- flights and splits


def load_flights(cfg: DataConfig) -> dict[str, Any]:
    """Read every configured flight: name -> :class:`scenes.flight.FlightData`."""
    from scenes.flight import read_flight
    from vlm.finetune.recipe import flight_name

    return {flight_name(src): read_flight(src.path, adapter=src.adapter) for src in cfg.flights}


def flight_queries(flight: Any, src: Any) -> list[PlanningQuery]:
    """The flight's PathGuide queries with the block split of its annotated frames.

    The split is :func:`scenes.split.block_split` over the frames that carry PathGuides
    (the paper's "selected samples": D1 99 frames -> 69 train / 30 test), with the
    source's ``test_fraction`` / ``n_test_frames``, ``block_size`` and ``split_seed``.
    """
    from scenes.split import block_split

    ids = flight.annotated_frames
    if not ids:
        return []
    n_test = src.n_test_frames
    frac = None if n_test is not None else (src.test_fraction or 0.0)
    splits = block_split(ids, n_test=n_test, test_fraction=frac, block_size=src.block_size,
                         seed=src.split_seed)
    return flight.queries(splits)
