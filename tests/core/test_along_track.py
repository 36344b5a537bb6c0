"""The along-track fit from fixture intervals: a known shift model is recovered, a moved fixture
does not bend it, and the bound it reports covers the truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tubewatch.compare.register.along_track import (
    AlongTrackParams,
    Measurement,
    _cross_sections,
    fit_shifts,
)

PARAMS = AlongTrackParams()
TRUE = np.array([0.031, 0.0015, -0.004, 0.003])  # offset, scale, shear y, shear z
CENTRE = np.array([7.5, 0.0, 1.2])


def truth(p: np.ndarray) -> np.ndarray:
    g = np.column_stack([np.ones(len(p)), p - CENTRE])
    return g @ TRUE


def fixtures(n: int, spacing_m: float, seed: int) -> tuple[list[Measurement], np.ndarray]:
    """n fixtures over 15 m, on both walls and at several heights, each seen as an interval
    of about two line spacings that holds the true shift somewhere inside."""
    rng = np.random.default_rng(seed)
    pos = np.column_stack(
        [rng.uniform(0, 15, n), rng.choice([-1.1, 1.1], n), rng.uniform(0.2, 2.6, n)]
    )
    s = truth(pos)
    lo = s - rng.uniform(0, 2 * spacing_m, n)
    return [Measurement(*p, a, a + 2 * spacing_m) for p, a in zip(pos, lo, strict=True)], pos


def test_the_model_is_recovered_within_the_bound_it_reports() -> None:
    ms, pos = fixtures(40, 0.01, seed=0)
    fit = fit_shifts(ms, PARAMS)
    assert fit.fixed and fit.n_inliers >= 38
    probe = np.column_stack(
        [np.linspace(0, 15, 50), np.linspace(-1.1, 1.1, 50), np.linspace(0.2, 2.6, 50)]
    )
    est = np.column_stack([np.ones(50), probe - fit.centre]) @ fit.coefficients
    err = np.abs(est - truth(probe))
    assert err.max() < 0.004
    assert np.all(err <= fit.x_bound_at(probe))


def test_a_moved_fixture_does_not_bend_the_fit() -> None:
    ms, pos = fixtures(20, 0.01, seed=1)
    moved = ms[5]
    ms[5] = Measurement(moved.x_m, moved.y_m, moved.z_m, moved.lo_m + 0.06, moved.hi_m + 0.06)
    fit = fit_shifts(ms, PARAMS)
    assert fit.n_inliers == 19
    est = np.column_stack([np.ones(len(pos)), pos - fit.centre]) @ fit.coefficients
    assert np.all(np.abs(est - truth(pos)) <= fit.x_bound_at(pos))
    # ... while the moved fixture lies far outside what the fit allows there.
    p5 = pos[5:6]
    off = abs(float(np.r_[1.0, p5[0] - fit.centre] @ fit.coefficients) - ms[5].shift_m)
    assert off > 3 * fit.x_bound_at(p5)[0]


def test_few_fixtures_leave_x_to_the_encoder_and_say_so() -> None:
    ms, _ = fixtures(2, 0.01, seed=2)
    fit = fit_shifts(ms, PARAMS)
    assert not fit.fixed
    assert "encoder" in fit.notes[-1]
    assert np.all(fit.x_bound_at(np.zeros((3, 3))) == 3 * PARAMS.unfixed_sigma_m)


def test_unresolved_terms_keep_their_doubt_away_from_the_fixtures() -> None:
    # All fixtures on one wall at one height: nothing resolves shear in y or z there.
    rng = np.random.default_rng(3)
    pos = np.column_stack([rng.uniform(0, 15, 30), np.full(30, 1.1), np.full(30, 1.5)])
    s = truth(pos)
    ms = [Measurement(*p, v - 0.01, v + 0.01) for p, v in zip(pos, s, strict=True)]
    fit = fit_shifts(ms, PARAMS)
    near = fit.x_bound_at(np.array([[7.5, 1.1, 1.5]]))[0]
    far = fit.x_bound_at(np.array([[7.5, -1.1, 0.1]]))[0]
    assert far > 2 * near


# A round tube seen on helical lines: the mover advances one line spacing per rotation, so a
# line's x grows with the beam angle, and across a rib round three quarters of the tube one
# line's points spread over three quarters of a spacing: the lines run into one another.
RADIUS, SPACING = 1.75, 0.017
RIBS_X = (1.0, 2.4, 3.8, 5.2)


def helical_tube(
    shift_m: float, phase: float, tilt_per_m: float = 0.0, ribs_x: tuple[float, ...] = RIBS_X
) -> np.ndarray:
    """Points of a 6.5 m tube (axis at y 0, z 1.75, the scanner on it) with ribs 22 cm wide
    round all but its floor (15 cm deep), on helical lines; the cloud's x is the scene's plus
    ``shift_m`` plus ``tilt_per_m`` times y (a yawed mount)."""
    theta = np.deg2rad(np.arange(0.0, 360.0, 0.5))
    starts = np.arange(phase * SPACING, 6.5, SPACING)
    line_x = starts[:, None] + SPACING * theta[None, :] / (2 * np.pi)
    t = np.broadcast_to(theta, line_x.shape)
    x = line_x.ravel()
    tt = t.ravel()
    up = np.sin(tt) > -0.7
    on_rib = np.zeros(len(x), dtype=bool)
    for x0 in ribs_x:
        on_rib |= (x >= x0) & (x < x0 + 0.22) & up
    r = np.where(on_rib, RADIUS - 0.15, RADIUS)
    y, z = r * np.cos(tt), RADIUS + r * np.sin(tt)
    return np.column_stack([x + shift_m + tilt_per_m * y, y, z])


def test_ribs_round_the_tube_are_measured_on_helical_lines() -> None:
    from tubewatch.compare.register.along_track import fit_along_track, measure_shifts

    ref = helical_tube(0.0, 0.0)
    # The comparison's encoder reads 12 mm long and its mount is yawed 0.2 degrees (3.5 mm of
    # x per metre of y); its lines fall between the reference's.
    cmp = helical_tube(0.012, 0.45, tilt_per_m=np.tan(np.deg2rad(0.2)))
    spacing = {"reference_line_spacing_m": SPACING, "comparison_line_spacing_m": SPACING}
    found = measure_shifts(ref, cmp, PARAMS, **spacing)
    # Every rib measured (the ribs' pieces together count as one each), each piece's interval
    # holding the true shift there: reference = comparison + shift.
    assert round(sum(1.0 / m.tiles for m in found)) == len(RIBS_X)
    assert all(m.tiles > 1 for m in found)
    true = -0.012 - np.tan(np.deg2rad(0.2)) * np.array([m.y_m for m in found])
    lo, hi = np.array([m.lo_m for m in found]), np.array([m.hi_m for m in found])
    assert np.all((lo <= true) & (true <= hi))
    fit = fit_along_track(ref, cmp, PARAMS, **spacing)
    assert fit.fixed and fit.n_measurements == len(RIBS_X)
    probe = np.array([[x0 + 0.11, y, 2.5] for x0 in RIBS_X for y in (-1.4, 0.0, 1.4)])
    est = np.column_stack([np.ones(len(probe)), probe - fit.centre]) @ fit.coefficients
    want = -0.012 - np.tan(np.deg2rad(0.2)) * probe[:, 1]
    assert np.all(np.abs(est - want) <= fit.x_bound_at(probe))


def test_one_rib_in_many_pieces_does_not_fix_x_alone() -> None:
    from tubewatch.compare.register.along_track import fit_along_track

    fit = fit_along_track(
        helical_tube(0.0, 0.0, ribs_x=RIBS_X[:1]),
        helical_tube(0.012, 0.45, ribs_x=RIBS_X[:1]),
        PARAMS,
        reference_line_spacing_m=SPACING,
        comparison_line_spacing_m=SPACING,
    )
    assert not fit.fixed and fit.n_measurements == 1
    assert "fewer than 3" in fit.notes[-1]


def test_a_few_tight_wrong_fixtures_widen_the_bound_where_they_carry_the_fit() -> None:
    """Ribs up a wall, each in four tiles with wide intervals, show the mount's pitch (x
    shifts 10 mm per metre of height); two small fixtures near the top hold tight intervals
    that are wrong by 20 mm (a fixture cut up differently in the two scans). They pull the fit;
    the bound reported above them, where nothing else constrains it, must still hold the truth
    (the fit's own covariance alone did not: it trusts the tight intervals)."""
    pitch = -0.010

    def shift(z: float) -> float:
        return pitch * (z - 1.0)

    ms = []
    for k, x in enumerate(np.arange(0.8, 19.0, 2.3)):
        for z in (0.3, 0.8, 1.3, 1.8):
            s = shift(z) + 0.004 * np.sin(7 * x + z)  # where in its interval the truth lies
            ms.append(Measurement(x, 0.99, z, s - 0.015, s + 0.015, 0.005, 4, k))
    for k, x in ((100, 3.1), (101, 12.4)):
        s = shift(2.1) + 0.020
        ms.append(Measurement(x, 0.99, 2.1, s - 0.004, s + 0.004, 0.005, 1, k))
    fit = fit_shifts(ms, PARAMS)
    assert fit.fixed
    probe = np.array([[x, 0.99, 2.9] for x in (3.2, 5.5, 12.4)])
    est = np.column_stack([np.ones(len(probe)), probe - fit.centre]) @ fit.coefficients
    assert np.all(np.abs(est - shift(2.9)) <= fit.x_bound_at(probe))


def test_fixtures_as_good_as_their_intervals_get_a_bound_that_holds_and_is_not_absurd() -> None:
    """Where every fixture's interval is honest (the truth anywhere inside it), the error in
    units of the reported sigma has an RMS below 1 (the bound is on the safe side: the fit's
    covariance and the jackknife both estimate the spread and are added) and above 0.5 (it
    is not more than twice as wide as it need be), and the 3-sigma bound holds every draw."""
    probe = np.array([[7.5, 1.1, 1.2], [1.0, -1.1, 0.4], [14.0, 1.1, 2.4]])
    z = []
    for seed in range(100):
        ms, _ = fixtures(20, 0.01, seed=100 + seed)
        fit = fit_shifts(ms, PARAMS)
        est = np.column_stack([np.ones(len(probe)), probe - fit.centre]) @ fit.coefficients
        z.append((est - truth(probe)) / fit.sigma_x_at(probe))
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.5) & (rms < 1.0)), rms
    assert np.all(np.abs(z) <= PARAMS.bound_sigmas)


def test_fixtures_that_scatter_less_than_their_intervals_narrow_the_bound_to_the_floor() -> None:
    """Intervals that overstate the fixtures' scatter (the truth near each one's middle, as
    the simulator's runs show: chi-square per degree of freedom about 0.15) leave the bound
    as it is by default (``min_scatter`` 1); with a lower floor they narrow the fit's own
    part of it, by the square root of the floor at most; the estimate is the same and the
    bound still holds the truth."""
    rng = np.random.default_rng(11)
    pos = np.column_stack(
        [rng.uniform(0, 15, 20), rng.choice([-1.1, 1.1], 20), rng.uniform(0.2, 2.6, 20)]
    )
    s = truth(pos) + rng.normal(0.0, 0.001, 20)
    ms = [Measurement(*p, v - 0.015, v + 0.015) for p, v in zip(pos, s, strict=True)]
    as_before = fit_shifts(ms, PARAMS)
    floor = PARAMS.model_copy(update={"min_scatter": 0.5})
    fit = fit_shifts(ms, floor)
    np.testing.assert_array_equal(fit.coefficients, as_before.coefficients)
    probe = np.column_stack(
        [np.linspace(0, 15, 7), np.linspace(-1.1, 1.1, 7), np.linspace(0.2, 2.6, 7)]
    )
    ratio = fit.sigma_x_at(probe) / as_before.sigma_x_at(probe)
    assert np.all(ratio < 0.9), ratio
    assert np.all(ratio >= np.sqrt(floor.min_scatter) - 1e-12), ratio
    est = np.column_stack([np.ones(len(probe)), probe - fit.centre]) @ fit.coefficients
    assert np.all(np.abs(est - truth(probe)) <= fit.x_bound_at(probe))


def test_pieces_at_one_place_along_x_weigh_as_one_fixture() -> None:
    """A frame round a corridor, cut into a dozen fixtures (one per face and height), is
    bracketed by the same lines of both scans: where those lines fell is one draw, and all
    its intervals miss the truth together. Joined, they weigh and vote as one fixture, and
    the bound holds the truth; counted as twelve, they pulled x beyond it."""
    ms, _ = fixtures(20, 0.01, seed=7)
    frame_yz = [(y, z) for y in (-1.5, 1.5) for z in (0.5, 1.3, 2.1, 2.9)] + [
        (y, 3.7) for y in (-1.0, -0.3, 0.4, 1.1)
    ]
    frame = []
    for i, (y, z) in enumerate(frame_yz):
        p = np.array([[5.93 + 0.001 * (i % 3), y, z]])
        s = float(truth(p)[0])
        # Every piece's interval lies 5 mm beyond the truth, on the same side.
        frame.append(Measurement(*p[0], s + 0.005, s + 0.025, fixture=100 + i))
    joined = _cross_sections([replace(m, fixture=i) for i, m in enumerate(ms)] + frame, 0.005)
    assert {m.fixture for m in joined[20:]} == {joined[20].fixture}
    assert all(m.tiles == len(frame) for m in joined[20:])
    assert all(m.tiles == 1 for m in joined[:20])
    fit = fit_shifts(joined, PARAMS)
    assert fit.n_measurements == 21
    probe = np.column_stack(
        [np.linspace(0, 15, 40), np.linspace(-1.5, 1.5, 40), np.linspace(0.3, 3.6, 40)]
    )
    est = np.column_stack([np.ones(len(probe)), probe - fit.centre]) @ fit.coefficients
    assert np.all(np.abs(est - truth(probe)) <= fit.x_bound_at(probe))
