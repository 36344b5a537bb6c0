"""The revisions, one chain for SQLite and PostgreSQL (Alembic skips this file)."""
