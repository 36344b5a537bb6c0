"""What the viewer draws: level of detail, the fixed deviation scale, outlines and ticks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from frontend.scene import (
    BELOW_THRESHOLD,
    DEVIATION_COLOURS,
    NO_SUPPORT,
    Cloud,
    box_edges,
    camera_for_box,
    chainage_ticks,
    deviation_colours,
    envelope_outline,
    level_of_detail,
    near_boxes,
)


def _cloud(n: int, seed: int = 0) -> Cloud:
    rng = np.random.default_rng(seed)
    pts = (rng.random((n, 3)) * [20.0, 2.0, 3.0]).astype(np.float32)
    dev = rng.normal(0, 0.01, n).astype(np.float32)
    labels = np.full(n, -1, np.int32)
    return Cloud(pts, dev, labels)


def test_level_of_detail_keeps_anomalies_whole_and_thins_the_rest() -> None:
    cloud = _cloud(200_000)
    lo, hi = np.array([[5.0, 0.5, 0.5]]), np.array([[5.4, 0.9, 1.0]])
    labels = cloud.labels.copy()
    inside = near_boxes(cloud.points, lo, hi, 0.0)
    labels[inside] = 0
    cloud = Cloud(cloud.points, cloud.deviation_m, labels)
    near = near_boxes(cloud.points, lo, hi, 0.5)
    idx = level_of_detail(cloud, lo, hi, max_overview=10_000, margin_m=0.5)
    assert np.all(np.diff(idx) > 0)  # sorted, no repeats
    chosen = np.zeros(len(cloud.points), bool)
    chosen[idx] = True
    assert chosen[near].all(), "every point around the anomaly is kept"
    assert chosen[labels >= 0].all()
    assert (chosen & ~near).sum() == 10_000, "the overview is capped"
    # The overview is even along the tube: every metre keeps points.
    x = cloud.points[chosen & ~near, 0]
    assert np.histogram(x, bins=20, range=(0, 20))[0].min() > 300
    assert np.array_equal(idx, level_of_detail(cloud, lo, hi, 10_000, 0.5)), "same picture"


def test_level_of_detail_keeps_everything_below_the_budget() -> None:
    cloud = _cloud(5_000)
    idx = level_of_detail(cloud, np.zeros((0, 3)), np.zeros((0, 3)), max_overview=10_000)
    assert np.array_equal(idx, np.arange(5_000))


def test_cloud_checks_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Cloud(np.zeros((4, 2), np.float32), np.zeros(4, np.float32), np.zeros(4, np.int32))
    with pytest.raises(ValueError, match="must have shape"):
        Cloud(np.zeros((4, 3), np.float32), np.zeros(3, np.float32), np.zeros(4, np.int32))


def test_deviation_colours_use_a_fixed_scale() -> None:
    dev_m = np.array([-0.2, -0.05, 0.0, 0.05, 0.2, 0.005, np.nan], np.float32)
    c = deviation_colours(dev_m, threshold_m=0.01)
    assert tuple(c[0]) == DEVIATION_COLOURS[0] == tuple(c[1]), "clipped at -50 mm"
    assert tuple(c[3]) == DEVIATION_COLOURS[-1] == tuple(c[4]), "clipped at +50 mm"
    assert tuple(c[5]) == BELOW_THRESHOLD and tuple(c[2]) == BELOW_THRESHOLD
    assert tuple(c[6]) == NO_SUPPORT
    # The same deviation gets the same colour whatever else is in the cloud (no autoscale).
    alone = deviation_colours(np.array([0.03], np.float32), 0.01)
    assert np.array_equal(alone[0], deviation_colours(np.array([0.03, 5.0], np.float32), 0.01)[0])


def test_threshold_recolours() -> None:
    dev_m = np.linspace(-0.0395, 0.0395, 80).astype(np.float32)  # +/-0.5, 1.5, ... mm
    low = deviation_colours(dev_m, 0.005)
    high = deviation_colours(dev_m, 0.03)
    grey_low = np.all(low == BELOW_THRESHOLD, axis=1).sum()
    grey_high = np.all(high == BELOW_THRESHOLD, axis=1).sum()
    assert grey_low == 10 and grey_high == 60  # |d| < 5 mm and < 30 mm


def test_box_edges_are_the_twelve_edges() -> None:
    lo, hi = np.array([1.0, 2.0, 3.0]), np.array([1.5, 2.2, 3.9])
    edges = box_edges(lo, hi)
    assert edges.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))
    assert np.allclose(lengths, [0.2] * 4 + [0.5] * 4 + [0.9] * 4, atol=1e-6)
    assert np.all((edges >= lo - 1e-6) & (edges <= hi + 1e-6))


@settings(max_examples=25, deadline=None)
@given(cy=st.floats(-1, 1), cz=st.floats(0, 2), r=st.floats(0.2, 3.0), x1=st.floats(1.0, 60.0))
def test_envelope_outline_lies_on_the_envelope(cy: float, cz: float, r: float, x1: float) -> None:
    segs = envelope_outline((cy, cz), r, (0.0, x1))
    pts = segs.reshape(-1, 3)
    radius = np.hypot(pts[:, 1] - cy, pts[:, 2] - cz)
    assert np.allclose(radius, r, atol=1e-4 * max(1.0, r))
    assert pts[:, 0].min() >= -1e-4 and pts[:, 0].max() <= x1 + 1e-3


def test_chainage_ticks_are_round_and_shifted() -> None:
    ticks = chainage_ticks((0.2, 14.8), offset_m=1000.0)
    chainages = [c for _, c in ticks]
    assert chainages == [1002.0, 1004.0, 1006.0, 1008.0, 1010.0, 1012.0, 1014.0]
    assert all(abs(x + 1000.0 - c) < 1e-9 for x, c in ticks)
    assert len(chainage_ticks((0.0, 2000.0), 0.0)) <= 12


def test_camera_for_box_looks_at_the_box_from_the_axis() -> None:
    lo, hi = np.array([5.0, 0.6, 0.0]), np.array([5.2, 0.8, 0.4])
    position, look_at = camera_for_box(lo, hi, axis_yz=(0.0, 1.2))
    assert np.allclose(look_at, [5.1, 0.7, 0.2])
    assert np.allclose(position[1:], [0.0, 1.2]), "on the tube's axis, inside the tube"
    assert position[0] < lo[0] and 1.4 < look_at[0] - position[0] < 3.0
