"""The benchmarks' scoring (benchmarks/evaluate.py) on hand-made detections and truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.evaluate import (
    SimpleDetection,
    category_points,
    is_samplable,
    locate,
    mapping_error_m,
    pose_error,
    score_run,
)


def box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> dict:
    return {"min": list(lo), "max": list(hi)}


PILLAR_BEFORE = box((7.45, -0.65, 0.0), (7.55, -0.55, 1.0))
PILLAR_AFTER = box((7.50, -0.65, 0.0), (7.60, -0.55, 1.0))
TRUTH = {
    "changes": [
        {
            "kind": "displaced",
            "object": "pillar_10",
            "aabb_before_m": PILLAR_BEFORE,
            "aabb_after_m": PILLAR_AFTER,
        },
        {
            "kind": "missing",
            "object": "bracket_L03",
            "aabb_before_m": box((8.71, 1.0, 0.8), (8.79, 1.1, 1.0)),
            "aabb_after_m": None,
        },
    ],
    "objects": [
        {
            "name": "floor",
            "category": "structure",
            "aabb_reference_m": box((-1, -1.2, -0.1), (16, 1.2, 0)),
        },
        {
            "name": "wall_left",
            "category": "structure",
            "aabb_reference_m": box((-1, 1.1, -0.1), (16, 1.2, 3.1)),
        },
        {
            "name": "bracket_L01",
            "category": "fixture",
            "aabb_reference_m": box((3.71, 1.0, 0.8), (3.79, 1.1, 1.0)),
        },
    ],
}


def det(lo: tuple[float, float, float], hi: tuple[float, float, float], kind: str = "appeared"):
    return SimpleDetection(kind, lo, hi)


def test_detection_inside_truth_box_counts_and_kind_is_noted() -> None:
    score = score_run([det((7.56, -0.64, 0.1), (7.60, -0.56, 0.9), "displaced")], TRUTH, 15.0)
    pillar, bracket = score.changes
    assert pillar.found and pillar.kinds_found == ("displaced",)
    assert not bracket.found
    assert score.recall == 0.5
    assert score.false_alarms == ()


def test_detection_within_the_margin_counts_but_not_beyond() -> None:
    # The before box ends at x = 7.45; a detection ending 4 cm short still touches it once
    # grown by 5 cm, one 6 cm short does not and is a false alarm.
    near = score_run([det((7.30, -0.6, 0.2), (7.41, -0.58, 0.4))], TRUTH, 15.0)
    far = score_run([det((7.30, -0.6, 0.2), (7.39, -0.58, 0.4))], TRUTH, 15.0)
    assert near.changes[0].found and not near.false_alarms
    assert not far.changes[0].found and len(far.false_alarms) == 1


def test_detection_elsewhere_is_a_false_alarm_named_by_its_part() -> None:
    score = score_run(
        [
            det((3.70, 1.0, 0.85), (3.78, 1.08, 0.95), "missing"),
            det((12.0, 0.1, -0.01), (12.1, 0.2, 0.01)),
        ],
        TRUTH,
        15.0,
    )
    assert score.n_found == 0
    parts = sorted(fa.on_part for fa in score.false_alarms)
    # The smallest part within reach wins: the bracket, not the wall it hangs on.
    assert parts == ["bracket_L01", "floor"]
    assert score.false_alarms_per_100m == pytest.approx(100 * 2 / 15.0)


def test_unchanged_run_has_no_recall_and_counts_every_detection() -> None:
    truth = {"changes": [], "objects": TRUTH["objects"]}
    assert score_run([], truth, 15.0).recall is None
    score = score_run([det((1, 0, 0), (1.1, 0.1, 0.1))], truth, 30.0)
    assert len(score.false_alarms) == 1
    assert score.false_alarms_per_100m == pytest.approx(100 / 30.0)


def test_one_detection_can_find_two_changes_and_is_no_false_alarm() -> None:
    spanning = det((7.5, -0.6, 0.5), (8.75, 1.05, 0.9))
    score = score_run([spanning], TRUTH, 15.0)
    assert score.recall == 1.0 and not score.false_alarms


def test_locate_outside_everything_names_the_nearest_part() -> None:
    name, category = locate((5.0, 0.0, 1.5), TRUTH["objects"])
    assert name == "near wall_left"  # 0.4 m from the wall's box, 1.5 m above the floor
    assert category == "structure"


@pytest.mark.parametrize(
    ("speed", "hz", "size", "move_x", "expected"),
    [
        (0.3, 20, 0.05, 0.025, True),  # 15 mm lines, 50 mm pillar, 25 mm move
        (0.5, 20, 0.05, 0.025, False),  # 25 mm lines: not smaller than the 25 mm move
        (0.5, 20, 0.05, 0.0, True),  # the same lines suffice for a move along y
        (1.7, 20, 0.05, 0.0, False),  # 85 mm lines miss a 5 cm pillar
        (1.7, 40, 0.05, 0.0, True),  # 42.5 mm lines
        (1.0, 20, 1.05 - 1.0, 0.0, False),  # 50 mm lines, a 50 mm pillar's float width
        (1.0, 40, 0.05, 0.1 - 0.075, False),  # 25 mm lines, a 25 mm move's float length
    ],
)
def test_samplable_rule(
    speed: float, hz: float, size: float, move_x: float, expected: bool
) -> None:
    assert is_samplable(speed, hz, size, move_x) is expected


def test_mapping_error_of_a_pure_offset_and_of_a_scale() -> None:
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    A = np.eye(4)
    T = np.eye(4)
    T[0, 3] = 0.003
    assert mapping_error_m(T, A, pts) == pytest.approx(0.003)
    S = np.eye(4)
    S[0, 0] = 1.001  # 0 mm at x = 0, 10 mm at x = 10 m
    assert mapping_error_m(S, A, pts) == pytest.approx(math.sqrt((0 + 0.01**2) / 2))


def test_pose_error_of_a_known_perturbation() -> None:
    a = math.radians(0.4)
    E = np.eye(4)
    E[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    E[:3, 3] = (0.03, -0.04, 0.0)
    T_true = np.eye(4)
    T_true[:3, 3] = (0.5, 0.1, 0.0)
    t_err, r_err = pose_error(T_true @ E, T_true)
    assert t_err == pytest.approx(0.05)
    assert r_err == pytest.approx(0.4)


def test_category_points_selects_by_part_label() -> None:
    class P:
        def __init__(self, category: str) -> None:
            self.category = category

    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    labels = np.array([0, 1, -1, 1])
    out = category_points(pts, labels, [P("structure"), P("fixture")], "fixture")
    assert out.tolist() == [pts[1].tolist(), pts[3].tolist()]
