"""Library entry point of ``udav plan vlm``: config -> backend -> sampler -> UDAV -> JSONL.

The config (YAML/JSON, typed, unknown keys rejected)::

    backend: openai            # or transformers
    openai: {model: Qwen/Qwen2.5-VL-7B-Instruct, base_urls: [http://gpu1:8000/v1]}
    transformers: {model: /models/qwen2.5-vl-7b, adapter: runs/lora_d1, load_in_4bit: false}
    sampler: {convention: input_px, max_pixels: 602112, reconsider_crop: none}
    udav: {k: 5, k_ref: 5, taus: [0.3, 0.5, 0.6, 0.8], seed: 0}
    cache: runs/vlm_cache.jsonl  # default: <out>.cache.jsonl
    models:                      # optional: the zero-shot sweep (udav plan vlm --models ...)
      internvl3: {transformers: {model: /models/InternVL3-8B-hf}}
      qwen3-vl: {openai: {model: Qwen/Qwen3-VL-8B-Instruct}, sampler: {temperature: 0.6}}
      internvl3-2b: {adapter: internvl3, transformers: {model: /models/InternVL3-2B-hf}}

A sweep model is a registered adapter name (:mod:`vlm.adapters`) or a ``models`` entry
naming its ``adapter``; it inherits the base ``backend``, ``transformers`` / ``openai``
transport settings, ``udav`` and the sampler's shared settings (pixel budget, crops, N),
never the base model location, method name, convention or generation values, which are
the adapter's unless its entry sets them. Its method names use the adapter's prefix
(``qwen`` for qwen2.5-vl, so existing runs stay valid) or the entry's name.

Queries come from a flight folder (``scenes.flight.read_flight``) or a JSONL file of
``{"query_id", "image", "start": [x, y], "target": [x, y], "split" (optional)}``
lines (image relative to the file).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scenes.config import from_dict, load_mapping
from scenes.errors import ConfigError, DataFormatError, MissingFileError
from scenes.frames import PlanningQuery, parse_query_id
from scenes.io import iter_jsonl, read_json, write_json
from vlm.adapters import ADAPTERS, get_adapter
from vlm.backends import make_backend
from vlm.backends.openai_backend import OpenAIConfig
from vlm.backends.transformers_backend import TransformersConfig
from vlm.cache import ResponseCache
from vlm.runner import PlanSummary, UdavPlanner, plan_queries
from vlm.sampler import ADAPTER_DEFAULTS, SamplerConfig, VlmSampler
from vlm.udav import Mode, UdavConfig


@dataclass(frozen=True)
class PlanVlmConfig:
    """Everything ``udav plan vlm`` needs besides the queries."""

    backend: Literal["transformers", "openai"] = "transformers"
    transformers: TransformersConfig = field(default_factory=TransformersConfig)
    openai: OpenAIConfig = field(default_factory=OpenAIConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    udav: UdavConfig = field(default_factory=UdavConfig)
    cache: Path | None = field(default=None, metadata={"help": "response cache JSONL"})
    models: dict[str, dict[str, Any]] = field(default_factory=dict, metadata={
        "help": "sweep models: name -> {adapter, backend, transformers, openai, sampler} overrides"})


def load_plan_config(path: str | Path | None) -> PlanVlmConfig:
    return PlanVlmConfig() if path is None else from_dict(PlanVlmConfig, load_mapping(path), path=path)


def _queries_from_jsonl(path: Path) -> list[PlanningQuery]:
    out = []
    for line, obj in iter_jsonl(path, "queries file"):
        try:
            qid = str(obj["query_id"])
            flight, frame_id, index = parse_query_id(qid)
            image = (path.parent / str(obj["image"])).resolve()
            q = PlanningQuery(qid, flight, frame_id, index, np.asarray(obj["start"], float),
                              np.asarray(obj["target"], float), split=str(obj.get("split", "unassigned")),
                              image_path=image)
        except KeyError as err:
            raise DataFormatError(f"missing key {err}.", path=path, line=line,
                                  fix='each line needs "query_id", "image", "start", "target"') from None
        except (DataFormatError, TypeError, ValueError) as err:
            raise DataFormatError(str(err), path=path, line=line) from None
        out.append(q)
    return out


def load_queries(source: str | Path, *, splits: Mapping[str, str] | None = None,
                 only_split: str | None = None, frames: list[str] | None = None) -> list[PlanningQuery]:
    """Queries of a flight folder or a queries JSONL, optionally filtered by split / frames."""
    src = Path(source)
    if src.is_dir():
        from scenes.flight import read_flight

        qs = read_flight(src).queries(splits)
    elif src.is_file():
        qs = _queries_from_jsonl(src)
    else:
        raise MissingFileError(src, "queries (flight folder or queries JSONL)")
    if only_split is not None:
        qs = [q for q in qs if q.split == only_split]
    if frames:
        keep = set(frames)
        qs = [q for q in qs if q.frame_id in keep]
    return qs


def check_pixel_budgets(cfg: PlanVlmConfig) -> None:
    """The processor must not resize what the sampler prepared (answers would change frame)."""
    if cfg.backend != "transformers":
        return
    t, s = cfg.transformers, cfg.sampler
    if s.visual_tokens is not None:  # per-view budgets; the processor must hold the largest
        adapter = s.model_adapter
        need = int(1.1 * s.visual_tokens * adapter.factor ** 2) if adapter.tokens_per_tile == 0 else 0
        if need > t.max_pixels:
            raise ConfigError(f"sampler.visual_tokens {s.visual_tokens} needs views of up to {need} "
                              f"pixels; the processor's max_pixels is {t.max_pixels}.",
                              key="transformers.max_pixels", fix=f"set transformers.max_pixels: {need}")
        return
    if s.max_pixels > t.max_pixels or s.min_pixels < t.min_pixels:
        raise ConfigError(f"sampler pixel budget [{s.min_pixels}, {s.max_pixels}] is not inside the "
                          f"processor's [{t.min_pixels}, {t.max_pixels}].", key="sampler.max_pixels",
                          fix="use the same min_pixels/max_pixels in 'sampler' and 'transformers'")


def build_sampler(cfg: PlanVlmConfig, cache_path: Path | None, *, cache: ResponseCache | None = None
                  ) -> VlmSampler:
    """The sampler of ``cfg`` with its backend (a transformers model is loaded here) and the
    response cache at ``cache_path``, or ``cache`` itself (a detached copy on a remote worker)."""
    check_pixel_budgets(cfg)
    backend = make_backend(cfg.backend, cfg.transformers if cfg.backend == "transformers" else cfg.openai,
                           cfg.sampler.model_adapter)
    if cache is None and cache_path is not None:
        cache = ResponseCache(cache_path)
    return VlmSampler(backend, cfg.sampler, cache)


_MODEL_KEYS = ("adapter", "backend", "transformers", "openai", "sampler")


def model_config(cfg: PlanVlmConfig, name: str) -> PlanVlmConfig:
    """The resolved config of sweep model ``name`` (see the module docstring)."""
    from scenes.io import to_jsonable

    entry = dict(cfg.models.get(name) or {})
    key = f"models.{name}"
    if name not in cfg.models and name not in ADAPTERS:
        raise ConfigError(f"model {name!r} is neither a registered adapter nor a 'models' entry.",
                          key="--models", fix=f"use one of {sorted(ADAPTERS)} or add models.{name} "
                          f"to the config (have {sorted(cfg.models)})")
    unknown = sorted(set(entry) - set(_MODEL_KEYS))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown}.", key=key, fix=f"valid keys: {', '.join(_MODEL_KEYS)}")
    adapter = get_adapter(str(entry.get("adapter", name)), key=f"{key}.adapter")
    base = to_jsonable(cfg)
    shared = {k: v for k, v in base["sampler"].items()
              if k not in (*ADAPTER_DEFAULTS, "adapter", "name")}
    sampler = {**shared, "adapter": adapter.name,
               "name": adapter.method_family if name in ADAPTERS else name, **(entry.get("sampler") or {})}
    data: dict[str, Any] = {"backend": entry.get("backend", cfg.backend), "udav": base["udav"],
                            "sampler": sampler, "cache": base["cache"]}
    for sect in ("transformers", "openai"):
        data[sect] = {**base[sect], "model": adapter.default_model, **(entry.get(sect) or {})}
        if sect == "transformers" and "adapter" not in (entry.get(sect) or {}):
            data[sect]["adapter"] = None  # a LoRA belongs to the base model
        if sect == "openai" and "adapter_hash" not in (entry.get(sect) or {}):
            data[sect]["adapter_hash"] = None
    return from_dict(PlanVlmConfig, data, prefix=f"{key}.")


def sweep_configs(cfg: PlanVlmConfig, names: list[str]) -> dict[str, PlanVlmConfig]:
    """name -> resolved config of every sweep model; their method prefixes must differ."""
    if not names:
        raise ConfigError("no models given.", key="--models", fix=f"e.g. --models {','.join(ADAPTERS)}")
    out = {n: model_config(cfg, n) for n in dict.fromkeys(names)}
    seen: dict[str, str] = {}
    for n, c in out.items():
        if c.sampler.name in seen:
            raise ConfigError(f"models {seen[c.sampler.name]!r} and {n!r} would both write methods "
                              f"{c.sampler.name}_*.", key=f"models.{n}.sampler.name",
                              fix="give one of them another sampler.name")
        seen[c.sampler.name] = n
    return out


def plan_vlm_models(cfg: PlanVlmConfig, names: list[str], queries: list[PlanningQuery], out: str | Path,
                    *, mode: Mode = "udav", k: int | None = None, taus: tuple[float, ...] | None = None,
                    progress: bool = True) -> dict[str, PlanSummary]:
    """The zero-shot sweep: every model in turn, all records in one predictions log ``out``
    (records are keyed by method, and each model has its own), each resumable as
    :func:`plan_vlm`; one manifest ``<out>.<model>.manifest.json`` per model."""
    configs = sweep_configs(cfg, names)
    return {n: plan_vlm(c, queries, out, mode=mode, k=k, taus=taus, progress=progress, tag=n)
            for n, c in configs.items()}


def vlm_planner(cfg: PlanVlmConfig, out: str | Path, *, mode: Mode = "udav", k: int | None = None,
                taus: tuple[float, ...] | None = None, tag: str | None = None,
                n_queries: int = 0) -> UdavPlanner:
    """The UDAV runner of ``cfg`` in ``mode`` for the predictions log ``out``: builds the
    backend and sampler (response cache ``<out>.cache.jsonl`` unless the config names one)
    and writes the manifest ``<out>.manifest.json`` (with a ``tag``:
    ``<out>.<tag>.manifest.json``: resolved config, model ids, model adapter, versions).
    ``k`` / ``taus`` override the config."""
    out = Path(out)
    cfg = with_overrides(cfg, k=k, taus=taus)
    sampler = build_sampler(cfg, cache_path_of(cfg, out))
    write_vlm_manifest(manifest_path_of(out, tag), vlm_manifest(cfg, sampler, mode, n_queries))
    return UdavPlanner(sampler, mode, cfg.udav)


def with_overrides(cfg: PlanVlmConfig, *, k: int | None = None, taus: tuple[float, ...] | None = None
                   ) -> PlanVlmConfig:
    """``cfg`` with ``k`` / ``taus`` put into its udav section."""
    overrides: dict[str, Any] = {}
    if k is not None:
        overrides["k"] = k
    if taus:
        overrides["taus"] = tuple(taus)
    return dataclasses.replace(cfg, udav=dataclasses.replace(cfg.udav, **overrides)) if overrides else cfg


def cache_path_of(cfg: PlanVlmConfig, out: Path) -> Path:
    """The response cache of the predictions log ``out``: the config's, else ``<out>.cache.jsonl``."""
    return Path(cfg.cache) if cfg.cache is not None else out.with_name(out.name + ".cache.jsonl")


def manifest_path_of(out: Path, tag: str | None = None) -> Path:
    return out.with_name(out.name + (f".{tag}" if tag else "") + ".manifest.json")


def vlm_manifest(cfg: PlanVlmConfig, sampler: VlmSampler, mode: Mode, n_queries: int) -> dict[str, Any]:
    """The manifest of a VLM predictions log: resolved config, model ids, model adapter, versions."""
    from scenes.manifest import build_manifest

    return build_manifest(cfg, seeds={"udav": cfg.udav.seed},
                          model_ids={"vlm": sampler.backend.model_id,
                                     "adapter": sampler.backend.adapter_hash or "",
                                     "model_adapter": f"{sampler.adapter.name}@{sampler.adapter.version}"},
                          extra={"mode": mode, "sampler_settings_hash": sampler.settings_hash,
                                 "n_queries": n_queries, "method_family": sampler.name})


def write_vlm_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Write ``manifest``, noting the sampler settings hash of the one it replaces when it changed."""
    if path.is_file():
        old = read_json(path, "run manifest")
        if old.get("sampler_settings_hash") not in (None, manifest.get("sampler_settings_hash")):
            manifest = {**manifest, "previous_sampler_settings_hash": old["sampler_settings_hash"]}
    write_json(path, manifest)


def plan_vlm(cfg: PlanVlmConfig, queries: list[PlanningQuery], out: str | Path, *,
             mode: Mode = "udav", k: int | None = None, taus: tuple[float, ...] | None = None,
             progress: bool = True, drop_unlisted: bool = False, tag: str | None = None) -> PlanSummary:
    """Run the VLM planner over ``queries`` and append records to ``out`` (resumable); see
    :func:`vlm_planner` for the manifest and the overrides."""
    planner = vlm_planner(cfg, out, mode=mode, k=k, taus=taus, tag=tag, n_queries=len(queries))
    return plan_queries(planner.sampler, queries, out, mode=mode, cfg=planner.cfg, progress=progress,
                        drop_unlisted=drop_unlisted)


def frame_warnings(path: str | Path) -> list[str]:
    """One line per method of a predictions log whose answers look like another coordinate
    frame than the one asked for (:func:`planning.frames.check_answer_frames`); the run log
    and ``udav plan vlm`` print them, the zero-shot table notes them."""
    from planning.frames import check_answer_frames
    from scenes.records import read_predictions

    facts: dict[str, list[list[float]]] = {}
    for rec in read_predictions(path):
        frame = rec.extra.get("frame") if rec.ok and isinstance(rec.extra, dict) else None
        if not isinstance(frame, dict) or frame.get("answer_max") is None:
            continue
        try:
            row = [float(v) for key in ("answer_max", "prompt_max", "bounds", "sent") for v in frame[key]]
        except (KeyError, TypeError, ValueError):
            continue
        if len(row) == 8:
            facts.setdefault(rec.method, []).append(row)
    out = []
    for method, rows in facts.items():
        a = np.asarray(rows)
        check = check_answer_frames(a[:, 0:2], a[:, 2:4], a[:, 4:6], a[:, 6:8])
        if check.status == "suspect":
            out.append(f"{method}: {check.message}")
    return out
