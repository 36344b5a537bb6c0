"""SQLAlchemy 2.0 models. The database holds paths and hashes of stored files, never points.

Coordinates (centroids, bounding boxes) are in the reference scan's local frame, the segment
frame of the seed paper's Section 3.3; ``chainage_m`` columns are tube chainage, i.e. the
segment's ``chainage_start_m`` plus the local value. Later migrations add their own tables
(alarms, webhooks, outbox, mover runs) to this same ``Base.metadata``.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

ROLES = ("mover", "operator", "admin")
SCAN_KINDS = ("reference", "comparison")
JOB_STATUSES = ("queued", "running", "done", "failed")
ANOMALY_KINDS = ("appeared", "missing", "displaced", "intrusion")
"""What the core reports today; the column is not constrained, so new kinds need no migration."""
REVIEW_STATUSES = ("new", "acknowledged", "false_positive", "resolved")

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

JSONType = sa.JSON().with_variant(JSONB(), "postgresql")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(sa.TypeDecorator[datetime]):
    """Timezone-aware UTC on the way out, on SQLite (which stores no zone) as on PostgreSQL."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: sa.Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _one_of(column: str, values: tuple[str, ...]) -> sa.CheckConstraint:
    allowed = ", ".join(f"'{v}'" for v in values)
    return sa.CheckConstraint(f"{column} IN ({allowed})", name=f"{column}_allowed")


class Base(DeclarativeBase):
    metadata = sa.MetaData(naming_convention=NAMING)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSONType}


class ApiToken(Base):
    """A bearer token; only the sha256 of the secret is kept."""

    __tablename__ = "api_tokens"
    __table_args__ = (_one_of("role", ROLES),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200))
    role: Mapped[str] = mapped_column(sa.String(16))
    token_hash: Mapped[str] = mapped_column(sa.String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[datetime | None]
    revoked_at: Mapped[datetime | None]


class Tube(Base):
    __tablename__ = "tubes"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200), unique=True)
    description: Mapped[str] = mapped_column(sa.Text, default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    segments: Mapped[list[Segment]] = relationship(
        back_populates="tube", cascade="all, delete-orphan", order_by="Segment.chainage_start_m"
    )


class Segment(Base):
    """A stretch of tube between two chainages, with its current reference scan."""

    __tablename__ = "segments"
    __table_args__ = (
        sa.UniqueConstraint("tube_id", "name", name="uq_segments_tube_id_name"),
        sa.CheckConstraint("chainage_end_m > chainage_start_m", name="chainage_order"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    tube_id: Mapped[int] = mapped_column(sa.ForeignKey("tubes.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(sa.String(200))
    chainage_start_m: Mapped[float] = mapped_column(sa.Float)
    chainage_end_m: Mapped[float] = mapped_column(sa.Float)
    reference_scan_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("scans.id", ondelete="SET NULL", use_alter=True)
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    tube: Mapped[Tube] = relationship(back_populates="segments")
    reference_scan: Mapped[Scan | None] = relationship(foreign_keys=[reference_scan_id])


class Mover(Base):
    """A rail mover and its scanner as its calibration states it (``sensor``: a SensorSpec)."""

    __tablename__ = "movers"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200), unique=True)
    description: Mapped[str] = mapped_column(sa.Text, default="")
    sensor: Mapped[dict[str, Any]] = mapped_column(JSONType)
    """``tubewatch.scan.geometry.SensorSpec`` as JSON."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class Scan(Base):
    """One uploaded point-cloud file of a segment (content-addressed on disk)."""

    __tablename__ = "scans"
    __table_args__ = (_one_of("kind", SCAN_KINDS),)

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    kind: Mapped[str] = mapped_column(sa.String(16))
    sha256: Mapped[str] = mapped_column(sa.String(64), index=True)
    path: Mapped[str] = mapped_column(sa.String(500))
    """Relative to the data directory."""
    format: Mapped[str] = mapped_column(sa.String(8))
    size_bytes: Mapped[int] = mapped_column(sa.BigInteger)
    original_filename: Mapped[str] = mapped_column(sa.String(500), default="")
    point_count: Mapped[int] = mapped_column(sa.Integer)
    finite_point_count: Mapped[int] = mapped_column(sa.Integer)
    fields: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    bbox_min: Mapped[list[float]] = mapped_column(JSONType)
    bbox_max: Mapped[list[float]] = mapped_column(JSONType)
    sensor: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    mover_run_id: Mapped[str | None] = mapped_column(sa.String(200), index=True)
    mover_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("movers.id", ondelete="SET NULL"), index=True
    )
    geometry: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    """The scanner's geometry (``ScannerGeometry`` as JSON: source ``given`` from a mover record,
    a run header or a bag, ``viewpoint`` from the file), or None: the core estimates it."""
    captured_at: Mapped[datetime | None]
    uploaded_at: Mapped[datetime] = mapped_column(default=utcnow)
    uploaded_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )


class Comparison(Base):
    """A comparison job: one scan aligned to the segment's reference, then compared."""

    __tablename__ = "comparisons"
    __table_args__ = (_one_of("status", JOB_STATUSES),)

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    reference_scan_id: Mapped[int] = mapped_column(sa.ForeignKey("scans.id", ondelete="CASCADE"))
    scan_id: Mapped[int] = mapped_column(sa.ForeignKey("scans.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(sa.String(16), default="queued", index=True)
    progress: Mapped[float] = mapped_column(sa.Float, default=0.0)
    stage: Mapped[str] = mapped_column(sa.String(64), default="queued")
    threshold_m: Mapped[float] = mapped_column(sa.Float)
    params: Mapped[dict[str, Any]] = mapped_column(JSONType)
    registration: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    timings_s: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    tube_summary: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    """The reference's tube geometry as the core measured it (its TubeProfile's summary)."""
    scan_tube_summary: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    """The same measures of the aligned comparison scan: the tube as this run saw it
    (migration 0004), so geometry can be followed run by run."""
    geometry: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    """What the worker gave the core for each scan and what the core says it used
    (``ComparisonGeometryPublic``)."""
    error: Mapped[str | None] = mapped_column(sa.Text)
    trigger: Mapped[str] = mapped_column(sa.String(16), default="api")
    attempts: Mapped[int] = mapped_column(sa.Integer, default=0)
    owner: Mapped[str | None] = mapped_column(sa.String(200))
    """hostname:pid of the worker running it; with heartbeat_at, tells a live owner."""
    heartbeat_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    requested_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )

    segment: Mapped[Segment] = relationship()


class Anomaly(Base):
    """One anomaly of a comparison, with the operator's review."""

    __tablename__ = "anomalies"
    __table_args__ = (
        # One set of anomalies per comparison, however often the task runs.
        sa.UniqueConstraint("comparison_id", "index", name="uq_anomalies_comparison_id_index"),
        _one_of("review_status", REVIEW_STATUSES),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    comparison_id: Mapped[int] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="CASCADE"), index=True
    )
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(sa.Integer)
    """The core's anomaly id within its comparison (the label value in the viewer artefact)."""
    kind: Mapped[str] = mapped_column(sa.String(16))
    centroid: Mapped[list[float]] = mapped_column(JSONType)
    bbox_min: Mapped[list[float]] = mapped_column(JSONType)
    bbox_max: Mapped[list[float]] = mapped_column(JSONType)
    local_chainage_m: Mapped[float] = mapped_column(sa.Float)
    """Chainage in the scan files' own x (the core's ``chainage_m``)."""
    chainage_m: Mapped[float] = mapped_column(sa.Float)
    """Tube chainage (``backend.services.chainage.file_to_tube_m`` + the local value)."""
    max_deviation_m: Mapped[float] = mapped_column(sa.Float)
    mean_deviation_m: Mapped[float] = mapped_column(sa.Float)
    n_points: Mapped[int] = mapped_column(sa.Integer)
    n_points_comparison: Mapped[int] = mapped_column(sa.Integer, default=0)
    n_points_reference: Mapped[int] = mapped_column(sa.Integer, default=0)
    displacement_m: Mapped[list[float] | None] = mapped_column(JSONType)
    """For ``displaced``: the move from the reference position, metres, segment frame."""
    notes: Mapped[list[str]] = mapped_column(JSONType, default=list)
    severity: Mapped[str] = mapped_column(sa.String(32))
    in_envelope: Mapped[bool] = mapped_column(sa.Boolean)
    review_status: Mapped[str] = mapped_column(sa.String(16), default="new", index=True)
    reviewed_by: Mapped[str | None] = mapped_column(sa.String(200))
    reviewed_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )
    reviewed_at: Mapped[datetime | None]
    review_note: Mapped[str] = mapped_column(sa.Text, default="")
    track_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("anomaly_tracks.id", ondelete="SET NULL"), index=True
    )
    """The object this anomaly is one sighting of (migration 0004)."""
    track_state: Mapped[str | None] = mapped_column(sa.String(16))
    """new | persisting | growing (``TRACK_STATES``); None until the comparison is tracked."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Artefact(Base):
    """A file a comparison produced (viewer NPZ, aligned cloud), content-addressed on disk."""

    __tablename__ = "artefacts"
    __table_args__ = (
        sa.UniqueConstraint("comparison_id", "name", name="uq_artefacts_comparison_id_name"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    comparison_id: Mapped[int] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="CASCADE"), index=True
    )
    name: Mapped[str] = mapped_column(sa.String(64))
    path: Mapped[str] = mapped_column(sa.String(500))
    sha256: Mapped[str] = mapped_column(sa.String(64))
    size_bytes: Mapped[int] = mapped_column(sa.BigInteger)
    media_type: Mapped[str] = mapped_column(sa.String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WorkerHeartbeat(Base):
    """A worker process that is (or was) consuming the queue; health counts the fresh ones."""

    __tablename__ = "worker_heartbeats"

    hostname: Mapped[str] = mapped_column(sa.String(200), primary_key=True)
    pid: Mapped[int] = mapped_column(sa.Integer)
    queue: Mapped[str] = mapped_column(sa.String(200))
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(default=utcnow)


# --- history (migration 0004) ----------------------------------------------------------

TRACK_STATUSES = ("open", "gone", "accepted")
"""open: seen in the segment's latest comparison; gone: a later comparison of the same
reference no longer shows it; accepted: a new reference was chosen while it was open (the
reference now holds it)."""
TRACK_STATES = ("new", "persisting", "growing")
"""What an anomaly is in its track: first seen, seen again, seen again and larger."""


class AnomalyTrack(Base):
    """One object followed through a segment's runs: the anomalies of successive comparisons
    against the same reference that lie where it lay (``backend.services.history``)."""

    __tablename__ = "anomaly_tracks"
    __table_args__ = (_one_of("status", TRACK_STATUSES),)

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    reference_scan_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("scans.id", ondelete="SET NULL")
    )
    status: Mapped[str] = mapped_column(sa.String(16), default="open", index=True)
    kind: Mapped[str] = mapped_column(sa.String(16))
    """The kind of its latest anomaly."""
    chainage_m: Mapped[float] = mapped_column(sa.Float)
    centroid: Mapped[list[float]] = mapped_column(JSONType)
    size_m: Mapped[float] = mapped_column(sa.Float)
    """Largest bounding-box extent of its latest anomaly."""
    max_deviation_m: Mapped[float] = mapped_column(sa.Float)
    peak_deviation_m: Mapped[float] = mapped_column(sa.Float)
    """The largest max deviation over all its anomalies."""
    occurrences: Mapped[int] = mapped_column(sa.Integer, default=1)
    first_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    last_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    ended_comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    """The comparison that no longer showed it (status gone)."""
    reference_change_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("reference_changes.id", ondelete="SET NULL")
    )
    """The re-baselining that accepted it (status accepted)."""
    first_seen_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None]


class ReferenceChange(Base):
    """A segment's reference replaced: by whom, why, and from which comparison. Rows are never
    changed or deleted, so the old references and the reasons stay on record."""

    __tablename__ = "reference_changes"

    id: Mapped[int] = mapped_column(primary_key=True)
    segment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("segments.id", ondelete="CASCADE"), index=True
    )
    previous_scan_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("scans.id", ondelete="SET NULL")
    )
    scan_id: Mapped[int | None] = mapped_column(sa.ForeignKey("scans.id", ondelete="SET NULL"))
    comparison_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("comparisons.id", ondelete="SET NULL")
    )
    """The comparison accepted as the new reference (None: a scan chosen directly)."""
    reason: Mapped[str] = mapped_column(sa.Text, default="")
    changed_by: Mapped[str] = mapped_column(sa.String(200), default="")
    changed_by_token_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("api_tokens.id", ondelete="SET NULL")
    )
    changed_at: Mapped[datetime] = mapped_column(default=utcnow)
