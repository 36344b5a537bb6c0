"""tubewatch.simulate: geometry, counts, changes, mover errors and deskew against known truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tubewatch.scan.assemble import assemble, assemble_with_stats
from tubewatch.scan.types import PointCloud
from tubewatch.simulate import (
    Change,
    MoverParams,
    Part,
    SceneParams,
    SensorParams,
    SimulatedRun,
    SimulationParams,
    apply_changes,
    scene_parts,
    simulate_pair,
    simulate_run,
    write_pair,
)

SIGMA = 0.010
NO_ERRORS = MoverParams()


def assembled(run: SimulatedRun, deskew: bool = True) -> tuple[PointCloud, np.ndarray]:
    cloud = assemble(run.lines, run.odometry, run.sensor.assemble_params(deskew=deskew))
    return cloud, run.point_labels(cloud)


def of(run: SimulatedRun, cloud: PointCloud, labels: np.ndarray, name: str) -> np.ndarray:
    """(n, 3) float64 absolute points of one part."""
    return cloud.absolute()[labels == run.part_index(name)]


@pytest.fixture(scope="module")
def corridor_run() -> SimulatedRun:
    return simulate_run(
        SceneParams(length_m=4.0), SensorParams(), MoverParams(speed_mps=1.0), seed=1
    )


def test_corridor_walls_floor_lie_where_the_scene_puts_them(corridor_run: SimulatedRun) -> None:
    cloud, labels = assembled(corridor_run)
    for name, y_wall in (("wall_left", 1.1), ("wall_right", -1.1)):
        p = of(corridor_run, cloud, labels, name)
        # Near the sensor's height (1.5 m) the beams meet the wall almost square on, so the
        # spread across the wall is the range noise itself.
        square_on = p[np.abs(p[:, 2] - 1.45) < 0.05]
        assert len(square_on) > 1000
        assert square_on[:, 1].mean() == pytest.approx(y_wall, abs=1.5e-3)
        assert 0.85 * SIGMA < square_on[:, 1].std() < 1.15 * SIGMA
    floor = of(corridor_run, cloud, labels, "floor")
    assert abs(floor[:, 2].mean()) < 1.5e-3
    assert floor[:, 2].std() < 1.1 * SIGMA
    guideway = of(corridor_run, cloud, labels, "guideway")
    assert guideway[:, 2].mean() == pytest.approx(0.08, abs=1.5e-3)  # top of the 8 cm rail
    assert np.abs(guideway[:, 1]).max() < 0.25 + 4 * SIGMA
    # The 180-degree view looks down from the mast: nothing above it, ceiling unseen.
    assert cloud.points[:, 2].max() < 1.5 + 5 * SIGMA
    assert not np.any(labels == corridor_run.part_index("ceiling"))


def test_tube_wall_is_a_circle_of_the_given_diameter() -> None:
    scene = SceneParams(kind="tube", length_m=3.0)
    assert scene.bracket_spacing_m == 3.0  # the tube's defaults, not the corridor's
    run = simulate_run(scene, SensorParams(), MoverParams(speed_mps=1.0), seed=2)
    cloud, labels = assembled(run)
    wall = of(run, cloud, labels, "tube_wall")
    radius = np.hypot(wall[:, 1], wall[:, 2] - 1.75)
    sagitta = 1.75 * (1 - math.cos(math.pi / scene.tube_sides))
    assert radius.mean() == pytest.approx(1.75 - sagitta / 2, abs=1e-3)
    assert radius.std() < 1.1 * SIGMA
    for name in ("guideway", "cable_tray", "bracket_L00", "bracket_R00"):
        assert np.sum(labels == run.part_index(name)) > 50, name


def test_default_corridor_gives_the_papers_point_count() -> None:
    run = simulate_run(SceneParams(), SensorParams(), MoverParams(), seed=0)
    # 15 m at 0.3 m/s = 50 s; 20 Hz -> 1000 lines of 3750 * 180 / 360 = 1875 beams.
    assert len(run.lines) == 1000
    assert all(len(ln.ranges_m) == 1875 for ln in run.lines)
    cloud = assemble(run.lines, run.odometry, run.sensor.assemble_params())
    assert abs(len(cloud) - 1_800_000) <= 180_000
    assert len(cloud) == 1000 * 1875  # a closed corridor: every beam returns
    assert cloud.points[:, 0].min() >= -0.01 and cloud.points[:, 0].max() <= 15.01


def test_beams_per_line_follow_rotation_rate_and_field_of_view() -> None:
    assert SensorParams(rotation_hz=40).beams_per_turn == 1875
    assert SensorParams(fov_deg=360).beams_per_line == 3750
    run = simulate_run(
        SceneParams(length_m=1.0),
        SensorParams(fov_deg=360, rotation_hz=40),
        MoverParams(speed_mps=1.0),
    )
    assert len(run.lines) == 40 and len(run.lines[0].ranges_m) == 1875
    cloud, labels = assembled(run)
    assert np.any(labels == run.part_index("ceiling"))  # 360 degrees see the ceiling too
    with pytest.raises(ValueError, match="whole number of beams"):
        SensorParams(rotation_hz=33)


def test_range_limit_and_dropouts_are_dropped_by_assembly() -> None:
    sensor = SensorParams(max_range_m=1.6, dropout_fraction=0.1)
    run = simulate_run(SceneParams(length_m=1.0), sensor, MoverParams(speed_mps=1.0), seed=3)
    ranges = np.concatenate([ln.ranges_m for ln in run.lines])
    assert np.isnan(ranges).mean() == pytest.approx(0.1, abs=0.01)
    assert np.isinf(ranges).sum() > 1000  # the corners lie beyond 1.6 m: no return
    result = assemble_with_stats(run.lines, run.odometry, sensor.assemble_params())
    assert result.stats.n_nonfinite == np.sum(~np.isfinite(ranges))
    assert result.stats.n_points == np.sum(np.isfinite(ranges) & (ranges >= 0.05))
    sensor_at = np.array([0.0, 0.0, 1.5])
    reach = np.linalg.norm(result.cloud.points[:, 1:] - sensor_at[1:], axis=1)
    assert reach.max() <= 1.6


def test_runs_are_deterministic_per_seed() -> None:
    args = (SceneParams(length_m=0.5), SensorParams(), MoverParams(speed_mps=1.0))
    a, b, c = simulate_run(*args, seed=7), simulate_run(*args, seed=7), simulate_run(*args, seed=8)
    np.testing.assert_array_equal(a.lines[3].ranges_m, b.lines[3].ranges_m)
    assert not np.array_equal(a.lines[3].ranges_m, c.lines[3].ranges_m)


def _pillar_pair(**comparison: float) -> tuple:  # type: ignore[type-arg]
    mover = MoverParams(speed_mps=0.1, start_m=4.75, end_m=5.25)
    params = SimulationParams(
        scene=SceneParams(length_m=10.0),
        reference_mover=mover,
        comparison_mover=mover,
        changes=(Change(kind="move", target="pillar_10", displacement_m=(0.025, 0.05, 0.0)),),
        seed=4,
    )
    return params, simulate_pair(params)


def test_a_moved_pillar_moves_by_its_displacement_and_truth_boxes_hold() -> None:
    _, pair = _pillar_pair()
    # Local coordinates: the truth's boxes are in the reference cloud's frame.
    before = pair.reference.points[
        pair.reference_labels == pair.reference_run.part_index("pillar_10")
    ].astype(np.float64)
    after = pair.comparison.points[
        pair.comparison_labels == pair.comparison_run.part_index("pillar_10")
    ].astype(np.float64)
    assert len(before) > 1000 and len(after) > 1000
    tops_b, tops_a = before[before[:, 2] > 0.99], after[after[:, 2] > 0.99]
    shift = tops_a.mean(axis=0) - tops_b.mean(axis=0)
    assert shift[0] == pytest.approx(0.025, abs=4e-3)  # lines every 5 mm
    assert shift[1] == pytest.approx(0.05, abs=2e-3)
    (change,) = pair.truth["changes"]
    assert change["kind"] == "displaced" and change["object"] == "pillar_10"
    np.testing.assert_allclose(change["displacement_reference_m"], [0.025, 0.05, 0.0])
    for points, box in ((before, change["aabb_before_m"]), (after, change["aabb_after_m"])):
        # The pillar stands at y < 0: its +y side faces the sensor and lies on the box's max y.
        side = points[(points[:, 2] > 0.2) & (points[:, 2] < 0.9)]
        assert side[:, 1].mean() == pytest.approx(box["max"][1], abs=2e-3)
        assert side[:, 0].mean() == pytest.approx((box["min"][0] + box["max"][0]) / 2, abs=3e-3)
        assert box["min"][2] == pytest.approx(0.0) and box["max"][2] == pytest.approx(1.0)
    # Everything else stayed: the untouched wall is where it was.
    walls = [
        (pc.absolute()[lb == run.part_index("wall_left")][:, 1]).mean()
        for pc, lb, run in (
            (pair.reference, pair.reference_labels, pair.reference_run),
            (pair.comparison, pair.comparison_labels, pair.comparison_run),
        )
    ]
    assert walls[0] == pytest.approx(walls[1], abs=1e-3)


PLATE = Part(
    name="plate", centre_m=(2.5, 0.6, 0.6), size_m=(0.8, 0.1, 0.8), rpy_deg=(0.0, 0.0, 45.0)
)


def _plate_distance(
    points: np.ndarray, plate: Part = PLATE, A: np.ndarray | None = None
) -> np.ndarray:
    """Signed distance (n,) of points to the plate's sensor-side face, optionally with the face
    mapped by the affine A (scene -> cloud)."""
    normal = -plate.rotation()[:, 1]  # the face towards -y looks at the sensor
    d = normal @ (np.asarray(plate.centre_m) + 0.5 * plate.size_m[1] * normal)
    if A is not None:
        # n . p = d with p = L^-1 (p' - b)  ->  (L^-T n) . p' = d + n . L^-1 b
        L_inv = np.linalg.inv(A[:3, :3])
        d, normal = d + normal @ L_inv @ A[:3, 3], L_inv.T @ normal
        d, normal = d / np.linalg.norm(normal), normal / np.linalg.norm(normal)
    return np.asarray(points @ normal - d)


def _plate_face(points: np.ndarray, plate: Part = PLATE) -> np.ndarray:
    """(n,) mask of the plate's points on its broad face: not its top edge nor its narrow ends."""
    u = (points - np.asarray(plate.centre_m)) @ plate.rotation()[:, 0]
    return np.asarray((np.abs(u) < 0.3) & (points[:, 2] < 0.95))


def test_deskew_removes_the_motion_during_one_rotation() -> None:
    """At 1.7 m/s and 20 Hz (speed rippling by 20 %) a yawed plate seen late in the rotation
    sits ~v * dt off without per-beam timing, as the true poses predict; with it, at noise level."""
    scene = SceneParams(length_m=5.0, pillars=(), extra_parts=(PLATE,))
    mover = MoverParams(speed_mps=1.7, speed_ripple_fraction=0.2, speed_ripple_period_s=1.0)
    run = simulate_run(scene, SensorParams(), mover, seed=6)
    cloud, labels = assembled(run, deskew=True)
    plate = of(run, cloud, labels, "plate")
    face = plate[_plate_face(plate)]
    assert len(face) > 300
    dist = _plate_distance(face)
    assert abs(dist.mean()) < 1.5e-3
    assert dist.std() < 1.1 * SIGMA

    skewed, labels_s = assembled(run, deskew=False)
    on_plate = labels_s == run.part_index("plate")
    plate_s = skewed.absolute()[on_plate]
    on_face = _plate_face(plate_s)
    t_beam = skewed.fields["timestamp_s"][on_plate][on_face]
    t_line = np.array([ln.timestamp_s for ln in run.lines])[
        skewed.fields["line"][on_plate][on_face]
    ]
    # The +y side is swept in the second half of the rotation: 12.5-25 ms after the line starts.
    assert 0.0125 < (t_beam - t_line).mean() < 0.025
    # Placed where the mover was at the line's start, i.e. too far back in x by the distance
    # travelled since, seen along the face normal (45 degrees off x).
    travelled = run.true_poses.position_m(t_beam) - run.true_poses.position_m(t_line)
    predicted = -travelled.mean() * math.sin(math.radians(45))
    assert _plate_distance(plate_s[on_face]).mean() == pytest.approx(predicted, abs=1.5e-3)
    assert predicted < -0.015


def test_encoder_and_mount_errors_show_as_predicted() -> None:
    """Scale 0.2 %, start offset 3 cm and 0.3 deg mount yaw shift a plate 10.5 m down the
    corridor by what the truth's affine map says; the map brings it back onto the reference."""
    plate = PLATE.moved((8.0, 0.0, 0.0))
    scene = SceneParams(length_m=11.5, pillars=(), extra_parts=(plate,))
    errors = MoverParams(
        speed_mps=1.7, encoder_scale_error=0.002, start_offset_m=0.03, mount_yaw_error_deg=0.3
    )
    # Both runs start on the same spot so their odometry can be compared sample by sample.
    params = SimulationParams(
        scene=scene,
        reference_mover=MoverParams(speed_mps=1.7),
        comparison_mover=errors,
        random_line_phase=False,
    )
    pair = simulate_pair(params)
    truth = pair.truth
    run = pair.comparison_run
    on_plate = pair.comparison_labels == run.part_index("plate")
    pts = pair.comparison.absolute()[on_plate]
    face = pts[_plate_face(pts, plate)]
    assert len(face) > 200
    # Predicted x shift at the plate: offset + scale * 10.5 m + yaw shear * y, along the normal.
    dx = 0.03 + 0.002 * 10.5 + 1.002 * math.tan(math.radians(0.3)) * 0.6
    assert _plate_distance(face, plate).mean() == pytest.approx(
        dx * math.sin(math.radians(45)), abs=3e-3
    )
    A_cmp = np.asarray(truth["runs"]["comparison"]["A_cloud_scene"])
    assert abs(_plate_distance(face, plate, A_cmp).mean()) < 1.5e-3
    # Through the truth comparison -> reference map, the plate lands on the reference plate.
    A_ref = np.asarray(truth["runs"]["reference"]["A_cloud_scene"])
    np.testing.assert_allclose(A_ref, np.eye(4), atol=1e-12)  # the error-free reference
    A_rc = np.asarray(truth["A_reference_comparison_true"])
    back = face @ A_rc[:3, :3].T + A_rc[:3, 3]
    assert abs(_plate_distance(back, plate).mean()) < 1.5e-3
    assert truth["scale_x_reference_comparison"] == pytest.approx(1 / 1.002)
    T = np.asarray(truth["T_reference_comparison_true"])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    rigid_back = face @ T[:3, :3].T + T[:3, 3]
    assert abs(_plate_distance(rigid_back, plate).mean()) < truth["rigid_residual_m"]["max"]
    # The reported odometry: (1 + scale) * travelled + offset.
    ref_odo, cmp_odo = pair.reference_run.odometry, pair.comparison_run.odometry
    np.testing.assert_allclose(cmp_odo.chainage_m, 0.03 + 1.002 * ref_odo.chainage_m, atol=1e-9)


def test_rocking_mover_needs_its_imu() -> None:
    scene = SceneParams(length_m=3.0)
    wobble = {"speed_mps": 1.0, "attitude_wobble_deg": 1.0, "attitude_wobble_period_s": 1.5}
    spreads = []
    for imu in (True, False):
        run = simulate_run(scene, SensorParams(), MoverParams(imu=imu, **wobble), seed=9)
        assert (run.odometry.attitude_wxyz is not None) == imu
        cloud, labels = assembled(run)
        wall = of(run, cloud, labels, "wall_left")
        square_on = wall[np.abs(wall[:, 2] - 1.45) < 0.05]
        spreads.append(square_on[:, 1].std())
        if imu:
            assert square_on[:, 1].mean() == pytest.approx(1.1, abs=1.5e-3)
    assert spreads[0] < 1.15 * SIGMA
    assert spreads[1] > 1.5 * SIGMA  # 1 deg of roll at 1.5 m sways the wall by ~2.6 cm


def test_truth_is_json_and_write_pair_writes_three_files(tmp_path: Path) -> None:
    debris = Part(name="debris", centre_m=(1.0, 0.1, 0.11), size_m=(0.08, 0.08, 0.06))
    params = SimulationParams(
        scene=SceneParams(length_m=2.0, pillars=()),
        reference_mover=MoverParams(speed_mps=1.0),
        comparison_mover=MoverParams(speed_mps=1.0, start_offset_m=0.03),
        changes=(Change(kind="remove", target="bracket_L00"), Change(kind="add", part=debris)),
    )
    progress: list[float] = []
    pair = simulate_pair(params, on_progress=lambda f, stage: progress.append(f))
    assert progress == sorted(progress) and progress[-1] == 1.0
    kinds = {c["object"]: c for c in pair.truth["changes"]}
    assert (
        kinds["bracket_L00"]["kind"] == "missing" and kinds["bracket_L00"]["aabb_after_m"] is None
    )
    assert kinds["bracket_L00"]["points_before"] > 0 and kinds["bracket_L00"]["points_after"] == 0
    assert kinds["debris"]["kind"] == "appeared" and kinds["debris"]["points_after"] > 20
    assert pair.truth["n_points"] == {
        "reference": len(pair.reference),
        "comparison": len(pair.comparison),
    }
    assert np.array_equal(pair.reference.origin, pair.comparison.origin)

    written: dict[str, int] = {}

    def writer(path: Path, cloud: PointCloud) -> None:
        np.save(path.with_suffix(".npy"), cloud.points)
        path.write_text("stand-in")
        written[path.name] = len(cloud)

    files = write_pair(pair, tmp_path / "out", writer)
    assert written == {"reference.pcd": len(pair.reference), "comparison.pcd": len(pair.comparison)}
    truth = json.loads(files.truth.read_text())
    assert truth["params"] == params.model_dump(mode="json")
    assert SimulationParams.model_validate(truth["params"]) == params  # reproducible from truth


def test_changes_are_checked() -> None:
    parts = scene_parts(SceneParams(length_m=5.0))
    with pytest.raises(ValueError, match="no such part"):
        apply_changes(parts, [Change(kind="remove", target="pillar_99")])
    with pytest.raises(ValueError, match="already has one"):
        apply_changes(parts, [Change(kind="add", part=parts[0])])
    with pytest.raises(ValueError, match="more than once"):
        apply_changes(parts, [Change(kind="remove", target="floor")] * 2)
    with pytest.raises(ValueError, match="no change"):
        Change(kind="move", target="pillar_05")
    with pytest.raises(ValueError, match="needs `part`"):
        Change(kind="add", target="pillar_05")
    moved = apply_changes(
        parts, [Change(kind="move", target="bracket_L00", displacement_m=(0.03, 0, 0))]
    )
    old = next(p for p in parts if p.name == "bracket_L00")
    new = next(p for p in moved if p.name == "bracket_L00")
    assert new.centre_m[0] == pytest.approx(old.centre_m[0] + 0.03)
