"""Tube metrics only where they mean something: a round section gets a diameter and an ovality,
a box section a width and a height, each told from the other by the shape of its points."""

from __future__ import annotations

import numpy as np
import pytest

from tubewatch.compare.tube import analyse_tube

RNG = np.random.default_rng(3)


def _section_points(yz_of_t, n_lines: int = 200, per_line: int = 900, noise: float = 0.005):
    """Points (N, 3) along x in [0, 4) m; yz_of_t maps (K,) in [0, 1) to (K, 2)."""
    lines = []
    for x in np.linspace(0.0, 4.0, n_lines, endpoint=False):
        yz = yz_of_t(RNG.uniform(0.0, 1.0, per_line)) + RNG.normal(0, noise, (per_line, 2))
        lines.append(np.column_stack([np.full(per_line, x), yz]))
    return np.concatenate(lines)


def _box(width: float, height: float, sides: str = "lrbt"):
    """A box's outline, walls left/right (y = -+w/2), bottom z = 0, top z = height."""

    def outline(t):
        segs = [s for s in "lrbt" if s in sides]
        k = np.minimum((t * len(segs)).astype(int), len(segs) - 1)
        u = t * len(segs) - k
        out = np.empty((len(t), 2))
        for i, s in enumerate(segs):
            m = k == i
            if s == "l":
                out[m] = np.column_stack([np.full(m.sum(), -width / 2), u[m] * height])
            elif s == "r":
                out[m] = np.column_stack([np.full(m.sum(), width / 2), u[m] * height])
            elif s == "b":
                out[m] = np.column_stack([(u[m] - 0.5) * width, np.zeros(m.sum())])
            else:
                out[m] = np.column_stack([(u[m] - 0.5) * width, np.full(m.sum(), height)])
        return out

    return outline


def _circle(radius: float, centre_z: float):
    return lambda t: np.column_stack(
        [radius * np.cos(2 * np.pi * t), centre_z + radius * np.sin(2 * np.pi * t)]
    )


def test_a_box_section_reports_width_and_height_and_no_diameter() -> None:
    pts = _section_points(_box(2.2, 3.0))
    # A bracket on the wall must not pull the wall in.
    bracket = np.column_stack(
        [RNG.uniform(0, 4, 3000), RNG.uniform(0.97, 1.0, 3000), RNG.uniform(0.8, 1.0, 3000)]
    )
    profile = analyse_tube(np.concatenate([pts, bracket]))
    summary = profile.summary()
    assert summary["section"] == "rectangular"
    assert summary["width_m"]["mean"] == pytest.approx(2.2, abs=0.01)
    assert summary["height_m"]["mean"] == pytest.approx(3.0, abs=0.01)
    assert summary["diameter_m"]["mean"] is None and summary["ovality"]["mean"] is None
    assert abs(summary["gradient_percent"]) < 0.5
    as_json = profile.to_json_dict()
    assert as_json["section"] == "rectangular" and all(v is None for v in as_json["diameter_m"])


def test_a_box_seen_without_its_ceiling_has_a_width_but_no_height() -> None:
    summary = analyse_tube(_section_points(_box(2.2, 1.5, sides="lrb"))).summary()
    assert summary["section"] == "rectangular"
    assert summary["width_m"]["mean"] == pytest.approx(2.2, abs=0.01)
    assert summary["height_m"]["mean"] is None


def test_a_round_section_reports_diameter_and_ovality_and_no_width() -> None:
    summary = analyse_tube(_section_points(_circle(1.75, 1.75))).summary()
    assert summary["section"] == "circular"
    assert summary["diameter_m"]["mean"] == pytest.approx(3.5, abs=0.01)
    assert summary["ovality"]["mean"] is not None and summary["ovality"]["mean"] < 0.01
    assert summary["width_m"]["mean"] is None and summary["height_m"]["mean"] is None


def test_the_simulated_corridor_is_a_box_and_the_simulated_tube_is_round() -> None:
    """The demo's corridor once reported "ovality 9.6 %" and a diameter."""
    from tubewatch.simulate import SceneParams, SensorParams, SimulationParams, simulate_pair

    for kind, fov, want in (("corridor", 180.0, "rectangular"), ("tube", 360.0, "circular")):
        params = SimulationParams(
            scene=SceneParams(kind=kind, length_m=3.0), sensor=SensorParams(fov_deg=fov), seed=2
        )
        summary = analyse_tube(simulate_pair(params).reference.finite().points).summary()
        assert summary["section"] == want, (kind, summary)
        if want == "rectangular":
            assert summary["width_m"]["mean"] == pytest.approx(2.2, abs=0.02)
            assert summary["diameter_m"]["mean"] is None
        else:
            assert summary["diameter_m"]["mean"] == pytest.approx(3.5, abs=0.02)
