"""History: anomaly tracks across runs, the record of reference changes, each run's own tube.

Revision ID: 0004
Revises: 0003
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "reference_changes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("segment_id", sa.Integer(), nullable=False),
        sa.Column("previous_scan_id", sa.Integer(), nullable=True),
        sa.Column("scan_id", sa.Integer(), nullable=True),
        sa.Column("comparison_id", sa.Integer(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("changed_by", sa.String(length=200), nullable=False),
        sa.Column("changed_by_token_id", sa.Integer(), nullable=True),
        sa.Column("changed_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["segment_id"],
            ["segments.id"],
            name=op.f("fk_reference_changes_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["previous_scan_id"],
            ["scans.id"],
            name=op.f("fk_reference_changes_previous_scan_id_scans"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["scan_id"],
            ["scans.id"],
            name=op.f("fk_reference_changes_scan_id_scans"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["comparison_id"],
            ["comparisons.id"],
            name=op.f("fk_reference_changes_comparison_id_comparisons"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["changed_by_token_id"],
            ["api_tokens.id"],
            name=op.f("fk_reference_changes_changed_by_token_id_api_tokens"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_reference_changes")),
    )
    op.create_index(
        op.f("ix_reference_changes_segment_id"), "reference_changes", ["segment_id"], unique=False
    )
    op.create_table(
        "anomaly_tracks",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("segment_id", sa.Integer(), nullable=False),
        sa.Column("reference_scan_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("chainage_m", sa.Float(), nullable=False),
        sa.Column("centroid", JSON, nullable=False),
        sa.Column("size_m", sa.Float(), nullable=False),
        sa.Column("max_deviation_m", sa.Float(), nullable=False),
        sa.Column("peak_deviation_m", sa.Float(), nullable=False),
        sa.Column("occurrences", sa.Integer(), nullable=False),
        sa.Column("first_comparison_id", sa.Integer(), nullable=True),
        sa.Column("last_comparison_id", sa.Integer(), nullable=True),
        sa.Column("ended_comparison_id", sa.Integer(), nullable=True),
        sa.Column("reference_change_id", sa.Integer(), nullable=True),
        sa.Column("first_seen_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_seen_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "status IN ('open', 'gone', 'accepted')",
            name=op.f("ck_anomaly_tracks_status_allowed"),
        ),
        sa.ForeignKeyConstraint(
            ["segment_id"],
            ["segments.id"],
            name=op.f("fk_anomaly_tracks_segment_id_segments"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["reference_scan_id"],
            ["scans.id"],
            name=op.f("fk_anomaly_tracks_reference_scan_id_scans"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["first_comparison_id"],
            ["comparisons.id"],
            name=op.f("fk_anomaly_tracks_first_comparison_id_comparisons"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["last_comparison_id"],
            ["comparisons.id"],
            name=op.f("fk_anomaly_tracks_last_comparison_id_comparisons"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["ended_comparison_id"],
            ["comparisons.id"],
            name=op.f("fk_anomaly_tracks_ended_comparison_id_comparisons"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["reference_change_id"],
            ["reference_changes.id"],
            name=op.f("fk_anomaly_tracks_reference_change_id_reference_changes"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_anomaly_tracks")),
    )
    op.create_index(
        op.f("ix_anomaly_tracks_segment_id"), "anomaly_tracks", ["segment_id"], unique=False
    )
    op.create_index(op.f("ix_anomaly_tracks_status"), "anomaly_tracks", ["status"], unique=False)
    # Batch mode: SQLite adds a foreign key only by rebuilding the table.
    with op.batch_alter_table("anomalies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("track_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("track_state", sa.String(length=16), nullable=True))
        batch_op.create_index(batch_op.f("ix_anomalies_track_id"), ["track_id"], unique=False)
        batch_op.create_foreign_key(
            batch_op.f("fk_anomalies_track_id_anomaly_tracks"),
            "anomaly_tracks",
            ["track_id"],
            ["id"],
            ondelete="SET NULL",
        )
    with op.batch_alter_table("comparisons", schema=None) as batch_op:
        batch_op.add_column(sa.Column("scan_tube_summary", JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("comparisons", schema=None) as batch_op:
        batch_op.drop_column("scan_tube_summary")
    with op.batch_alter_table("anomalies", schema=None) as batch_op:
        batch_op.drop_constraint(
            batch_op.f("fk_anomalies_track_id_anomaly_tracks"), type_="foreignkey"
        )
        batch_op.drop_index(batch_op.f("ix_anomalies_track_id"))
        batch_op.drop_column("track_state")
        batch_op.drop_column("track_id")
    op.drop_index(op.f("ix_anomaly_tracks_status"), table_name="anomaly_tracks")
    op.drop_index(op.f("ix_anomaly_tracks_segment_id"), table_name="anomaly_tracks")
    op.drop_table("anomaly_tracks")
    op.drop_index(op.f("ix_reference_changes_segment_id"), table_name="reference_changes")
    op.drop_table("reference_changes")
