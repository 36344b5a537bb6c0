"""The free-space test on range images built by hand: what a 2D scanner's rays prove."""

from __future__ import annotations

import numpy as np
import pytest

from tubewatch.compare.free_space import (
    FreeSpaceParams,
    build_range_image,
    free_space_test,
    next_line_x,
)

AXIS = (0.0, 1.0)
PARAMS = FreeSpaceParams()


def ring_scan(xs: np.ndarray, radius: float, step_deg: float = 0.2) -> np.ndarray:
    """Lines at xs of a round wall of ``radius`` about the axis, one return every step."""
    ang = np.deg2rad(np.arange(0.0, 360.0, step_deg))
    lines = [
        np.column_stack(
            [np.full(len(ang), x), AXIS[0] + radius * np.cos(ang), AXIS[1] + radius * np.sin(ang)]
        )
        for x in xs
    ]
    return np.concatenate(lines)


def image_of(points: np.ndarray):  # noqa: ANN201
    return build_range_image(points, AXIS, PARAMS, -0.5, 3.5, 0.005)


def query(x: float, angle_deg: float, r: float) -> np.ndarray:
    a = np.deg2rad(angle_deg)
    return np.array([[x, AXIS[0] + r * np.cos(a), AXIS[1] + r * np.sin(a)]])


def test_a_point_in_front_of_the_wall_between_two_lines_is_in_free_space() -> None:
    image = image_of(ring_scan(np.arange(0.0, 3.0, 0.02), 1.5))
    changed, visible = free_space_test(
        query(1.51, 30.0, 1.0), np.array([0.02]), 0.003, image, PARAMS
    )
    assert changed[0] and visible[0]


def test_a_point_on_or_behind_the_wall_is_not() -> None:
    image = image_of(ring_scan(np.arange(0.0, 3.0, 0.02), 1.5))
    for r in (1.5, 1.49, 1.8):
        changed, _ = free_space_test(query(1.51, 30.0, r), np.array([0.02]), 0.003, image, PARAMS)
        assert not changed[0], r


def test_where_the_other_scan_has_no_line_on_one_side_nothing_is_claimed() -> None:
    # The other scan ends at x = 1.5: a query beyond its last line has a line on one side only.
    image = image_of(ring_scan(np.arange(0.0, 1.5, 0.02), 1.5))
    changed, _ = free_space_test(query(1.6, 30.0, 1.0), np.array([0.02]), 0.003, image, PARAMS)
    assert not changed[0]


def test_lines_farther_apart_than_the_gap_do_not_vouch() -> None:
    image = image_of(ring_scan(np.array([1.0, 1.3]), 1.5))
    changed, _ = free_space_test(query(1.15, 30.0, 1.0), np.array([0.02]), 0.003, image, PARAMS)
    assert not changed[0]


def test_the_change_must_hold_over_the_along_track_bound() -> None:
    # An object occupies x in [1.0, 1.2) in the other scan; a query just past its end is in
    # free space with a small bound, but not once the bound reaches back onto the object.
    lines = []
    for x in np.arange(0.0, 3.0, 0.02):
        line = ring_scan(np.array([x]), 1.5)
        if 1.0 <= x < 1.2:
            a = np.arctan2(line[:, 2] - AXIS[1], line[:, 1] - AXIS[0])
            near = np.abs(np.rad2deg(a) - 30.0) < 5.0
            line[near, 1:] = AXIS + 0.9 * (line[near, 1:] - AXIS) / 1.5
        lines.append(line)
    image = image_of(np.concatenate(lines))
    q = query(1.25, 30.0, 1.0)
    small, _ = free_space_test(q, np.array([0.02]), 0.01, image, PARAMS)
    large, _ = free_space_test(q, np.array([0.02]), 0.08, image, PARAMS)
    assert small[0] and not large[0]


def test_an_uncertain_axis_widens_the_window_onto_a_surface_beside_the_ray() -> None:
    # A thin rod at 1.0 m, 1 degree beside the query's direction: with a sure axis the query is
    # in free space; with the axis known to a few centimetres only, the rod may be what it hit.
    lines = []
    for x in np.arange(0.0, 3.0, 0.02):
        line = ring_scan(np.array([x]), 1.5)
        a = np.rad2deg(np.arctan2(line[:, 2] - AXIS[1], line[:, 1] - AXIS[0]))
        rod = np.abs(a - 31.0) < 0.3
        line[rod, 1:] = AXIS + (line[rod, 1:] - AXIS) / 1.5
        lines.append(line)
    image = image_of(np.concatenate(lines))
    q = query(1.51, 30.0, 1.0)
    sure, _ = free_space_test(q, np.array([0.02]), 0.003, image, PARAMS)
    unsure, _ = free_space_test(
        q, np.array([0.02]), 0.003, image, PARAMS, extra_window_rad=np.array([0.03 * 3 / 1.0])
    )
    assert sure[0] and not unsure[0]


def test_sparse_lines_vouch_with_a_gap_widened_to_their_spacing() -> None:
    # Lines 13 cm apart: beyond the 10 cm gap, so nothing is claimed; with the gap widened to
    # 1.6 spacings (detect.line_gap), the point between them is in free space again, and a
    # point on the wall still is not.
    image = image_of(ring_scan(np.arange(0.0, 3.0, 0.13), 1.5))
    q = query(1.36, 30.0, 1.0)
    assert not free_space_test(q, np.array([0.02]), 0.003, image, PARAMS)[0][0]
    wide = PARAMS.model_copy(update={"max_line_gap_m": PARAMS.gap_line_spacings * 0.13})
    assert free_space_test(q, np.array([0.02]), 0.003, image, wide)[0][0]
    on_wall = query(1.36, 30.0, 1.5)
    assert not free_space_test(on_wall, np.array([0.02]), 0.003, image, wide)[0][0]


def test_the_next_line_along_x_is_found_in_the_querys_direction() -> None:
    # Lines at 0, 0.13, 0.26, ...; in a sector where the line at 1.43 has no returns, the next
    # line there is the one after it.
    pts = ring_scan(np.arange(0.0, 3.0, 0.13), 1.5)
    angle = np.degrees(np.arctan2(pts[:, 2] - AXIS[1], pts[:, 1] - AXIS[0]))
    gone = (np.abs(pts[:, 0] - 1.43) < 1e-6) & (np.abs(angle - 30.0) < 5.0)
    image = image_of(pts[~gone])
    queries = np.vstack([query(1.36, 120.0, 1.0), query(1.36, 30.0, 1.0), query(3.0, 30.0, 1.0)])
    found = next_line_x(queries, image, PARAMS)
    assert found[0] == pytest.approx(1.43, abs=1e-4)
    assert found[1] == pytest.approx(1.56, abs=1e-4)
    assert np.isnan(found[2])  # no line beyond the last
