"""costmaps package of udav-toolkit (see docs/ARCHITECTURE.md): class maps / polygons -> cost maps."""

from costmaps.build import (
    CostMap,
    apply_clearance,
    base_cost_from_mask,
    clearance_profile,
    cost_from_labelme,
    cost_from_mask,
    cost_from_polygons,
    cost_from_probs,
    distance_to_lethal,
    expected_cost,
    lethal_probability,
    mask_from_polygons,
)
from costmaps.config import ClearanceConfig, CostConfig, load_cost_config
from costmaps.io import LETHAL_NODATA, load_costmap, save_costmap

__all__ = [
    "LETHAL_NODATA", "ClearanceConfig", "CostConfig", "CostMap", "apply_clearance",
    "base_cost_from_mask", "clearance_profile", "cost_from_labelme", "cost_from_mask",
    "cost_from_polygons", "cost_from_probs", "distance_to_lethal", "expected_cost",
    "lethal_probability", "load_cost_config", "load_costmap", "mask_from_polygons",
    "save_costmap",
]
