"""The method-name contract (scenes/methods.py): format, parse and row order (labels: tests/eval/test_labels.py)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from scenes.errors import ConfigError, DataFormatError
from scenes.methods import (
    GRID_ASTAR,
    HUMAN,
    Method,
    MethodKind,
    check_family,
    families,
    medoids,
    ordered,
    parse_method,
    try_parse,
    udav_sweep,
)

FAMILY = st.from_regex(r"\A[a-z0-9][a-z0-9.\-]{0,11}\Z").filter(lambda f: f != HUMAN)
TAU = st.integers(0, 1000).map(lambda i: round(i / 100, 2))


# ------------------------------------------------------------------ round trip

def test_round_trip_fixed_methods():
    """str() then parse() gives the same method back for every kind."""
    for m in (Method.human(), Method.plan(), Method.plan("astar"), Method.det("qwen"),
              Method.det("qwen2.5-vl"), Method.medoid("astar", 5), Method.medoid("qwen2.5-vl", 12),
              Method.udav("qwen", 0.6), Method.udav("astar", 0.05), Method.udav("qwen2.5-vl", 10)):
        assert Method.parse(str(m)) == m
        assert parse_method(str(m)) == m


@given(FAMILY)
def test_round_trip_plan_and_det(family: str):
    """PLAN and DET methods of any valid family survive formatting and parsing."""
    for m in (Method.plan(family), Method.det(family)):
        assert Method.parse(str(m)) == m
    assert str(Method.plan(family)) == family
    assert str(Method.det(family)) == f"{family}_det"


@given(FAMILY, st.integers(1, 50))
def test_round_trip_medoid(family: str, k: int):
    """MEDOID names carry K exactly."""
    m = Method.medoid(family, k)
    assert str(m) == f"{family}_medoid_k{k}"
    back = Method.parse(str(m))
    assert back == m and back.k == k and back.kind is MethodKind.MEDOID


@given(FAMILY, TAU)
def test_round_trip_udav(family: str, tau: float):
    """UDAV names keep two decimals and parse back to the same tau."""
    m = Method.udav(family, tau)
    name = str(m)
    assert name == f"{family}_udav_tau{tau:.2f}"
    back = Method.parse(name)
    assert back == m and back.tau == tau and back.family == family


@given(st.floats(0, 100, allow_nan=False))
def test_udav_tau_is_the_one_the_name_says(tau: float):
    """Any tau is rounded to two decimals, so the name and the stored tau agree."""
    m = Method.udav("qwen", tau)
    assert m.tau == round(tau, 2)
    assert Method.parse(str(m)).tau == m.tau


# ------------------------------------------------------------------ known strings

def test_known_strings():
    """Hand-written names parse to the expected kind, family and parameters."""
    m = Method.parse("astar_medoid_k5")
    assert (m.kind, m.family, m.k, m.tau) == (MethodKind.MEDOID, "astar", 5, None)
    m = Method.parse("qwen_udav_tau0.60")
    assert (m.kind, m.family, m.k, m.tau) == (MethodKind.UDAV, "qwen", None, 0.6)
    m = Method.parse("qwen_det")
    assert (m.kind, m.family) == (MethodKind.DET, "qwen")
    m = Method.parse("astar")
    assert (m.kind, m.family) == (MethodKind.PLAN, GRID_ASTAR)
    m = Method.parse("human")
    assert m.kind is MethodKind.HUMAN and str(m) == "human"
    m = Method.parse("qwen2.5-vl_udav_tau10.00")
    assert (m.kind, m.family, m.tau) == (MethodKind.UDAV, "qwen2.5-vl", 10.0)


@pytest.mark.parametrize("name", [
    "qwen_udav_tau0.6",      # one decimal
    "qwen_udav_tau0.600",    # three decimals
    "qwen_udav_tau.60",
    "Qwen_det",              # upper case
    "a_b_det",               # family with an underscore
    "qwen_medoid_k0",        # K must be >= 1
    "qwen_medoid_k05",       # no leading zero
    "qwen_medoid_k",
    "qwen_medoid",
    "qwen_det_det",
    "qwen_",
    "_det",
    "",
    "-qwen",                 # family starts with a letter or digit
    "qwen det",
    "qwen_udav_tau-1.00",
])
def test_invalid_names_raise_data_format_error(name: str):
    """Names outside the grammar are DataFormatError and try_parse gives None."""
    with pytest.raises(DataFormatError, match="is not a method name"):
        Method.parse(name)
    assert try_parse(name) is None


@given(FAMILY, FAMILY)
def test_family_with_underscore_never_parses(a: str, b: str):
    """'<a>_<b>' is never read as a family 'a_b' (it is not a valid suffix either)."""
    name = f"{a}_{b}"
    if b == "det":
        assert Method.parse(name) == Method.det(a)
    else:
        assert try_parse(name) is None


def test_reserved_family_in_a_name_is_a_data_format_error():
    """'human_det' is not a method name: parse raises DataFormatError (try_parse: None)."""
    assert try_parse("human_det") is None and try_parse("human_udav_tau0.10") is None
    with pytest.raises(DataFormatError, match="reserved"):
        Method.parse("human_medoid_k3")
    assert ordered(["human_det", "astar"]) == ["astar", "human_det"]


@pytest.mark.parametrize("family", ["human", "has_underscore", "", "Qwen", "-x", "a b"])
def test_check_family_rejects(family: str):
    """Reserved, empty or malformed families are ConfigError naming the key."""
    with pytest.raises(ConfigError, match="key 'sampler.name'"):
        check_family(family, key="sampler.name")


def test_check_family_rejects_non_strings_and_builders_check():
    """Non-strings are rejected; builders refuse bad families, K < 1 and negative tau."""
    with pytest.raises(ConfigError):
        check_family(None)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        Method.det("a_b")
    with pytest.raises(ConfigError):
        Method.plan(HUMAN)
    with pytest.raises(DataFormatError):
        Method.medoid("qwen", 0)
    with pytest.raises(DataFormatError):
        Method.udav("qwen", -0.01)
    with pytest.raises(DataFormatError):
        Method.udav("qwen", float("nan"))
    assert check_family("qwen2.5-vl") == "qwen2.5-vl"


# ------------------------------------------------------------------ labels and order

def test_ordered_rows():
    """Human, grid A*, classical medoid/UDAV (tau ascending), then Qwen det/medoid/UDAV."""
    want = ["human", "astar", "astar_medoid_k5", "astar_udav_tau0.05", "astar_udav_tau0.30",
            "astar_udav_tau1.00", "qwen_det", "qwen_medoid_k5", "qwen_udav_tau0.10",
            "qwen_udav_tau0.60", "qwen_udav_tau2.00", "zzz custom"]
    shuffled = ["qwen_udav_tau2.00", "zzz custom", "astar_udav_tau1.00", "qwen_det", "human",
                "qwen_udav_tau0.60", "astar_udav_tau0.05", "astar", "qwen_medoid_k5",
                "astar_medoid_k5", "qwen_udav_tau0.10", "astar_udav_tau0.30"]
    assert ordered(shuffled) == want
    assert ordered(set(shuffled)) == want


def test_ordered_medoids_by_k_numerically():
    """K sorts as a number (k10 after k5), not as text."""
    assert ordered(["qwen_medoid_k10", "qwen_medoid_k5", "qwen_medoid_k2"]) == [
        "qwen_medoid_k2", "qwen_medoid_k5", "qwen_medoid_k10"]


@given(st.lists(st.one_of(
    FAMILY.map(lambda f: str(Method.plan(f))),
    FAMILY.map(lambda f: str(Method.det(f))),
    st.tuples(FAMILY, st.integers(1, 50)).map(lambda t: str(Method.medoid(*t))),
    st.tuples(FAMILY, TAU).map(lambda t: str(Method.udav(*t))),
    st.just("human"),
    st.sampled_from(["Custom A", "x_y_z", "B!"]),
), unique=True, max_size=12))
def test_ordered_is_a_permutation_in_sort_key_order(names: list[str]):
    """ordered() keeps every name once; known names follow sort_key, unknown ones come last."""
    out = ordered(names)
    assert sorted(out) == sorted(names)
    known = [n for n in out if try_parse(n) is not None]
    keys = [Method.parse(n).sort_key() for n in known]
    assert keys == sorted(keys)
    assert out[:len(known)] == known
    assert ordered(list(reversed(names))) == out
    if "human" in names:
        assert out[0] == "human"


# ------------------------------------------------------------------ helpers

def test_udav_sweep():
    """tau -> name for one family, by tau, ignoring other kinds and families."""
    names = ["qwen_udav_tau0.80", "qwen_udav_tau0.05", "astar_udav_tau0.10", "qwen_det",
             "qwen_medoid_k5", "junk", "qwen_udav_tau0.60"]
    sweep = udav_sweep(names, "qwen")
    assert sweep == {0.05: "qwen_udav_tau0.05", 0.6: "qwen_udav_tau0.60", 0.8: "qwen_udav_tau0.80"}
    assert list(sweep) == [0.05, 0.6, 0.8]
    assert udav_sweep(names, "astar") == {0.1: "astar_udav_tau0.10"}
    assert udav_sweep(names, "llava") == {}


def test_medoids():
    """MEDOID names of one family by K."""
    names = ["qwen_medoid_k10", "qwen_medoid_k3", "astar_medoid_k5", "qwen_udav_tau0.60", "qwen"]
    assert medoids(names, "qwen") == ["qwen_medoid_k3", "qwen_medoid_k10"]
    assert medoids(names, "astar") == ["astar_medoid_k5"]
    assert medoids(names, "llava") == []


def test_families():
    """Families with at least one method of a kind, sorted."""
    names = ["qwen_det", "llava_det", "astar_medoid_k5", "qwen_udav_tau0.60", "astar", "human",
             "not a name"]
    assert families(names, MethodKind.DET) == ["llava", "qwen"]
    assert families(names, MethodKind.MEDOID) == ["astar"]
    assert families(names, MethodKind.UDAV) == ["qwen"]
    assert families(names, MethodKind.PLAN) == ["astar"]
    assert families(names, MethodKind.HUMAN) == ["human"]
