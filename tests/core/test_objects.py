"""Anomaly objects from changed points: grouping and the kinds (appeared, missing, displaced)."""

from __future__ import annotations

import numpy as np

from tubewatch.compare.objects import (
    ObjectParams,
    add_envelope_intrusions,
    build_anomalies,
    group_points,
)

PARAMS = ObjectParams()


def blob(centre: tuple[float, float, float], n: int = 200, size: float = 0.1) -> np.ndarray:
    rng = np.random.default_rng(abs(hash(centre)) % 2**32)
    return np.asarray(centre) + rng.uniform(-size / 2, size / 2, (n, 3))


def test_points_in_touching_voxels_group_and_stray_points_do_not() -> None:
    pts = np.vstack([blob((1.0, 0.0, 0.5)), blob((3.0, 0.0, 0.5)), [[5.0, 0.0, 0.5]]])
    g = group_points(pts, np.ones(len(pts), dtype=bool), PARAMS)
    assert g.n_groups == 2
    assert g.labels[-1] == -1
    assert len(set(g.labels[:200])) == 1 and len(set(g.labels[200:400])) == 1


def _line(x: float) -> np.ndarray:
    """One scan line across a 10 cm wide, 1 m tall face at y = -0.5 m: a point every 1 cm."""
    y, z = np.meshgrid(np.arange(-0.55, -0.45, 0.01), np.arange(0.0, 1.0, 0.01))
    return np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()])


def test_an_object_on_two_sparse_lines_is_one_group_whatever_the_lines_phase() -> None:
    # Two scan lines 50 mm apart on a 10 cm object: with 4 cm cells alone, lines at 6.478 and
    # 6.528 m fall in cells 161 and 163 with an empty one between (two one-line groups, each
    # unconfirmed); cells of 1.25 line spacings along x keep them one group at every phase.
    for phase in np.linspace(0.0, 0.05, 11):
        pts = np.vstack([_line(x) for x in 6.45 + phase + np.array([0.0, 0.05]) if x < 6.55])
        changed = np.ones(len(pts), bool)
        assert group_points(pts, changed, PARAMS, 4, line_spacing_m=0.05).n_groups == 1, phase
    pts = np.vstack([_line(6.478), _line(6.528)])
    changed = np.ones(len(pts), bool)
    assert group_points(pts, changed, PARAMS, 4).n_groups == 2  # cubes: the lines split
    assert group_points(pts, changed, PARAMS, 4, line_spacing_m=0.05).n_groups == 1
    # Lines farther apart than the bridge join only where they cut the same cross-section:
    # one face seen on lines 9 cm apart is one group; stray pieces on those lines that share
    # no footprint stay apart.
    far = np.vstack([_line(6.40), _line(6.49)])
    assert group_points(far, np.ones(len(far), bool), PARAMS, 4, line_spacing_m=0.09).n_groups == 1
    shifted = _line(6.49) + np.array([0.0, 0.3, 0.0])  # 30 cm across: another footprint
    apart = np.vstack([_line(6.40), shifted])
    grouped = group_points(apart, np.ones(len(apart), bool), PARAMS, 4, line_spacing_m=0.09)
    assert grouped.n_groups == 2
    # Nor do lines beyond 1.25 spacings: one line between them is missing.
    gap = np.vstack([_line(6.40), _line(6.58)])
    assert group_points(gap, np.ones(len(gap), bool), PARAMS, 4, line_spacing_m=0.09).n_groups == 2


def _sliver(x: float, y0: float, z0: float, width_m: float, height_m: float) -> np.ndarray:
    """One scan line's piece across a sliver at (x, y0..y0+width, z0..z0+height): a point per
    1 cm square."""
    y, z = np.meshgrid(np.arange(y0, y0 + width_m, 0.01), np.arange(z0, z0 + height_m, 0.01))
    return np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()])


def test_full_pieces_on_sparse_lines_join_and_few_point_slivers_do_not() -> None:
    # A tray moved 5 cm across the tube leaves on each line 11 cm apart the strip it left:
    # 6 x 4 cm, 24 points a line. One group over the nine lines (narrower than 8 cm across,
    # they stayed nine one-line pieces under the rule this replaced).
    xs = 5.0 + 0.11 * np.arange(9)
    strip = np.vstack([_sliver(x, -1.40, 1.00, 0.06, 0.04) for x in xs])
    g = group_points(strip, np.ones(len(strip), bool), PARAMS, 4, line_spacing_m=0.11)
    assert g.n_groups == 1 and (g.labels == 0).all()
    # Mixed pixels along a cable's edge: a 2 x 2 cm sliver of 4 points on each line. The
    # slivers stay apart (each is too few points to be an object by itself)...
    edge = np.vstack([_sliver(x, -1.40, 1.20, 0.02, 0.02) for x in xs])
    g = group_points(edge, np.ones(len(edge), bool), PARAMS, 4, line_spacing_m=0.11)
    assert g.n_groups == 9
    # ... nor does such a sliver on the next line make a bracket seen on one line a two-line
    # object: the bracket's piece stays one line wide (unconfirmed where lines are sparse).
    one_line = np.vstack(
        [_sliver(5.0, -1.41, 1.00, 0.08, 0.20), _sliver(5.11, -1.40, 1.10, 0.02, 0.02)]
    )
    g = group_points(one_line, np.ones(len(one_line), bool), PARAMS, 4, line_spacing_m=0.11)
    assert g.n_groups == 2
    bracket = one_line[g.labels == g.labels[0]]
    assert np.ptp(bracket[:, 0]) == 0.0


def test_more_faces_of_a_displaced_object_join_it_rather_than_a_second_mark() -> None:
    # A pillar moved across the tube: its old face missing, its new face appeared, and a side
    # face newly seen a few cm off, not touching the new face's cells.
    old, new = blob((2.0, -0.6, 0.5), 200, 0.08), blob((2.0, -0.5, 0.5), 200, 0.08)
    side = blob((2.12, -0.5, 0.5), 60, 0.02)
    cmp = np.vstack([new, side])
    dev_c, dev_r = np.full(len(cmp), 0.05, np.float32), np.full(len(old), 0.05, np.float32)
    cc, rc = np.ones(len(cmp), bool), np.ones(len(old), bool)
    cg, rg = group_points(cmp, cc, PARAMS, 4), group_points(old, rc, PARAMS, 4)
    assert cg.n_groups == 2 and rg.n_groups == 1
    objs = build_anomalies(cmp, dev_c, cg, old, dev_r, rg, PARAMS)
    assert [a.kind for a in objs.anomalies] == ["displaced"]
    (a,) = objs.anomalies
    assert a.n_points_comparison == len(cmp) and a.n_points_reference == len(old)
    assert (objs.comparison_labels == 0).all() and (objs.reference_labels == 0).all()
    assert a.displacement_m is not None and abs(a.displacement_m[1] - 0.1) < 0.02


def _anomalies(cmp_changed: np.ndarray | None, ref_changed: np.ndarray | None):  # noqa: ANN202
    cmp = np.vstack([blob((2.0, 0.5, 0.3)), blob((6.0, -0.5, 0.3))])
    ref = np.vstack([blob((2.05, 0.5, 0.3)), blob((9.0, 0.0, 1.0))])
    cc = np.zeros(len(cmp), bool) if cmp_changed is None else cmp_changed
    rc = np.zeros(len(ref), bool) if ref_changed is None else ref_changed
    dev_c, dev_r = np.full(len(cmp), 0.05, np.float32), np.full(len(ref), 0.05, np.float32)
    return build_anomalies(
        cmp,
        dev_c,
        group_points(cmp, cc, PARAMS, 4),
        ref,
        dev_r,
        group_points(ref, rc, PARAMS, 4),
        PARAMS,
        chainage_origin_m=100.0,
        comparison_line_spacing_m=0.01,
        reference_line_spacing_m=0.01,
    )


def test_an_appeared_and_a_missing_group_side_by_side_are_one_displaced_object() -> None:
    cc = np.r_[np.ones(200, bool), np.zeros(200, bool)]
    rc = np.r_[np.ones(200, bool), np.zeros(200, bool)]
    objs = _anomalies(cc, rc)
    assert [a.kind for a in objs.anomalies] == ["displaced"]
    a = objs.anomalies[0]
    assert a.chainage_m == np.float64(100.0 + a.centroid[0])
    assert a.displacement_m is not None and abs(a.displacement_m[0] + 0.05) < 0.02
    assert (objs.comparison_labels[:200] == 0).all() and (objs.reference_labels[:200] == 0).all()


def test_a_lone_group_is_appeared_or_missing() -> None:
    appeared = _anomalies(np.r_[np.zeros(200, bool), np.ones(200, bool)], None)
    missing = _anomalies(None, np.r_[np.zeros(200, bool), np.ones(200, bool)])
    assert [a.kind for a in appeared.anomalies] == ["appeared"]
    assert [a.kind for a in missing.anomalies] == ["missing"]
    assert missing.anomalies[0].centroid[0] > 8.5


def test_nothing_changed_is_no_anomaly() -> None:
    objs = _anomalies(None, None)
    assert objs.anomalies == [] and (objs.comparison_labels == -1).all()


def test_points_in_the_envelope_become_a_critical_intrusion() -> None:
    objs = _anomalies(None, None)
    cmp = np.vstack([blob((2.0, 0.5, 0.3)), blob((6.0, -0.5, 0.3))])
    env = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    out = add_envelope_intrusions(
        objs, cmp, np.zeros(len(cmp), np.float32), env, PARAMS, chainage_origin_m=100.0
    )
    assert [(a.kind, a.severity, a.in_envelope) for a in out.anomalies] == [
        ("intrusion", "critical", True)
    ]
    assert (out.comparison_labels[200:] == 0).all()


def test_a_single_sparse_line_is_unconfirmed_unless_it_is_part_of_a_displaced_object() -> None:
    # Lines 10 cm apart: a group seen on one of them alone is not raised, and counted.
    sparse = {"comparison_line_spacing_m": 0.10, "reference_line_spacing_m": 0.01}
    face = _line(4.0)
    dev = np.full(len(face), 0.05, np.float32)
    changed = np.ones(len(face), bool)
    none = np.zeros((0, 3))
    lone = build_anomalies(
        face,
        dev,
        group_points(face, changed, PARAMS, 4),
        none,
        np.zeros(0, np.float32),
        group_points(none, np.zeros(0, bool), PARAMS, 4),
        PARAMS,
        **sparse,
    )
    assert lone.anomalies == [] and lone.unconfirmed == 1
    # The same line beside a group gone from the reference (densely sampled there): the object
    # moved; the line is its new place, one displaced anomaly and nothing left unconfirmed.
    old = blob((4.0, -0.62, 0.5), 200, 0.08)
    moved = build_anomalies(
        face,
        dev,
        group_points(face, changed, PARAMS, 4),
        old,
        np.full(len(old), 0.05, np.float32),
        group_points(old, np.ones(len(old), bool), PARAMS, 4),
        PARAMS,
        **sparse,
    )
    assert [a.kind for a in moved.anomalies] == ["displaced"] and moved.unconfirmed == 0


def test_a_group_narrower_than_the_other_scans_sparse_lines_stands_only_if_one_passed_in_it() -> (
    None
):
    # Two lines 11 cm apart of a new object; the other scan's lines 13 cm apart: something
    # 11-13 cm long could have stood between them unseen, unless one of them passed inside.
    cmp = np.vstack([_line(6.40), _line(6.51)])
    changed = np.ones(len(cmp), bool)
    dev = np.full(len(cmp), 0.05, np.float32)
    no_ref = np.zeros((0, 3))

    def raised(line_after: np.ndarray | None) -> int:
        objs = build_anomalies(
            cmp,
            dev,
            group_points(cmp, changed, PARAMS, 4, line_spacing_m=0.11),
            no_ref,
            np.zeros(0, np.float32),
            group_points(no_ref, np.zeros(0, bool), PARAMS, 4),
            PARAMS,
            comparison_line_spacing_m=0.11,
            reference_line_spacing_m=0.13,
            comparison_min_extent_x_m=0.9 * 0.13,
            comparison_line_after_m=line_after,
        )
        return len(objs.anomalies)

    assert raised(None) == 0
    assert raised(np.full(len(cmp), 6.56, np.float32)) == 0  # the next line beyond it
    inside = np.full(len(cmp), 6.56, np.float32)
    inside[:10] = 6.47  # one of the other scan's lines passed between the two
    assert raised(inside) == 1
