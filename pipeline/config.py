"""The run configuration (YAML) of `udav run` and `udav demo`.

Validated on load: unknown keys get a did-you-mean, missing flight folders and
impossible combinations get one line naming the key and the fix.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from pipeline.planners.registry import check_run_config, planners_from_mapping, planners_type
from scenes.config import from_dict, load_mapping
from scenes.errors import ConfigError
from scenes.names import check_name


@dataclass(frozen=True)
class SyntheticFlight:
    """Generate the embedded synthetic sample flight instead of reading a folder.

    ``tiny`` starts from the 24-frame test flight; ``options`` are `synthetic.
    SyntheticConfig` keys (n_frames, width, height, gsd_m, annotate_every, ...)."""

    seed: int = 0
    tiny: bool = False
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightEntry:
    """One flight: a folder in the real-flight layout, or `synthetic: {...}`."""

    path: Path | None = None
    name: str | None = None
    synthetic: SyntheticFlight | None = None
    n_test_frames: int | None = None
    test_fraction: float | None = 0.3


@dataclass(frozen=True)
class SplitConfig:
    """The paper's block split of the annotated frames (its seed is ``seeds.split``)."""

    block_size: int = 10
    val_fraction: float = 0.0
    seed: int | None = None
    """Not used: kept only to point old configs at ``seeds.split``."""

    def __post_init__(self) -> None:
        if self.seed is not None:
            raise ConfigError(f"split.seed ({self.seed}) is not read; the split's seed is seeds.split.",
                              key="split.seed", fix=f"remove it and set seeds: {{split: {self.seed}}}")


@dataclass(frozen=True)
class SegmentationStage:
    """`config` is a segmentation config mapping (see `udav segment train --help`)."""

    enabled: bool = True
    config: dict[str, Any] = field(default_factory=dict)
    source: Literal["predicted", "labels"] = "predicted"


@dataclass(frozen=True)
class Seeds:
    split: int = 0
    segmentation: int = 0
    sampling: int = 0
    bootstrap: int = 0


@dataclass(frozen=True)
class RunConfig:
    """Everything `udav run` needs. Relative paths resolve against the config file's folder."""

    flights: tuple[FlightEntry, ...]
    name: str = "run"
    out_dir: Path = Path("runs/run")
    split: SplitConfig = field(default_factory=SplitConfig)
    classes: Path | None = None
    costs: dict[str, Any] = field(default_factory=dict)
    registration: dict[str, Any] = field(default_factory=dict)
    segmentation: SegmentationStage = field(default_factory=SegmentationStage)
    planners: Any = field(default_factory=lambda: planners_from_mapping({}))
    """One section per registered planner (:func:`pipeline.planners.registry.planners_type`)."""
    m: int = 16
    robot_radius_m: float | None = 0.3
    seeds: Seeds = field(default_factory=Seeds)
    report_queries: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.planners, planners_type()):
            object.__setattr__(self, "planners", planners_from_mapping(self.planners))
        if not self.flights:
            raise ConfigError("at least one flight is needed.", key="flights",
                              fix="add '- path: FLIGHT_DIR' or '- synthetic: {}'")
        if self.m < 2:
            raise ConfigError(f"m must be >= 2, got {self.m}.", key="m")


def _resolve(cfg: RunConfig, base: Path, path: Path | None) -> RunConfig:
    flights = []
    names: set[str] = set()
    for i, fl in enumerate(cfg.flights):
        key = f"flights[{i}]"
        if (fl.path is None) == (fl.synthetic is None):
            raise ConfigError("give exactly one of 'path' or 'synthetic'.", key=key, path=path)
        if fl.path is not None:
            p = fl.path if fl.path.is_absolute() else (base / fl.path)
            if not p.is_dir():
                raise ConfigError(f"flight folder {p} does not exist.", key=f"{key}.path", path=path,
                                  fix="point it at a folder in the real-flight layout (see README)")
            fl = replace(fl, path=p)
        if fl.test_fraction is not None and not 0.0 < fl.test_fraction < 1.0 and fl.n_test_frames is None:
            raise ConfigError(f"test_fraction {fl.test_fraction} is not in (0, 1).",
                              key=f"{key}.test_fraction", path=path)
        if fl.name is not None:
            nm = check_name(fl.name, "flight name", key=f"{key}.name", path=path)
        elif fl.path is not None:  # the flight's own name (flight.json), else its folder's
            nm = _flight_json_name(fl.path, f"{key}.name")
        else:
            nm = f"S{i + 1}"
        if nm in names:
            raise ConfigError(f"two flights are named {nm!r}.", key=f"{key}.name", path=path,
                              fix="give each flight a distinct 'name'")
        names.add(nm)
        flights.append(replace(fl, name=nm))
    out = cfg.out_dir if cfg.out_dir.is_absolute() else Path.cwd() / cfg.out_dir
    classes = cfg.classes
    if classes is not None and not classes.is_absolute():
        classes = base / classes
    resolved = replace(cfg, flights=tuple(flights), out_dir=out, classes=classes)
    validate_sections(resolved, path)
    check_run_config(resolved, path)
    return resolved


def validate_sections(cfg: RunConfig, path: Path | None) -> None:
    """Build every nested config now (segmentation model and trainer, cost table, registration;
    each planner checks its own section in :func:`check_run_config`), so a typo or a bad value is one line naming its full
    key and the file before any stage runs, not an error after minutes of registration."""
    from baselines.segmentation.config import config_from_mapping
    from costmaps.config import CostConfig
    from registration.config import SequenceConfig

    if cfg.segmentation.enabled:
        config_from_mapping(dict(cfg.segmentation.config), path=path, prefix="segmentation.config.")
    from_dict(CostConfig, dict(cfg.costs), path=path, prefix="costs.")
    from_dict(SequenceConfig, dict(cfg.registration), path=path, prefix="registration.")


def _flight_json_name(root: Path, key: str) -> str:
    """The name a flight folder gives itself: ``flight.json``'s ``name``, else the folder's name.

    It becomes a folder of the run (``data/<name>``, ``register/<name>``, ...), so it is checked
    now (:func:`scenes.names.check_name`): ``--dry-run`` refuses a name that is a path too."""
    import json

    try:
        meta = json.loads((root / "flight.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta = None  # the data stage reports a broken flight.json with its own message
    name = meta.get("name") if isinstance(meta, dict) else None
    if name is None or name == "":
        return check_name(root.name, "flight folder name", path=root,
                          fix=f"set 'name' in {root / 'flight.json'} or '{key}' in the run config")
    return check_name(name, "flight name", path=root / "flight.json",
                      fix="set 'name' in flight.json to a plain name such as 'D1' (letters, digits, '-', "
                      "'_' and '.', not first); it names the flight's folders in the run")


def load_run_config(path: str | Path, *, out_dir: str | Path | None = None) -> RunConfig:
    path = Path(path)
    data = load_mapping(path)
    if out_dir is not None:
        data["out_dir"] = str(out_dir)
    cfg = from_dict(RunConfig, data, path=path)
    return _resolve(cfg, path.resolve().parent, path)


def run_config_from_mapping(data: dict[str, Any], base: Path | None = None) -> RunConfig:
    cfg = from_dict(RunConfig, data)
    return _resolve(cfg, base or Path.cwd(), None)
