"""Typed configuration of cost maps: the class-to-cost table and the clearance margin.

Loadable from YAML/JSON with :func:`load_cost_config` (unknown keys are rejected with a
did-you-mean). Example ``costs.yaml``::

    costs: {background: 1.0, water: lethal, barrier: lethal, vehicle: lethal,
            person: lethal, animal: lethal, rock: lethal, bench: lethal, tree: lethal}
    clearance: {inscribed_radius: 0.3, inflation_radius: 1.5, cost_scaling_factor: 3.0,
                inflation_cost: 20.0, units: m}

A cost is a number >= 0 (per-cell traversal cost; background 1) or ``lethal`` /
``inf`` / ``.inf`` (never entered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from scenes.classes import PAPER_CLASSES
from scenes.config import from_dict, load_config
from scenes.errors import ConfigError
from scenes.io import stable_hash, to_jsonable

#: The paper's lethal classes (Sec. "A* Planning"): everything but background.
DEFAULT_LETHAL: tuple[str, ...] = ("water", "barrier", "vehicle", "person", "animal", "rock",
                                   "bench", "tree")


def _default_costs() -> dict[str, float | str]:
    out: dict[str, float | str] = {"background": 1.0}
    out.update({name: "lethal" for name in DEFAULT_LETHAL})
    return out


def parse_cost(value: float | str, key: str) -> float:
    """A table value -> float cost (inf for lethal). Raises ConfigError when invalid."""
    if isinstance(value, str):
        if value.strip().lower() in ("lethal", "inf", "+inf", ".inf", "infinity"):
            return math.inf
        raise ConfigError(f"{value!r} is not a cost.", key=key,
                          fix="use a number >= 0 or 'lethal'")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{value!r} is not a cost.", key=key)
    v = float(value)
    if math.isnan(v) or v < 0:
        raise ConfigError(f"cost {v} must be >= 0 (or 'lethal').", key=key)
    return v


@dataclass(frozen=True)
class ClearanceConfig:
    """nav2-style inflation around lethal cells (distances from cell centres, Euclidean).

    With d the distance of a cell to the nearest lethal cell:
    ``d <= inscribed_radius`` is lethal; for ``inscribed_radius < d <= inflation_radius``
    the cell costs ``base + inflation_cost * exp(-cost_scaling_factor * (d - inscribed_radius))``;
    farther cells keep their class cost. The added cost never increases with d.
    """

    inscribed_radius: float = field(default=0.0, metadata={"help": "lethal margin (units)"})
    inflation_radius: float = field(default=0.0, metadata={"help": "decay band end (units); 0 = off"})
    cost_scaling_factor: float = field(default=1.0, metadata={"help": "decay rate per unit"})
    inflation_cost: float = field(default=10.0, metadata={"help": "added cost at the inscribed edge"})
    units: Literal["px", "m"] = field(default="px", metadata={"help": "px, or m via the frame's gsd"})

    def __post_init__(self) -> None:
        for name in ("inscribed_radius", "inflation_radius", "cost_scaling_factor",
                     "inflation_cost"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{v!r} must be a finite number >= 0.", key=f"clearance.{name}")
        if self.units not in ("px", "m"):
            raise ConfigError(f"{self.units!r} is not 'px' or 'm'.", key="clearance.units")

    @property
    def enabled(self) -> bool:
        return self.inscribed_radius > 0 or (self.inflation_radius > 0 and self.inflation_cost > 0)

    def in_pixels(self, gsd_m: float | None) -> tuple[float, float, float]:
        """(inscribed_px, inflation_px, scaling per px), converting metres through ``gsd_m``."""
        if self.units == "px":
            return self.inscribed_radius, self.inflation_radius, self.cost_scaling_factor
        if gsd_m is None or not (gsd_m > 0 and math.isfinite(gsd_m)):
            raise ConfigError(f"clearance radii are in metres but the ground sample distance is "
                              f"{gsd_m!r}.", key="clearance.units",
                              fix="set gsd_m in flight.json (or pass --gsd-m), or give radii in px")
        return (self.inscribed_radius / gsd_m, self.inflation_radius / gsd_m,
                self.cost_scaling_factor * gsd_m)


@dataclass(frozen=True)
class CostConfig:
    """Class-to-cost table plus clearance and soft-cost settings.

    Attributes:
        classes: class names in id order (mask value i = classes[i]); the paper's nine.
        costs: class name -> cost (number >= 0 or "lethal"); every class needs an entry.
        ignore_cost: cost of pixels with the ignore index or an id outside ``classes``.
        clearance: the inflation layer.
        soft_lethal_threshold: with class probabilities, a cell is lethal when the
            probability mass of lethal classes is >= this.
        soft_lethal_cost: the finite stand-in cost of a lethal class inside the expected
            cost of a non-lethal cell (a risk price).
        label_mapping: LabelMe label renames before rasterising (value null drops the label).
        unknown_labels: "error" or "ignore" LabelMe labels not in ``classes``.
    """

    classes: tuple[str, ...] = PAPER_CLASSES
    costs: dict[str, float | str] = field(default_factory=_default_costs)
    ignore_cost: float | str = "lethal"
    clearance: ClearanceConfig = field(default_factory=ClearanceConfig)
    soft_lethal_threshold: float = 0.5
    soft_lethal_cost: float = 50.0
    label_mapping: dict[str, str | None] = field(default_factory=lambda: {"ugv": None})
    unknown_labels: Literal["error", "ignore"] = "error"

    def __post_init__(self) -> None:
        classes = tuple(self.classes)
        if not classes or len(set(classes)) != len(classes):
            raise ConfigError(f"classes must be non-empty and unique, got {classes}.", key="classes")
        object.__setattr__(self, "classes", classes)
        for name in self.costs:
            if name not in classes:
                raise ConfigError(f"class {name!r} is not in classes {list(classes)}.",
                                  key=f"costs.{name}")
        missing = [c for c in classes if c not in self.costs]
        if missing:
            raise ConfigError(f"no cost for class(es) {missing}.", key="costs",
                              fix="give every class a cost (a number or 'lethal')")
        for name, v in self.costs.items():
            parse_cost(v, f"costs.{name}")
        parse_cost(self.ignore_cost, "ignore_cost")
        if not (0.0 < self.soft_lethal_threshold <= 1.0):
            raise ConfigError(f"{self.soft_lethal_threshold} must be in (0, 1].",
                              key="soft_lethal_threshold")
        if not (math.isfinite(self.soft_lethal_cost) and self.soft_lethal_cost >= 0):
            raise ConfigError(f"{self.soft_lethal_cost} must be a finite number >= 0.",
                              key="soft_lethal_cost")
        if self.unknown_labels not in ("error", "ignore"):
            raise ConfigError(f"{self.unknown_labels!r} is not 'error' or 'ignore'.",
                              key="unknown_labels")

    def class_costs(self) -> tuple[float, ...]:
        """Per class id, the float cost (inf = lethal)."""
        return tuple(parse_cost(self.costs[c], f"costs.{c}") for c in self.classes)

    @property
    def ignore_value(self) -> float:
        return parse_cost(self.ignore_cost, "ignore_cost")

    def lethal_classes(self) -> tuple[str, ...]:
        return tuple(c for c, v in zip(self.classes, self.class_costs(), strict=True)
                     if math.isinf(v))

    def table_hash(self) -> str:
        """Stable hash of everything that changes the cost values."""
        return stable_hash(to_jsonable({"classes": self.classes,
                                        "costs": [str(v) for v in self.class_costs()],
                                        "ignore": str(self.ignore_value),
                                        "clearance": self.clearance,
                                        "soft": [self.soft_lethal_threshold, self.soft_lethal_cost],
                                        "mapping": self.label_mapping}))


def load_cost_config(path: str | Path | None = None) -> CostConfig:
    """The paper's defaults, or a YAML/JSON file (missing keys keep their defaults)."""
    if path is None:
        return CostConfig()
    return load_config(CostConfig, path)


def cost_config_from_dict(data: dict[str, object]) -> CostConfig:
    return from_dict(CostConfig, data)
