"""Display labels of methods: the row names of tables and the legends of figures.

A method *name* (``astar_udav_tau0.05``) is data, formatted and parsed by
:mod:`scenes.methods`; its *label* (``Classical UDAV (τ=0.05)``) is presentation, made here,
next to the tables that show it. Each planner family may give its labels as a
:class:`FamilyLabels`; the run's planner registry (:mod:`pipeline.planners`) passes those of
every registered planner, and a family without one is shown as written
(``llava UDAV (τ=0.1)``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from scenes.methods import Method, MethodKind, ordered, try_parse

HUMAN_LABEL = "Human (PathGuide 1)"


@dataclass(frozen=True)
class FamilyLabels:
    """How one planner family's methods are labelled.

    Attributes:
        name: the family in words (``Qwen``): ``Qwen (deterministic)``, ``Qwen medoid (K=5)``.
        plan: label of its single-planner method (kind PLAN); default ``name``.
        udav: prefix of its UDAV rows (``UDAV (τ=0.6)``); default ``"<name> UDAV"``.
        stem: file stem of its report tables and figures (``classical_threshold_sweep.csv``);
            default the family.
    """

    name: str
    plan: str | None = None
    udav: str | None = None
    stem: str | None = None


def family_labels(family: str, families: Mapping[str, FamilyLabels] | None = None) -> FamilyLabels:
    """The labels of ``family`` (its name as written when none are given)."""
    found = (families or {}).get(family)
    return found if found is not None else FamilyLabels(family)


def method_label(method: Method, families: Mapping[str, FamilyLabels] | None = None) -> str:
    """The row label of one parsed method."""
    if method.kind is MethodKind.HUMAN:
        return HUMAN_LABEL
    fam = family_labels(method.family, families)
    if method.kind is MethodKind.PLAN:
        return fam.plan or fam.name
    if method.kind is MethodKind.DET:
        return f"{fam.name} (deterministic)"
    if method.kind is MethodKind.MEDOID:
        return f"{fam.name} medoid (K={method.k})"
    return f"{fam.udav or fam.name + ' UDAV'} (τ={method.tau:g})"


def udav_label(family: str, families: Mapping[str, FamilyLabels] | None = None) -> str:
    """The name of ``family``'s UDAV method without its tau (figure captions)."""
    fam = family_labels(family, families)
    return fam.udav or f"{fam.name} UDAV"


def file_stem(family: str, families: Mapping[str, FamilyLabels] | None = None) -> str:
    """The stem of ``family``'s report files (``classical`` for the classical sampler)."""
    return family_labels(family, families).stem or family


def labels(names: Iterable[str], families: Mapping[str, FamilyLabels] | None = None) -> dict[str, str]:
    """name -> display label, in row order (names outside the grammar keep their own name)."""
    out: dict[str, str] = {}
    for n in ordered(list(names)):
        m = try_parse(n)
        out[n] = n if m is None else method_label(m, families)
    return out
