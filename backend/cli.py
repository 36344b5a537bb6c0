"""``tubewatch serve | token create | migrate | worker``: running the service.

``main(argv)`` is what ``tubewatch <command> ...`` dispatches to. Embedded by default: the
SQLite database, the local broker and the stored files all live under ``--data-dir``; set
DATABASE_URL (PostgreSQL) and REDIS_URL to share them between machines instead.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Sequence
from pathlib import Path

from backend.core.logs import configure_logging
from backend.core.settings import Settings

log = logging.getLogger("tubewatch.serve")


def _settings(args: argparse.Namespace) -> Settings:
    """Settings from the environment, with --data-dir exported for the worker processes."""
    if getattr(args, "data_dir", None):
        os.environ["TUBEWATCH_DATA_DIR"] = str(Path(args.data_dir).expanduser().resolve())
    settings = Settings()
    os.environ["TUBEWATCH_DATA_DIR"] = str(settings.data_path)
    return settings


def _describe(settings: Settings) -> str:
    store = (
        f", files in s3://{settings.s3_bucket}/{settings.s3_prefix.lstrip('/')}"
        if settings.storage == "s3"
        else ""
    )
    if settings.embedded:
        return f"embedded: SQLite and a local broker in {settings.data_path}{store}"
    broker = "Redis" if settings.uses_redis else settings.celery_broker_url.split("://")[0]
    database = settings.sqlalchemy_url.split("@")[-1]
    return f"distributed: database {database}, broker {broker}{store}"


def _check_or_migrate(settings: Settings, migrate: bool | None) -> int:
    from backend.core.db import UnmigratedDatabaseError, ensure_migrated, make_engine
    from backend.core.db import migrate as run_migrations

    # The embedded database belongs to this data directory alone: bring it up to date.
    if migrate or (migrate is None and (settings.embedded or settings.auto_migrate)):
        run_migrations(settings)
        return 0
    engine = make_engine(settings)
    try:
        ensure_migrated(settings, engine)
    except UnmigratedDatabaseError as exc:
        print(f"tubewatch: {exc}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    return 0


# --- worker processes -------------------------------------------------------------------


def _die_with_parent() -> None:
    """In the child: receive SIGTERM when the parent dies (Linux), so no worker is orphaned."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def worker_command(concurrency: int, hostname: str | None = None) -> list[str]:
    """The command line of a worker process (run as a module: the backend never imports it)."""
    cmd = [sys.executable, "-m", "worker", "--concurrency", str(concurrency)]
    if hostname:
        cmd += ["--hostname", hostname]
    return cmd


def start_worker(
    concurrency: int, hostname: str | None = None, log_path: Path | None = None
) -> subprocess.Popen[bytes]:
    return start_process(worker_command(concurrency, hostname), log_path)


def stop_process(process: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    """SIGTERM (Celery's warm shutdown), then SIGKILL after ``timeout_s``."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def viewer_command(api_url: str, host: str, port: int) -> list[str]:
    """The command line of the viewer process (``tubewatch viewer``, run as a module)."""
    return [sys.executable, "-m", "frontend.viewer", "--api", api_url]  + [
        "--host", host, "--port", str(port),
    ]  # fmt: skip


def start_process(cmd: list[str], log_path: Path | None = None) -> subprocess.Popen[bytes]:
    out = log_path.open("ab") if log_path else None
    return subprocess.Popen(
        cmd,
        env=os.environ.copy(),
        stdout=out,
        stderr=subprocess.STDOUT if out else None,
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )


class ProcessKeeper:
    """Runs a subprocess (the worker, the viewer) beside the API and restarts it if it dies."""

    def __init__(self, name: str, cmd: list[str], log_path: Path | None) -> None:
        self.name, self.cmd, self.log_path = name, cmd, log_path
        self.process = start_process(cmd, log_path)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name=f"{name}-keeper", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        delay = 1.0
        while not self._stop.wait(1.0):
            code = self.process.poll()
            if code is None:
                continue
            print(f"tubewatch: the {self.name} exited ({code}); restarting in {delay:.0f} s")
            if self._stop.wait(delay):
                return
            delay = min(delay * 2, 60.0)
            self.process = start_process(self.cmd, self.log_path)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        stop_process(self.process)


class WorkerKeeper(ProcessKeeper):
    """The worker beside the API, under one hostname across restarts."""

    def __init__(self, concurrency: int, log_path: Path | None) -> None:
        self.concurrency = concurrency
        self.hostname = f"tw-{uuid.uuid4().hex[:8]}@%h"
        super().__init__("worker", worker_command(concurrency, self.hostname), log_path)


# --- commands ---------------------------------------------------------------------------


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from backend.api.app import create_app

    settings = _settings(args)
    if args.viewer_port is not None:
        # Links point at the viewer this command starts (unless TUBEWATCH_VIEWER_URL says).
        os.environ["TUBEWATCH_VIEWER_PORT"] = str(args.viewer_port)
        settings = settings.model_copy(update={"viewer_port": args.viewer_port})
    configure_logging(settings.log_format, settings.log_level)
    code = _check_or_migrate(settings, args.migrate)
    if code:
        return code
    keepers: list[ProcessKeeper] = []
    if args.workers > 0:
        log_path = settings.data_path / "worker.log" if settings.embedded else None
        keepers.append(WorkerKeeper(args.workers, log_path))
    local_host = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
    local = f"http://{local_host}:{args.port}"
    if args.viewer:
        # The viewer reads the API over loopback; who may frame it: TUBEWATCH_PUBLIC_URL.
        cmd = viewer_command(local, args.host, settings.viewer_port)
        keepers.append(ProcessKeeper("viewer", cmd, None))
    for line in serve_banner(settings, local, args.workers, args.viewer):
        print(line, flush=True)
    # uvicorn shuts down on SIGTERM / SIGINT, then raises the signal again for the handler
    # that was there before it: make that one end this function cleanly, worker included.
    previous = {sig: signal.signal(sig, _stop_serving) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        # Our handler and format for uvicorn's own lines; our access line replaces its.
        uvicorn.run(
            create_app(settings),
            host=args.host,
            port=args.port,
            log_config=None,
            access_log=False,
        )
    except _StopServingError:
        pass
    finally:
        for keeper in reversed(keepers):
            keeper.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def serve_banner(settings: Settings, url: str, workers: int, viewer: bool) -> list[str]:
    """What ``tubewatch serve`` prints first: where a person goes for each part."""
    viewer_line = (
        f"{settings.viewer_base_url}/view/<ticket> (opened from the dashboard)"
        if viewer
        else f"not started here (--no-viewer); links point to {settings.viewer_base_url}"
    )
    return [
        f"TubeWatch API on {url}",
        f"  dashboard  {url}/dashboard/",
        f"  API        {url}/api/v1 (bearer tokens: tubewatch token create)",
        f"  docs       {url}/docs (Swagger UI), {url}/redoc (ReDoc), {url}/openapi.json",
        f"  viewer     {viewer_line}",
        f"  {_describe(settings)}; {workers} worker process(es)",
    ]


class _StopServingError(Exception):
    pass


def _stop_serving(signum: int, _frame: object) -> None:
    raise _StopServingError(signal.Signals(signum).name)


def create_admin_token(settings: Settings, role: str = "admin", name: str = "") -> str:
    """A new token of ``role``; returns the secret (stored only as its sha256)."""
    from backend.core.db import make_engine, make_sessionmaker
    from backend.core.security import create_token

    engine = make_engine(settings)
    try:
        with make_sessionmaker(engine)() as session:
            _, secret = create_token(session, role=role, name=name)
            session.commit()
    finally:
        engine.dispose()
    return secret


def cmd_token_create(args: argparse.Namespace) -> int:
    settings = _settings(args)
    code = _check_or_migrate(settings, None)
    if code:
        return code
    print(create_admin_token(settings, args.role, args.name or ""))
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    from backend.core.db import downgrade, migrate

    settings = _settings(args)
    if args.downgrade:
        downgrade(settings, args.downgrade)
        print(f"downgraded to {args.downgrade} ({_describe(settings)})")
    else:
        migrate(settings, args.revision)
        print(f"migrated to {args.revision} ({_describe(settings)})")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    settings = _settings(args)
    code = _check_or_migrate(settings, None)
    if code:
        return code
    print(f"TubeWatch worker, {_describe(settings)}", flush=True)
    process = start_worker(args.concurrency)
    try:
        return process.wait()
    except KeyboardInterrupt:
        stop_process(process)
        return 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tubewatch", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def data_dir(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--data-dir",
            help="files, and in embedded mode the database and broker (default ./data, "
            "or TUBEWATCH_DATA_DIR)",
        )

    serve = sub.add_parser("serve", help="the API and a worker")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    data_dir(serve)
    serve.add_argument(
        "--workers", type=int, default=1, help="concurrent comparisons of the worker (0: none)"
    )
    serve.add_argument(
        "--viewer",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="start the 3D viewer beside the API (--no-viewer: run it elsewhere)",
    )
    serve.add_argument(
        "--viewer-port",
        type=int,
        default=None,
        help="the viewer's port (default TUBEWATCH_VIEWER_PORT or 8080)",
    )
    serve.add_argument(
        "--migrate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="migrate at start (default: yes for the embedded database, else no)",
    )
    serve.set_defaults(func=cmd_serve)

    token = sub.add_parser("token", help="API tokens")
    token_sub = token.add_subparsers(dest="token_command", required=True)
    create = token_sub.add_parser("create", help="print a new token")
    create.add_argument("--role", required=True, choices=("mover", "operator", "admin"))
    create.add_argument("--name", default="")
    data_dir(create)
    create.set_defaults(func=cmd_token_create)

    migrate = sub.add_parser("migrate", help="alembic upgrade head")
    data_dir(migrate)
    migrate.add_argument("--revision", default="head")
    migrate.add_argument("--downgrade", metavar="REVISION", help="downgrade instead (e.g. base)")
    migrate.set_defaults(func=cmd_migrate)

    worker = sub.add_parser("worker", help="a Celery worker process")
    data_dir(worker)
    worker.add_argument("--concurrency", type=int, default=1)
    worker.set_defaults(func=cmd_worker)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return int(args.func(args))
    except ValueError as exc:  # e.g. settings refusing a default secret
        print(f"tubewatch: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
