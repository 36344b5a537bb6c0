"""The along-track fit from fixture intervals: a known shift model is recovered, a moved fixture
does not bend it, and the bound it reports covers the truth."""

from __future__ import annotations

import numpy as np

from tubewatch.compare.register.along_track import AlongTrackParams, Measurement, fit_shifts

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
