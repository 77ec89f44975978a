"""The planners of a run, one spec each (:mod:`pipeline.planners.registry`).

To add a planner: write its module here with a ``SPEC``, a
:class:`~pipeline.planners.registry.PlannerSpec` (``human.py`` is the smallest), and add its
name to :data:`PLANNERS`. The order is the order of the stages and of the report's rows.
"""

import importlib

from pipeline.planners.registry import register

PLANNERS = ("human", "astar", "classical_udav", "vlm")
"""The shipped planner modules of this package, in row order."""

for _name in PLANNERS:
    register(importlib.import_module(f"pipeline.planners.{_name}").SPEC, replace=True)
