"""Movers and scanner geometry: mover records, each scan's geometry and mover, each comparison's.

Revision ID: 0003
Revises: 0002
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "movers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("description", sa.Text(), nullable=False),
        sa.Column("sensor", JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_movers")),
        sa.UniqueConstraint("name", name=op.f("uq_movers_name")),
    )
    # Batch mode: SQLite adds a foreign key only by rebuilding the table.
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.add_column(sa.Column("mover_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("geometry", JSON, nullable=True))
        batch_op.create_index(batch_op.f("ix_scans_mover_id"), ["mover_id"], unique=False)
        batch_op.create_foreign_key(
            batch_op.f("fk_scans_mover_id_movers"),
            "movers",
            ["mover_id"],
            ["id"],
            ondelete="SET NULL",
        )
    with op.batch_alter_table("comparisons", schema=None) as batch_op:
        batch_op.add_column(sa.Column("geometry", JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("comparisons", schema=None) as batch_op:
        batch_op.drop_column("geometry")
    with op.batch_alter_table("scans", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_scans_mover_id_movers"), type_="foreignkey")
        batch_op.drop_index(batch_op.f("ix_scans_mover_id"))
        batch_op.drop_column("geometry")
        batch_op.drop_column("mover_id")
    op.drop_table("movers")
