"""Migrations up and down on SQLite and PostgreSQL, and the gate on unmigrated databases."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.core.db import UnmigratedDatabaseError, downgrade, migrate
from backend.models import Base
from tests.backend.stack import MODES, ROOT, auth, make_stack

TABLES = {
    "api_tokens", "tubes", "segments", "scans", "comparisons", "anomalies", "artefacts",
    "worker_heartbeats",
    # 0002: alarms and webhooks
    "alarm_rules", "alarms", "webhook_endpoints", "webhook_messages", "webhook_attempts",
    # 0003: movers
    "movers",
    # 0004: history
    "anomaly_tracks", "reference_changes",
}  # fmt: skip


def _tables(engine: sa.Engine) -> set[str]:
    return set(sa.inspect(engine).get_table_names())


@pytest.mark.parametrize("mode", MODES)
def test_migrations_go_up_and_down_and_match_the_models(mode: str, tmp_path: Path) -> None:
    with make_stack(mode, tmp_path, migrated=False) as stack:
        engine = stack.engine()
        try:
            migrate(stack.settings)
            assert _tables(engine) >= TABLES
            with engine.connect() as conn:
                # The models and the migrations describe the same schema.
                assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
            downgrade(stack.settings, "base")
            assert _tables(engine) - {"alembic_version"} == set()
            migrate(stack.settings)  # and up again
            assert _tables(engine) >= TABLES
        finally:
            engine.dispose()


@pytest.mark.parametrize("mode", MODES)
def test_the_api_refuses_an_unmigrated_database_and_says_what_to_run(
    mode: str, tmp_path: Path
) -> None:
    with make_stack(mode, tmp_path, migrated=False) as stack:
        with pytest.raises(UnmigratedDatabaseError) as err, TestClient(create_app(stack.settings)):
            pass
        assert "not migrated" in str(err.value) and "tubewatch migrate" in str(err.value)
        assert "TUBEWATCH_AUTO_MIGRATE" in str(err.value)
        settings = stack.settings.model_copy(update={"auto_migrate": True})
        with TestClient(create_app(settings)) as client:
            admin = auth(stack.token("admin"))
            assert client.get("/api/v1/health", headers=admin).json()["migrations"] == "at head"


def test_migrate_command_on_an_embedded_data_dir(tmp_path: Path) -> None:
    with make_stack("embedded", tmp_path / "d", migrated=False) as stack:
        out = subprocess.run(
            [sys.executable, "-m", "backend.cli", "migrate", "--data-dir", str(stack.data_dir)],
            env=stack.env, cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert "migrated to head" in out.stdout
        engine = stack.engine()
        assert _tables(engine) >= TABLES
        engine.dispose()
        assert (stack.data_dir / "tubewatch.sqlite").is_file()


def test_a_later_migration_can_chain_after_the_service_tables() -> None:
    """Later helpers add tables in their own migrations: the head chain starts at 0001."""
    from alembic.script import ScriptDirectory

    from backend.core.db import alembic_config
    from backend.core.settings import Settings

    script = ScriptDirectory.from_config(alembic_config(Settings(database_url=None)))
    revisions = {r.revision: r for r in script.walk_revisions()}
    assert revisions["0001"].down_revision is None
    assert revisions["0002"].down_revision == "0001"
    assert revisions["0003"].down_revision == "0002"
    assert revisions["0004"].down_revision == "0003"
    assert len(script.get_heads()) == 1


@pytest.mark.postgres
def test_serve_refuses_an_unmigrated_postgresql_database(tmp_path: Path) -> None:
    with make_stack("postgres", tmp_path, migrated=False) as stack:
        out = subprocess.run(
            [sys.executable, "-m", "backend.cli", "serve", "--port", "0", "--workers", "0",
             "--no-viewer"],
            env=stack.env, cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert out.returncode == 2, (out.stdout, out.stderr)
        assert "is not migrated" in out.stderr and "tubewatch migrate" in out.stderr
