"""Method names: the one place that formats and parses the ``method`` of a prediction record.

Their display labels are made by :mod:`eval.labels`.

Every prediction file, table row, figure and tau sweep names its planner by a string
such as ``astar_medoid_k5``. Those strings are built here and taken apart here, never
by slicing elsewhere. The grammar::

    human                        the human PathGuide (kind HUMAN)
    <family>                     one deterministic planner, e.g. astar = grid A* (kind PLAN)
    <family>_det                 a stochastic planner's greedy answer (kind DET)
    <family>_medoid_k<K>         medoid of K samples (kind MEDOID, Eq. initial_medoid)
    <family>_udav_tau<t:.2f>     UDAV at threshold t (kind UDAV, Eq. selective_replanning)

A family is lower-case letters, digits, ``.`` and ``-`` (``qwen``, ``qwen2.5-vl``,
``astar``): no underscore, so parsing is unambiguous. ``astar`` is both the grid A*
planner (kind PLAN) and the family of the classical stochastic A* sampler, whose
records are ``astar_medoid_k5`` / ``astar_udav_tau0.05``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

from scenes.errors import DataFormatError


class MethodKind(StrEnum):
    HUMAN = "human"
    PLAN = "plan"
    DET = "det"
    MEDOID = "medoid"
    UDAV = "udav"


HUMAN = "human"
GRID_ASTAR = "astar"
"""Family of grid A* (kind PLAN) and of the classical stochastic A* sampler (MEDOID/UDAV)."""

_FAMILY = r"[a-z0-9][a-z0-9.\-]*"
_FAMILY_RE = re.compile(rf"^{_FAMILY}$")
_NAME_RE = re.compile(rf"^(?P<family>{_FAMILY})(?:_(?P<det>det)|_medoid_k(?P<k>[1-9][0-9]*)"
                      rf"|_udav_tau(?P<tau>[0-9]+\.[0-9]{{2}}))?$")

_KIND_ORDER = {MethodKind.HUMAN: 0, MethodKind.PLAN: 1, MethodKind.DET: 2, MethodKind.MEDOID: 3,
               MethodKind.UDAV: 4}


def check_family(family: str, *, key: str = "name") -> str:
    """``family`` if it is a valid family name; a one-line error naming ``key`` otherwise."""
    from scenes.errors import ConfigError

    if not isinstance(family, str) or not _FAMILY_RE.match(family) or family == HUMAN:
        raise ConfigError(f"{family!r} is not a method family name.", key=key,
                          fix="use lower-case letters, digits, '.' and '-' (no '_'), e.g. qwen or "
                              "qwen2.5-vl; 'human' is reserved")
    return family


@dataclass(frozen=True)
class Method:
    """A parsed method name. Build with the class methods; ``str()`` formats it."""

    kind: MethodKind
    family: str = HUMAN
    k: int | None = None
    tau: float | None = None

    # ------------------------------------------------------------- builders
    @classmethod
    def human(cls) -> Method:
        return cls(MethodKind.HUMAN)

    @classmethod
    def plan(cls, family: str = GRID_ASTAR) -> Method:
        return cls(MethodKind.PLAN, check_family(family))

    @classmethod
    def det(cls, family: str) -> Method:
        return cls(MethodKind.DET, check_family(family))

    @classmethod
    def medoid(cls, family: str, k: int) -> Method:
        if int(k) < 1:
            raise DataFormatError(f"K must be >= 1, got {k}.")
        return cls(MethodKind.MEDOID, check_family(family), k=int(k))

    @classmethod
    def udav(cls, family: str, tau: float) -> Method:
        if not (tau >= 0):
            raise DataFormatError(f"tau must be >= 0, got {tau}.")
        # the name keeps two decimals: the tau it carries is the one the name says
        return cls(MethodKind.UDAV, check_family(family), tau=round(float(tau), 2))

    @classmethod
    def parse(cls, name: str) -> Method:
        """The method a record's ``method`` string names; DataFormatError when it is none."""
        if name == HUMAN:
            return cls.human()
        m = _NAME_RE.match(str(name))
        if m is None:
            raise DataFormatError(f"method {name!r} is not a method name.",
                                  fix="use human, <family>, <family>_det, <family>_medoid_k<K> or "
                                      "<family>_udav_tau<tau> (see scenes/methods.py)")
        fam = m["family"]
        if fam == HUMAN:
            raise DataFormatError(f"method {name!r}: 'human' is reserved for the human PathGuide.",
                                  fix="give the planner another family name")
        if m["det"]:
            return cls.det(fam)
        if m["k"]:
            return cls.medoid(fam, int(m["k"]))
        if m["tau"]:
            return cls.udav(fam, float(m["tau"]))
        return cls.plan(fam)

    # ------------------------------------------------------------- views
    def __str__(self) -> str:
        if self.kind is MethodKind.HUMAN:
            return HUMAN
        if self.kind is MethodKind.PLAN:
            return self.family
        if self.kind is MethodKind.DET:
            return f"{self.family}_det"
        if self.kind is MethodKind.MEDOID:
            return f"{self.family}_medoid_k{self.k}"
        return f"{self.family}_udav_tau{self.tau:.2f}"

    def sort_key(self) -> tuple[int, int, str, int, int, float]:
        """Row order: human, single planners, then per family (classical first) det, medoid
        by K, UDAV by tau."""
        group = 0 if self.kind is MethodKind.HUMAN else 1 if self.kind is MethodKind.PLAN else 2
        fam_rank = 0 if self.family == GRID_ASTAR else 1
        return (group, fam_rank, self.family, _KIND_ORDER[self.kind], self.k or 0,
                -1.0 if self.tau is None else self.tau)


def parse_method(name: str) -> Method:
    return Method.parse(name)


def try_parse(name: str) -> Method | None:
    """The parsed method, or None for a name outside the grammar (a user's own label)."""
    try:
        return Method.parse(name)
    except DataFormatError:
        return None


def ordered(names: set[str] | list[str]) -> list[str]:
    """Method names in row order (names outside the grammar last, alphabetically)."""
    known = [(m.sort_key(), n) for n in names if (m := try_parse(n)) is not None]
    unknown = sorted(n for n in names if try_parse(n) is None)
    return [n for _, n in sorted(known)] + unknown


def udav_sweep(names: set[str] | list[str], family: str) -> dict[float, str]:
    """tau -> method name of the UDAV records of ``family`` among ``names``, by tau."""
    out = {}
    for n in names:
        m = try_parse(n)
        if m is not None and m.kind is MethodKind.UDAV and m.family == family:
            assert m.tau is not None
            out[m.tau] = n
    return dict(sorted(out.items()))


def medoids(names: set[str] | list[str], family: str) -> list[str]:
    """The MEDOID method names of ``family`` among ``names`` (by K)."""
    found = [(m.k, n) for n in names if (m := try_parse(n)) is not None
             and m.kind is MethodKind.MEDOID and m.family == family]
    return [n for _, n in sorted(found)]


def families(names: set[str] | list[str], kind: MethodKind) -> list[str]:
    """Families with at least one method of ``kind`` among ``names``."""
    return sorted({m.family for n in names if (m := try_parse(n)) is not None and m.kind is kind})


def sweep_of(names: set[str] | list[str], family: str) -> tuple[str, str, list[float]]:
    """(nominal medoid, reconsidered method, taus) of ``family``'s one-pass UDAV sweep: the
    medoid with the smallest K, the UDAV method at the smallest tau, and every swept tau."""
    sweep, nominal = udav_sweep(names, family), medoids(names, family)
    if not sweep or not nominal:
        raise DataFormatError(f"no {family}_medoid_k<K> and {family}_udav_tau<tau> methods among "
                              f"{sorted(names)}.", fix=f"plan {family!r} with --mode udav and score it")
    return nominal[0], sweep[min(sweep)], sorted(sweep)
