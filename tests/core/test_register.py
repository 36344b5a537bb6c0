"""Registration: known transforms recovered, the encoder's errors corrected, the real pair."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.sim_cases import corridor_pair
from tubewatch.compare.register import OUTDOOR_SCAN_PARAMS, RegistrationParams, register
from tubewatch.io import read_point_cloud
from tubewatch.scan.types import PointCloud

GENERIC = OUTDOOR_SCAN_PARAMS


def rigid(rx: float, ry: float, rz: float, t: tuple[float, float, float]) -> np.ndarray:
    """4x4 from rotation angles in degrees about x, then y, then z, and a translation."""
    a, b, c = np.deg2rad([rx, ry, rz])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = t
    return T


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error degrees) of T_est against T_true."""
    d = np.linalg.inv(T_true) @ T_est
    # The estimate may carry a tiny along-track scale and shear: compare its rotation part.
    u, _, vt = np.linalg.svd(d[:3, :3])
    rot = u @ vt
    angle = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


def mapping_rms(A_est: np.ndarray, A_true: np.ndarray, points: np.ndarray) -> float:
    p = points.astype(np.float64)
    diff = (p @ A_est[:3, :3].T + A_est[:3, 3]) - (p @ A_true[:3, :3].T + A_true[:3, 3])
    return float(np.sqrt((diff**2).sum(axis=1).mean()))


@pytest.mark.parametrize(
    "noise",
    [
        rigid(0, 0, 0, (0.05, 0.0, 0.0)),
        rigid(0.5, -0.3, 0.4, (-0.04, 0.03, -0.02)),
        rigid(-0.4, 0.2, -0.5, (0.03, -0.05, 0.04)),
    ],
)
def test_known_rigid_transform_is_recovered_from_noisy_guesses(noise: np.ndarray) -> None:
    pair = corridor_pair()
    ref = pair.reference
    T_true = rigid(0.3, -0.2, 0.5, (0.02, -0.015, 0.01))
    # The comparison is the reference seen from T_true: T_reference_comparison = T_true.
    pts = ref.points.astype(np.float64)
    moved = (pts - T_true[:3, 3]) @ T_true[:3, :3]
    cmp = PointCloud(moved.astype(np.float32), origin=ref.origin)
    # Along the corridor only the fixtures fix x: the default along-track step must find it.
    result = register(ref, cmp, RegistrationParams(estimate_scale=False), T_init=noise @ T_true)
    t_err, r_err = pose_error(result.T_reference_comparison, T_true)
    # Over the segment's own points: the estimate may carry a small along-track scale, which
    # moves its translation at x = 0 but not the fit where the points are.
    rms = mapping_rms(result.T_reference_comparison, T_true, cmp.points)
    # The rotation part carries the along-track shears the fixtures fix only to millimetres
    # (a shear of 1 mm per m reads as 0.06 degrees): the fit where the points are is what counts.
    assert rms < 0.003 and r_err < 0.1, (rms, t_err, r_err, result.notes)
    assert result.rmse_m < 0.008
    # The x uncertainty registration reports covers its actual x error where the points are.
    p = cmp.points.astype(np.float64)
    est = p @ result.T_reference_comparison[:3, :3].T + result.T_reference_comparison[:3, 3]
    true = p @ T_true[:3, :3].T + T_true[:3, 3]
    assert np.mean(np.abs(est[:, 0] - true[:, 0]) <= result.x_bound_at(est)) > 0.99


def test_encoder_scale_offset_and_yaw_are_corrected_against_truth() -> None:
    # The paper's 15 m corridor: six brackets a wall fix x, the scale and the yaw's shear.
    pair = corridor_pair(seed=3, length=15.0)
    A_true = np.asarray(pair.truth["A_reference_comparison_true"])
    prior = np.eye(4)
    prior[:3, 3] = pair.comparison.origin - pair.reference.origin
    before = mapping_rms(prior, A_true, pair.comparison.points)
    result = register(pair.reference, pair.comparison)
    after = mapping_rms(result.T_reference_comparison, A_true, pair.comparison.points)
    # The encoder alone is centimetres off (3 cm offset, 0.2 % scale); registration must do
    # far better: within 5 mm over the segment. (The 0.3 degree mount yaw shears x by 5 mm per
    # metre of y; the brackets of the two walls fix that shear to a few mm per metre.)
    assert before > 0.02
    assert after < 0.005, (before, after, result.notes)
    assert abs(result.scale_x - (A_true[0, 0] - 1)) < 1e-3


def test_degenerate_axis_keeps_the_encoder_value() -> None:
    """A featureless corridor (no fixtures, no pillars) cannot fix x: ICP must not drift."""
    from tubewatch.simulate import MoverParams, SceneParams, SimulationParams, simulate_pair

    plain = SceneParams(
        kind="corridor",
        length_m=6.0,
        pillars=(),
        cable_tray=False,
        bracket_spacing_m=100.0,
        guideway=False,
    )
    pair = simulate_pair(
        SimulationParams(
            scene=plain,
            reference_mover=MoverParams(speed_mps=0.5),
            comparison_mover=MoverParams(speed_mps=0.5, start_offset_m=0.03),
        )
    )
    result = register(pair.reference, pair.comparison)
    assert "x" in result.degenerate_axes
    prior_x = pair.comparison.origin[0] - pair.reference.origin[0]
    assert abs(result.T_reference_comparison[0, 3] - prior_x) < 1e-3


def test_real_scan_pair_registers_within_budget(shared_data) -> None:  # noqa: ANN001
    folder = shared_data / "real-registration"
    source = read_point_cloud(folder / "source.ply")
    target = read_point_cloud(folder / "target.ply")
    T_true = np.loadtxt(folder / "T_target_source.txt")
    for guess in (
        np.eye(4),
        rigid(1.5, -1.0, 2.0, (0.3, -0.2, 0.1)),
        rigid(-2, 1, -1.5, (0.8, 0.4, 0)),
    ):
        result = register(target, source, GENERIC, T_init=guess)
        t_err, r_err = pose_error(result.T_reference_comparison, T_true)
        assert t_err < 0.05 and r_err < 0.5, (guess, t_err, r_err)


def test_global_fallback_without_prior(shared_data) -> None:  # noqa: ANN001
    """No prior at all: FPFH + RANSAC (the paper's coarse step) then robust ICP."""
    folder = shared_data / "real-registration"
    source = read_point_cloud(folder / "source.ply")
    target = read_point_cloud(folder / "target.ply")
    T_true = np.loadtxt(folder / "T_target_source.txt")
    far = rigid(0, 0, 25, (3.0, -2.0, 0.0))
    pts = source.points.astype(np.float64) @ far[:3, :3].T + far[:3, 3]
    moved = PointCloud(pts.astype(np.float32))
    result = register(
        target, moved, GENERIC.model_copy(update={"global_fallback_voxel_m": 0.5}), global_init=True
    )
    t_err, r_err = pose_error(result.T_reference_comparison, T_true @ np.linalg.inv(far))
    assert result.method.startswith("fpfh")
    assert t_err < 0.05 and r_err < 0.5, (t_err, r_err)


def test_too_few_points_is_a_clear_error() -> None:
    tiny = PointCloud(np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="too few finite points"):
        register(tiny, tiny)
