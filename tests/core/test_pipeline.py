"""Change detection end to end on simulated scans: invariances, each kind of change, occlusion."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.sim_cases import box, corridor_pair, tube_pair
from tubewatch.compare.objects import Anomaly
from tubewatch.compare.pipeline import ComparisonResult, PipelineParams, compare
from tubewatch.compare.tube import EnvelopeParams
from tubewatch.simulate import Change


def inside(a: Anomaly, truth_box: dict, grow: float = 0.05) -> bool:
    """The anomaly's box meets the truth box grown by ``grow`` metres."""
    lo = np.asarray(truth_box["min"]) - grow
    hi = np.asarray(truth_box["max"]) + grow
    return bool(np.all(np.asarray(a.bbox_max) >= lo) and np.all(np.asarray(a.bbox_min) <= hi))


def run(pair, params: PipelineParams = PipelineParams()) -> ComparisonResult:  # noqa: ANN001
    return compare(pair.reference, pair.comparison, params)


def test_scan_compared_with_itself_has_no_change() -> None:
    pair = corridor_pair()
    result = compare(pair.reference, pair.reference)
    assert result.anomalies == []
    assert not result.changes.comparison.changed.any()
    assert not result.changes.reference.changed.any()
    dev = result.comparison_deviation_m[np.isfinite(result.comparison_deviation_m)]
    # Point-to-plane distances of a scan to itself are its noise about its own planes.
    assert np.median(np.abs(dev)) < 0.01


@pytest.mark.parametrize("seed", [1, 2])
def test_unchanged_second_scan_with_mover_errors_has_no_anomaly(seed: int) -> None:
    pair = corridor_pair(seed=seed)
    result = run(pair)
    assert result.anomalies == [], [a.to_json_dict() for a in result.anomalies]


def test_unchanged_tube_has_no_anomaly() -> None:
    result = run(tube_pair())
    assert result.anomalies == [], [a.to_json_dict() for a in result.anomalies]


@pytest.mark.parametrize(
    ("displacement", "speed", "rate"),
    # Along x a move shows only where scan lines fall between its old and new ends; at 0.3 m/s
    # and 20 Hz the lines are 15 mm apart, finer than the 25 mm move (benchmarks/ has the
    # whole matrix of speeds and rates).
    [
        ((0.025, 0.0, 0.0), 0.3, 40.0),
        ((0.0, 0.025, 0.0), 0.5, 20.0),
        ((0.0, -0.05, 0.0), 0.5, 20.0),
    ],
)
def test_a_25mm_move_is_found_as_displaced_in_place(
    displacement: tuple[float, float, float], speed: float, rate: float
) -> None:
    change = Change(kind="move", target="pillar_10", displacement_m=displacement)
    # The paper's 15 m corridor: along x, registration needs its fixtures (six per wall).
    pair = corridor_pair((change,), speed=speed, rate=rate, length=15.0)
    result = run(pair)
    truth = pair.truth["changes"][0]
    assert len(result.anomalies) == 1, [a.to_json_dict() for a in result.anomalies]
    a = result.anomalies[0]
    assert a.kind == "displaced"
    assert inside(a, truth["aabb_before_m"]) or inside(a, truth["aabb_after_m"])


def test_added_object_is_found_as_appeared() -> None:
    # A 10 cm box left on the corridor floor.
    pair = corridor_pair(
        (Change(kind="add", part=box("toolbox", (3.0, 0.3, 0.05), (0.1, 0.1, 0.1))),)
    )
    result = run(pair)
    truth = pair.truth["changes"][0]
    assert [a.kind for a in result.anomalies] == ["appeared"]
    a = result.anomalies[0]
    assert inside(a, truth["aabb_after_m"])
    assert a.max_deviation_m > 0.05
    assert a.chainage_m == pytest.approx(pair.reference.origin[0] + a.centroid[0])


def test_removed_object_is_found_as_missing_and_its_shadow_is_not_reported() -> None:
    # Without the pillar the comparison sees the floor and wall the reference never saw: that
    # surface is new to the comparison, but it was occluded in the reference, not added.
    pair = corridor_pair((Change(kind="remove", target="pillar_15"),))
    result = run(pair)
    truth = pair.truth["changes"][0]
    assert [a.kind for a in result.anomalies] == ["missing"], [
        a.to_json_dict() for a in result.anomalies
    ]
    assert inside(result.anomalies[0], truth["aabb_before_m"])
    assert not result.changes.comparison.changed.any()


def test_occlusion_by_a_new_object_is_not_a_missing_surface() -> None:
    # A large crate hides a stretch of wall and floor from the comparison's scanner.
    pair = corridor_pair(
        (Change(kind="add", part=box("crate", (3.0, -0.45, 0.25), (0.4, 0.3, 0.5))),)
    )
    result = run(pair)
    kinds = [a.kind for a in result.anomalies]
    assert kinds == ["appeared"], [a.to_json_dict() for a in result.anomalies]
    # Reference points in the crate's shadow were not seen by the comparison: not changes.
    assert not result.changes.reference.changed.any()


def test_tube_foreign_object_and_missing_bracket() -> None:
    changes = (
        Change(kind="add", part=box("bolt_bag", (3.2, 0.1, 0.19), (0.08, 0.06, 0.08))),
        Change(kind="remove", target="bracket_L01"),
    )
    pair = tube_pair(changes)
    result = run(pair)
    found = {a.kind for a in result.anomalies}
    assert found == {"appeared", "missing"}, [a.to_json_dict() for a in result.anomalies]
    by_kind = {a.kind: a for a in result.anomalies}
    assert inside(by_kind["appeared"], pair.truth["changes"][0]["aabb_after_m"])
    assert inside(by_kind["missing"], pair.truth["changes"][1]["aabb_before_m"])


def test_anything_inside_the_envelope_is_critical() -> None:
    pair = tube_pair((Change(kind="add", part=box("ladder", (5.0, 0.0, 1.75), (0.1, 0.4, 0.1))),))
    params = PipelineParams().model_copy(
        update={
            "tube": PipelineParams().tube.model_copy(
                update={"envelope": EnvelopeParams(centre_yz_m=(0.0, 1.75), radius_m=1.2)}
            )
        }
    )
    result = run(pair, params)
    assert result.anomalies, "the object in the envelope was not reported"
    assert all(a.severity == "critical" and a.in_envelope for a in result.anomalies)
    assert result.tube.envelope_points > 0


def test_results_carry_parameters_and_timings() -> None:
    pair = corridor_pair()
    seen: list[tuple[float, str]] = []
    result = compare(
        pair.reference,
        pair.comparison,
        PipelineParams().with_threshold(0.03),
        on_progress=lambda f, s: seen.append((f, s)),
    )
    out = result.to_json_dict()
    assert out["params"]["threshold_m"] == 0.03
    assert out["params"]["detection"]["threshold_m"] == 0.03
    assert set(out["timings_s"]) >= {"register", "detect", "objects", "tube", "total"}
    assert np.asarray(out["registration"]["T_reference_comparison"]).shape == (4, 4)
    assert seen[0][0] == 0.0 and seen[-1] == (1.0, "done")
    assert all(b[0] >= a[0] for a, b in zip(seen, seen[1:], strict=False))
    assert PipelineParams.model_validate(out["params"]) == result.params
