"""Display labels (eval/labels.py) with the registered planners' family labels."""

from __future__ import annotations

from eval.labels import FamilyLabels, file_stem, labels, udav_label
from pipeline.planners.registry import family_labels


def test_registered_labels_known_answers() -> None:
    """Display labels of the shipped families, as the report and `udav tables` print them."""
    fams = family_labels()
    assert labels(["human"], fams) == {"human": "Human (PathGuide 1)"}
    lab = labels(["astar", "astar_medoid_k5", "astar_udav_tau0.05", "qwen_det",
                  "qwen_udav_tau0.60", "qwen_medoid_k5", "astar_det"], fams)
    assert lab["astar"] == "SegFormer + A*"
    assert lab["astar_medoid_k5"] == "Classical medoid (K=5)"
    assert lab["astar_udav_tau0.05"] == "Classical UDAV (τ=0.05)"
    assert lab["qwen_det"] == "Qwen (deterministic)"
    assert lab["qwen_udav_tau0.60"] == "UDAV (τ=0.6)"
    assert lab["qwen_medoid_k5"] == "Qwen medoid (K=5)"
    assert lab["astar_det"] == "Classical (deterministic)"
    assert (file_stem("astar", fams), file_stem("qwen", fams), file_stem("llava", fams)) == (
        "classical", "vlm", "llava")
    assert (udav_label("astar", fams), udav_label("qwen", fams)) == ("Classical UDAV", "UDAV")


def test_labels_of_other_families_use_the_family_name() -> None:
    """A family without a display name is shown as written."""
    lab = labels(["llava", "llava_det", "llava_udav_tau0.10"], family_labels())
    assert lab == {"llava": "llava", "llava_det": "llava (deterministic)",
                   "llava_udav_tau0.10": "llava UDAV (τ=0.1)"}
    assert labels(["astar"]) == {"astar": "astar"}  # no registry given: names as written


def test_a_family_brings_its_own_labels() -> None:
    fams = {"straight": FamilyLabels("Straight line", plan="Straight line (start to target)")}
    assert labels(["straight", "straight_medoid_k3", "straight_udav_tau0.20"], fams) == {
        "straight": "Straight line (start to target)", "straight_medoid_k3": "Straight line medoid (K=3)",
        "straight_udav_tau0.20": "Straight line UDAV (τ=0.2)"}


def test_labels_unknown_names_keep_their_name_and_come_last() -> None:
    """Names outside the grammar keep their own name and follow the known ones."""
    lab = labels(["My Label", "qwen_det", "Other_thing", "human"], family_labels())
    assert list(lab) == ["human", "qwen_det", "My Label", "Other_thing"]
    assert lab["My Label"] == "My Label" and lab["Other_thing"] == "Other_thing"
