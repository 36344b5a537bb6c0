"""Request and response schemas: XCreate in, XPublic out, XsPublic{data, count} for lists.

Lengths in metres, times in seconds, datetimes in UTC (ISO 8601). Coordinates (centroid,
bbox) are segment-local, in the reference scan's frame; ``chainage_m`` is tube chainage.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    model_validator,
)

from tubewatch.scan.geometry import ScannerGeometry, SensorSpec

Role = Literal["mover", "operator", "admin"]
ScanKind = Literal["reference", "comparison"]
JobStatus = Literal["queued", "running", "done", "failed"]
ReviewStatus = Literal["new", "acknowledged", "false_positive", "resolved"]
TrackState = Literal["new", "persisting", "growing"]
TrackStatus = Literal["open", "gone", "accepted"]
SectionShape = Literal["circular", "rectangular", "unknown"]

# --- the bounds of every value a client sends -------------------------------------------

MAX_ID = 2**31 - 1
"""Ids are the tables' INTEGER keys (32 bits in PostgreSQL): anything above is refused before it
reaches the database, whose driver would fail on it."""
MAX_SKIP = 2**63 - 1
"""OFFSET is a 64-bit integer in both databases."""
MAX_CHAINAGE_M = 1.0e7
"""10,000 km: beyond any tube, and small enough that lengths stay finite and exact to 1 mm."""
MIN_THRESHOLD_M, MAX_THRESHOLD_M = 0.005, 0.5
"""The change threshold a client may ask for (below 5 mm is the scanner's noise)."""


def _no_control_characters(text: str) -> str:
    if any(ord(c) < 32 or ord(c) == 127 for c in text):
        raise ValueError("control characters (NUL, newline, tab, ...) are not allowed in a name")
    return text


def _no_nul(text: str) -> str:
    if "\x00" in text:
        raise ValueError("NUL characters are not allowed")
    return text


DbId = Annotated[int, Field(ge=1, le=MAX_ID)]
Name = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=200),
    AfterValidator(_no_control_characters),
]
"""A name: trimmed first, then checked (so "   " is refused), one line, no NUL."""
OptionalName = Annotated[
    str,
    StringConstraints(strip_whitespace=True, max_length=200),
    AfterValidator(_no_control_characters),
]
Text = Annotated[str, Field(max_length=10_000), AfterValidator(_no_nul)]
"""Free text (descriptions, notes): any line breaks, no NUL (PostgreSQL cannot store it)."""
Chainage = Annotated[float, Field(ge=-MAX_CHAINAGE_M, le=MAX_CHAINAGE_M, allow_inf_nan=False)]
ThresholdM = Annotated[
    float,
    Field(
        ge=MIN_THRESHOLD_M,
        le=MAX_THRESHOLD_M,
        allow_inf_nan=False,
        description=f"Change threshold, metres ({MIN_THRESHOLD_M} to {MAX_THRESHOLD_M}).",
    ),
]


class _Request(BaseModel):
    """A request body: finite floats only (the JSON reader refuses NaN and Infinity too)."""

    model_config = ConfigDict(allow_inf_nan=False)


class _Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Message(BaseModel):
    detail: str


# --- tokens -----------------------------------------------------------------------------


class TokenCreate(_Request):
    role: Role
    name: OptionalName = ""


class TokenPublic(_Public):
    id: int
    name: str
    role: Role
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None


class TokenCreatedPublic(TokenPublic):
    token: str = Field(description="The bearer secret; shown once, only its sha256 is stored.")


class TokensPublic(BaseModel):
    data: list[TokenPublic]
    count: int


# --- tubes and segments -----------------------------------------------------------------


class TubeCreate(_Request):
    name: Name
    description: Text = ""


class TubePublic(_Public):
    id: int
    name: str
    description: str
    created_at: datetime
    segment_count: int = 0


class TubesPublic(BaseModel):
    data: list[TubePublic]
    count: int


class SegmentCreate(_Request):
    name: Name
    chainage_start_m: Chainage
    chainage_end_m: Chainage

    @model_validator(mode="after")
    def _ordered(self) -> SegmentCreate:
        if self.chainage_end_m <= self.chainage_start_m:
            raise ValueError(
                f"chainage_end_m ({self.chainage_end_m}) must be greater than "
                f"chainage_start_m ({self.chainage_start_m})"
            )
        return self


class SegmentReference(_Request):
    scan_id: DbId
    reason: Text = Field(default="", description="Kept on record.")


class SegmentPublic(_Public):
    id: int
    tube_id: int
    name: str
    chainage_start_m: float
    chainage_end_m: float
    reference_scan_id: int | None
    created_at: datetime
    length_m: float = 0.0
    scan_count: int = 0
    latest_comparison_id: int | None = None


class SegmentsPublic(BaseModel):
    data: list[SegmentPublic]
    count: int


class TubeInfoPublic(BaseModel):
    """Tube geometry of a segment from its latest finished comparison (seed paper Sec. 3.3)."""

    segment_id: int
    comparison_id: int | None
    measured_at: datetime | None
    summary: dict[str, Any] | None = Field(
        description="gradient, diameter, ovality, envelope clearance (the core's TubeProfile)"
    )


# --- movers -----------------------------------------------------------------------------


class MoverCreate(_Request):
    """A rail mover and its scanner: ``sensor`` needs ``axis_yz_m`` (or ``T_body_sensor``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: Name
    description: Text = ""
    sensor: SensorSpec


class MoverUpdate(_Request):
    """Fields to change; ``sensor`` replaces the whole sensor (scans keep what they stored)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: Name | None = None
    description: Text | None = None
    sensor: SensorSpec | None = None


class MoverPublic(_Public):
    id: int
    name: str
    description: str
    sensor: SensorSpec
    created_at: datetime
    updated_at: datetime


class MoversPublic(BaseModel):
    data: list[MoverPublic]
    count: int


# --- scans ------------------------------------------------------------------------------


class ScanPublic(_Public):
    id: int
    segment_id: int
    kind: ScanKind
    sha256: str
    format: str
    size_bytes: int
    original_filename: str
    point_count: int
    finite_point_count: int
    fields: dict[str, Any]
    bbox_min: list[float]
    bbox_max: list[float]
    sensor: dict[str, Any]
    mover_run_id: str | None
    mover_id: int | None = None
    geometry: ScannerGeometry | None = Field(
        default=None,
        description="The scanner's geometry stored with the scan: source given (a mover record, "
        "a run header, a bag's TF) or viewpoint (the file's); null: the core estimates it.",
    )
    captured_at: datetime | None
    uploaded_at: datetime
    is_reference: bool = False


class ScansPublic(BaseModel):
    data: list[ScanPublic]
    count: int


# --- comparisons and anomalies ----------------------------------------------------------


Coordinate = Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)]


class EnvelopeRequest(_Request):
    """The vehicle's clearance envelope: a circle in the cross-section, segment frame."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    centre_yz_m: tuple[Coordinate, Coordinate] = (0.0, 0.0)
    radius_m: float = Field(default=1.0, ge=0.05, le=5.0, allow_inf_nan=False)


class TubeRequest(_Request):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    envelope: EnvelopeRequest | None = None


class ComparisonParams(_Request):
    """The comparison parameters a client may set; every other one is the server's (stored
    with the comparison as ``params``, so a result can be reproduced)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    threshold_m: ThresholdM | None = None
    tube: TubeRequest | None = Field(
        default=None, description="tube.envelope: check the vehicle envelope's clearance."
    )


class ComparisonCreate(_Request):
    scan_id: DbId
    threshold_m: ThresholdM | None = None
    reference_scan_id: DbId | None = Field(
        default=None, description="Defaults to the segment's current reference scan."
    )
    params: ComparisonParams | None = Field(
        default=None, description="threshold_m and tube.envelope; the top-level threshold_m wins."
    )


class ScanPairGeometry(BaseModel):
    reference: ScannerGeometry | None
    comparison: ScannerGeometry | None


class ComparisonGeometryPublic(BaseModel):
    """The scanner geometry of each scan of a comparison.

    stored: each scan's geometry as stored with it; the worker hands the core those of source
    ``given`` and leaves the rest to it (it reads a file's VIEWPOINT itself, else estimates).
    used: what the core used for each scan (``given``, ``viewpoint`` or ``estimated``, with the
    estimate's uncertainty); null where the core did not report it.
    """

    stored: ScanPairGeometry
    used: ScanPairGeometry | None = None


class ComparisonPublic(_Public):
    id: int
    segment_id: int
    reference_scan_id: int
    scan_id: int
    status: JobStatus
    progress: float
    stage: str
    threshold_m: float
    params: dict[str, Any]
    registration: dict[str, Any] | None
    timings_s: dict[str, Any] | None
    tube: dict[str, Any] | None = None
    scan_tube: dict[str, Any] | None = Field(
        default=None, description="The comparison scan's own tube geometry (same measures)."
    )
    geometry: ComparisonGeometryPublic | None = None
    error: str | None
    trigger: str
    attempts: int
    anomaly_count: int = 0
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class ComparisonsPublic(BaseModel):
    data: list[ComparisonPublic]
    count: int


class ScanUploadPublic(ScanPublic):
    """The stored scan, and what the upload set off."""

    duplicate: bool = Field(description="The same file was already a scan of this segment.")
    became_reference: bool
    comparison_queued: bool
    comparison: ComparisonPublic | None
    note: str = ""


class AnomalyPublic(_Public):
    id: int
    comparison_id: int
    segment_id: int
    index: int
    kind: str = Field(description="appeared | missing | displaced | intrusion")
    centroid: list[float]
    bbox_min: list[float]
    bbox_max: list[float]
    chainage_m: float
    local_chainage_m: float
    max_deviation_m: float
    mean_deviation_m: float
    n_points: int
    n_points_comparison: int
    n_points_reference: int
    displacement_m: list[float] | None
    notes: list[str]
    severity: str = Field(description="low | medium | high | critical")
    in_envelope: bool
    review_status: ReviewStatus
    reviewed_by: str | None
    reviewed_at: datetime | None
    review_note: str
    track_id: int | None = Field(
        default=None, description="The object this is one sighting of (GET /tracks/{id})."
    )
    track_state: TrackState | None = Field(
        default=None, description="new | persisting | growing, against the previous run"
    )
    created_at: datetime


class AnomaliesPublic(BaseModel):
    data: list[AnomalyPublic]
    count: int


class AnomalyReview(_Request):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    review_status: ReviewStatus = Field(
        validation_alias=AliasChoices("status", "review_status"),
        description="new | acknowledged | false_positive | resolved",
    )
    note: Text = ""


# --- history: tracks, reference changes, geometry over time, the tube's overview --------


class AnomalyTrackPublic(_Public):
    """One object followed through a segment's runs against one reference.

    status: open (in the latest run), gone (a later run no longer shows it), accepted (a new
    reference was chosen while it was open). The measures are its latest sighting's."""

    id: int
    segment_id: int
    reference_scan_id: int | None
    status: TrackStatus
    kind: str
    chainage_m: float
    centroid: list[float]
    size_m: float
    max_deviation_m: float
    peak_deviation_m: float
    occurrences: int
    first_comparison_id: int | None
    last_comparison_id: int | None
    ended_comparison_id: int | None
    reference_change_id: int | None
    first_seen_at: datetime
    last_seen_at: datetime
    ended_at: datetime | None
    latest_state: TrackState | None = None


class AnomalyTracksPublic(BaseModel):
    data: list[AnomalyTrackPublic]
    count: int


class TrackEventPublic(BaseModel):
    """One run in a track's life: the anomaly it showed, or the run that no longer showed it
    (``gone``), or the reference change that accepted it (``accepted``)."""

    state: Literal["new", "persisting", "growing", "gone", "accepted"]
    comparison_id: int | None
    scan_id: int | None
    measured_at: datetime | None
    anomaly: AnomalyPublic | None = None
    reference_change_id: int | None = None


class AnomalyTrackHistoryPublic(AnomalyTrackPublic):
    timeline: list[TrackEventPublic]


class RebaselineCreate(BaseModel):
    """Accept a finished comparison's scan as the segment's new reference."""

    model_config = ConfigDict(extra="forbid")

    comparison_id: DbId
    reason: str = Field(
        min_length=3, max_length=10_000, description="Why (maintenance done, ...): on record."
    )


class ReferenceChangePublic(_Public):
    id: int
    segment_id: int
    previous_scan_id: int | None
    scan_id: int | None
    comparison_id: int | None
    reason: str
    changed_by: str
    changed_at: datetime


class ReferenceChangesPublic(BaseModel):
    data: list[ReferenceChangePublic]
    count: int


class GeometryPointPublic(BaseModel):
    """The tube's geometry as one scan saw it. Lengths in metres, gradient in per cent;
    diameter and ovality only for circular sections, width and height for rectangular ones."""

    source: Literal["reference", "comparison"]
    comparison_id: int
    scan_id: int
    measured_at: datetime | None
    section: SectionShape | None
    diameter_m: float | None = None
    ovality: float | None = None
    width_m: float | None = None
    height_m: float | None = None
    gradient_percent: float | None = None
    min_clearance_m: float | None = None


class GeometryHistoryPublic(BaseModel):
    segment_id: int
    data: list[GeometryPointPublic]
    count: int


class LastRunPublic(BaseModel):
    scan_id: int
    mover_run_id: str | None
    measured_at: datetime


class SegmentOverviewPublic(BaseModel):
    """One segment on the tube's chainage strip.

    anomaly_counts: anomalies of its last comparisons (at most 8), oldest first; trend:
    rising / falling / steady from the last two of them, none with fewer than two."""

    segment: SegmentPublic
    last_run: LastRunPublic | None
    latest_comparison: ComparisonPublic | None
    open_alarm_level: Literal["warning", "critical"] | None
    open_alarm_id: int | None
    open_tracks: int
    new_tracks: int
    growing_tracks: int
    anomaly_counts: list[int]
    trend: Literal["rising", "falling", "steady", "none"]


class TubeOverviewPublic(BaseModel):
    tube: TubePublic
    chainage_start_m: float | None
    chainage_end_m: float | None
    open_alarms: int
    segments: list[SegmentOverviewPublic]


# --- viewer links and reports ----------------------------------------------------------


class ViewerLinkPublic(BaseModel):
    comparison_id: int
    url: str = Field(description="Open this in a browser (or an iframe): the 3D viewer.")
    ticket: str
    expires_at: datetime


class ViewerSessionPublic(BaseModel):
    """What the viewer needs besides the points (``GET /viewer/viewer.npz``)."""

    tube_name: str
    segment: SegmentPublic
    comparison: ComparisonPublic
    anomalies: list[AnomalyPublic]
    chainage_offset_m: float = Field(description="Tube chainage of the viewer frame's x = 0.")
    envelope: dict[str, Any] | None = Field(description="params.tube.envelope, or None.")
    viewer_sha256: str
    expires_at: datetime


class DeviationProfilePublic(BaseModel):
    """|deviation| per chainage bin of both clouds (empty bins are None), and what the change
    decision rested on there.

    chainage_m: (B,) bin centres, tube chainage.  comparison_max_mm, comparison_p95_mm,
    reference_max_mm, reference_p95_mm: (B,), the max and the 95th percentile of |deviation| of
    all the points in a bin (context: noise, edges and shadows included).  threshold_mm: the
    comparison's threshold.

    The decision's measures (``decision`` False for comparisons stored before they were kept):
    comparison_changed_max_mm / reference_changed_max_mm: max |deviation| of the points that
    changed (appeared or moved in / went missing or moved out), None where none did;
    lod_median_mm, lod_p95_mm: the tolerance the points were held to (max of the threshold and
    the level of detection), median and 95th percentile; anomaly_points_per_m: changed or
    anomaly points that belong to an anomaly, per metre; other_changed_per_m: changed points in
    no anomaly (too small or unconfirmed), per metre.
    """

    model_config = ConfigDict(frozen=True)

    comparison_id: int
    bin_m: float
    threshold_mm: float
    chainage_m: list[float]
    comparison_max_mm: list[float | None]
    comparison_p95_mm: list[float | None]
    reference_max_mm: list[float | None]
    reference_p95_mm: list[float | None]
    points: int
    decision: bool = False
    comparison_changed_max_mm: list[float | None] = Field(default_factory=list)
    reference_changed_max_mm: list[float | None] = Field(default_factory=list)
    lod_median_mm: list[float | None] = Field(default_factory=list)
    lod_p95_mm: list[float | None] = Field(default_factory=list)
    anomaly_points_per_m: list[float] = Field(default_factory=list)
    other_changed_per_m: list[float] = Field(default_factory=list)


# --- health -----------------------------------------------------------------------------


class HealthStatusPublic(BaseModel):
    """What anyone learns from GET /health: ok or degraded, nothing about the deployment."""

    model_config = ConfigDict(extra="forbid")  # so an admin's answer is never read as this one

    status: Literal["ok", "degraded"]


class HealthPublic(HealthStatusPublic):
    """The checks behind the status (an admin's GET /health, readiness' ``details``)."""

    mode: Literal["embedded", "distributed"]
    database: str
    migrations: str
    broker: str
    storage: str = Field(
        description="The file store: ``ok (local directory)``, ``ok (s3 s3://bucket/prefix)``, "
        "or what is wrong with it."
    )
    workers: int = Field(description="Worker processes seen within the staleness window.")
    version: str


class LivePublic(BaseModel):
    status: Literal["alive"] = "alive"


class ReadinessPublic(BaseModel):
    status: Literal["ready", "not ready"]
    details: HealthPublic | None = Field(
        default=None,
        description="The checks behind the answer (mode, database, migrations, broker, workers, "
        "version): for an admin token only.",
    )
