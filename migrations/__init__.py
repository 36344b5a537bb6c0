"""Alembic migrations, shipped in the package so any install can migrate (``backend.core.db``
builds Alembic's config from this folder; ``alembic.ini`` serves only a source checkout)."""
