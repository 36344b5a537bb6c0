"""Engine, sessions, the migration gate (SQLite embedded, PostgreSQL distributed), and the two
query helpers every service uses: load-or-404 and one page of a query."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.orm import Session, sessionmaker

import migrations
from backend.core.errors import not_found
from backend.core.settings import Settings

T = TypeVar("T")

MIGRATIONS_DIR = Path(migrations.__file__).resolve().parent
"""The migrations as installed: beside the package in a checkout, in site-packages from a wheel."""


class UnmigratedDatabaseError(RuntimeError):
    """The database schema is not at the head revision of migrations/."""


def make_engine(settings: Settings) -> sa.Engine:
    """An engine for the configured database; SQLite gets WAL, a busy timeout and FK checks."""
    url = settings.sqlalchemy_url
    if url.startswith("sqlite"):
        settings.data_path.mkdir(parents=True, exist_ok=True)
        engine = sa.create_engine(url, connect_args={"timeout": 30})

        @sa.event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
            # The API and the worker processes share the file: WAL lets readers run beside
            # the one writer, and the timeout makes a writer wait instead of failing.
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA busy_timeout=30000")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        return engine
    return sa.create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=10)


def make_sessionmaker(engine: sa.Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits on success and rolls back on error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def alembic_config(settings: Settings) -> Config:
    """Alembic's config built in code (no alembic.ini needed), pointed at this deployment's
    database and at the migrations package wherever it is installed."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("path_separator", "os")
    config.attributes["sqlalchemy_url"] = settings.sqlalchemy_url
    # Called from the service: keep its logging as it is.
    config.attributes["skip_logging"] = True
    return config


def migrate(settings: Settings, revision: str = "head") -> None:
    """``alembic upgrade <revision>`` on the configured database."""
    if settings.embedded:
        settings.data_path.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(settings), revision)


def downgrade(settings: Settings, revision: str = "base") -> None:
    command.downgrade(alembic_config(settings), revision)


def migration_state(settings: Settings, engine: sa.Engine) -> tuple[set[str], set[str]]:
    """(revisions the database is at, head revisions of migrations/)."""
    heads = set(ScriptDirectory.from_config(alembic_config(settings)).get_heads())
    with engine.connect() as connection:
        current = set(MigrationContext.configure(connection).get_current_heads())
    return current, heads


def ensure_migrated(settings: Settings, engine: sa.Engine) -> None:
    """Refuse an unmigrated database, or migrate it when ``auto_migrate`` says so."""
    current, heads = migration_state(settings, engine)
    if current == heads:
        return
    if settings.auto_migrate:
        migrate(settings)
        return
    where = "the embedded SQLite database" if settings.embedded else "the database"
    at = ", ".join(sorted(current)) or "no revision (empty database)"
    raise UnmigratedDatabaseError(
        f"{where} is not migrated: it is at {at}, migrations/ is at {', '.join(sorted(heads))}. "
        f"Run `tubewatch migrate --data-dir {settings.data_dir}` (or `alembic upgrade head`), "
        "or set TUBEWATCH_AUTO_MIGRATE=1 to migrate at start-up."
    )


def wait_for_database(engine: sa.Engine, timeout_s: float = 60.0) -> None:
    """Block until the database answers (the prestart step of a container)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with engine.connect() as connection:
                connection.execute(sa.text("SELECT 1"))
            return
        except sa.exc.OperationalError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def get_or_404(session: Session, model: type[T], ident: int) -> T:
    """The row of ``model`` with primary key ``ident``; a 404 naming it when there is none."""
    obj = session.get(model, ident)
    if obj is None:
        raise not_found(getattr(model, "__tablename__", model.__name__).rstrip("s"), ident)
    return obj


def page(session: Session, query: sa.Select[Any], skip: int, limit: int) -> tuple[list[Any], int]:
    """One page of a query and the total count."""
    total = session.scalar(sa.select(sa.func.count()).select_from(query.order_by(None).subquery()))
    rows = list(session.scalars(query.offset(skip).limit(limit)))
    return rows, int(total or 0)
