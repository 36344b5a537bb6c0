"""The method, step by step: register, detect both ways, group into anomalies, check the tube.

Seed paper, Fig. 2: reference model, comparison model, compare with a user threshold, show the
result. Each step is one module; this one only composes them, times them and keeps the
parameters with the result so it can be reproduced.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from tubewatch.compare.detect import ChangeResult, DetectionParams, detect_changes
from tubewatch.compare.objects import (
    Anomaly,
    AnomalyJSON,
    ObjectParams,
    add_envelope_intrusions,
    build_anomalies,
    group_points,
)
from tubewatch.compare.register import (
    RegistrationJSON,
    RegistrationParams,
    RegistrationResult,
    register,
)
from tubewatch.compare.scan_model import ScanModel
from tubewatch.compare.tube import (
    TubeParams,
    TubeProfile,
    TubeProfileJSON,
    analyse_tube,
    envelope_intrusions,
    min_clearance,
)
from tubewatch.io.viewer import ViewerArtefact
from tubewatch.scan.axis_estimate import estimate_geometry
from tubewatch.scan.geometry import ScannerGeometry
from tubewatch.scan.median import median
from tubewatch.scan.types import PointCloud, ProgressFn, no_progress


class PipelineParams(BaseModel):
    """Every algorithm parameter of a comparison, stored as JSON with its result."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    threshold_m: float = 0.02
    registration: RegistrationParams = RegistrationParams()
    detection: DetectionParams = DetectionParams()
    objects: ObjectParams = ObjectParams()
    tube: TubeParams = TubeParams()

    def with_threshold(self, threshold_m: float) -> PipelineParams:
        det = self.detection.model_copy(update={"threshold_m": threshold_m})
        return self.model_copy(update={"threshold_m": threshold_m, "detection": det})

    @classmethod
    def from_stored(cls, data: Mapping[str, Any]) -> tuple[PipelineParams, tuple[str, ...]]:
        """Parameters stored by this or an earlier version, and the fields it dropped.

        A comparison queued before an upgrade holds the parameters of the version that queued
        it; a field removed since (dotted path, e.g. ``"objects.min_extent_m"``) is dropped and
        named instead of failing the job. Every field this version knows is validated as
        strictly as ever (a wrong type or value still fails)."""
        kept, dropped = _known_fields(cls, data, "")
        return cls.model_validate(kept), tuple(dropped)


def _known_fields(
    model: type[BaseModel], data: Mapping[str, Any], prefix: str
) -> tuple[dict[str, Any], list[str]]:
    kept: dict[str, Any] = {}
    dropped: list[str] = []
    for name, value in data.items():
        field = model.model_fields.get(name)
        if field is None:
            dropped.append(prefix + name)
            continue
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel) and isinstance(value, Mapping):
            value, below = _known_fields(sub, value, f"{prefix}{name}.")
            dropped += below
        kept[name] = value
    return kept, dropped


class GeometryJSON(TypedDict):
    """Each scan's :class:`ScannerGeometry` as used, dumped as JSON (None: not known)."""

    reference: dict[str, Any] | None
    comparison: dict[str, Any] | None


class ComparisonJSON(TypedDict):
    """The ``tubewatch compare --json`` contract: :meth:`ComparisonResult.to_json_dict`."""

    registration: RegistrationJSON
    anomalies: list[AnomalyJSON]
    tube: TubeProfileJSON
    timings_s: dict[str, float]
    params: dict[str, Any]
    """:class:`PipelineParams` dumped as JSON."""
    reference_origin: list[float]
    noise_sigma_m: float
    unconfirmed_changes: int
    geometry: GeometryJSON


@dataclass(frozen=True, eq=False)
class ComparisonResult:
    """Everything one comparison produced.

    aligned_comparison: the comparison cloud mapped into the reference-local frame (origin of the
        reference). comparison_deviation_m (M,), reference_deviation_m (N,): signed point-to-plane
        distances, NaN without support. comparison_labels (M,), reference_labels (N,): anomaly id
        per point or -1. The reference's finite points are ``reference_points`` (N, 3).
    """

    registration: RegistrationResult
    anomalies: list[Anomaly]
    tube: TubeProfile
    timings_s: dict[str, float]
    params: PipelineParams
    reference_points: NDArray[np.float32]
    reference_origin: NDArray[np.float64]
    aligned_comparison: PointCloud
    comparison_deviation_m: NDArray[np.float32]
    reference_deviation_m: NDArray[np.float32]
    comparison_labels: NDArray[np.int32]
    reference_labels: NDArray[np.int32]
    changes: ChangeResult
    unconfirmed_changes: int = 0
    """Changes seen on one scan line only where lines are sparse: not raised (see objects)."""
    reference_geometry: ScannerGeometry | None = None
    comparison_geometry: ScannerGeometry | None = None
    """Each scan's scanner geometry as used (the comparison's in its own frame)."""

    def viewer_artefact(self, chainage_start_m: float) -> ViewerArtefact:
        """This result as the viewer and the exports read it (segment frame); chainage_start_m
        is the segment's start in the tube."""
        return ViewerArtefact(
            reference_points=self.reference_points,
            comparison_points=self.aligned_comparison.points,
            reference_deviation_m=self.reference_deviation_m,
            comparison_deviation_m=self.comparison_deviation_m,
            reference_labels=self.reference_labels,
            comparison_labels=self.comparison_labels,
            origin=self.reference_origin,
            T_reference_comparison=self.registration.T_reference_comparison,
            chainage_start_m=chainage_start_m,
        )

    def to_json_dict(self) -> ComparisonJSON:
        """The ``tubewatch compare --json`` contract."""
        return {
            "registration": self.registration.to_json_dict(),
            "anomalies": [a.to_json_dict() for a in self.anomalies],
            "tube": self.tube.to_json_dict(),
            "timings_s": dict(self.timings_s),
            "params": self.params.model_dump(mode="json"),
            "reference_origin": [float(v) for v in self.reference_origin],
            "noise_sigma_m": self.changes.noise_sigma_m,
            "unconfirmed_changes": self.unconfirmed_changes,
            "geometry": {
                "reference": _geometry_json(self.reference_geometry),
                "comparison": _geometry_json(self.comparison_geometry),
            },
        }


def _geometry_json(geometry: ScannerGeometry | None) -> dict[str, Any] | None:
    return None if geometry is None else geometry.model_dump(mode="json")


def compare(
    reference: PointCloud,
    comparison: PointCloud,
    params: PipelineParams = PipelineParams(),
    *,
    reference_geometry: ScannerGeometry | None = None,
    comparison_geometry: ScannerGeometry | None = None,
    T_init: NDArray[np.float64] | None = None,
    on_progress: ProgressFn = no_progress,
) -> ComparisonResult:
    """Compare a comparison scan with its segment's reference.

    Both clouds are local to their origins (chainages); the reference's frame is the frame of the
    result. Each scan's scanner geometry is the one given, else its cloud's viewpoint, else
    estimated from its points. ``T_init`` overrides the encoder's prior (4, 4).
    """
    with ThreadPoolExecutor(max_workers=1) as side:
        return _compare(
            reference,
            comparison,
            params,
            reference_geometry,
            comparison_geometry,
            T_init,
            on_progress,
            side,
        )


def _compare(
    reference: PointCloud,
    comparison: PointCloud,
    params: PipelineParams,
    reference_geometry: ScannerGeometry | None,
    comparison_geometry: ScannerGeometry | None,
    T_init: NDArray[np.float64] | None,
    on_progress: ProgressFn,
    side: ThreadPoolExecutor,
) -> ComparisonResult:
    """:func:`compare`, with a second thread ``side`` for work that needs nothing of the steps
    beside it: the comparison's axis while the reference's is estimated; each scan's line
    structure while its plane map is built, and its noise after; the reference's fixtures and
    the comparison's patches while registration fits; the tube's profile while the scans are
    compared, and each direction's deviations while its free-space test runs. numpy releases
    the GIL in its large kernels, so on two cores such work costs little time; each piece
    computes exactly what it computes alone. ``timings_s["tube"]`` is the profile's own time,
    alongside the other steps."""
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    ref_cloud = reference.finite()
    cmp_cloud = comparison.finite()
    ref = ref_cloud.points
    on_progress(0.0, "geometry")

    # 0. Each scanner's axis: as given, else the file's viewpoint, else estimated.
    t = time.perf_counter()
    cmp_geom_later = side.submit(_geometry_of, comparison_geometry, cmp_cloud)
    ref_geom = _geometry_of(reference_geometry, ref_cloud)
    cmp_geom = cmp_geom_later.result()
    timings["geometry"] = time.perf_counter() - t
    on_progress(0.02, "register")

    # 1. The reference as the stages see it: its plane map serves registration and detection.
    t = time.perf_counter()
    det = params.detection
    ref_model = ScanModel.build(ref, ref_geom, det.plane_voxel_m, side=side)

    # 2. Align the comparison to the reference: encoder prior, robust ICP, fixtures along x.
    reg = register(
        ref_cloud,
        cmp_cloud,
        params.registration,
        T_init=T_init,
        reference_map=(
            ref_model.planes if params.registration.voxel_size_m == det.plane_voxel_m else None
        ),
        reference_lines=ref_model.lines,
        reference_points=ref_model.points,
        on_progress=lambda f, s: on_progress(0.45 * f, s),
        side=side,
    )
    cmp_aligned = reg.apply(cmp_cloud.points)
    # The comparison's axis seen in the reference frame (registration moved its points).
    x_mid = float(median(cmp_cloud.points[:, 0]))
    cmp_model = ScanModel.build(
        cmp_aligned,
        cmp_geom.mapped(reg.T_reference_comparison, x_mid),
        det.plane_voxel_m,
        side=side,
    )
    timings["register"] = time.perf_counter() - t

    # 3. Changes both ways with a level of detection (Eq. 3 distances, M3C2's LoD, free space);
    # along x a change must hold over registration's bound there.
    on_progress(0.45, "detect")
    t = time.perf_counter()

    # 5 (early). The tube itself from the reference alone, beside detection (not beside
    # registration, whose KD-tree queries take both cores): centreline, gradient, diameter,
    # ovality; the envelope's clearance joins it at the end.
    # It reads the model's float64 points (what it would convert ``ref`` to: one copy less).
    def tube_profile(points: NDArray[np.float64]) -> tuple[TubeProfile, float]:
        t_tube = time.perf_counter()
        out = analyse_tube(points, params.tube, chainage_origin_m=float(reference.origin[0]))
        return out, time.perf_counter() - t_tube

    profile_later = side.submit(tube_profile, ref_model.points)
    changes = detect_changes(
        ref_model,
        cmp_model,
        det,
        registration_error_m=_reg_error(reg),
        x_bound=reg.x_bound_at,
        side=side,
    )
    timings["detect"] = time.perf_counter() - t
    # Beyond detection only the points and line spacings of the models are read: the rest
    # (plane maps, fitted planes, dense indexes) goes now.
    ref_points, ref_spacing = ref_model.points, ref_model.line_spacing_m
    cmp_spacing = cmp_model.line_spacing_m
    del ref_model, cmp_model

    # 4. Group changed points into anomaly objects; anything in the envelope is critical.
    on_progress(0.8, "objects")
    t = time.perf_counter()
    env_mask = (
        envelope_intrusions(cmp_aligned, params.tube.envelope) if params.tube.envelope else None
    )
    small = params.objects.min_partner_points
    cmp_groups = group_points(
        cmp_aligned, changes.comparison.changed, params.objects, small, cmp_spacing
    )
    ref_groups = group_points(
        ref_points, changes.reference.changed, params.objects, small, ref_spacing
    )
    objects = build_anomalies(
        cmp_aligned,
        changes.comparison.deviation_m,
        cmp_groups,
        ref_points,
        changes.reference.deviation_m,
        ref_groups,
        params.objects,
        chainage_origin_m=float(reference.origin[0]),
        in_envelope=env_mask,
        comparison_line_spacing_m=cmp_spacing,
        reference_line_spacing_m=ref_spacing,
        comparison_min_extent_x_m=changes.comparison.min_extent_x_m,
        reference_min_extent_x_m=changes.reference.min_extent_x_m,
        comparison_line_after_m=changes.comparison.line_after_m,
        reference_line_after_m=changes.reference.line_after_m,
    )
    if env_mask is not None:
        objects = add_envelope_intrusions(
            objects,
            cmp_aligned,
            changes.comparison.deviation_m,
            env_mask,
            params.objects.model_copy(update={"min_points": params.tube.envelope_min_points}),
            chainage_origin_m=float(reference.origin[0]),
        )
    anomalies, cmp_labels, ref_labels = (
        objects.anomalies,
        objects.comparison_labels,
        objects.reference_labels,
    )
    # The groups' member lists and the reference's float64 points are not needed beyond here.
    del cmp_groups, ref_groups, ref_points
    timings["objects"] = time.perf_counter() - t

    # 5. The tube itself (analysed alongside the steps above), and the envelope's clearance.
    on_progress(0.9, "tube")
    profile, timings["tube"] = profile_later.result()
    if params.tube.envelope is not None and env_mask is not None:
        t = time.perf_counter()
        profile = replace(
            profile,
            envelope_points=int(env_mask.sum()),
            min_clearance_m=min_clearance(cmp_aligned, params.tube.envelope),
        )
        timings["tube"] += time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    on_progress(1.0, "done")
    return ComparisonResult(
        registration=reg,
        anomalies=anomalies,
        tube=profile,
        timings_s=timings,
        params=params,
        # The reference's finite points as given (float32 to float64 and back is exact).
        reference_points=ref.astype(np.float32),
        reference_origin=reference.origin.copy(),
        aligned_comparison=PointCloud(
            cmp_aligned.astype(np.float32), dict(cmp_cloud.fields), reference.origin.copy()
        ),
        comparison_deviation_m=changes.comparison.deviation_m,
        reference_deviation_m=changes.reference.deviation_m,
        comparison_labels=cmp_labels,
        reference_labels=ref_labels,
        changes=changes,
        unconfirmed_changes=objects.unconfirmed,
        reference_geometry=ref_geom,
        comparison_geometry=cmp_geom,
    )


def _geometry_of(given: ScannerGeometry | None, cloud: PointCloud) -> ScannerGeometry:
    """The scanner geometry of a scan: given, else its viewpoint, else estimated from it."""
    if given is not None:
        return given
    from_file = ScannerGeometry.from_viewpoint(cloud.viewpoint)
    return from_file if from_file is not None else estimate_geometry(cloud)


def _reg_error(reg: RegistrationResult) -> float:
    """Registration error for the LoD: the misalignment part of the stable-structure RMS.

    Along the axis the error is handled by the detector's x tolerance instead; across it the
    fit on walls and floor is sub-millimetre to millimetres.
    """
    err = reg.alignment_error_m
    return float(err) if np.isfinite(err) else 0.05
