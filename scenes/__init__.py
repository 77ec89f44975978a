"""Data model and dataset I/O shared by every stage of udav-toolkit.

Everything in the toolkit imports from here; nothing here imports from the other
packages (see docs/ARCHITECTURE.md, "Layers").
"""

from scenes.classes import ClassMap
from scenes.errors import (
    ConfigError,
    DataFormatError,
    MissingFileError,
    ToolkitError,
)
from scenes.frames import Frame, PlanningQuery, Sequence
from scenes.trajectory import Trajectory

__version__ = "0.1.0"

__all__ = [
    "ClassMap",
    "ConfigError",
    "DataFormatError",
    "Frame",
    "MissingFileError",
    "PlanningQuery",
    "Sequence",
    "ToolkitError",
    "Trajectory",
    "__version__",
]
